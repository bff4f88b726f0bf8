//! The commit log: one framed, checksummed record per committed episode.
//!
//! Frame: `b"LFDR"`, payload length (`u32` LE), JSON payload, CRC-32 of the payload (`u32` LE).
//! A record is committed once its last byte is on disk; a torn tail (a writer killed
//! mid-append) fails the frame checks and is treated as never written. The same frame is also
//! written into one segment right after the episode's bytes (the footer, see
//! [`super::store`]), so that the segments alone delimit and describe their episodes. Decoding
//! is pure code over bytes, so it is tested without files.

use serde::{Deserialize, Serialize};

const MAGIC: &[u8; 4] = b"LFDR";
const HEADER: usize = 8;
const TRAILER: usize = 4;
/// Larger payloads are rejected as corrupt rather than allocated (and refused on write).
pub const MAX_PAYLOAD: usize = 64 << 20;

/// The per-step chunks of a compressed field's extent, in step order, back to back from the
/// extent's offset.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Chunks {
    /// Stored bytes of each step: its LZ4 block, or the raw step when the size equals the
    /// step's (see [`super::codec`]).
    pub sizes: Vec<u32>,
    /// CRC-32 of each step's stored bytes.
    pub crc32: Vec<u32>,
}

/// The checksums of an uncompressed field's extent, one per block of `steps` consecutive steps
/// (the last block may be shorter): every read checks the blocks it touches.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Blocks {
    /// Steps per block, at least 1.
    pub steps: u64,
    /// CRC-32 of each block's bytes, in step order.
    pub crc32: Vec<u32>,
}

/// Where one field of one episode lives in its segment file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Extent {
    /// Byte offset in the field's segment file.
    pub offset: u64,
    /// Byte length (`steps × step_bytes` uncompressed, the sum of the chunk sizes compressed).
    pub bytes: u64,
    /// CRC-32 of those bytes.
    pub crc32: u32,
    /// The steps' chunks, for a compressed field; absent (and not written) otherwise, so
    /// records of uncompressed fields keep the version-1 layout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunks: Option<Chunks>,
    /// Block checksums of an uncompressed field; absent in records written before they
    /// existed (those extents are checked whole, once per handle, before their first read).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blocks: Option<Blocks>,
}

/// One committed episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Episode number, 0-based and dense.
    pub episode: u64,
    /// Number of steps.
    pub steps: u64,
    /// One extent per schema field, in schema order.
    pub extents: Vec<Extent>,
    /// Episode-level metadata (task, instruction, seed, success, cameras, ...), a JSON object.
    pub meta: serde_json::Value,
}

/// Frames a record for appending to the log; None when its payload would exceed
/// [`MAX_PAYLOAD`] (readers would take the frame for damage).
#[must_use]
pub fn encode(record: &Record) -> Option<Vec<u8>> {
    // A struct of plain fields and a JSON value always serialises.
    let payload = serde_json::to_vec(record).unwrap_or_default();
    if payload.len() > MAX_PAYLOAD {
        return None;
    }
    let mut out = Vec::with_capacity(HEADER + payload.len() + TRAILER);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&payload);
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    Some(out)
}

/// Decodes every complete, intact record from the start of `bytes`.
///
/// Returns the records and the number of bytes they span; decoding stops at the first frame
/// that is incomplete or fails its checks (everything after it is an uncommitted tail).
#[must_use]
pub fn decode_all(bytes: &[u8]) -> (Vec<Record>, usize) {
    let mut records = Vec::new();
    let mut at = 0;
    while let Some((record, used)) = decode_one(&bytes[at..]) {
        records.push(record);
        at += used;
    }
    (records, at)
}

/// Decodes every complete, intact record from the start of `bytes`, with the byte range of
/// each frame; stops where [`decode_all`] stops.
#[must_use]
pub fn decode_frames(bytes: &[u8]) -> Vec<(Record, std::ops::Range<usize>)> {
    let mut out = Vec::new();
    let mut at = 0;
    while let Some((record, used)) = decode_one(&bytes[at..]) {
        out.push((record, at..at + used));
        at += used;
    }
    out
}

/// Decodes the intact frame starting at `bytes[0]`, if there is one: the record and the
/// frame's length.
#[must_use]
pub fn decode_at(bytes: &[u8]) -> Option<(Record, usize)> {
    decode_one(bytes)
}

/// Every intact frame anywhere in `bytes` (found by its magic, then checked whole), with its
/// byte range, in order; frames do not overlap. Used on segment tails and by repair.
#[must_use]
pub fn scan_frames(bytes: &[u8]) -> Vec<(Record, std::ops::Range<usize>)> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + HEADER + TRAILER <= bytes.len() {
        let Some(next) = bytes[at..].windows(4).position(|w| w == MAGIC) else {
            break;
        };
        let next = next + at;
        if let Some((record, used)) = decode_one(&bytes[next..]) {
            out.push((record, next..next + used));
            at = next + used;
        } else {
            at = next + 1;
        }
    }
    out
}

/// Whether `tail`, the bytes after the last intact record, is what an interrupted append leaves:
/// nothing, zeros, or the start of one frame cut short. A complete frame that fails its checks, or
/// bytes that do not start a frame, are damage instead.
#[must_use]
pub fn tail_is_torn(tail: &[u8]) -> bool {
    // Zeros carry nothing (a file grown but not yet written when the machine stopped).
    if tail.iter().all(|&b| b == 0) {
        return true;
    }
    if tail.len() < HEADER {
        return tail
            .iter()
            .zip(MAGIC.iter().chain(&[0; 4]))
            .take(4)
            .all(|(a, b)| a == b);
    }
    if &tail[..4] != MAGIC {
        return false;
    }
    let len = u32::from_le_bytes([tail[4], tail[5], tail[6], tail[7]]) as usize;
    tail.len() < HEADER + len + TRAILER
}

/// The position of the first intact record that starts after byte `from` (a record following
/// damage, as opposed to a torn tail), if any.
#[must_use]
pub fn find_record_after(bytes: &[u8], from: usize) -> Option<usize> {
    let mut at = from + 1;
    while at + HEADER <= bytes.len() {
        let next = bytes[at..].windows(4).position(|w| w == MAGIC)? + at;
        if decode_one(&bytes[next..]).is_some() {
            return Some(next);
        }
        at = next + 1;
    }
    None
}

fn decode_one(bytes: &[u8]) -> Option<(Record, usize)> {
    if bytes.len() < HEADER || &bytes[..4] != MAGIC {
        return None;
    }
    let len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    if len > MAX_PAYLOAD || bytes.len() < HEADER + len + TRAILER {
        return None;
    }
    let payload = &bytes[HEADER..HEADER + len];
    let t = &bytes[HEADER + len..HEADER + len + TRAILER];
    if crc32fast::hash(payload) != u32::from_le_bytes([t[0], t[1], t[2], t[3]]) {
        return None;
    }
    let record = serde_json::from_slice(payload).ok()?;
    Some((record, HEADER + len + TRAILER))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(episode: u64) -> Record {
        Record {
            episode,
            steps: 3,
            extents: vec![
                Extent {
                    offset: 10 * episode,
                    bytes: 12,
                    crc32: 7,
                    chunks: None,
                    blocks: None,
                },
                Extent {
                    offset: 3 * episode,
                    bytes: 5,
                    crc32: 9,
                    chunks: Some(Chunks {
                        sizes: vec![2, 3],
                        crc32: vec![4, 5],
                    }),
                    blocks: None,
                },
            ],
            meta: serde_json::json!({"task": "OM", "seed": episode}),
        }
    }

    fn enc(r: &Record) -> Vec<u8> {
        encode(r).unwrap()
    }

    #[test]
    fn records_round_trip() {
        let mut log = enc(&record(0));
        log.extend(enc(&record(1)));
        let (records, used) = decode_all(&log);
        assert_eq!(records, vec![record(0), record(1)]);
        assert_eq!(used, log.len());
    }

    #[test]
    fn a_torn_tail_is_not_a_record() {
        let mut log = enc(&record(0));
        let whole = log.len();
        let second = enc(&record(1));
        for cut in 0..second.len() {
            let mut torn = log.clone();
            torn.extend_from_slice(&second[..cut]);
            let (records, used) = decode_all(&torn);
            assert_eq!(records.len(), 1, "cut at {cut}");
            assert_eq!(used, whole);
        }
        log.extend(second);
        assert_eq!(decode_all(&log).0.len(), 2);
    }

    #[test]
    fn a_flipped_byte_ends_the_log_there() {
        let mut log = enc(&record(0));
        let first = log.len();
        log.extend(enc(&record(1)));
        log[first + 12] ^= 0x40;
        let (records, used) = decode_all(&log);
        assert_eq!(records.len(), 1);
        assert_eq!(used, first);
    }

    #[test]
    fn damage_followed_by_intact_records_is_told_apart_from_a_torn_tail() {
        let mut log = enc(&record(0));
        let second = log.len();
        log.extend(enc(&record(1)));
        let third = log.len();
        log.extend(enc(&record(2)));
        log[second + 12] ^= 0x40;
        let (_, used) = decode_all(&log);
        assert_eq!(find_record_after(&log, used), Some(third));
        let torn = &log[..third - 3];
        assert_eq!(find_record_after(torn, decode_all(torn).1), None);
    }

    #[test]
    fn torn_tails_are_told_apart_from_damaged_ones() {
        let frame = enc(&record(4));
        for cut in 0..frame.len() {
            assert!(tail_is_torn(&frame[..cut]), "cut at {cut}");
        }
        let mut bad = frame.clone();
        bad[10] ^= 1;
        assert!(
            !tail_is_torn(&bad),
            "a whole frame with a bad checksum is damage"
        );
        assert!(!tail_is_torn(b"garbage!"));
    }

    #[test]
    fn uncompressed_extents_keep_the_version_1_layout() {
        let text = serde_json::to_string(&record(1).extents[0]).unwrap();
        assert_eq!(text, r#"{"offset":10,"bytes":12,"crc32":7}"#);
        let old: Extent = serde_json::from_str(&text).unwrap();
        assert_eq!(old.chunks, None);
    }

    #[test]
    fn frames_are_found_anywhere_and_in_order() {
        let mut bytes = b"junk LFDR junk".to_vec();
        let a = bytes.len();
        bytes.extend(enc(&record(3)));
        let b = bytes.len();
        bytes.extend(b"\0\0LF");
        let c = bytes.len();
        bytes.extend(enc(&record(4)));
        let found = scan_frames(&bytes);
        assert_eq!(found.len(), 2);
        assert_eq!(found[0], (record(3), a..b));
        assert_eq!(found[1].1, c..bytes.len());
        let frames = decode_frames(&bytes[a..]);
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].1, 0..b - a);
    }

    #[test]
    fn an_oversized_record_is_refused_not_written() {
        let mut r = record(0);
        r.meta = serde_json::json!({ "blob": "x".repeat(MAX_PAYLOAD) });
        assert!(encode(&r).is_none());
    }

    #[test]
    fn garbage_never_panics_or_allocates_wildly() {
        let mut junk = b"LFDR".to_vec();
        junk.extend_from_slice(&u32::MAX.to_le_bytes());
        junk.extend_from_slice(&[0; 16]);
        assert!(decode_all(&junk).0.is_empty());
        assert!(decode_all(&[]).0.is_empty());
    }
}
