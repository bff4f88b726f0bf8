//! Timing statistics of the loop: fixed-size rings of recent periods and command latencies
//! (filled by the loop without allocating) and the summary computed from them on request.

/// A ring of the most recent `capacity` samples, allocated once.
#[derive(Debug, Clone)]
pub struct Ring {
    data: Vec<f64>,
    next: usize,
    full: bool,
}

impl Ring {
    /// An empty ring holding up to `capacity` (at least 1) samples.
    #[must_use]
    pub fn new(capacity: usize) -> Self {
        Self {
            data: vec![0.0; capacity.max(1)],
            next: 0,
            full: false,
        }
    }

    /// Adds a sample, overwriting the oldest when full. Never allocates.
    pub fn push(&mut self, v: f64) {
        if let Some(slot) = self.data.get_mut(self.next) {
            *slot = v;
        }
        self.next += 1;
        if self.next == self.data.len() {
            self.next = 0;
            self.full = true;
        }
    }

    /// Number of samples held.
    #[must_use]
    pub fn len(&self) -> usize {
        if self.full {
            self.data.len()
        } else {
            self.next
        }
    }

    /// Whether no sample was added yet.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The samples held, in no particular order.
    #[must_use]
    pub fn samples(&self) -> &[f64] {
        self.data.get(..self.len()).unwrap_or_default()
    }
}

/// The `q`-quantile (0..=1) of `values` by the nearest-rank rule; NaN when empty. Sorts a copy.
#[must_use]
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = (q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize;
    v.get(rank.saturating_sub(1).min(v.len() - 1))
        .copied()
        .unwrap_or(f64::NAN)
}

/// Counters and rings the loop updates every tick.
#[derive(Debug, Clone)]
pub struct LoopCounters {
    /// Host-time intervals between consecutive output packages [s].
    pub periods: Ring,
    /// Command latency: from writing a sequence number to seeing its echo [s].
    pub latencies: Ring,
    /// Output packages handled.
    pub ticks: u64,
    /// Intervals longer than 1.5 nominal periods.
    pub deadline_misses: u64,
    /// Output packages dropped because a newer one arrived in the same read.
    pub skipped_packages: u64,
    /// Sequence numbers whose echo never came (a newer echo came first).
    pub lost_echoes: u64,
    /// Waypoints ignored because their time was not in the future.
    pub ignored_waypoints: u64,
    /// Times the command watchdog stopped the arm.
    pub watchdog_stops: u64,
    /// Times the stream fell silent long enough to hold.
    pub stream_holds: u64,
    /// Gap since the last package when the last hold was declared [s] (NaN: never).
    pub last_hold_gap: f64,
    /// Gap since the last package when the last silence fault was declared [s] (NaN: never).
    pub last_fault_gap: f64,
}

impl LoopCounters {
    /// Zeroed counters with rings of `capacity` samples.
    #[must_use]
    pub fn new(capacity: usize) -> Self {
        Self {
            periods: Ring::new(capacity),
            latencies: Ring::new(capacity),
            ticks: 0,
            deadline_misses: 0,
            skipped_packages: 0,
            lost_echoes: 0,
            ignored_waypoints: 0,
            watchdog_stops: 0,
            stream_holds: 0,
            last_hold_gap: f64::NAN,
            last_fault_gap: f64::NAN,
        }
    }

    /// The summary reported to users.
    #[must_use]
    pub fn summary(&self) -> StatsSummary {
        let p = self.periods.samples();
        let l = self.latencies.samples();
        StatsSummary {
            period_p50: quantile(p, 0.5),
            period_p99: quantile(p, 0.99),
            period_max: p.iter().copied().fold(f64::NAN, f64::max),
            command_latency_p50: quantile(l, 0.5),
            command_latency_p99: quantile(l, 0.99),
            ticks: self.ticks,
            deadline_misses: self.deadline_misses,
            skipped_packages: self.skipped_packages,
            lost_echoes: self.lost_echoes,
            ignored_waypoints: self.ignored_waypoints,
            watchdog_stops: self.watchdog_stops,
            stream_holds: self.stream_holds,
            last_hold_gap: self.last_hold_gap,
            last_fault_gap: self.last_fault_gap,
        }
    }
}

/// What [`LoopCounters::summary`] reports (seconds for times; NaN before any sample).
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(
    missing_docs,
    reason = "the fields are those of `LoopCounters`, summarised"
)]
pub struct StatsSummary {
    pub period_p50: f64,
    pub period_p99: f64,
    pub period_max: f64,
    pub command_latency_p50: f64,
    pub command_latency_p99: f64,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub skipped_packages: u64,
    pub lost_echoes: u64,
    pub ignored_waypoints: u64,
    pub watchdog_stops: u64,
    pub stream_holds: u64,
    pub last_hold_gap: f64,
    pub last_fault_gap: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_overwrites_the_oldest() {
        let mut r = Ring::new(3);
        assert!(r.is_empty());
        for v in [1.0, 2.0, 3.0, 4.0] {
            r.push(v);
        }
        assert_eq!(r.len(), 3);
        let mut s = r.samples().to_vec();
        s.sort_by(f64::total_cmp);
        assert_eq!(s, vec![2.0, 3.0, 4.0]);
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert!((quantile(&v, 0.5) - 50.0).abs() < 1e-12);
        assert!((quantile(&v, 0.99) - 99.0).abs() < 1e-12);
        assert!((quantile(&v, 1.0) - 100.0).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
