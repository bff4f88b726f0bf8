//! The on-disk store: one writer appending episodes, readers in any process.

use std::cell::RefCell;
use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, ErrorKind, Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;
use serde::Serialize;

use super::codec;
use super::log::{
    decode_at, decode_frames, encode, find_record_after, scan_frames, tail_is_torn, Blocks, Chunks,
    Extent, Record, MAX_PAYLOAD,
};
use super::schema::{Compression, Schema};
use super::source::Source;
use crate::{Error, InputError, Result, StoreError};

const SCHEMA_FILE: &str = "schema.json";
const LOG_FILE: &str = "commits.log";
const LOCK_FILE: &str = "LOCK";
/// Compressed chunks are read in runs of about this many bytes (at least one chunk): a window
/// is one read, a whole episode a few, and the per-thread buffer stays small.
const READ_RUN: u64 = 4 << 20;
/// An uncompressed field gets one checksum per block of steps of about this many bytes (one
/// step per block when a step is larger): a read checks every block it touches, so it reads
/// at most two blocks' worth of steps it was not asked for.
const BLOCK_BYTES: u64 = 4096;
/// Blocks larger than this (and than one step) are refused as a forged record.
const MAX_BLOCK_BYTES: u64 = 1 << 20;
/// Uncompressed steps are read and checked in runs of about this many bytes (at least one
/// block), so that each run is checked while it is still in the cache.
const CHECK_RUN: u64 = 256 << 10;
/// A read-only open that finds the log and the segments out of step retries this often: a
/// writer that commits between the two reads looks like damage for a moment.
const OPEN_RETRIES: usize = 20;

thread_local! {
    /// Each reading thread's buffer for compressed chunks, reused across reads.
    static SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

fn io(path: &Path, what: &str) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.display().to_string();
    let what = what.to_owned();
    move |e| {
        Error::Store(StoreError::Io {
            path,
            message: format!("{what}: {e}"),
        })
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(io(path, "creating"))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(io(path, "writing"))
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir, "syncing the directory"))
}

/// The field whose segment holds each episode's footer: a copy of its commit frame right after
/// the field's bytes. The smallest step (uncompressed first) keeps scans of that segment cheap.
#[must_use]
pub fn footer_field(schema: &Schema) -> usize {
    let key = |f: &super::schema::Field| (!f.compression.is_none(), f.step_bytes());
    (0..schema.fields.len())
        .min_by_key(|&k| key(&schema.fields[k]))
        .unwrap_or(0)
}

/// Whether two records describe the same bytes: every extent's place, length and checksum.
fn same_bytes(a: &Record, b: &Record) -> bool {
    a.extents.len() == b.extents.len()
        && a.extents
            .iter()
            .zip(&b.extents)
            .all(|(x, y)| (x.offset, x.bytes, x.crc32) == (y.offset, y.bytes, y.crc32))
}

/// Steps per checksum block of an uncompressed field with `step`-byte steps.
fn block_steps(step: usize) -> u64 {
    (BLOCK_BYTES / step.max(1) as u64).max(1)
}

/// Block checksums of one uncompressed field of the open episode.
#[derive(Debug)]
struct BlockState {
    per: u64,
    in_block: u64,
    hasher: crc32fast::Hasher,
    table: Vec<u32>,
}

impl BlockState {
    fn new(step: usize) -> Self {
        Self {
            per: block_steps(step),
            in_block: 0,
            hasher: crc32fast::Hasher::new(),
            table: Vec::new(),
        }
    }

    /// Adds whole steps of `step` bytes each.
    fn update(&mut self, mut bytes: &[u8], step: usize) {
        while !bytes.is_empty() {
            let room = (self.per - self.in_block) as usize;
            let take = (bytes.len() / step).min(room);
            let (head, rest) = bytes.split_at(take * step);
            self.hasher.update(head);
            self.in_block += take as u64;
            bytes = rest;
            if self.in_block == self.per {
                let h = std::mem::replace(&mut self.hasher, crc32fast::Hasher::new());
                self.table.push(h.finalize());
                self.in_block = 0;
            }
        }
    }

    fn finish(&self) -> Blocks {
        let mut crc32 = self.table.clone();
        if self.in_block > 0 {
            crc32.push(self.hasher.clone().finalize());
        }
        Blocks {
            steps: self.per,
            crc32,
        }
    }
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
    /// The block checksums of each uncompressed field (None for a compressed one).
    blocks: Vec<Option<BlockState>>,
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
    /// Per visible episode and field: whether an extent without block checksums (written
    /// before they existed) has been checked whole by this handle.
    checked: Vec<Vec<AtomicBool>>,
    log_consumed: u64,
    writer: Option<Writer>,
}

/// What the log and the segments say together (see [`Store::survey`]).
#[derive(Debug)]
struct Survey {
    /// The intact records from the start of the log, with their frames' byte ranges.
    frames: Vec<(Record, Range<usize>)>,
    /// Bytes of the log they span.
    used: usize,
    /// The committed end of every segment (the last record's extents, its footer included).
    ends: Vec<u64>,
    /// A complete footer beyond the log: an episode whose commit was interrupted after its
    /// bytes and footer reached the segments. Its record and frame.
    pending: Option<(Record, Vec<u8>)>,
}

/// What [`Store::prove`] found.
struct Proven {
    records: Vec<Record>,
    from_log: usize,
    from_footers: usize,
    excluded: Vec<String>,
    /// Where the proven episodes end in each segment (the footer included).
    ends: Vec<u64>,
}

/// A segment's bytes that no proven record covers, copied aside by [`Store::repair`].
#[derive(Debug, Clone, Serialize)]
pub struct TailCopy {
    /// The field.
    pub field: String,
    /// Where the unproven bytes start in its segment.
    pub offset: u64,
    /// How many there are.
    pub bytes: u64,
    /// The file they were copied to.
    pub saved_to: String,
}

/// What [`Store::repair`] found and did.
#[derive(Debug, Clone, Serialize)]
pub struct RepairReport {
    /// The store.
    pub store: String,
    /// Whether anything was written (false: the log already listed every provable episode).
    pub changed: bool,
    /// Intact records the old log started with.
    pub log_records_before: usize,
    /// Episodes in the rebuilt log.
    pub episodes: usize,
    /// Of those, how many records came from the old log (anywhere in it, past damage too).
    pub from_log: usize,
    /// And how many only from the footers in the segments.
    pub from_footers: usize,
    /// Records found but left out, each with the reason (its bytes stay in the segments).
    pub excluded: Vec<String>,
    /// Segment bytes past the last proven episode, copied aside (the segments keep them too).
    pub tails: Vec<TailCopy>,
    /// Where the old log was kept.
    pub damaged_log: Option<String>,
    /// Where this report was written.
    pub report: Option<String>,
}

/// Checks a committed record against the schema and indexes its compressed chunks. A record
/// that passed its checksum but does not fit the schema (a writer bug, or a forged log) is
/// refused here, so reads never index past a table or trust a chunk larger than a step.
fn index_record(schema: &Schema, r: &Record) -> Result<Vec<Vec<u64>>> {
    let corrupt = |field: &str, detail: String| {
        Error::Store(StoreError::Corrupt {
            episode: r.episode,
            field: field.into(),
            detail,
        })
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
        if x.offset.checked_add(x.bytes).is_none() {
            return Err(corrupt(&f.name, "its extent ends past 2^64".into()));
        }
        match (f.compression, &x.chunks) {
            (Compression::None, None) => {
                if r.steps.checked_mul(step) != Some(x.bytes) {
                    return Err(corrupt(
                        &f.name,
                        format!("its record spans {} bytes for {} steps", x.bytes, r.steps),
                    ));
                }
                if let Some(b) = &x.blocks {
                    let fits = b.steps >= 1
                        && b.steps
                            .checked_mul(step)
                            .is_some_and(|n| n <= MAX_BLOCK_BYTES.max(step))
                        && b.crc32.len() as u64 == r.steps.div_ceil(b.steps);
                    if !fits {
                        return Err(corrupt(
                            &f.name,
                            format!(
                                "its record lists {} block checksums of {} steps each for {} \
                                 steps",
                                b.crc32.len(),
                                b.steps,
                                r.steps
                            ),
                        ));
                    }
                }
                ends.push(Vec::new());
            }
            (Compression::None, Some(_)) | (_, None) => {
                return Err(corrupt(
                    &f.name,
                    "its record's chunk table does not fit the field's compression".into(),
                ));
            }
            (_, Some(_)) if x.blocks.is_some() => {
                return Err(corrupt(
                    &f.name,
                    "its record lists block checksums for a compressed field".into(),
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
    /// [`StoreError::State`] when `dir` holds anything, [`StoreError::Io`] when it cannot be
    /// created.
    pub fn create(dir: &Path, schema: Schema) -> Result<Self> {
        if dir.exists() {
            let mut entries = fs::read_dir(dir).map_err(io(dir, "reading the directory"))?;
            if entries.next().is_some() {
                return Err(StoreError::State(format!(
                    "{} already exists and is not empty; open it instead, or pick a new path",
                    dir.display()
                ))
                .into());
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
    /// uncommitted tail a killed writer may have left (or completes its interrupted commit,
    /// when the episode's footer is whole and its bytes check).
    ///
    /// A log and segments that disagree by more than one interrupted writer can leave (a
    /// zeroed, emptied, cut or altered log, junk after it, whole episodes past the last
    /// record) are refused in both modes with [`StoreError::Damaged`]: nothing is cut, and
    /// [`Store::repair`] rebuilds the log from the segments.
    ///
    /// # Errors
    /// [`StoreError::Io`] when `dir` is not a store, [`StoreError::Damaged`] for a damaged schema,
    /// a missing segment or a damaged log, [`StoreError::Corrupt`] for a record that does not fit
    /// the schema or (writable) a truncated segment, [`StoreError::State`] when another process
    /// holds the writer's lock.
    pub fn open(dir: &Path, writable: bool) -> Result<Self> {
        let mut store = Self::open_files(dir)?;
        if writable {
            store.take_writer()?;
        } else {
            store.load_read_only()?;
        }
        Ok(store)
    }

    /// The schema and the segment handles, without reading the log.
    fn open_files(dir: &Path) -> Result<Self> {
        let schema_path = dir.join(SCHEMA_FILE);
        let text = fs::read(&schema_path).map_err(io(
            &schema_path,
            "reading the schema (is this an episode store?)",
        ))?;
        let invalid = |e: &dyn std::fmt::Display| {
            Error::Store(StoreError::Damaged {
                path: schema_path.display().to_string(),
                detail: format!(
                    "the schema is not valid ({e}); it is written once, at creation, so the file \
                 was damaged or edited: restore it from a copy of the store, or rewrite it by \
                 hand from the fields the store was created with"
                ),
            })
        };
        let schema: Schema = serde_json::from_slice(&text).map_err(|e| invalid(&e))?;
        let schema = schema.check_stored().map_err(|e| match e {
            Error::Store(StoreError::SchemaMismatch(m)) => Error::Store(
                StoreError::SchemaMismatch(format!("{} is {m}", dir.display())),
            ),
            other => invalid(&other),
        })?;
        let mut segments = Vec::with_capacity(schema.fields.len());
        for f in &schema.fields {
            let p = dir.join(format!("{}.seg", f.name));
            let seg = File::open(&p).map_err(|e| {
                if e.kind() == ErrorKind::NotFound {
                    Error::Store(StoreError::Damaged {
                        path: p.display().to_string(),
                        detail: format!(
                            "the segment of field {:?} is missing (the schema lists it); \
                             restore it from a copy of the store",
                            f.name
                        ),
                    })
                } else {
                    io(&p, "opening a segment")(e)
                }
            })?;
            segments.push(seg);
        }
        Ok(Self {
            dir: dir.to_owned(),
            schema,
            segments,
            records: Vec::new(),
            chunk_ends: Vec::new(),
            checked: Vec::new(),
            log_consumed: 0,
            writer: None,
        })
    }

    fn read_log(&self) -> Result<Vec<u8>> {
        let log_path = self.dir.join(LOG_FILE);
        fs::read(&log_path).map_err(|e| {
            if e.kind() == ErrorKind::NotFound {
                Error::Store(StoreError::Damaged {
                    path: log_path.display().to_string(),
                    detail: format!(
                        "the commit log is missing; run `lifd data repair {}` to rebuild it \
                         from the segments",
                        self.dir.display()
                    ),
                })
            } else {
                io(&log_path, "reading the commit log")(e)
            }
        })
    }

    fn segment_sizes(&self) -> Result<Vec<u64>> {
        (0..self.segments.len())
            .map(|f| {
                self.segments[f]
                    .metadata()
                    .map(|m| m.len())
                    .map_err(io(&self.segment_path(f), "reading the size"))
            })
            .collect()
    }

    /// The length of the footer that follows `r`'s extent in the footer segment: its frame's,
    /// when an intact frame of the same extents sits there, else 0 (a record written before
    /// footers existed, or a damaged footer).
    fn footer_len(&self, r: &Record) -> u64 {
        let f = footer_field(&self.schema);
        let Some(x) = r.extents.get(f) else {
            return 0;
        };
        let at = x.offset + x.bytes;
        let mut head = [0_u8; 8];
        if self.segments[f].read_exact_at(&mut head, at).is_err() || &head[..4] != b"LFDR" {
            return 0;
        }
        let len = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        if len > MAX_PAYLOAD {
            return 0;
        }
        let mut frame = vec![0_u8; 12 + len];
        if self.segments[f].read_exact_at(&mut frame, at).is_err() {
            return 0;
        }
        match decode_at(&frame) {
            Some((footer, used)) if same_bytes(&footer, r) => used as u64,
            _ => 0,
        }
    }

    /// A [`StoreError::Damaged`] for the commit log, with what was found and how to recover.
    fn damaged(&self, log_len: usize, s: &Survey, sizes: &[u64], what: &str) -> Error {
        let segs: Vec<String> = self
            .schema
            .fields
            .iter()
            .zip(sizes.iter().zip(&s.ends))
            .map(|(f, (have, end))| format!("{}.seg {have} (records cover {end})", f.name))
            .collect();
        Error::Store(StoreError::Damaged {
            path: self.dir.join(LOG_FILE).display().to_string(),
            detail: format!(
                "the commit log is damaged: {what}. Found: the log is {log_len} bytes, of which \
                 {} intact records span {} bytes; segment bytes: {}. An interrupted writer \
                 leaves at most one uncommitted episode and a torn last record, so this is \
                 damage; nothing was changed. Run `lifd data repair {}` to rebuild the commit \
                 records the segments prove (it deletes nothing and keeps the damaged log)",
                s.frames.len(),
                s.used,
                segs.join(", "),
                self.dir.display()
            ),
        })
    }

    /// Compares the log with the segments. Past the last intact record an interrupted writer
    /// leaves at most: bytes of one episode in each segment (with, once its bytes are synced,
    /// its footer), and a torn record (cut short, or zero-filled by the file system) of that
    /// same episode. Anything else is damage.
    fn survey(&self, log: &[u8]) -> Result<Survey> {
        let frames = decode_frames(log);
        for (r, _) in &frames {
            index_record(&self.schema, r)?; // a record that does not fit is named as such
        }
        let used = frames.last().map_or(0, |(_, r)| r.end);
        let fields = self.schema.fields.len();
        let mut ends = vec![0_u64; fields];
        let ff = footer_field(&self.schema);
        if let Some((last, _)) = frames.last() {
            if last.extents.len() == fields {
                for (end, x) in ends.iter_mut().zip(&last.extents) {
                    *end = x.offset.saturating_add(x.bytes);
                }
                ends[ff] += self.footer_len(last);
            }
        }
        let sizes = self.segment_sizes()?;
        let mut s = Survey {
            frames,
            used,
            ends,
            pending: None,
        };
        let tail = &log[used..];
        if let Some(at) = find_record_after(log, used) {
            let what = format!("byte {used} starts no intact record but one follows at byte {at}");
            return Err(self.damaged(log.len(), &s, &sizes, &what));
        }
        // Footers past the committed end of the footer segment.
        let from = s.ends[ff];
        let mut found = Vec::new();
        if sizes[ff] > from {
            let mut bytes = vec![0_u8; (sizes[ff] - from) as usize];
            self.segments[ff]
                .read_exact_at(&mut bytes, from)
                .map_err(io(&self.segment_path(ff), "reading"))?;
            found = scan_frames(&bytes)
                .into_iter()
                .map(|(r, range)| (r, bytes[range.clone()].to_vec(), from + range.start as u64))
                .collect();
        }
        if found.is_empty() {
            if !tail_is_torn(tail) {
                let what = format!(
                    "its last {} bytes are neither a record nor a torn append",
                    tail.len()
                );
                return Err(self.damaged(log.len(), &s, &sizes, &what));
            }
            return Ok(s);
        }
        if found.len() > 1 {
            let what = format!(
                "{}.seg holds the footers of {} whole episodes past the last record",
                self.schema.fields[ff].name,
                found.len()
            );
            return Err(self.damaged(log.len(), &s, &sizes, &what));
        }
        let (record, frame, at) = found.pop().unwrap_or_else(|| unreachable!());
        let n = s.frames.len() as u64;
        let fits = record.extents.len() == fields
            && record.episode == n
            && record
                .extents
                .iter()
                .zip(&s.ends)
                .all(|(x, &end)| x.offset == end)
            && at == s.ends[ff] + record.extents[ff].bytes
            && sizes[ff] == at + frame.len() as u64
            && (0..fields)
                .filter(|&f| f != ff)
                .all(|f| sizes[f] == s.ends[f] + record.extents[f].bytes);
        let torn_copy =
            tail.len() <= frame.len() && tail.iter().zip(&frame).all(|(&a, &b)| a == b || a == 0);
        if !fits {
            let what = format!(
                "{}.seg holds a whole episode's footer (episode {}) that does not continue the \
                 last record",
                self.schema.fields[ff].name, record.episode
            );
            return Err(self.damaged(log.len(), &s, &sizes, &what));
        }
        if !torn_copy {
            let what = format!(
                "its last {} bytes should be the start of episode {n}'s record (its footer is \
                 whole in the segments) but differ from it",
                tail.len()
            );
            return Err(self.damaged(log.len(), &s, &sizes, &what));
        }
        s.pending = Some((record, frame));
        Ok(s)
    }

    /// Loads the log for a read-only handle: the survey, retried while a writer's commit
    /// makes the log and the segments disagree for a moment.
    fn load_read_only(&mut self) -> Result<()> {
        let mut tries = 0;
        let s = loop {
            let log = self.read_log()?;
            match self.survey(&log) {
                Ok(s) => break s,
                Err(e @ Error::Store(StoreError::Damaged { .. })) => {
                    tries += 1;
                    let again = self.read_log()?;
                    if again.len() == log.len() || tries >= OPEN_RETRIES {
                        return Err(e);
                    }
                }
                Err(e) => return Err(e),
            }
        };
        self.take_records(s.frames.into_iter().map(|(r, _)| r).collect(), s.used)
    }

    /// Indexes `records` (all or none) and makes them this handle's.
    fn take_records(&mut self, records: Vec<Record>, used: usize) -> Result<()> {
        let ends = records
            .iter()
            .map(|r| index_record(&self.schema, r))
            .collect::<Result<Vec<_>>>()?;
        self.checked = records
            .iter()
            .map(|r| r.extents.iter().map(|_| AtomicBool::new(false)).collect())
            .collect();
        self.records = records;
        self.chunk_ends = ends;
        self.log_consumed = used as u64;
        Ok(())
    }

    fn lock(&self) -> Result<File> {
        let lock_path = self.dir.join(LOCK_FILE);
        let lock = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(io(
                &lock_path,
                "opening the lock (a plain file the writer locks)",
            ))?;
        lock.try_lock().map_err(|_| {
            Error::Store(StoreError::State(format!(
                "{} is open for writing by another process; one writer at a time",
                self.dir.display()
            )))
        })?;
        Ok(lock)
    }

    fn take_writer(&mut self) -> Result<()> {
        let lock = self.lock()?;
        // Under the lock, the log read now is final: cut everything past it.
        let log_path = self.dir.join(LOG_FILE);
        let bytes = self.read_log()?;
        let survey = self.survey(&bytes)?;
        let used = survey.used;
        let mut records: Vec<Record> = survey.frames.into_iter().map(|(r, _)| r).collect();
        for r in &records {
            index_record(&self.schema, r)?;
        }
        let mut ends = survey.ends;
        let sizes = self.segment_sizes()?;
        for (f, field) in self.schema.fields.iter().enumerate() {
            if sizes[f] < ends[f] {
                // Committed bytes are missing: growing the file would hide that behind zeros.
                return Err(StoreError::Corrupt {
                    episode: records.len().saturating_sub(1) as u64,
                    field: field.name.clone(),
                    detail: format!(
                        "the segment holds {} bytes but the commits need {}; it was \
                         truncated (open read-only to read the intact episodes)",
                        sizes[f], ends[f]
                    ),
                }
                .into());
            }
        }
        let mut log = OpenOptions::new()
            .write(true)
            .open(&log_path)
            .map_err(io(&log_path, "opening"))?;
        log.set_len(used as u64)
            .map_err(io(&log_path, "truncating an uncommitted tail"))?;
        log.seek(SeekFrom::End(0))
            .map_err(io(&log_path, "seeking"))?;
        let mut used = used as u64;
        if let Some((record, frame)) = survey.pending {
            // The episode's bytes and footer are whole: finish its commit if they check.
            let ok = index_record(&self.schema, &record)
                .and_then(|ce| self.verify_record(&record, &ce))
                .is_ok();
            if ok {
                log.write_all(&frame)
                    .and_then(|()| log.sync_data())
                    .map_err(io(&log_path, "completing an interrupted commit"))?;
                used += frame.len() as u64;
                let ff = footer_field(&self.schema);
                for (end, x) in ends.iter_mut().zip(&record.extents) {
                    *end = x.offset + x.bytes;
                }
                ends[ff] += frame.len() as u64;
                records.push(record);
            }
        }
        let mut segments = Vec::with_capacity(ends.len());
        for (f, &end) in ends.iter().enumerate() {
            let p = self.segment_path(f);
            let mut seg = OpenOptions::new()
                .write(true)
                .open(&p)
                .map_err(io(&p, "opening"))?;
            seg.set_len(end)
                .map_err(io(&p, "truncating an uncommitted tail"))?;
            seg.seek(SeekFrom::Start(end)).map_err(io(&p, "seeking"))?;
            seg.sync_all().map_err(io(&p, "syncing"))?;
            segments.push(BufWriter::with_capacity(1 << 20, seg));
        }
        log.sync_all().map_err(io(&log_path, "syncing"))?;
        self.take_records(records, used as usize)?;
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
    /// [`StoreError::Io`] when the log cannot be read, [`StoreError::Corrupt`] for an intact record
    /// that does not fit the schema (then none of the new records is taken).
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
        let frames = decode_frames(&tail);
        let used = frames.last().map_or(0, |(_, r)| r.end);
        let records: Vec<Record> = frames.into_iter().map(|(r, _)| r).collect();
        // All new records or none: a refused one leaves this handle as it was.
        let ends = records
            .iter()
            .map(|r| index_record(&self.schema, r))
            .collect::<Result<Vec<_>>>()?;
        self.checked.extend(
            records
                .iter()
                .map(|r| r.extents.iter().map(|_| AtomicBool::new(false)).collect()),
        );
        self.records.extend(records);
        self.chunk_ends.extend(ends);
        self.log_consumed += used as u64;
        Ok(self.records.len())
    }

    /// Rebuilds the commit log from what the segments prove, for a store whose log is
    /// damaged (see [`Store::open`]). Deletes nothing.
    ///
    /// Candidates are every intact record anywhere in the old log (before and after damage)
    /// and every intact footer in the footer field's segment that sits right after its own
    /// extent. A candidate is proven when it fits the schema, overlaps no earlier proven
    /// episode, and every extent's bytes match its checksums (whole, per block, per chunk);
    /// proven episodes are renumbered densely in segment order. The new log is written to a
    /// temporary file and renamed over `commits.log`; the old log stays as
    /// `commits.log.damaged-<n>`, segment bytes past the last proven episode are copied to
    /// `repair-<n>.tails/` (the segments keep them too), and the report goes to
    /// `repair-<n>.json`. When the log already lists every proven episode and nothing lies
    /// past them, nothing is written.
    ///
    /// # Errors
    /// [`StoreError::State`] while a writer holds the store, [`StoreError::Io`] /
    /// [`StoreError::Damaged`] when the schema or a segment cannot be read.
    pub fn repair(dir: &Path) -> Result<RepairReport> {
        let store = Self::open_files(dir)?;
        let _lock = store.lock()?;
        let log_path = dir.join(LOG_FILE);
        let old = match fs::read(&log_path) {
            Ok(b) => Some(b),
            Err(e) if e.kind() == ErrorKind::NotFound => None,
            Err(e) => return Err(io(&log_path, "reading the commit log")(e)),
        };
        let log = old.clone().unwrap_or_default();
        let fields = store.schema.fields.len();
        let sizes = store.segment_sizes()?;
        let Proven {
            records: proven,
            from_log,
            from_footers,
            excluded,
            ends: prev,
        } = store.prove(&log, &sizes)?;
        let mut new_log = Vec::new();
        for r in &proven {
            new_log.extend(encode(r).unwrap_or_default());
        }
        let mut report = RepairReport {
            store: dir.display().to_string(),
            changed: false,
            log_records_before: decode_frames(&log).len(),
            episodes: proven.len(),
            from_log,
            from_footers,
            excluded,
            tails: Vec::new(),
            damaged_log: None,
            report: None,
        };
        let has_tail = (0..fields).any(|f| sizes[f] > prev[f]);
        if old.as_deref() == Some(&new_log[..]) && !has_tail {
            return Ok(report);
        }
        report.changed = true;
        let n = (1..=u32::MAX)
            .find(|n| {
                !dir.join(format!("{LOG_FILE}.damaged-{n}")).exists()
                    && !dir.join(format!("repair-{n}.json")).exists()
                    && !dir.join(format!("repair-{n}.tails")).exists()
            })
            .unwrap_or(0);
        if has_tail {
            let tails = dir.join(format!("repair-{n}.tails"));
            fs::create_dir(&tails).map_err(io(&tails, "creating"))?;
            for f in (0..fields).filter(|&f| sizes[f] > prev[f]) {
                let mut bytes = vec![0_u8; (sizes[f] - prev[f]) as usize];
                store.segments[f]
                    .read_exact_at(&mut bytes, prev[f])
                    .map_err(io(&store.segment_path(f), "reading"))?;
                let name = &store.schema.fields[f].name;
                let to = tails.join(format!("{name}.seg.tail"));
                write_synced(&to, &bytes)?;
                report.tails.push(TailCopy {
                    field: name.clone(),
                    offset: prev[f],
                    bytes: bytes.len() as u64,
                    saved_to: to.display().to_string(),
                });
            }
        }
        if old.is_some() {
            let kept = dir.join(format!("{LOG_FILE}.damaged-{n}"));
            if fs::hard_link(&log_path, &kept).is_err() {
                fs::copy(&log_path, &kept).map_err(io(&kept, "keeping the damaged log"))?;
            }
            report.damaged_log = Some(kept.display().to_string());
        }
        let tmp = dir.join(format!("{LOG_FILE}.tmp"));
        write_synced(&tmp, &new_log)?;
        fs::rename(&tmp, &log_path).map_err(io(&log_path, "replacing the commit log"))?;
        let path = dir.join(format!("repair-{n}.json"));
        report.report = Some(path.display().to_string());
        let text = serde_json::to_vec_pretty(&report).unwrap_or_default();
        write_synced(&path, &text)?;
        sync_dir(dir)?;
        Ok(report)
    }

    /// The records [`Store::repair`] can prove, renumbered, and where they end.
    fn prove(&self, log: &[u8], sizes: &[u64]) -> Result<Proven> {
        let store = self;
        let ff = footer_field(&store.schema);
        let fields = store.schema.fields.len();
        let mut seg_ff = vec![0_u8; sizes[ff] as usize];
        store.segments[ff]
            .read_exact_at(&mut seg_ff, 0)
            .map_err(io(&store.segment_path(ff), "reading"))?;
        // (record, from the log, footer length)
        let mut candidates: Vec<(Record, bool)> = scan_frames(log)
            .into_iter()
            .map(|(r, _)| (r, true))
            .collect();
        let footers: Vec<(Record, Range<usize>)> = scan_frames(&seg_ff)
            .into_iter()
            .filter(|(r, range)| {
                r.extents
                    .get(ff)
                    .is_some_and(|x| x.offset.checked_add(x.bytes) == Some(range.start as u64))
            })
            .collect();
        for (r, _) in &footers {
            if !candidates.iter().any(|(c, _)| same_bytes(c, r)) {
                candidates.push((r.clone(), false));
            }
        }
        let footer_at = |r: &Record| {
            footers
                .iter()
                .find(|(f, _)| same_bytes(f, r))
                .map_or(0, |(_, range)| range.len() as u64)
        };
        let key = |r: &Record| {
            r.extents
                .get(ff)
                .map_or((u64::MAX, 0), |x| (x.offset, r.episode))
        };
        candidates.sort_by_key(|(r, _)| key(r));
        let mut proven: Vec<Record> = Vec::new();
        let (mut from_log, mut from_footers) = (0, 0);
        let mut excluded = Vec::new();
        let mut prev = vec![0_u64; fields];
        for (mut r, in_log) in candidates {
            let origin = if in_log { "the log" } else { "a footer" };
            let label = format!("episode {} (from {origin})", r.episode);
            let checked = index_record(&store.schema, &r)
                .and_then(|ce| store.verify_record(&r, &ce).map(|()| ce));
            if let Err(e) = checked {
                excluded.push(format!("{label}: {e}"));
                continue;
            }
            if let Some(f) = (0..fields).find(|&f| r.extents[f].offset < prev[f]) {
                excluded.push(format!(
                    "{label}: its {} bytes at {} overlap an earlier proven episode",
                    store.schema.fields[f].name, r.extents[f].offset
                ));
                continue;
            }
            for (end, x) in prev.iter_mut().zip(&r.extents) {
                *end = x.offset + x.bytes;
            }
            prev[ff] += footer_at(&r);
            if in_log {
                from_log += 1;
            } else {
                from_footers += 1;
            }
            r.episode = proven.len() as u64;
            proven.push(r);
        }
        Ok(Proven {
            records: proven,
            from_log,
            from_footers,
            excluded,
            ends: prev,
        })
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
    /// [`InputError::InvalidArgument`] when `i` is out of range.
    pub fn record(&self, i: usize) -> Result<&Record> {
        self.records.get(i).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "episode index {i} is out of range; the store has {} episodes",
                self.records.len()
            )))
        })
    }

    /// Path of field `f`'s segment file (for memory-mapping an extent).
    #[must_use]
    pub fn segment_path(&self, f: usize) -> PathBuf {
        self.dir.join(format!("{}.seg", self.schema.fields[f].name))
    }

    /// Copies steps `start..start + steps` of field `f` of episode `i` into `out`.
    ///
    /// Every byte handed out was checked against its checksum on the way: a compressed
    /// field's chunks (then decoded), an uncompressed field's checksum blocks (each block the
    /// range touches). An uncompressed extent written before block checksums existed is
    /// checked whole on this handle's first read of it.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for a range outside the episode or a wrong `out` length,
    /// [`StoreError::Io`] for a failed read, [`StoreError::Corrupt`] naming the episode, field and
    /// step of bytes that fail their checksum, do not decode, or lie past the end of a truncated
    /// segment.
    pub fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()> {
        let r = self.record(i)?;
        let field = self.schema.fields.get(f).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "field index {f} is out of range; the store has {} fields",
                self.schema.fields.len()
            )))
        })?;
        let step = field.step_bytes() as u64;
        let fits = start
            .checked_add(steps)
            .is_some_and(|end| end <= r.steps && out.len() as u64 == steps * step);
        if !fits {
            return Err(InputError::InvalidArgument(format!(
                "steps {start}..{} of episode {i} (length {}) into {} bytes",
                start.saturating_add(steps),
                r.steps,
                out.len()
            ))
            .into());
        }
        if steps == 0 {
            return Ok(());
        }
        if r.extents[f].chunks.is_some() {
            return self.read_chunks(i, f, start, out);
        }
        let Some(blocks) = &r.extents[f].blocks else {
            self.check_whole(i, f)?;
            let at = r.extents[f].offset + start * step;
            return self.segments[f]
                .read_exact_at(out, at)
                .map_err(|e| self.read_error(i, f, start, &e));
        };
        if blocks.steps == 1 {
            // One block per step: read in place, a run at a time, and check each step.
            let per_run = (CHECK_RUN / step).max(1);
            let mut s = 0;
            while s < steps {
                let n = per_run.min(steps - s);
                let run = &mut out[(s * step) as usize..((s + n) * step) as usize];
                let at = r.extents[f].offset + (start + s) * step;
                self.segments[f]
                    .read_exact_at(run, at)
                    .map_err(|e| self.read_error(i, f, start + s, &e))?;
                for (t, chunk) in (start + s..).zip(run.chunks_exact(step as usize)) {
                    if crc32fast::hash(chunk) != blocks.crc32[t as usize] {
                        return Err(self.mismatch(i, f, t..t + 1));
                    }
                }
                s += n;
            }
            return Ok(());
        }
        // Small steps, several per block: read the blocks whole, check them, copy the range.
        let k = blocks.steps;
        let (lo, hi) = (
            start / k * k,
            ((start + steps).div_ceil(k) * k).min(r.steps),
        );
        SCRATCH.with(|cell| {
            let mut local = Vec::new();
            let mut guard = cell.try_borrow_mut();
            let buf = match guard.as_deref_mut() {
                Ok(b) => b,
                Err(_) => &mut local,
            };
            let n = ((hi - lo) * step) as usize;
            if buf.len() < n {
                buf.resize(n, 0);
            }
            let run = &mut buf[..n];
            self.segments[f]
                .read_exact_at(run, r.extents[f].offset + lo * step)
                .map_err(|e| self.read_error(i, f, lo, &e))?;
            for (b, chunk) in (lo / k..).zip(run.chunks((k * step) as usize)) {
                if crc32fast::hash(chunk) != blocks.crc32[b as usize] {
                    let first = b * k;
                    return Err(self.mismatch(i, f, first..(first + k).min(r.steps)));
                }
            }
            let from = ((start - lo) * step) as usize;
            out.copy_from_slice(&run[from..from + out.len()]);
            Ok(())
        })
    }

    /// The error for a failed read of field `f` of episode `i` from step `at`.
    fn read_error(&self, i: usize, f: usize, at: u64, e: &std::io::Error) -> Error {
        if e.kind() == ErrorKind::UnexpectedEof {
            Error::Store(StoreError::Corrupt {
                episode: i as u64,
                field: self.schema.fields[f].name.clone(),
                detail: format!(
                    "the segment ends inside the steps read from step {at}; it was truncated"
                ),
            })
        } else {
            Error::Store(StoreError::Io {
                path: self.segment_path(f).display().to_string(),
                message: format!("reading: {e}"),
            })
        }
    }

    /// The error for uncompressed steps `steps` whose checksum block does not match.
    fn mismatch(&self, i: usize, f: usize, steps: Range<u64>) -> Error {
        let which = if steps.end == steps.start + 1 {
            format!("step {}", steps.start)
        } else {
            format!(
                "steps {}..{} (one checksum block; step {} is the first)",
                steps.start, steps.end, steps.start
            )
        };
        Error::Store(StoreError::Corrupt {
            episode: i as u64,
            field: self.schema.fields[f].name.clone(),
            detail: format!("checksum mismatch in {which}: the stored bytes changed after commit"),
        })
    }

    /// Checks an extent without block checksums whole, once per handle.
    fn check_whole(&self, i: usize, f: usize) -> Result<()> {
        let flag = &self.checked[i][f];
        if flag.load(Ordering::Acquire) {
            return Ok(());
        }
        self.verify_field(i, f)?;
        flag.store(true, Ordering::Release);
        Ok(())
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
        let corrupt = |detail: String| {
            Error::Store(StoreError::Corrupt {
                episode: i as u64,
                field: field.name.clone(),
                detail,
            })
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
    /// [`StoreError::Corrupt`] naming the episode and field whose bytes changed (and the step, for
    /// a compressed field or one with block checksums).
    pub fn verify(&self, i: usize) -> Result<()> {
        let r = self.record(i)?;
        self.verify_record(r, &self.chunk_ends[i])
    }

    /// Recomputes the checksums of field `f` of episode `i` (what a memory-mapped view of it
    /// is checked with before it is handed out).
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for an index out of range, [`StoreError::Corrupt`] as
    /// [`Store::verify`].
    pub fn verify_field(&self, i: usize, f: usize) -> Result<()> {
        let r = self.record(i)?;
        if f >= self.schema.fields.len() {
            return Err(InputError::InvalidArgument(format!(
                "field index {f} is out of range; the store has {} fields",
                self.schema.fields.len()
            ))
            .into());
        }
        self.verify_extent(r.episode, f, &r.extents[f], &self.chunk_ends[i][f])
    }

    fn verify_record(&self, r: &Record, chunk_ends: &[Vec<u64>]) -> Result<()> {
        for (f, x) in r.extents.iter().enumerate() {
            self.verify_extent(r.episode, f, x, &chunk_ends[f])?;
        }
        Ok(())
    }

    fn verify_extent(&self, episode: u64, f: usize, x: &Extent, ends: &[u64]) -> Result<()> {
        let field = &self.schema.fields[f];
        let corrupt = |detail: String| {
            Error::Store(StoreError::Corrupt {
                episode,
                field: field.name.clone(),
                detail,
            })
        };
        let mut buf = vec![0_u8; x.bytes as usize];
        self.segments[f]
            .read_exact_at(&mut buf, x.offset)
            .map_err(|e| {
                corrupt(format!(
                    "its bytes cannot be read ({e}); the segment was truncated"
                ))
            })?;
        let changed = "checksum mismatch: the stored bytes changed after commit";
        let Some(chunks) = &x.chunks else {
            if let Some(b) = &x.blocks {
                let step = field.step_bytes();
                let steps = x.bytes / step as u64;
                for (k, block) in buf.chunks((b.steps as usize) * step).enumerate() {
                    if crc32fast::hash(block) != b.crc32[k] {
                        let first = k as u64 * b.steps;
                        let end = (first + b.steps).min(steps);
                        let which = if end == first + 1 {
                            format!("step {first}")
                        } else {
                            format!("steps {first}..{end}, one checksum block")
                        };
                        return Err(corrupt(format!("{changed} (in {which})")));
                    }
                }
            }
            if crc32fast::hash(&buf) != x.crc32 {
                return Err(corrupt(changed.into()));
            }
            return Ok(());
        };
        // Compressed: name the step whose chunk changed, and decode every chunk, so that a
        // store that verifies is a store whose reads succeed.
        let chunk = |t: usize| {
            let lo = if t == 0 { 0 } else { ends[t - 1] as usize };
            &buf[lo..ends[t] as usize]
        };
        if let Some(t) = (0..ends.len()).find(|&t| crc32fast::hash(chunk(t)) != chunks.crc32[t]) {
            return Err(corrupt(format!(
                "{changed} (in step {t}'s compressed chunk)"
            )));
        }
        if crc32fast::hash(&buf) != x.crc32 {
            return Err(corrupt(changed.into()));
        }
        let mut step = vec![0_u8; field.step_bytes()];
        for t in 0..ends.len() {
            codec::decode(field.compression, chunk(t), &mut step)
                .map_err(|e| corrupt(format!("step {t}'s compressed chunk: {e}")))?;
        }
        Ok(())
    }

    fn writer(&mut self) -> Result<&mut Writer> {
        let dir = self.dir.display().to_string();
        self.writer.as_mut().ok_or_else(|| {
            Error::Store(StoreError::State(format!(
                "{dir} is open read-only; open it writable"
            )))
        })
    }

    /// Starts an episode with metadata `meta` (a JSON object).
    ///
    /// # Errors
    /// [`StoreError::State`] when an episode is already open or the store is read-only.
    pub fn begin_episode(&mut self, meta: serde_json::Value) -> Result<()> {
        let n = self.schema.fields.len();
        let chunks = self
            .schema
            .fields
            .iter()
            .map(|f| (!f.compression.is_none()).then(Chunks::default))
            .collect();
        let blocks = self
            .schema
            .fields
            .iter()
            .map(|f| {
                f.compression
                    .is_none()
                    .then(|| BlockState::new(f.step_bytes()))
            })
            .collect();
        let w = self.writer()?;
        if w.open.is_some() {
            return Err(StoreError::State(
                "an episode is already open; end_episode() or abort_episode() first".into(),
            )
            .into());
        }
        w.open = Some(OpenEpisode {
            meta,
            steps: 0,
            crcs: vec![crc32fast::Hasher::new(); n],
            written: vec![0; n],
            chunks,
            blocks,
        });
        Ok(())
    }

    /// Appends `steps` steps; `fields[k]` holds `steps × step_bytes` bytes of schema field `k`.
    /// Every field is checked before anything is written, so a rejected call writes nothing.
    /// A compressed field's steps are encoded first (in parallel when there are several), one
    /// chunk per step.
    ///
    /// # Errors
    /// [`StoreError::State`] outside an episode, [`InputError::InvalidArgument`] for a wrong field
    /// count or byte length, [`InputError::NonFinite`] for a NaN in a field that forbids it,
    /// [`StoreError::Io`] for a failed write.
    pub fn append(&mut self, fields: &[&[u8]], steps: u64) -> Result<()> {
        let first = self
            .writer
            .as_ref()
            .and_then(|w| w.open.as_ref())
            .map(|o| o.steps);
        self.schema.check_steps(fields, steps, first)?;
        if self.writer()?.open.is_none() {
            return Err(StoreError::State(
                "append outside an episode; call begin_episode(meta) first".into(),
            )
            .into());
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
        let step_bytes: Vec<usize> = self
            .schema
            .fields
            .iter()
            .map(super::schema::Field::step_bytes)
            .collect();
        let w = self.writer()?;
        let Some(open) = w.open.as_mut() else {
            return Err(StoreError::State("append outside an episode".into()).into());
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
                if let Some(blocks) = open.blocks[k].as_mut() {
                    blocks.update(piece, step_bytes[k]);
                }
            }
        }
        if let Some(err) = failed {
            // Some fields got this step and others not: the episode cannot be completed.
            let _ = self.abort_episode();
            return Err(StoreError::State(format!("{err}; the open episode was aborted")).into());
        }
        open.steps += steps;
        Ok(())
    }

    /// Commits the open episode: syncs its bytes, then appends and syncs its record. Returns
    /// the episode's index.
    ///
    /// # Errors
    /// [`StoreError::State`] outside an episode, for an episode without steps, or one whose record
    /// would exceed the log's frame limit (metadata or chunk tables over 64 MiB; the episode
    /// stays open, to be aborted); [`StoreError::Io`].
    pub fn end_episode(&mut self) -> Result<u64> {
        let episode = self.records.len() as u64;
        let dir = self.dir.clone();
        let log_len = self.log_consumed;
        let ff = footer_field(&self.schema);
        let w = self.writer()?;
        let Some(open) = w.open.as_ref() else {
            return Err(StoreError::State("end_episode without begin_episode".into()).into());
        };
        if open.steps == 0 {
            return Err(StoreError::State(
                "the open episode has no steps; append at least one, or abort_episode()".into(),
            )
            .into());
        }
        let extents: Vec<Extent> = (0..w.segments.len())
            .map(|k| Extent {
                offset: w.ends[k],
                bytes: open.written[k],
                crc32: open.crcs[k].clone().finalize(),
                chunks: open.chunks[k].clone(),
                blocks: open.blocks[k].as_ref().map(BlockState::finish),
            })
            .collect();
        let record = Record {
            episode,
            steps: open.steps,
            extents,
            meta: open.meta.clone(),
        };
        let Some(frame) = encode(&record) else {
            return Err(StoreError::State(format!(
                "the episode's commit record would exceed {} MiB (its metadata, or the chunk \
                 tables of {} steps); abort_episode() and write it as shorter episodes",
                MAX_PAYLOAD >> 20,
                open.steps
            ))
            .into());
        };
        // The episode's bytes first, then its footer (the same frame, in the footer field's
        // segment, once every other segment is synced), then its record.
        let mut synced = Ok(());
        for (k, seg) in w.segments.iter_mut().enumerate() {
            if k != ff {
                synced = synced.and_then(|()| seg.flush().and_then(|()| seg.get_ref().sync_data()));
            }
        }
        let seg = &mut w.segments[ff];
        let synced = synced.and_then(|()| {
            seg.write_all(&frame)
                .and_then(|()| seg.flush())
                .and_then(|()| seg.get_ref().sync_data())
        });
        if let Err(e) = synced {
            let _ = self.abort_episode();
            let err = io(&dir, "syncing the episode's bytes")(e);
            return Err(StoreError::State(format!("{err}; the open episode was aborted")).into());
        }
        let w = self.writer()?;
        let log_path = dir.join(LOG_FILE);
        if let Err(e) = w.log.write_all(&frame).and_then(|()| w.log.sync_data()) {
            // Leave neither a partial frame nor the episode's bytes behind: the next commit
            // must start where the last one ended.
            let _ = w.log.set_len(log_len);
            let _ = w.log.seek(SeekFrom::End(0));
            let _ = self.abort_episode();
            let err = io(&log_path, "appending a commit")(e);
            return Err(StoreError::State(format!("{err}; the open episode was aborted")).into());
        }
        w.open = None;
        for (end, x) in w.ends.iter_mut().zip(&record.extents) {
            *end = x.offset + x.bytes;
        }
        w.ends[ff] += frame.len() as u64;
        let ends = index_record(&self.schema, &record)?;
        self.log_consumed += frame.len() as u64;
        self.checked.push(
            record
                .extents
                .iter()
                .map(|_| AtomicBool::new(false))
                .collect(),
        );
        self.records.push(record);
        self.chunk_ends.push(ends);
        Ok(episode)
    }

    /// Drops the open episode's steps (nothing of it becomes visible).
    ///
    /// # Errors
    /// [`StoreError::State`] outside an episode, [`StoreError::Io`].
    pub fn abort_episode(&mut self) -> Result<()> {
        let dir = self.dir.clone();
        let w = self.writer()?;
        if w.open.take().is_none() {
            return Err(StoreError::State("abort_episode without begin_episode".into()).into());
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
    /// [`StoreError::Io`] when truncating an open episode fails.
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
    use super::super::log::decode_all;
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
        assert!(matches!(
            w.append(&[&rgb, &a], 1),
            Err(Error::Store(StoreError::State(_)))
        ));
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
        let at = Store::open(&path, false)
            .unwrap()
            .record(1)
            .unwrap()
            .extents[1]
            .offset;
        bytes[at as usize + 1] ^= 1; // episode 1's action
        fs::write(&seg, bytes).unwrap();
        let r = Store::open(&path, false).unwrap();
        r.verify(0).unwrap();
        let err = r.verify(1).unwrap_err();
        assert_eq!(
            err,
            Error::Store(StoreError::Corrupt {
                episode: 1,
                field: "action".into(),
                detail: "checksum mismatch: the stored bytes changed after commit (in step 0)"
                    .into()
            })
        );
        // Every read path checks it too, naming the step.
        let mut a = [0_u8; 8];
        let err = r.read(1, 1, 0, 1, &mut a).unwrap_err();
        assert!(
            matches!(&err, Error::Store(StoreError::Corrupt { episode: 1, field, detail })
                if field == "action" && detail.contains("step 0")),
            "{err}"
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
            matches!(err, Error::Store(StoreError::Corrupt { ref field, .. }) if field == "rgb"),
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
            matches!(&err, Error::Store(StoreError::Corrupt { episode: 1, field, detail })
                if field == "rgb" && detail.contains("checksum mismatch")
                    && detail.contains("step 2")),
            "{err}"
        );
        let mut out = vec![0_u8; 768 * 3];
        let err = r.read(1, 0, 1, 3, &mut out).unwrap_err();
        assert!(
            matches!(&err, Error::Store(StoreError::Corrupt { episode: 1, field, detail })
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
            matches!(
                &err,
                Error::Store(StoreError::Corrupt { episode: 2, detail, .. })
                    if detail.contains("truncated")
            ),
            "{err}"
        );
        r.read(2, 0, 0, 1, &mut out[..768]).unwrap();
        assert!(r.verify(2).is_err());
        r.verify(1).unwrap();
        assert!(matches!(
            Store::open(&path, true),
            Err(Error::Store(StoreError::Corrupt { .. }))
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
                matches!(
                    &err,
                    Error::Store(StoreError::Corrupt { episode: 2, detail, .. })
                        if detail.contains(want)
                ),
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

    /// Every way the issue damaged the log: each is refused by both opens (nothing cut), and
    /// repair brings back all three episodes.
    #[test]
    fn a_damaged_log_is_refused_and_repaired_without_loss() {
        type Damage = fn(&mut Vec<u8>);
        let damages: [(&str, Damage); 6] = [
            ("zeros", |b| b.iter_mut().for_each(|x| *x = 0)),
            ("empty", Vec::clear),
            ("half", |b| b.truncate(b.len() / 2)),
            ("flipped length", |b| {
                let (_, used) = decode_all(b);
                let last = decode_frames(b).last().unwrap().1.start;
                assert_eq!(used, b.len());
                b[last + 4] ^= 0x01;
            }),
            ("flipped crc", |b| {
                let n = b.len();
                b[n - 1] ^= 0x80;
            }),
            ("junk", |b| b.extend_from_slice(b"not a record at all")),
        ];
        for (name, damage) in damages {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("s");
            let frames = image_store(&path);
            let sizes: Vec<u64> = ["rgb.seg", "action.seg"]
                .iter()
                .map(|f| fs::metadata(path.join(f)).unwrap().len())
                .collect();
            let log_path = path.join(LOG_FILE);
            let mut log = fs::read(&log_path).unwrap();
            damage(&mut log);
            fs::write(&log_path, &log).unwrap();
            for writable in [false, true] {
                let err = Store::open(&path, writable).unwrap_err();
                assert!(
                    matches!(&err, Error::Store(StoreError::Damaged { detail, .. })
                        if detail.contains("lifd data repair") && detail.contains("rgb.seg")),
                    "{name} (writable {writable}): {err}"
                );
            }
            let now: Vec<u64> = ["rgb.seg", "action.seg"]
                .iter()
                .map(|f| fs::metadata(path.join(f)).unwrap().len())
                .collect();
            assert_eq!(now, sizes, "{name}: a refused open changed a segment");
            assert_eq!(fs::read(&log_path).unwrap(), log, "{name}: the log changed");
            let report = Store::repair(&path).unwrap();
            assert!(report.changed, "{name}");
            assert_eq!(report.episodes, 3, "{name}: {report:?}");
            let kept = fs::read(path.join("commits.log.damaged-1")).unwrap();
            assert_eq!(kept, log, "{name}: the damaged log was not kept");
            assert!(path.join("repair-1.json").exists());
            let mut w = Store::open(&path, true).unwrap();
            assert_eq!(w.lengths(), vec![3, 5, 4], "{name}");
            for (i, ep) in frames.iter().enumerate() {
                w.verify(i).unwrap();
                let mut out = vec![0_u8; 768];
                w.read(i, 0, 1, 1, &mut out).unwrap();
                assert_eq!(out, ep[1]);
                assert_eq!(w.record(i).unwrap().meta["e"], i);
            }
            // The repaired store takes new episodes and reopens with them.
            w.begin_episode(serde_json::json!({})).unwrap();
            w.append(&[&frame(7), &[0; 8]], 1).unwrap();
            w.end_episode().unwrap();
            drop(w);
            assert_eq!(Store::open(&path, false).unwrap().len(), 4);
            assert!(
                !Store::repair(&path).unwrap().changed,
                "{name}: a second repair"
            );
        }
    }

    #[test]
    fn an_interrupted_commit_with_a_whole_footer_is_completed() {
        // A whole footer past the log, with nothing or a torn copy of its record in the log:
        // the writer died between the footer and the record. The next writer commits it.
        for torn in [0_usize, 1, 10, usize::MAX] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("s");
            image_store(&path);
            let log_path = path.join(LOG_FILE);
            let log = fs::read(&log_path).unwrap();
            let last = decode_frames(&log).last().unwrap().1.clone();
            let mut cut = log[..last.start].to_vec();
            if torn == usize::MAX {
                cut.extend(vec![0; last.len()]); // zero-filled by the file system
            } else {
                cut.extend_from_slice(&log[last.start..last.start + torn]);
            }
            fs::write(&log_path, &cut).unwrap();
            let r = Store::open(&path, false).unwrap();
            assert_eq!(r.len(), 2, "a reader sees only commits");
            let w = Store::open(&path, true).unwrap();
            assert_eq!(w.lengths(), vec![3, 5, 4]);
            assert_eq!(fs::read(&log_path).unwrap(), log);
        }
    }

    #[test]
    fn uncompressed_reads_check_their_blocks_and_old_extents_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s");
        image_store(&path);
        let r = Store::open(&path, false).unwrap();
        let x = r.record(1).unwrap().extents[1].clone();
        let blocks = x.blocks.clone().unwrap();
        assert_eq!(blocks.steps, 512, "8-byte steps, 4 KiB blocks");
        assert_eq!(blocks.crc32.len(), 1);
        drop(r);
        let seg = path.join("action.seg");
        let mut bytes = fs::read(&seg).unwrap();
        bytes[x.offset as usize + 8 * 3] ^= 4; // episode 1, step 3
        fs::write(&seg, &bytes).unwrap();
        let r = Store::open(&path, false).unwrap();
        let mut a = [0_u8; 8];
        let err = r.read(1, 1, 0, 1, &mut a).unwrap_err();
        assert!(
            matches!(&err, Error::Store(StoreError::Corrupt { episode: 1, field, detail })
                if field == "action" && detail.contains("steps 0..5")),
            "{err}"
        );
        r.read(0, 1, 0, 1, &mut a).unwrap();
        assert!(r.verify_field(1, 1).is_err());
        r.verify_field(1, 0).unwrap();
        // A record without block checksums (an old store): checked whole on first read.
        forge_last_record(&path, |rec| {
            rec.extents[1].blocks = None;
        });
        let a2 = fs::read(&seg).unwrap();
        let r = Store::open(&path, false).unwrap();
        let x2 = r.record(2).unwrap().extents[1].clone();
        drop(r);
        let mut b2 = a2.clone();
        b2[x2.offset as usize + 8 * 3 + 1] ^= 4;
        fs::write(&seg, &b2).unwrap();
        let r = Store::open(&path, false).unwrap();
        assert!(r.read(2, 1, 0, 1, &mut a).is_err());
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
            Err(Error::Store(StoreError::SchemaMismatch(_)))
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
            matches!(&err, Error::Input(InputError::NonFinite { name, location })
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
            Err(Error::Store(StoreError::State(_)))
        ));
        assert!(matches!(
            Store::open(dir.path(), false),
            Err(Error::Store(StoreError::Io { .. }))
        ));
    }
}
