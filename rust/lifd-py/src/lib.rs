//! `lifd._core`: the PyO3 face of `lifd-core`, one file per domain; `docs/architecture.md`
//! shows where each is used.
//!
//! - **SCI** (`sci.rs`): linear sum assignment, the matched cosine, the SCI and its summaries,
//!   for `lifd.sci`.
//! - **Episode store** (`buffer.rs`): the on-disk store (`docs/store.md`) behind
//!   `lifd.data.EpisodeStore`, which checks names, dtypes and shapes before calling in.
//! - **Control**: `UR5e` kinematics (`control.rs`), and the real-time RTDE loop with its Ruckig
//!   streaming and target checks (`robot.rs`) behind `lifd.control.robot.UR5eController`
//!   (`docs/rtde.md`). Blocking calls release the GIL; the loop thread never takes it.
//!
//! Arguments are checked here; every core error becomes a `lifd.errors.LifdError` subclass
//! through the one table in `errors.rs` (bad input: `ValueError`/`TypeError` subclasses; the
//! store: `StoreError`; the robot: `RobotConnectionError` / `RobotFaultError`).

// The `///` docs here are the Python docstrings (`help()` shows them), written in Python's
// terms, not rustdoc's.
#![allow(clippy::doc_markdown)]

mod buffer;
mod control;
mod errors;
mod robot;
mod sci;

use pyo3::prelude::*;

/// The native core of LIFD.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    sci::register(m)?;
    buffer::register(m)?;
    control::register(m)?;
    robot::register(m)?;
    Ok(())
}
