//! The on-disk store: one writer appending episodes, readers in any process.

use std::cell::RefCell;
use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, ErrorKind, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::codec;
use super::log::{
    decode_all, encode, find_record_after, tail_is_torn, Chunks, Extent, Record, MAX_PAYLOAD,
};
use super::schema::{Compression, Schema};
use super::source::Source;
use crate::{Error, Result};

const SCHEMA_FILE: &str = "schema.json";
const LOG_FILE: &str = "commits.log";
const LOCK_FILE: &str = "LOCK";
/// Compressed chunks are read in runs of about this many bytes (at least one chunk): a window
/// is one read, a whole episode a few, and the per-thread buffer stays small.
const READ_RUN: u64 = 4 << 20;

thread_local! {
    /// Each reading thread's buffer for compressed chunks, reused across reads.
    static SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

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
    /// Bytes appended to each segment so far.
    written: Vec<u64>,
    /// The chunk table of each compressed field (None for an uncompressed one).
    chunks: Vec<Option<Chunks>>,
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
    /// Per visible episode and field: where each compressed step's chunk ends, relative to the
    /// extent's offset (empty for an uncompressed field).
    chunk_ends: Vec<Vec<Vec<u64>>>,
    log_consumed: u64,
    writer: Option<Writer>,
}

/// Checks a committed record against the schema and indexes its compressed chunks. A record
/// that passed its checksum but does not fit the schema (a writer bug, or a forged log) is
/// refused here, so reads never index past a table or trust a chunk larger than a step.
fn index_record(schema: &Schema, r: &Record) -> Result<Vec<Vec<u64>>> {
    let corrupt = |field: &str, detail: String| Error::Corrupt {
        episode: r.episode,
        field: field.into(),
        detail,
    };
    if r.extents.len() != schema.fields.len() {
        return Err(corrupt(
            LOG_FILE,
            format!(
                "its commit record has {} extents for {} fields",
                r.extents.len(),
                schema.fields.len()
            ),
        ));
    }
    let mut ends = Vec::with_capacity(r.extents.len());
    for (f, x) in schema.fields.iter().zip(&r.extents) {
        let step = f.step_bytes() as u64;
        match (f.compression, &x.chunks) {
            (Compression::None, None) => {
                if r.steps.checked_mul(step) != Some(x.bytes) {
                    return Err(corrupt(
                        &f.name,
                        format!("its record spans {} bytes for {} steps", x.bytes, r.steps),
                    ));
                }
                ends.push(Vec::new());
            }
            (Compression::None, Some(_)) | (_, None) => {
                return Err(corrupt(
                    &f.name,
                    "its record's chunk table does not fit the field's compression".into(),
                ));
            }
            (_, Some(c)) => {
                if c.sizes.len() as u64 != r.steps || c.crc32.len() as u64 != r.steps {
                    return Err(corrupt(
                        &f.name,
                        format!(
                            "its chunk table lists {} sizes and {} checksums for {} steps",
                            c.sizes.len(),
                            c.crc32.len(),
                            r.steps
                        ),
                    ));
                }
                let mut at = 0_u64;
                let mut e = Vec::with_capacity(c.sizes.len());
                for (k, &size) in c.sizes.iter().enumerate() {
                    if size == 0 || u64::from(size) > step {
                        return Err(corrupt(
                            &f.name,
                            format!("step {k}'s chunk is {size} bytes; a step has {step}"),
                        ));
                    }
                    at += u64::from(size);
                    e.push(at);
                }
                if at != x.bytes {
                    return Err(corrupt(
                        &f.name,
                        format!("its chunks add up to {at} bytes, its extent to {}", x.bytes),
                    ));
                }
                ends.push(e);
            }
        }
    }
    Ok(ends)
}

/// Encodes the steps of a compressed field, in parallel when there are several.
fn encode_steps(compression: Compression, bytes: &[u8], step: usize) -> Vec<Vec<u8>> {
    if bytes.len() <= step {
        return vec![codec::encode(compression, bytes)];
    }
    crate::pool::install(|| {
        bytes
            .par_chunks(step)
            .map(|s| codec::encode(compression, s))
            .collect()
    })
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
        let invalid = |e: &dyn std::fmt::Display| Error::Io {
            path: schema_path.display().to_string(),
            message: format!("the schema is not valid: {e}"),
        };
        let schema: Schema = serde_json::from_slice(&text).map_err(|e| invalid(&e))?;
        let schema = schema.check_stored().map_err(|e| match e {
            Error::SchemaMismatch(m) => Error::SchemaMismatch(format!("{} is {m}", dir.display())),
            other => invalid(&other),
        })?;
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
            chunk_ends: Vec::new(),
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
        let chunk_ends = records
            .iter()
            .map(|r| index_record(&self.schema, r))
            .collect::<Result<Vec<_>>>()?;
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
        self.chunk_ends = chunk_ends;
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
    /// [`Error::Io`] when the log cannot be read, [`Error::Corrupt`] for an intact record that
    /// does not fit the schema (then none of the new records is taken).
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
        // All new records or none: a refused one leaves this handle as it was.
        let ends = records
            .iter()
            .map(|r| index_record(&self.schema, r))
            .collect::<Result<Vec<_>>>()?;
        self.records.extend(records);
        self.chunk_ends.extend(ends);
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
    ///
    /// A compressed field's chunks are checked against their checksums and decoded on the way
    /// (an uncompressed one is copied as stored; [`Store::verify`] checks it).
    ///
    /// # Errors
    /// [`Error::Corrupt`] naming the episode, field and step of a compressed chunk that fails
    /// its checksum, does not decode, or lies past the end of a truncated segment.
    pub fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()> {
        let r = self.record(i)?;
        let field = self.schema.fields.get(f).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "field index {f} is out of range; the store has {} fields",
                self.schema.fields.len()
            ))
        })?;
        let step = field.step_bytes() as u64;
        let fits = start
            .checked_add(steps)
            .is_some_and(|end| end <= r.steps && out.len() as u64 == steps * step);
        if !fits {
            return Err(Error::InvalidArgument(format!(
                "steps {start}..{} of episode {i} (length {}) into {} bytes",
                start.saturating_add(steps),
                r.steps,
                out.len()
            )));
        }
        if r.extents[f].chunks.is_some() {
            return self.read_chunks(i, f, start, out);
        }
        let at = r.extents[f].offset + start * step;
        self.segments[f]
            .read_exact_at(out, at)
            .map_err(io(&self.segment_path(f), "reading"))
    }

    /// Reads and decodes the compressed steps `start..` of field `f` of episode `i` that fill
    /// `out` (already checked to fit the episode).
    fn read_chunks(&self, i: usize, f: usize, start: u64, out: &mut [u8]) -> Result<()> {
        SCRATCH.with(|cell| {
            // A nested read on this thread (none today) would get a buffer of its own.
            let mut local = Vec::new();
            let mut guard = cell.try_borrow_mut();
            let buf = match guard.as_deref_mut() {
                Ok(b) => b,
                Err(_) => &mut local,
            };
            let result = self.read_chunks_into(i, f, start, out, buf);
            if buf.len() as u64 > 2 * READ_RUN {
                *buf = Vec::new(); // one huge step: do not keep its buffer
            }
            result
        })
    }

    fn read_chunks_into(
        &self,
        i: usize,
        f: usize,
        start: u64,
        out: &mut [u8],
        buf: &mut Vec<u8>,
    ) -> Result<()> {
        let field = &self.schema.fields[f];
        let x = &self.records[i].extents[f];
        let crcs = x.chunks.as_ref().map_or(&[][..], |c| &c.crc32[..]);
        let ends = &self.chunk_ends[i][f];
        let begin = |s: usize| if s == 0 { 0 } else { ends[s - 1] };
        let step = field.step_bytes();
        let corrupt = |detail: String| Error::Corrupt {
            episode: i as u64,
            field: field.name.clone(),
            detail,
        };
        let (first, stop) = (start as usize, start as usize + out.len() / step);
        let mut s = first;
        while s < stop {
            // A run of whole chunks of about READ_RUN bytes, at least one.
            let lo = begin(s);
            let mut e = s + 1;
            while e < stop && ends[e] - lo <= READ_RUN {
                e += 1;
            }
            let n = (ends[e - 1] - lo) as usize;
            let read_run = |run: &mut [u8]| {
                self.segments[f]
                    .read_exact_at(run, x.offset + lo)
                    .map_err(|err| {
                        if err.kind() == ErrorKind::UnexpectedEof {
                            let len = self.segments[f].metadata().map_or(0, |m| m.len());
                            let t = (s..e).find(|&t| x.offset + ends[t] > len).unwrap_or(s);
                            corrupt(format!(
                                "the segment ends inside step {t}'s compressed chunk; it was \
                                 truncated"
                            ))
                        } else {
                            io(&self.segment_path(f), "reading")(err)
                        }
                    })
            };
            let mismatch = |t: usize| {
                corrupt(format!(
                    "checksum mismatch in step {t}'s compressed chunk: the stored bytes changed \
                     after commit"
                ))
            };
            if n == (e - s) * step {
                // Every step of the run is stored raw (none shrank): read straight into place.
                let run = &mut out[(s - first) * step..(e - first) * step];
                read_run(run)?;
                for (t, chunk) in (s..e).zip(run.chunks_exact(step)) {
                    if crc32fast::hash(chunk) != crcs[t] {
                        return Err(mismatch(t));
                    }
                }
                s = e;
                continue;
            }
            if buf.len() < n {
                buf.resize(n, 0);
            }
            let run = &mut buf[..n];
            read_run(run)?;
            for t in s..e {
                let chunk = &run[(begin(t) - lo) as usize..(ends[t] - lo) as usize];
                if crc32fast::hash(chunk) != crcs[t] {
                    return Err(mismatch(t));
                }
                let dst = &mut out[(t - first) * step..(t - first + 1) * step];
                codec::decode(field.compression, chunk, dst)
                    .map_err(|e| corrupt(format!("step {t}'s compressed chunk: {e}")))?;
            }
            s = e;
        }
        Ok(())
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
            let Some(chunks) = &x.chunks else {
                if crc32fast::hash(&buf) != x.crc32 {
                    return Err(Error::Corrupt {
                        episode: i as u64,
                        field: field.name.clone(),
                        detail: "checksum mismatch: the stored bytes changed after commit".into(),
                    });
                }
                continue;
            };
            // Compressed: name the step whose chunk changed, and decode every chunk, so that a
            // store that verifies is a store whose reads succeed.
            let ends = &self.chunk_ends[i][f];
            let corrupt = |detail: String| Error::Corrupt {
                episode: i as u64,
                field: field.name.clone(),
                detail,
            };
            let chunk = |t: usize| {
                let lo = if t == 0 { 0 } else { ends[t - 1] as usize };
                &buf[lo..ends[t] as usize]
            };
            if let Some(t) = (0..ends.len()).find(|&t| crc32fast::hash(chunk(t)) != chunks.crc32[t])
            {
                return Err(corrupt(format!(
                    "checksum mismatch: the stored bytes changed after commit (in step {t}'s \
                     compressed chunk)"
                )));
            }
            if crc32fast::hash(&buf) != x.crc32 {
                return Err(corrupt(
                    "checksum mismatch: the stored bytes changed after commit".into(),
                ));
            }
            let mut step = vec![0_u8; field.step_bytes()];
            for t in 0..ends.len() {
                codec::decode(field.compression, chunk(t), &mut step)
                    .map_err(|e| corrupt(format!("step {t}'s compressed chunk: {e}")))?;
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
        let chunks = self
            .schema
            .fields
            .iter()
            .map(|f| (!f.compression.is_none()).then(Chunks::default))
            .collect();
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
            written: vec![0; n],
            chunks,
        });
        Ok(())
    }

    /// Appends `steps` steps; `fields[k]` holds `steps × step_bytes` bytes of schema field `k`.
    /// Every field is checked before anything is written, so a rejected call writes nothing.
    /// A compressed field's steps are encoded first (in parallel when there are several), one
    /// chunk per step.
    ///
    /// # Errors
    /// [`Error::State`] outside an episode, [`Error::InvalidArgument`] for a wrong field count
    /// or byte length, [`Error::NonFinite`] for a NaN in a field that forbids it, [`Error::Io`]
    /// for a failed write.
    pub fn append(&mut self, fields: &[&[u8]], steps: u64) -> Result<()> {
        let first = self
            .writer
            .as_ref()
            .and_then(|w| w.open.as_ref())
            .map(|o| o.steps);
        self.schema.check_steps(fields, steps, first)?;
        if self.writer()?.open.is_none() {
            return Err(Error::State(
                "append outside an episode; call begin_episode(meta) first".into(),
            ));
        }
        let encoded: Vec<Option<Vec<Vec<u8>>>> = self
            .schema
            .fields
            .iter()
            .zip(fields)
            .map(|(f, bytes)| {
                (!f.compression.is_none())
                    .then(|| encode_steps(f.compression, bytes, f.step_bytes()))
            })
            .collect();
        let dir = self.dir.clone();
        let names: Vec<String> = self.schema.fields.iter().map(|f| f.name.clone()).collect();
        let w = self.writer()?;
        let Some(open) = w.open.as_mut() else {
            return Err(Error::State("append outside an episode".into()));
        };
        let mut failed = None;
        'fields: for (k, (bytes, chunks)) in fields.iter().zip(&encoded).enumerate() {
            let pieces: Vec<&[u8]> = match chunks {
                None => vec![bytes],
                Some(c) => c.iter().map(Vec::as_slice).collect(),
            };
            for piece in pieces {
                if let Err(e) = w.segments[k].write_all(piece) {
                    failed = Some(io(&dir.join(format!("{}.seg", names[k])), "appending")(e));
                    break 'fields;
                }
                open.crcs[k].update(piece);
                open.written[k] += piece.len() as u64;
                if let Some(table) = open.chunks[k].as_mut() {
                    table.sizes.push(piece.len() as u32);
                    table.crc32.push(crc32fast::hash(piece));
                }
            }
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
    /// [`Error::State`] outside an episode, for an episode without steps, or one whose record
    /// would exceed the log's frame limit (metadata or chunk tables over 64 MiB; the episode
    /// stays open, to be aborted); [`Error::Io`].
    pub fn end_episode(&mut self) -> Result<u64> {
        let episode = self.records.len() as u64;
        let dir = self.dir.clone();
        let log_len = self.log_consumed;
        let w = self.writer()?;
        let Some(open) = w.open.as_ref() else {
            return Err(Error::State("end_episode without begin_episode".into()));
        };
        if open.steps == 0 {
            return Err(Error::State(
                "the open episode has no steps; append at least one, or abort_episode()".into(),
            ));
        }
        let extents: Vec<Extent> = (0..w.segments.len())
            .map(|k| Extent {
                offset: w.ends[k],
                bytes: open.written[k],
                crc32: open.crcs[k].clone().finalize(),
                chunks: open.chunks[k].clone(),
            })
            .collect();
        let record = Record {
            episode,
            steps: open.steps,
            extents,
            meta: open.meta.clone(),
        };
        let Some(frame) = encode(&record) else {
            return Err(Error::State(format!(
                "the episode's commit record would exceed {} MiB (its metadata, or the chunk \
                 tables of {} steps); abort_episode() and write it as shorter episodes",
                MAX_PAYLOAD >> 20,
                open.steps
            )));
        };
        for seg in &mut w.segments {
            seg.flush()
                .and_then(|()| seg.get_ref().sync_data())
                .map_err(io(&dir, "syncing"))?;
        }
        let log_path = dir.join(LOG_FILE);
        if let Err(e) = w.log.write_all(&frame).and_then(|()| w.log.sync_data()) {
            // Leave neither a partial frame nor the episode's bytes behind: the next commit
            // must start where the last one ended.
            let _ = w.log.set_len(log_len);
            let _ = w.log.seek(SeekFrom::End(0));
            let _ = self.abort_episode();
            let err = io(&log_path, "appending a commit")(e);
            return Err(Error::State(format!("{err}; the open episode was aborted")));
        }
        w.open = None;
        for (end, x) in w.ends.iter_mut().zip(&record.extents) {
            *end = x.offset + x.bytes;
        }
        let ends = index_record(&self.schema, &record)?;
        self.log_consumed += frame.len() as u64;
        self.records.push(record);
        self.chunk_ends.push(ends);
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

    fn schema_with(rgb: Compression) -> Schema {
        Schema::new(vec![
            Field {
                name: "rgb".into(),
                dtype: DType::U8,
                shape: vec![2, 2, 3],
                allow_nan: false,
                compression: rgb,
            },
            Field {
                name: "action".into(),
                dtype: DType::F32,
                shape: vec![2],
                allow_nan: false,
                compression: Compression::None,
            },
        ])
        .unwrap()
    }

    fn schema() -> Schema {
        schema_with(Compression::None)
    }

    /// A smooth 16x16 RGB frame that LZ4 shrinks, different for every `v`.
    fn frame(v: u8) -> Vec<u8> {
        (0..16 * 16 * 3)
            .map(|i| v.wrapping_add((i / 40) as u8))
            .collect()
    }

    fn image_schema() -> Schema {
        Schema::new(vec![
            Field {
                name: "rgb".into(),
                dtype: DType::U8,
                shape: vec![16, 16, 3],
                allow_nan: false,
                compression: Compression::Lz4,
            },
            Field {
                name: "action".into(),
                dtype: DType::F32,
                shape: vec![2],
                allow_nan: false,
                compression: Compression::None,
            },
        ])
        .unwrap()
    }

    /// Episodes of 3, 5 and 4 steps: rgb frame(10 e + t), action [e, t].
    fn image_store(path: &Path) -> Vec<Vec<Vec<u8>>> {
        let mut w = Store::create(path, image_schema()).unwrap();
        let mut frames = Vec::new();
        for (e, n) in [3_u8, 5, 4].into_iter().enumerate() {
            w.begin_episode(serde_json::json!({ "e": e })).unwrap();
            let ep: Vec<Vec<u8>> = (0..n).map(|t| frame(10 * e as u8 + t)).collect();
            // The first step alone, the rest as one batch: both paths of append.
            let a: Vec<u8> = [e as f32, 0.0]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect();
            w.append(&[&ep[0], &a], 1).unwrap();
            let rest: Vec<u8> = ep[1..].concat();
            let acts: Vec<u8> = (1..n)
                .flat_map(|t| [e as f32, f32::from(t)])
                .flat_map(f32::to_le_bytes)
                .collect();
            w.append(&[&rest, &acts], u64::from(n - 1)).unwrap();
            w.end_episode().unwrap();
            frames.push(ep);
        }
        frames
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
    fn compressed_steps_round_trip_for_any_range() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let frames = image_store(&path);
        let r = Store::open(&path, false).unwrap();
        assert_eq!(r.schema().version, 2);
        assert_eq!(r.lengths(), vec![3, 5, 4]);
        let seg = fs::metadata(path.join("rgb.seg")).unwrap().len();
        assert!(seg < 12 * 768 / 4, "frames should shrink: {seg} bytes");
        for (i, ep) in frames.iter().enumerate() {
            r.verify(i).unwrap();
            for start in 0..ep.len() {
                for n in 1..=ep.len() - start {
                    let mut out = vec![0_u8; n * 768];
                    r.read(i, 0, start as u64, n as u64, &mut out).unwrap();
                    assert_eq!(
                        out,
                        ep[start..start + n].concat(),
                        "episode {i} {start}+{n}"
                    );
                }
            }
        }
        let mut a = [0_u8; 8];
        r.read(1, 1, 4, 1, &mut a).unwrap();
        assert_eq!(a[4..], 4.0_f32.to_le_bytes());
        // Out of range: the field, the steps, the buffer.
        assert!(r.read(0, 2, 0, 1, &mut a).is_err());
        assert!(r.read(0, 0, 2, 2, &mut vec![0; 1536]).is_err());
        assert!(r.read(0, 0, 0, 1, &mut vec![0; 767]).is_err());
        assert!(r.read(0, 0, u64::MAX, 2, &mut vec![0; 1536]).is_err());
    }

    #[test]
    fn a_reopened_writer_continues_a_compressed_segment() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let frames = image_store(&path);
        {
            let mut w = Store::open(&path, true).unwrap();
            w.begin_episode(serde_json::json!({})).unwrap();
            let a = [0_u8; 8];
            w.append(&[&frame(99), &a], 1).unwrap();
            w.end_episode().unwrap();
            // An uncommitted step, then a kill: cut on the next open.
            w.begin_episode(serde_json::json!({})).unwrap();
            w.append(&[&frame(98), &a], 1).unwrap();
            w.writer.as_mut().unwrap().segments[0].flush().unwrap();
        }
        let w = Store::open(&path, true).unwrap();
        assert_eq!(w.lengths(), vec![3, 5, 4, 1]);
        let mut out = vec![0_u8; 768];
        w.read(3, 0, 0, 1, &mut out).unwrap();
        assert_eq!(out, frame(99));
        w.read(2, 0, 3, 1, &mut out).unwrap();
        assert_eq!(out, frames[2][3]);
        for i in 0..4 {
            w.verify(i).unwrap();
        }
    }

    #[test]
    fn incompressible_steps_are_stored_raw_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let mut w = Store::create(&path, schema_with(Compression::Lz4)).unwrap();
        w.begin_episode(serde_json::json!({})).unwrap();
        let (rgb, a) = step(7);
        let noisy: Vec<u8> = (0..12_u8).map(|i| i.wrapping_mul(73) ^ 0x5a).collect();
        w.append(
            &[
                &[rgb.clone(), noisy.clone()].concat(),
                &[a.clone(), a].concat(),
            ],
            2,
        )
        .unwrap();
        w.end_episode().unwrap();
        // 12-byte steps never shrink under LZ4: stored as they are, 24 bytes in all.
        assert_eq!(fs::metadata(path.join("rgb.seg")).unwrap().len(), 24);
        let mut out = vec![0_u8; 24];
        w.read(0, 0, 0, 2, &mut out).unwrap();
        assert_eq!(out, [rgb, noisy].concat());
        w.verify(0).unwrap();
    }

    fn chunk_offset(path: &Path, episode: usize, step: usize) -> (u64, u64) {
        let r = Store::open(path, false).unwrap();
        let x = &r.record(episode).unwrap().extents[0];
        let ends = &r.chunk_ends[episode][0];
        let lo = if step == 0 { 0 } else { ends[step - 1] };
        (x.offset + lo, ends[step] - lo)
    }

    #[test]
    fn a_flipped_byte_in_a_compressed_chunk_names_episode_field_and_step() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let frames = image_store(&path);
        let (at, len) = chunk_offset(&path, 1, 2);
        let seg = path.join("rgb.seg");
        let mut bytes = fs::read(&seg).unwrap();
        bytes[(at + len / 2) as usize] ^= 0x20;
        fs::write(&seg, bytes).unwrap();
        let r = Store::open(&path, false).unwrap();
        let err = r.verify(1).unwrap_err();
        assert!(
            matches!(&err, Error::Corrupt { episode: 1, field, detail }
                if field == "rgb" && detail.contains("checksum mismatch")
                    && detail.contains("step 2")),
            "{err}"
        );
        let mut out = vec![0_u8; 768 * 3];
        let err = r.read(1, 0, 1, 3, &mut out).unwrap_err();
        assert!(
            matches!(&err, Error::Corrupt { episode: 1, field, detail }
                if field == "rgb" && detail.contains("step 2")),
            "{err}"
        );
        // The steps around it, the other episodes and the other field still read.
        let mut one = vec![0_u8; 768];
        r.read(1, 0, 3, 1, &mut one).unwrap();
        assert_eq!(one, frames[1][3]);
        r.verify(0).unwrap();
        r.verify(2).unwrap();
        let mut a = [0_u8; 8];
        r.read(1, 1, 2, 1, &mut a).unwrap();
    }

    #[test]
    fn a_truncated_compressed_segment_is_corruption_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        image_store(&path);
        let (at, len) = chunk_offset(&path, 2, 1);
        let seg = path.join("rgb.seg");
        OpenOptions::new()
            .write(true)
            .open(&seg)
            .unwrap()
            .set_len(at + len / 2)
            .unwrap();
        let r = Store::open(&path, false).unwrap();
        let mut out = vec![0_u8; 768 * 2];
        let err = r.read(2, 0, 0, 2, &mut out).unwrap_err();
        assert!(
            matches!(&err, Error::Corrupt { episode: 2, detail, .. } if detail.contains("truncated")),
            "{err}"
        );
        r.read(2, 0, 0, 1, &mut out[..768]).unwrap();
        assert!(r.verify(2).is_err());
        r.verify(1).unwrap();
        assert!(matches!(
            Store::open(&path, true),
            Err(Error::Corrupt { .. })
        ));
    }

    /// Rewrites the last commit record with `edit` applied (and a valid checksum).
    fn forge_last_record(path: &Path, edit: impl FnOnce(&mut Record)) {
        let log_path = path.join(LOG_FILE);
        let bytes = fs::read(&log_path).unwrap();
        let (mut records, _) = decode_all(&bytes);
        let mut out = Vec::new();
        let last = records.len() - 1;
        edit(&mut records[last]);
        for r in &records {
            out.extend(encode(r).unwrap());
        }
        fs::write(&log_path, out).unwrap();
    }

    #[test]
    fn a_record_that_does_not_fit_the_schema_is_refused() {
        type Edit = fn(&mut Record);
        let edits: [(Edit, &str); 5] = [
            (
                |r| r.extents[0].chunks.as_mut().unwrap().sizes[0] = 769,
                "769 bytes",
            ),
            (
                |r| r.extents[0].chunks.as_mut().unwrap().sizes[1] = 0,
                "0 bytes",
            ),
            (
                |r| r.extents[0].chunks.as_mut().unwrap().crc32.truncate(1),
                "checksums",
            ),
            (|r| r.extents[0].chunks = None, "compression"),
            (|r| r.extents[1].bytes += 8, "bytes for"),
        ];
        for (edit, want) in edits {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("s");
            image_store(&path);
            forge_last_record(&path, edit);
            let err = Store::open(&path, false).unwrap_err();
            assert!(
                matches!(&err, Error::Corrupt { episode: 2, detail, .. } if detail.contains(want)),
                "{want}: {err}"
            );
        }
    }

    #[test]
    fn a_reader_refuses_a_bad_new_record_and_keeps_what_it_had() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        let mut w = Store::create(&path, image_schema()).unwrap();
        let mut r = Store::open(&path, false).unwrap();
        w.begin_episode(serde_json::json!({})).unwrap();
        w.append(&[&frame(1), &[0; 8]], 1).unwrap();
        w.end_episode().unwrap();
        drop(w);
        forge_last_record(&path, |r| r.extents.truncate(1));
        assert!(r.refresh().is_err());
        assert_eq!(r.len(), 0);
    }

    #[test]
    fn a_version_1_store_without_compression_keys_opens() {
        // The schema and record layout written before compression existed.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        fs::create_dir(&path).unwrap();
        fs::write(
            path.join(SCHEMA_FILE),
            r#"{"version": 1, "fields": [{"name": "x", "dtype": "u8", "shape": [2],
                "allow_nan": false}]}"#,
        )
        .unwrap();
        fs::write(path.join("x.seg"), [1_u8, 2, 3, 4]).unwrap();
        let payload = format!(
            r#"{{"episode":0,"steps":2,"extents":[{{"offset":0,"bytes":4,"crc32":{}}}],"meta":{{}}}}"#,
            crc32fast::hash(&[1, 2, 3, 4])
        );
        let mut frame = b"LFDR".to_vec();
        frame.extend((payload.len() as u32).to_le_bytes());
        frame.extend(payload.as_bytes());
        frame.extend(crc32fast::hash(payload.as_bytes()).to_le_bytes());
        fs::write(path.join(LOG_FILE), frame).unwrap();
        let mut w = Store::open(&path, true).unwrap();
        assert_eq!(w.schema().version, 1);
        w.verify(0).unwrap();
        let mut out = [0_u8; 4];
        w.read(0, 0, 0, 2, &mut out).unwrap();
        assert_eq!(out, [1, 2, 3, 4]);
        w.begin_episode(serde_json::json!({})).unwrap();
        w.append(&[&[5, 6]], 1).unwrap();
        w.end_episode().unwrap();
        // An uncompressed store stays version 1, its records without chunk tables.
        let text = fs::read_to_string(path.join(LOG_FILE)).unwrap_or_default();
        assert!(!text.contains("chunks"));
        assert_eq!(Store::open(&path, false).unwrap().len(), 2);
    }

    #[test]
    fn an_inconsistent_schema_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        image_store(&path);
        let schema_path = path.join(SCHEMA_FILE);
        let text = fs::read_to_string(&schema_path).unwrap();
        fs::write(
            &schema_path,
            text.replace("\"version\": 2", "\"version\": 1"),
        )
        .unwrap();
        let err = Store::open(&path, false).unwrap_err();
        assert!(err.to_string().contains("compresses a field"), "{err}");
        fs::write(
            &schema_path,
            text.replace("\"version\": 2", "\"version\": 3"),
        )
        .unwrap();
        assert!(matches!(
            Store::open(&path, false),
            Err(Error::SchemaMismatch(_))
        ));
        fs::write(&schema_path, text.replace("\"lz4\"", "\"zstd\"")).unwrap();
        let err = Store::open(&path, false).unwrap_err();
        assert!(err.to_string().contains("zstd"), "{err}");
    }

    #[test]
    fn nan_is_a_non_finite_error_naming_field_and_step() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = Store::create(&dir.path().join("s"), schema()).unwrap();
        w.begin_episode(serde_json::json!({})).unwrap();
        let (rgb, a) = step(1);
        w.append(&[&rgb, &a], 1).unwrap();
        let two = [rgb.clone(), rgb].concat();
        let nan: Vec<u8> = [0.0, 1.0, f32::NAN, 0.0]
            .iter()
            .flat_map(|x: &f32| x.to_le_bytes())
            .collect();
        let err = w.append(&[&two, &nan], 2).unwrap_err();
        assert!(
            matches!(&err, Error::NonFinite { name, location }
                if name == "field \"action\"" && location.starts_with("episode step 2")),
            "{err}"
        );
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
