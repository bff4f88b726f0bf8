//! Optional real-time scheduling of the loop thread: `SCHED_FIFO` at a fixed priority.
//!
//! Without it the loop thread competes with every other runnable thread (a Python thread
//! holding the GIL, a busy core) and can miss whole periods. With `SCHED_FIFO` it preempts
//! every normal thread as soon as a package arrives. Setting it needs `CAP_SYS_NICE` or an
//! `RLIMIT_RTPRIO` limit (`ulimit -r`) at least as high as the priority; without either,
//! connecting fails rather than running at a priority the caller did not get.
//!
//! The system call goes through the `thread-priority` crate (its `unsafe` stays there; the
//! workspace denies `unsafe` in our code). Memory is not locked (`mlockall`): the crate
//! offers no safe wrapper for it.

use std::ops::RangeInclusive;

use crate::{Error, InputError, Result, RobotError};

/// The `SCHED_FIFO` priorities Linux accepts.
pub const RT_PRIORITY_RANGE: RangeInclusive<i32> = 1..=99;

/// Checks an optional real-time priority (`None`: normal scheduling).
///
/// # Errors
/// [`InputError::InvalidArgument`] for a priority outside 1..=99.
pub fn validate(priority: Option<i32>) -> Result<()> {
    match priority {
        Some(p) if !RT_PRIORITY_RANGE.contains(&p) => Err(InputError::InvalidArgument(format!(
            "rt_priority must be a SCHED_FIFO priority in [{}, {}] (or None for normal \
             scheduling), got {p}",
            RT_PRIORITY_RANGE.start(),
            RT_PRIORITY_RANGE.end()
        ))
        .into()),
        _ => Ok(()),
    }
}

/// The error for a refused priority, naming what is missing.
fn refused(priority: i32, why: &str) -> Error {
    RobotError::Priority {
        priority,
        why: why.to_owned(),
    }
    .into()
}

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1..=99).
///
/// # Errors
/// [`InputError::InvalidArgument`] for a priority out of range; [`RobotError::Priority`] naming the
/// missing
/// capability when the kernel refuses it.
#[cfg(unix)]
pub fn apply_to_current_thread(priority: i32) -> Result<()> {
    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    };
    validate(Some(priority))?;
    let value = u8::try_from(priority)
        .ok()
        .and_then(|p| ThreadPriorityValue::try_from(p).ok())
        .ok_or_else(|| {
            InputError::InvalidArgument(format!("rt_priority {priority} out of range"))
        })?;
    let policy = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        policy,
    )
    .map_err(|e| match e {
        // EPERM: neither the capability nor a high enough rtprio limit.
        thread_priority::Error::OS(1) => refused(priority, "permission denied"),
        other => refused(priority, &other.to_string()),
    })
}

/// Real-time priority is only implemented for Unix threads.
///
/// # Errors
/// Always [`RobotError::Priority`]: not supported here.
#[cfg(not(unix))]
pub fn apply_to_current_thread(priority: i32) -> Result<()> {
    validate(Some(priority))?;
    Err(refused(
        priority,
        "SCHED_FIFO is not available on this platform",
    ))
}

/// Tries `priority` on a short-lived thread, so a refusal is reported before anything is
/// sent to the controller.
///
/// # Errors
/// As [`apply_to_current_thread`].
pub fn probe(priority: i32) -> Result<()> {
    std::thread::Builder::new()
        .name("lifd-rt-probe".into())
        .spawn(move || apply_to_current_thread(priority))
        .map_err(|e| RobotError::State(format!("cannot start the priority probe thread: {e}")))?
        .join()
        .map_err(|_| RobotError::State("the priority probe thread panicked".into()))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_accepts_none_and_1_to_99_only() {
        assert!(validate(None).is_ok());
        assert!(validate(Some(1)).is_ok());
        assert!(validate(Some(99)).is_ok());
        for bad in [0, 100, -1, i32::MIN, i32::MAX] {
            let err = validate(Some(bad)).expect_err("out of range");
            let text = err.to_string();
            assert!(
                matches!(err, Error::Input(InputError::InvalidArgument(_))),
                "{text}"
            );
            assert!(
                text.contains("rt_priority") && text.contains(&bad.to_string()),
                "{text}"
            );
        }
    }

    #[test]
    fn applying_out_of_range_is_refused_before_the_system_call() {
        let err = apply_to_current_thread(0).expect_err("0 is not a FIFO priority");
        assert!(matches!(err, Error::Input(InputError::InvalidArgument(_))));
    }

    #[test]
    fn refusal_names_the_missing_capability() {
        let text = refused(42, "permission denied").to_string();
        assert!(
            text.contains("CAP_SYS_NICE") && text.contains("ulimit -r 42"),
            "{text}"
        );
    }
}
