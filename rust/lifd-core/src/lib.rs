//! `lifd-core`: the native core of LIFD, free of any Python. Three domains, one module each;
//! `docs/architecture.md` places them in the whole system.
//!
//! - **SCI** ([`sci`]): the Scene Contradiction Index (paper eq. 19). An exact rectangular
//!   linear-sum-assignment solver ([`sci::lsap`]), the per-step matched cosine between generated
//!   and teacher scene tokens ([`sci::cosine`], through faer's GEMM, threaded over steps) and the
//!   paper's summaries over episodes ([`sci::index`]).
//! - **Episode store** ([`buffer`]): typed per-step fields in append-only segments, a
//!   checksummed commit log, crash recovery, verification and repair, and reproducible window
//!   draws with parallel gathers. `docs/store.md` gives the on-disk format and the damage rules.
//! - **Control** ([`control`]): the real-time path to a `UR5e`. The RTDE codec, recipes and
//!   session ([`control::protocol`], [`control::recipe`], [`control::session`]), analytic
//!   `UR5e` kinematics ([`control::kinematics`]), jerk-limited Ruckig streaming along a
//!   waypoint schedule ([`control::trajectory`]), our `URScript` servo program
//!   ([`control::script`]) and the real-time loop that drives it ([`control::looper`]).
//!   `docs/rtde.md` gives the wire facts, the servo program and the loop.
//!
//! Every fallible function returns [`Result`]; nothing here panics on input. [`Error`] nests
//! one enum per domain ([`InputError`], [`StoreError`], [`RobotError`]). Parallel work runs on
//! the fork-safe pools of [`pool`]. The `PyO3` binding crate (`lifd-py`) is a thin layer over
//! this API.

pub mod buffer;
pub mod control;
pub mod error;
pub mod pool;
pub mod sci;

pub use error::{Error, InputError, Result, RobotError, StoreError};
