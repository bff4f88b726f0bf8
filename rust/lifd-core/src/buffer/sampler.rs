//! Windows of consecutive steps for recurrent training (BPTT chunks), drawn reproducibly.

use rayon::prelude::*;

use super::source::Source;
use crate::{Error, InputError, Result};

/// A small, fast, seedable generator (`SplitMix64`): reproducible windows from a seed without a
/// dependency.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator seeded with `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`), without modulo bias (Lemire's method with rejection).
    pub fn below(&mut self, n: u64) -> u64 {
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = u128::from(self.next_u64()) * u128::from(n);
            if (m as u64) >= threshold {
                return (m >> 64) as u64;
            }
        }
    }
}

/// How windows are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    /// Windows per batch, `B`.
    pub batch: usize,
    /// Steps per window, `T`.
    pub length: u64,
    /// Allow windows that start before step 0 (and episodes shorter than `T`); the missing
    /// steps are zero and marked invalid. Without it every window lies inside one episode.
    pub pad: bool,
    /// Draw the episode uniformly first (then a window in it) instead of uniformly over all
    /// windows, which favours long episodes.
    pub per_episode: bool,
}

/// Draws `spec.batch` windows over episodes of the given `lengths`: returns each window's
/// episode and first step (negative when padded).
///
/// # Errors
/// [`InputError::InvalidArgument`] for an empty batch, `T = 0`, or no episode that can hold a
/// window.
pub fn draw(lengths: &[u64], spec: WindowSpec, rng: &mut Rng) -> Result<(Vec<u64>, Vec<i64>)> {
    if spec.batch == 0 || spec.length == 0 {
        return Err(InputError::InvalidArgument(format!(
            "batch ({}) and window length ({}) must both be positive",
            spec.batch, spec.length
        ))
        .into());
    }
    // Number of windows each episode offers: with padding one per step (the window's last
    // step), without it one per start that fits.
    let room: Vec<u64> = lengths
        .iter()
        .map(|&l| {
            if spec.pad {
                l
            } else {
                (l + 1).saturating_sub(spec.length)
            }
        })
        .collect();
    let total: u64 = room.iter().sum();
    if total == 0 {
        return Err(InputError::InvalidArgument(format!(
            "no episode holds a window of {} steps (longest has {}); use pad=True or a shorter \
             window",
            spec.length,
            lengths.iter().max().copied().unwrap_or(0)
        ))
        .into());
    }
    let eligible: Vec<usize> = (0..room.len()).filter(|&e| room[e] > 0).collect();
    let mut prefix = Vec::with_capacity(room.len() + 1);
    prefix.push(0_u64);
    for r in &room {
        prefix.push(prefix.last().copied().unwrap_or(0) + r);
    }
    let mut episodes = Vec::with_capacity(spec.batch);
    let mut starts = Vec::with_capacity(spec.batch);
    for _ in 0..spec.batch {
        let (e, k) = if spec.per_episode {
            let e = eligible[rng.below(eligible.len() as u64) as usize];
            (e, rng.below(room[e]))
        } else {
            let k = rng.below(total);
            // The episode whose range of window numbers holds k.
            let e = prefix.partition_point(|&p| p <= k) - 1;
            (e, k - prefix[e])
        };
        let start = if spec.pad {
            k as i64 - spec.length as i64 + 1
        } else {
            k as i64
        };
        episodes.push(e as u64);
        starts.push(start);
    }
    Ok((episodes, starts))
}

/// Copies field `f` of each window into `out` (`B × T × step_bytes` bytes, window-major) and
/// marks in `valid` (`B × T`) which steps exist; steps outside the episode are zero.
/// Windows are read in parallel.
///
/// # Errors
/// [`InputError::InvalidArgument`] for mismatched buffer sizes or an episode index out of range,
/// [`StoreError::Io`](crate::StoreError::Io) for a failed read.
pub fn gather<S: Source + ?Sized>(
    store: &S,
    f: usize,
    episodes: &[u64],
    starts: &[i64],
    length: u64,
    out: &mut [u8],
    valid: &mut [bool],
) -> Result<()> {
    let step = store.schema().fields[f].step_bytes();
    let t = length as usize;
    if episodes.len() != starts.len()
        || out.len() != episodes.len() * t * step
        || valid.len() != episodes.len() * t
    {
        return Err(InputError::InvalidArgument(format!(
            "{} episodes, {} starts, {} output bytes and {} flags for windows of {t} steps of \
             {step} bytes do not fit together",
            episodes.len(),
            starts.len(),
            out.len(),
            valid.len()
        ))
        .into());
    }
    crate::pool::install_io(|| gather_windows(store, f, (episodes, starts), t, step, out, valid))
}

fn gather_windows<S: Source + ?Sized>(
    store: &S,
    f: usize,
    (episodes, starts): (&[u64], &[i64]),
    t: usize,
    step: usize,
    out: &mut [u8],
    valid: &mut [bool],
) -> Result<()> {
    let lengths = store.lengths();
    out.par_chunks_mut(t * step)
        .zip(valid.par_chunks_mut(t))
        .zip(episodes.par_iter().zip(starts.par_iter()))
        .try_for_each(|((window, flags), (&e, &s))| {
            let len = *lengths.get(e as usize).ok_or_else(|| {
                Error::Input(InputError::InvalidArgument(format!(
                    "episode index {e} is out of range; the store has {} episodes",
                    lengths.len()
                )))
            })? as i64;
            let lo = s.max(0);
            let hi = (s + t as i64).min(len);
            window.fill(0);
            flags.fill(false);
            if hi > lo {
                let skip = (lo - s) as usize;
                let n = (hi - lo) as usize;
                flags[skip..skip + n].fill(true);
                let dst = &mut window[skip * step..(skip + n) * step];
                store.read(e as usize, f, lo as u64, n as u64, dst)?;
            }
            Ok(())
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(batch: usize, length: u64, pad: bool, per_episode: bool) -> WindowSpec {
        WindowSpec {
            batch,
            length,
            pad,
            per_episode,
        }
    }

    #[test]
    fn below_is_in_range_and_roughly_uniform() {
        let mut rng = Rng::new(1);
        let mut counts = [0_u32; 3];
        for _ in 0..30_000 {
            counts[rng.below(3) as usize] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn windows_fit_inside_their_episode_without_padding() {
        let lengths = [5_u64, 1, 20, 16];
        let (eps, starts) = draw(&lengths, spec(2000, 16, false, false), &mut Rng::new(3)).unwrap();
        for (&e, &s) in eps.iter().zip(&starts) {
            assert!(
                s >= 0 && s as u64 + 16 <= lengths[e as usize],
                "episode {e} start {s}"
            );
        }
        // Episode 2 offers 5 windows, episode 3 one: uniform over windows gives about 5:1.
        let n2 = eps.iter().filter(|&&e| e == 2).count();
        assert!((1500..1830).contains(&n2), "{n2}");
    }

    #[test]
    fn per_episode_draws_balance_episodes() {
        let lengths = [100_u64, 10];
        let (eps, _) = draw(&lengths, spec(4000, 4, false, true), &mut Rng::new(4)).unwrap();
        let n0 = eps.iter().filter(|&&e| e == 0).count();
        assert!((1800..2200).contains(&n0), "{n0}");
    }

    #[test]
    fn padding_reaches_episode_starts_and_short_episodes() {
        let lengths = [3_u64];
        let (_, starts) = draw(&lengths, spec(200, 8, true, false), &mut Rng::new(5)).unwrap();
        assert!(starts.iter().all(|&s| (-7..=-5).contains(&s)), "{starts:?}");
        assert!(draw(&lengths, spec(1, 8, false, false), &mut Rng::new(5)).is_err());
    }

    #[test]
    fn the_same_seed_gives_the_same_windows() {
        let lengths = [50_u64, 70, 30];
        let a = draw(&lengths, spec(64, 16, false, false), &mut Rng::new(9)).unwrap();
        let b = draw(&lengths, spec(64, 16, false, false), &mut Rng::new(9)).unwrap();
        let c = draw(&lengths, spec(64, 16, false, false), &mut Rng::new(10)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
