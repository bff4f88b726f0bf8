//! `lifd-core`: the native core of LIFD, free of any Python.
//!
//! The crate holds the Scene Contradiction Index (paper eq. 19): an exact rectangular
//! linear-sum-assignment solver ([`sci::lsap`]), the per-step matched cosine between generated
//! and teacher scene tokens ([`sci::cosine`]) and the paper's summaries over episodes
//! ([`sci::index`]). Every fallible function returns [`Result`]; nothing here panics on input.
//! The `PyO3` binding crate (`lifd-py`) is a thin layer over this API.

pub mod buffer;
pub mod control;
pub mod error;
pub mod pool;
pub mod sci;

pub use error::{Error, InputError, Result, RobotError, StoreError};
