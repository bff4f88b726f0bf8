//! The on-disk store: one writer appending episodes, readers in any process.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use super::log::{decode_all, encode, find_record_after, tail_is_torn, Extent, Record};
use super::schema::Schema;
use super::source::Source;
use crate::{Error, Result};

const SCHEMA_FILE: &str = "schema.json";
const LOG_FILE: &str = "commits.log";
const LOCK_FILE: &str = "LOCK";

fn io(path: &Path, what: &str) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.display().to_string();
    let what = what.to_owned();
    move |e| Error::Io {
        path,
        message: format!("{what}: {e}"),
    }
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir, "syncing the directory"))
}

/// An episode being written.
#[derive(Debug)]
struct OpenEpisode {
    meta: serde_json::Value,
    steps: u64,
    crcs: Vec<crc32fast::Hasher>,
}

/// The writer's half: the lock, append handles and the committed ends.
#[derive(Debug)]
struct Writer {
    _lock: File,
    log: File,
    segments: Vec<BufWriter<File>>,
    /// Committed end of each segment; an open episode's bytes lie past it.
    ends: Vec<u64>,
    open: Option<OpenEpisode>,
}

/// An episode store opened for reading, or for reading and appending.
#[derive(Debug)]
pub struct Store {
    dir: PathBuf,
    schema: Schema,
    segments: Vec<File>,
    records: Vec<Record>,
    log_consumed: u64,
    writer: Option<Writer>,
}

impl Store {
    /// Creates a store at `dir` (which must not exist, or be an empty directory) and opens it
    /// for writing.
    ///
    /// # Errors
    /// [`Error::State`] when `dir` holds anything, [`Error::Io`] when it cannot be created.
    pub fn create(dir: &Path, schema: Schema) -> Result<Self> {
        if dir.exists() {
            let mut entries = fs::read_dir(dir).map_err(io(dir, "reading the directory"))?;
            if entries.next().is_some() {
                return Err(Error::State(format!(
                    "{} already exists and is not empty; open it instead, or pick a new path",
                    dir.display()
                )));
            }
        }
        fs::create_dir_all(dir).map_err(io(dir, "creating the store directory"))?;
        for f in &schema.fields {
            let p = dir.join(format!("{}.seg", f.name));
            File::create(&p).map_err(io(&p, "creating a segment"))?;
        }
        let log = dir.join(LOG_FILE);
        File::create(&log).map_err(io(&log, "creating the commit log"))?;
        // The schema goes last and atomically: its presence marks a complete store.
        let tmp = dir.join(format!("{SCHEMA_FILE}.tmp"));
        let text = serde_json::to_vec_pretty(&schema).unwrap_or_default();
        let mut f = File::create(&tmp).map_err(io(&tmp, "writing the schema"))?;
        f.write_all(&text)
            .and_then(|()| f.sync_all())
            .map_err(io(&tmp, "writing the schema"))?;
        fs::rename(&tmp, dir.join(SCHEMA_FILE)).map_err(io(dir, "committing the schema"))?;
        sync_dir(dir)?;
        Self::open(dir, true)
    }

    /// Opens an existing store; with `writable`, takes the writer's lock and truncates the
    /// uncommitted tail a killed writer may have left.
    ///
    /// # Errors
    /// [`Error::Io`] when `dir` is not a store, [`Error::State`] when another process holds the
    /// writer's lock.
    pub fn open(dir: &Path, writable: bool) -> Result<Self> {
        let schema_path = dir.join(SCHEMA_FILE);
        let text = fs::read(&schema_path).map_err(io(
            &schema_path,
            "reading the schema (is this an episode store?)",
        ))?;
        let schema: Schema = serde_json::from_slice(&text).map_err(|e| Error::Io {
            path: schema_path.display().to_string(),
            message: format!("the schema is not valid: {e}"),
        })?;
        if schema.version != 1 {
            return Err(Error::SchemaMismatch(format!(
                "{} is format version {}; this lifd reads version 1",
                dir.display(),
                schema.version
            )));
        }
        let mut segments = Vec::with_capacity(schema.fields.len());
        for f in &schema.fields {
            let p = dir.join(format!("{}.seg", f.name));
            segments.push(File::open(&p).map_err(io(&p, "opening a segment"))?);
        }
        let mut store = Self {
            dir: dir.to_owned(),
            schema,
            segments,
            records: Vec::new(),
            log_consumed: 0,
            writer: None,
        };
        if writable {
            store.take_writer()?;
        } else {
            store.refresh()?;
        }
        Ok(store)
    }

    fn take_writer(&mut self) -> Result<()> {
        let lock_path = self.dir.join(LOCK_FILE);
        let lock = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(io(&lock_path, "opening the lock"))?;
        lock.try_lock().map_err(|_| {
            Error::State(format!(
                "{} is open for writing by another process; one writer at a time",
                self.dir.display()
            ))
        })?;
        // Under the lock, the log read now is final: cut everything past it.
        let log_path = self.dir.join(LOG_FILE);
        let bytes = fs::read(&log_path).map_err(io(&log_path, "reading the commit log"))?;
        let (records, used) = decode_all(&bytes);
        if !tail_is_torn(&bytes[used..]) && find_record_after(&bytes, used).is_none() {
            // A whole record that fails its checks is damage, not an interrupted append.
            return Err(Error::Corrupt {
                episode: records.len() as u64,
                field: LOG_FILE.into(),
                detail: format!(
                    "the commit log's last {} bytes are a damaged record, not an interrupted \
                     append; refusing to truncate it (open read-only to read the {} intact \
                     episodes)",
                    bytes.len() - used,
                    records.len()
                ),
            });
        }
        if let Some(at) = find_record_after(&bytes, used) {
            // Not a torn tail: intact commits follow the damage. Cutting here would delete them.
            return Err(Error::Corrupt {
                episode: records.len() as u64,
                field: LOG_FILE.into(),
                detail: format!(
                    "the commit log is damaged at byte {used} but intact records follow at byte \
                     {at}; refusing to truncate it (open read-only to read the episodes before \
                     the damage)"
                ),
            });
        }
        let log = OpenOptions::new()
            .write(true)
            .open(&log_path)
            .map_err(io(&log_path, "opening"))?;
        log.set_len(used as u64)
            .map_err(io(&log_path, "truncating an uncommitted tail"))?;
        let mut ends = vec![0_u64; self.schema.fields.len()];
        if let Some(last) = records.last() {
            for (end, x) in ends.iter_mut().zip(&last.extents) {
                *end = x.offset + x.bytes;
            }
        }
        let mut segments = Vec::with_capacity(ends.len());
        for (f, &end) in self.schema.fields.iter().zip(&ends) {
            let p = self.dir.join(format!("{}.seg", f.name));
            let mut seg = OpenOptions::new()
                .write(true)
                .open(&p)
                .map_err(io(&p, "opening"))?;
            let have = seg.metadata().map_err(io(&p, "reading the size"))?.len();
            if have < end {
                // Committed bytes are missing: growing the file would hide that behind zeros.
                return Err(Error::Corrupt {
                    episode: records.len().saturating_sub(1) as u64,
                    field: f.name.clone(),
                    detail: format!(
                        "the segment holds {have} bytes but the commits need {end}; it was \
                         truncated (open read-only to read the intact episodes)"
                    ),
                });
            }
            seg.set_len(end)
                .map_err(io(&p, "truncating an uncommitted tail"))?;
            seg.seek(SeekFrom::Start(end)).map_err(io(&p, "seeking"))?;
            seg.sync_all().map_err(io(&p, "syncing"))?;
            segments.push(BufWriter::with_capacity(1 << 20, seg));
        }
        let mut log = log;
        log.seek(SeekFrom::End(0))
            .map_err(io(&log_path, "seeking"))?;
        log.sync_all().map_err(io(&log_path, "syncing"))?;
        self.log_consumed = used as u64;
        self.records = records;
        self.writer = Some(Writer {
            _lock: lock,
            log,
            segments,
            ends,
            open: None,
        });
        Ok(())
    }

    /// Reads records committed since the last call; returns how many episodes are visible.
    ///
    /// # Errors
    /// [`Error::Io`] when the log cannot be read.
    pub fn refresh(&mut self) -> Result<usize> {
        if self.writer.is_some() {
            return Ok(self.records.len());
        }
        let log_path = self.dir.join(LOG_FILE);
        let mut f = File::open(&log_path).map_err(io(&log_path, "opening the commit log"))?;
        f.seek(SeekFrom::Start(self.log_consumed))
            .map_err(io(&log_path, "seeking"))?;
        let mut tail = Vec::new();
        f.read_to_end(&mut tail)
            .map_err(io(&log_path, "reading the commit log"))?;
        let (records, used) = decode_all(&tail);
        self.records.extend(records);
        self.log_consumed += used as u64;
        Ok(self.records.len())
    }

    /// The schema.
    #[must_use]
    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// The store's directory.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Number of visible (committed) episodes.
    #[must_use]
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether no episode is visible.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Steps of every visible episode.
    #[must_use]
    pub fn lengths(&self) -> Vec<u64> {
        self.records.iter().map(|r| r.steps).collect()
    }

    /// The committed record of episode `i`.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] when `i` is out of range.
    pub fn record(&self, i: usize) -> Result<&Record> {
        self.records.get(i).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "episode index {i} is out of range; the store has {} episodes",
                self.records.len()
            ))
        })
    }

    /// Path of field `f`'s segment file (for memory-mapping an extent).
    #[must_use]
    pub fn segment_path(&self, f: usize) -> PathBuf {
        self.dir.join(format!("{}.seg", self.schema.fields[f].name))
    }

    /// Copies steps `start..start + steps` of field `f` of episode `i` into `out`.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for a range outside the episode or a wrong `out` length,
    /// [`Error::Io`] for a failed read.
    pub fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()> {
        let r = self.record(i)?;
        let step = self.schema.fields[f].step_bytes() as u64;
        if start + steps > r.steps || out.len() as u64 != steps * step {
            return Err(Error::InvalidArgument(format!(
                "steps {start}..{} of episode {i} (length {}) into {} bytes",
                start + steps,
                r.steps,
                out.len()
            )));
        }
        let at = r.extents[f].offset + start * step;
        self.segments[f]
            .read_exact_at(out, at)
            .map_err(io(&self.segment_path(f), "reading"))
    }

    /// Recomputes the checksum of every field of episode `i`.
    ///
    /// # Errors
    /// [`Error::Corrupt`] naming the episode and field whose bytes changed.
    pub fn verify(&self, i: usize) -> Result<()> {
        let r = self.record(i)?;
        for (f, (field, x)) in self.schema.fields.iter().zip(&r.extents).enumerate() {
            let mut buf = vec![0_u8; x.bytes as usize];
            self.segments[f]
                .read_exact_at(&mut buf, x.offset)
                .map_err(|e| Error::Corrupt {
                    episode: i as u64,
                    field: field.name.clone(),
                    detail: format!("its bytes cannot be read ({e}); the segment was truncated"),
                })?;
            if crc32fast::hash(&buf) != x.crc32 {
                return Err(Error::Corrupt {
                    episode: i as u64,
                    field: field.name.clone(),
                    detail: "checksum mismatch: the stored bytes changed after commit".into(),
                });
            }
        }
        Ok(())
    }

    fn writer(&mut self) -> Result<&mut Writer> {
        let dir = self.dir.display().to_string();
        self.writer
            .as_mut()
            .ok_or_else(|| Error::State(format!("{dir} is open read-only; open it writable")))
    }

    /// Starts an episode with metadata `meta` (a JSON object).
    ///
    /// # Errors
    /// [`Error::State`] when an episode is already open or the store is read-only.
    pub fn begin_episode(&mut self, meta: serde_json::Value) -> Result<()> {
        let n = self.schema.fields.len();
        let w = self.writer()?;
        if w.open.is_some() {
            return Err(Error::State(
                "an episode is already open; end_episode() or abort_episode() first".into(),
            ));
        }
        w.open = Some(OpenEpisode {
            meta,
            steps: 0,
            crcs: vec![crc32fast::Hasher::new(); n],
        });
        Ok(())
    }

    /// Appends `steps` steps; `fields[k]` holds `steps × step_bytes` bytes of schema field `k`.
    /// Every field is checked before anything is written, so a rejected call writes nothing.
    ///
    /// # Errors
    /// [`Error::State`] outside an episode, [`Error::InvalidArgument`] for a wrong field count,
    /// byte length or a NaN in a field that forbids it, [`Error::Io`] for a failed write.
    pub fn append(&mut self, fields: &[&[u8]], steps: u64) -> Result<()> {
        self.schema.check_steps(fields, steps)?;
        let dir = self.dir.clone();
        let names: Vec<String> = self.schema.fields.iter().map(|f| f.name.clone()).collect();
        let w = self.writer()?;
        let open = w.open.as_mut().ok_or_else(|| {
            Error::State("append outside an episode; call begin_episode(meta) first".into())
        })?;
        let mut failed = None;
        for (k, bytes) in fields.iter().enumerate() {
            if let Err(e) = w.segments[k].write_all(bytes) {
                failed = Some(io(&dir.join(format!("{}.seg", names[k])), "appending")(e));
                break;
            }
            open.crcs[k].update(bytes);
        }
        if let Some(err) = failed {
            // Some fields got this step and others not: the episode cannot be completed.
            let _ = self.abort_episode();
            return Err(Error::State(format!("{err}; the open episode was aborted")));
        }
        open.steps += steps;
        Ok(())
    }

    /// Commits the open episode: syncs its bytes, then appends and syncs its record. Returns
    /// the episode's index.
    ///
    /// # Errors
    /// [`Error::State`] outside an episode or for an episode without steps, [`Error::Io`].
    pub fn end_episode(&mut self) -> Result<u64> {
        let episode = self.records.len() as u64;
        let steps_bytes: Vec<u64> = self
            .schema
            .fields
            .iter()
            .map(|f| f.step_bytes() as u64)
            .collect();
        let dir = self.dir.clone();
        let w = self.writer()?;
        let Some(open) = w.open.take() else {
            return Err(Error::State("end_episode without begin_episode".into()));
        };
        if open.steps == 0 {
            w.open = Some(open);
            return Err(Error::State(
                "the open episode has no steps; append at least one, or abort_episode()".into(),
            ));
        }
        let mut extents = Vec::with_capacity(w.segments.len());
        for (k, seg) in w.segments.iter_mut().enumerate() {
            seg.flush()
                .and_then(|()| seg.get_ref().sync_data())
                .map_err(io(&dir, "syncing"))?;
            let bytes = open.steps * steps_bytes[k];
            extents.push(Extent {
                offset: w.ends[k],
                bytes,
                crc32: open.crcs[k].clone().finalize(),
            });
        }
        let record = Record {
            episode,
            steps: open.steps,
            extents,
            meta: open.meta,
        };
        let frame = encode(&record);
        let log_path = dir.join(LOG_FILE);
        w.log
            .write_all(&frame)
            .map_err(io(&log_path, "appending a commit"))?;
        w.log
            .sync_data()
            .map_err(io(&log_path, "syncing a commit"))?;
        for (end, x) in w.ends.iter_mut().zip(&record.extents) {
            *end = x.offset + x.bytes;
        }
        self.log_consumed += frame.len() as u64;
        self.records.push(record);
        Ok(episode)
    }

    /// Drops the open episode's steps (nothing of it becomes visible).
    ///
    /// # Errors
    /// [`Error::State`] outside an episode, [`Error::Io`].
    pub fn abort_episode(&mut self) -> Result<()> {
        let dir = self.dir.clone();
        let w = self.writer()?;
        if w.open.take().is_none() {
            return Err(Error::State("abort_episode without begin_episode".into()));
        }
        for (seg, &end) in w.segments.iter_mut().zip(&w.ends) {
            seg.flush().map_err(io(&dir, "flushing"))?;
            let f = seg.get_mut();
            f.set_len(end).map_err(io(&dir, "truncating"))?;
            f.seek(SeekFrom::Start(end)).map_err(io(&dir, "seeking"))?;
        }
        Ok(())
    }

    /// Drops the open episode, if any, and gives up writing: the lock is released and the
    /// store stays open for reading.
    ///
    /// # Errors
    /// [`Error::Io`] when truncating an open episode fails.
    pub fn close_writer(&mut self) -> Result<()> {
        if self.in_episode() {
            self.abort_episode()?;
        }
        self.writer = None;
        Ok(())
    }

    /// Whether an episode is open for appending.
    #[must_use]
    pub fn in_episode(&self) -> bool {
        self.writer.as_ref().is_some_and(|w| w.open.is_some())
    }
}

impl Source for Store {
    fn schema(&self) -> &Schema {
        &self.schema
    }

    fn lengths(&self) -> Vec<u64> {
        Store::lengths(self)
    }

    fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()> {
        Store::read(self, i, f, start, steps, out)
    }
}

#[cfg(test)]
mod tests {
    use super::super::schema::{DType, Field};
    use super::*;

    fn schema() -> Schema {
        Schema::new(vec![
            Field {
                name: "rgb".into(),
                dtype: DType::U8,
                shape: vec![2, 2, 3],
                allow_nan: false,
            },
            Field {
                name: "action".into(),
                dtype: DType::F32,
                shape: vec![2],
                allow_nan: false,
            },
        ])
        .unwrap()
    }

    fn step(v: u8) -> (Vec<u8>, Vec<u8>) {
        let a: Vec<u8> = [f32::from(v), -f32::from(v)]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        (vec![v; 12], a)
    }

    #[test]
    fn episodes_round_trip_and_readers_see_only_commits() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("store");
        let mut w = Store::create(&path, schema()).unwrap();
        w.begin_episode(serde_json::json!({"task": "OM"})).unwrap();
        for v in 0..3 {
            let (rgb, a) = step(v);
            w.append(&[&rgb, &a], 1).unwrap();
        }
        let mut r = Store::open(&path, false).unwrap();
        assert_eq!(r.len(), 0);
        assert_eq!(w.end_episode().unwrap(), 0);
        assert_eq!(r.refresh().unwrap(), 1);
        assert_eq!(r.lengths(), vec![3]);
        let mut out = vec![0_u8; 12];
        r.read(0, 0, 2, 1, &mut out).unwrap();
        assert_eq!(out, vec![2; 12]);
        assert_eq!(r.record(0).unwrap().meta["task"], "OM");
        r.verify(0).unwrap();
    }

    #[test]
    fn rejected_appends_write_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let mut w = Store::create(&path, schema()).unwrap();
        let (rgb, a) = step(1);
        assert!(matches!(w.append(&[&rgb, &a], 1), Err(Error::State(_))));
        w.begin_episode(serde_json::json!({})).unwrap();
        let nan: Vec<u8> = [f32::NAN, 0.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert!(w
            .append(&[&rgb, &nan], 1)
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        assert!(w.append(&[&rgb[..5], &a], 1).is_err());
        w.append(&[&rgb, &a], 1).unwrap();
        w.end_episode().unwrap();
        assert_eq!(fs::metadata(path.join("rgb.seg")).unwrap().len(), 12);
    }

    #[test]
    fn a_second_writer_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let _w = Store::create(&path, schema()).unwrap();
        let err = Store::open(&path, true).unwrap_err();
        assert!(err.to_string().contains("another process"), "{err}");
    }

    #[test]
    fn an_abandoned_episode_is_cut_on_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        {
            let mut w = Store::create(&path, schema()).unwrap();
            let (rgb, a) = step(5);
            w.begin_episode(serde_json::json!({})).unwrap();
            w.append(&[&rgb, &a], 1).unwrap();
            w.end_episode().unwrap();
            w.begin_episode(serde_json::json!({})).unwrap();
            w.append(&[&rgb, &a], 1).unwrap();
            // dropped without end_episode: like a killed writer, minus the kill
            let seg = w.writer.as_mut().unwrap();
            seg.segments[0].flush().unwrap();
            seg.log.write_all(b"LFDR\x10\x00").unwrap();
        }
        let w = Store::open(&path, true).unwrap();
        assert_eq!(w.len(), 1);
        assert_eq!(fs::metadata(path.join("rgb.seg")).unwrap().len(), 12);
        w.verify(0).unwrap();
    }

    #[test]
    fn a_flipped_byte_is_reported_with_episode_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let mut w = Store::create(&path, schema()).unwrap();
        for e in 0..2 {
            w.begin_episode(serde_json::json!({})).unwrap();
            let (rgb, a) = step(e);
            w.append(&[&rgb, &a], 1).unwrap();
            w.end_episode().unwrap();
        }
        drop(w);
        let seg = path.join("action.seg");
        let mut bytes = fs::read(&seg).unwrap();
        bytes[9] ^= 1; // episode 1's action
        fs::write(&seg, bytes).unwrap();
        let r = Store::open(&path, false).unwrap();
        r.verify(0).unwrap();
        let err = r.verify(1).unwrap_err();
        assert_eq!(
            err,
            Error::Corrupt {
                episode: 1,
                field: "action".into(),
                detail: "checksum mismatch: the stored bytes changed after commit".into()
            }
        );
    }

    #[test]
    fn a_truncated_segment_is_reported_not_regrown() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let mut w = Store::create(&path, schema()).unwrap();
        w.begin_episode(serde_json::json!({})).unwrap();
        let (rgb, a) = step(3);
        w.append(&[&rgb, &a], 1).unwrap();
        w.end_episode().unwrap();
        drop(w);
        let seg = path.join("rgb.seg");
        OpenOptions::new()
            .write(true)
            .open(&seg)
            .unwrap()
            .set_len(5)
            .unwrap();
        let err = Store::open(&path, true).unwrap_err();
        assert!(
            matches!(err, Error::Corrupt { ref field, .. } if field == "rgb"),
            "{err}"
        );
        assert_eq!(fs::metadata(&seg).unwrap().len(), 5);
        assert!(Store::open(&path, false).unwrap().verify(0).is_err());
    }

    #[test]
    fn create_refuses_a_non_empty_directory_and_open_a_non_store() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("x"), b"1").unwrap();
        assert!(matches!(
            Store::create(dir.path(), schema()),
            Err(Error::State(_))
        ));
        assert!(matches!(
            Store::open(dir.path(), false),
            Err(Error::Io { .. })
        ));
    }
}
