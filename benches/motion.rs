//! Motion quality on the synthetic 10 Hz chunked policy stream (`docs/dp-baseline.md` §2.3), side
//! by side: Diffusion Policy's pose-trajectory interpolator sampled at 125 Hz (what its controller
//! sends with `servoL`) against our jerk-limited `Streamer` following the same waypoints. Both are
//! measured on the commanded stream by finite differences, as flange position (m/s², m/s³, mm)
//! and as joints (rad/s², rad/s³, mrad). Deterministic: no timing is involved, so the machine
//! does not matter. Run with `cargo bench -p lifd-benches --bench motion`.
#![allow(missing_docs)]
#![allow(
    clippy::doc_markdown,
    reason = "document and project names are not code"
)]

use std::io::{self, Write};

use lifd_benches::dp_baseline::{compare, MotionBench, MotionComparison, MotionMetrics};

fn row(
    out: &mut impl Write,
    name: &str,
    dp: f64,
    ours: f64,
    ratio: f64,
    target: &str,
) -> io::Result<()> {
    writeln!(
        out,
        "{name:<34}{dp:>12.3}{ours:>12.3}{ratio:>10.2}x  {target}"
    )
}

fn table(
    out: &mut impl Write,
    title: &str,
    unit: [&str; 3],
    dp: &MotionMetrics,
    ours: &MotionMetrics,
    targets: bool,
) -> io::Result<()> {
    writeln!(out, "{title}")?;
    writeln!(
        out,
        "{:<34}{:>12}{:>12}{:>11}  target",
        "", "DP interp", "lifd", "ratio"
    )?;
    let (jerk_t, acc_t, dev_t) = if targets {
        ("DP / lifd >= 10", "DP / lifd >= 10", "lifd / DP <= 2")
    } else {
        ("", "", "")
    };
    row(
        out,
        &format!("jerk p99 [{}]", unit[0]),
        dp.jerk_p99,
        ours.jerk_p99,
        dp.jerk_p99 / ours.jerk_p99,
        jerk_t,
    )?;
    row(
        out,
        &format!("jerk max [{}]", unit[0]),
        dp.jerk_max,
        ours.jerk_max,
        dp.jerk_max / ours.jerk_max,
        "",
    )?;
    row(
        out,
        &format!("peak acceleration [{}]", unit[1]),
        dp.acceleration_max,
        ours.acceleration_max,
        dp.acceleration_max / ours.acceleration_max,
        acc_t,
    )?;
    row(
        out,
        &format!("mean deviation [{}]", unit[2]),
        1e3 * dp.mean_deviation,
        1e3 * ours.mean_deviation,
        ours.mean_deviation / dp.mean_deviation,
        dev_t,
    )?;
    row(
        out,
        &format!("max deviation [{}]", unit[2]),
        1e3 * dp.max_deviation,
        1e3 * ours.max_deviation,
        ours.max_deviation / dp.max_deviation,
        "",
    )?;
    writeln!(out)
}

fn report(out: &mut impl Write, c: &MotionComparison) -> io::Result<()> {
    let b = &c.bench;
    let s = &b.stream;
    writeln!(
        out,
        "synthetic policy stream: {:.0} mm circle radius at {} Hz, a chunk of {} actions \
         {} s apart every {} s, chunks off by up to +-{:.0} mm per axis, observation age {} s, \
         inference {} s, exec latency {} s; {} s at {:.0} Hz, measured after {} s ({} commands)",
        1e3 * s.radius,
        s.frequency,
        s.horizon,
        s.policy_dt,
        s.steps_per_inference as f64 * s.policy_dt,
        1e3 * s.disagreement,
        s.observation_age,
        s.inference_latency,
        s.exec_latency,
        s.duration,
        1.0 / b.dt,
        b.warmup,
        c.ours_tcp.samples,
    )?;
    writeln!(
        out,
        "DP interpolator: RealEnv speed caps {:.3} m/s, {:.3} rad/s; lifd streamer: joint limits \
         v {:.3} rad/s, a {:.3} rad/s^2, j {:.3} rad/s^3 (joint 0)\n",
        b.speeds.position,
        b.speeds.rotation,
        b.limits.velocity[0],
        b.limits.acceleration[0],
        b.limits.jerk[0],
    )?;
    table(
        out,
        "flange position (Cartesian, base frame)",
        ["m/s^3", "m/s^2", "mm"],
        &c.dp_tcp,
        &c.ours_tcp,
        true,
    )?;
    table(
        out,
        "joint space (largest joint)",
        ["rad/s^3", "rad/s^2", "mrad"],
        &c.dp_joint,
        &c.ours_joint,
        false,
    )?;
    writeln!(
        out,
        "targets (Cartesian): jerk p99 ratio {:.1} (>= {}), peak acceleration ratio {:.1} (>= {}), \
         mean deviation ratio {:.2} (<= {}): {}",
        c.jerk_ratio(),
        MotionComparison::SMOOTHNESS_FACTOR,
        c.acceleration_ratio(),
        MotionComparison::SMOOTHNESS_FACTOR,
        c.deviation_ratio(),
        MotionComparison::DEVIATION_FACTOR,
        if c.meets_targets() { "met" } else { "NOT met" },
    )
}

fn main() -> io::Result<()> {
    // `cargo bench` passes `--bench`; there is nothing to filter, so arguments are ignored.
    let mut out = io::stdout().lock();
    let fixed = MotionBench::default();
    writeln!(
        out,
        "== the fixed stream (the one the tests assert on): the first kept action of a chunk \
         falls on the last one of the previous chunk, so DP replaces the plan's future from now"
    )?;
    report(&mut out, &compare(&fixed).map_err(io::Error::other)?)?;
    let mut slower = fixed;
    slower.stream.inference_latency = 0.08;
    writeln!(
        out,
        "\n== slower inference ({} s): that action is dropped as late too, so DP appends after \
         the previous chunk's end",
        slower.stream.inference_latency
    )?;
    report(&mut out, &compare(&slower).map_err(io::Error::other)?)
}
