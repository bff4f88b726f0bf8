//! Per-step chunks of compressed fields: encoding on append, checked decoding on read.
//!
//! A compressed field stores every step as one chunk (its LZ4 block), back to back in the
//! field's segment; the commit record lists each chunk's size and CRC-32. One chunk per step
//! keeps reads exact: a window of `T` steps reads one contiguous byte range and decodes exactly
//! `T` chunks, and a single step (a `StepDataset` item) decodes one. Chunks of several steps
//! would compress no better with LZ4 (its match window is 64 KiB, less than one 224x224 RGB
//! frame) and would make a window decode up to a chunk's worth of steps it does not use.
//!
//! A step that does not shrink (sensor noise defeats LZ matching) is stored as its raw bytes,
//! so a chunk is never larger than a step, and one whose size equals the step's is raw: that
//! bounds every buffer by the schema, whatever the record says, and makes incompressible data
//! cost a copy on read instead of a decode.

use super::schema::Compression;

/// Encodes one step: its LZ4 block if that is smaller than the step, else the step itself.
/// The result is never longer than `step`.
#[must_use]
pub fn encode(compression: Compression, step: &[u8]) -> Vec<u8> {
    match compression {
        Compression::None => step.to_vec(),
        Compression::Lz4 => {
            let block = lz4_flex::block::compress(step);
            if block.len() < step.len() {
                block
            } else {
                step.to_vec()
            }
        }
    }
}

/// Decodes one stored chunk into `out`, which must be exactly one step long.
///
/// Never panics and never allocates: a chunk longer than a step, an LZ4 block that is
/// malformed, or one that decodes to anything but exactly `out.len()` bytes is an error.
///
/// # Errors
/// A description of what is wrong with the chunk.
pub fn decode(compression: Compression, chunk: &[u8], out: &mut [u8]) -> Result<(), String> {
    if chunk.len() == out.len() {
        out.copy_from_slice(chunk); // stored raw (it did not shrink)
        return Ok(());
    }
    if chunk.len() > out.len() {
        return Err(format!(
            "a {}-byte chunk for a {}-byte step (chunks are never larger than a step)",
            chunk.len(),
            out.len()
        ));
    }
    match compression {
        Compression::None => Err(format!(
            "a {}-byte chunk for a {}-byte uncompressed step",
            chunk.len(),
            out.len()
        )),
        Compression::Lz4 => match lz4_flex::block::decompress_into(chunk, out) {
            Ok(n) if n == out.len() => Ok(()),
            Ok(n) => Err(format!(
                "the LZ4 block decodes to {n} bytes, not the step's {}",
                out.len()
            )),
            Err(e) => Err(format!("the LZ4 block is malformed ({e})")),
        },
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn smooth(n: usize) -> Vec<u8> {
        (0..n).map(|i| (i / 97) as u8).collect()
    }

    #[test]
    fn smooth_steps_shrink_and_round_trip() {
        let step = smooth(30_000);
        let chunk = encode(Compression::Lz4, &step);
        assert!(chunk.len() < step.len() / 10, "{}", chunk.len());
        let mut out = vec![0_u8; step.len()];
        decode(Compression::Lz4, &chunk, &mut out).unwrap();
        assert_eq!(out, step);
    }

    #[test]
    fn incompressible_steps_are_stored_raw() {
        let mut x = 0x1234_5678_u32;
        let step: Vec<u8> = (0..4096)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x as u8
            })
            .collect();
        let chunk = encode(Compression::Lz4, &step);
        assert_eq!(chunk, step);
        let mut out = vec![0_u8; step.len()];
        decode(Compression::Lz4, &chunk, &mut out).unwrap();
        assert_eq!(out, step);
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let step = smooth(1000);
        let chunk = encode(Compression::Lz4, &step);
        let mut short = vec![0_u8; 999];
        assert!(decode(Compression::Lz4, &chunk, &mut short).is_err());
        let mut long = vec![0_u8; 1001];
        assert!(decode(Compression::Lz4, &chunk, &mut long).is_err());
        let mut tiny = vec![0_u8; 4];
        assert!(decode(Compression::Lz4, &chunk, &mut tiny).is_err());
        assert!(decode(Compression::Lz4, &[], &mut tiny).is_err());
    }

    proptest! {
        /// Arbitrary bytes, and valid blocks with a byte flipped or cut short, never panic and
        /// never write past the step.
        #[test]
        fn malformed_chunks_never_panic(
            junk in proptest::collection::vec(any::<u8>(), 0..600),
            len in 1_usize..2000,
            flip in any::<(usize, u8)>(),
            cut in any::<usize>(),
        ) {
            let mut out = vec![0_u8; len];
            let _ = decode(Compression::Lz4, &junk, &mut out);
            let step = smooth(len);
            let mut chunk = encode(Compression::Lz4, &step);
            let at = flip.0 % chunk.len();
            chunk[at] ^= flip.1 | 1;
            let _ = decode(Compression::Lz4, &chunk, &mut out);
            chunk.truncate(cut % chunk.len());
            let _ = decode(Compression::Lz4, &chunk, &mut out);
            prop_assert_eq!(out.len(), len);
        }
    }
}
