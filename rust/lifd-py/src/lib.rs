//! `lifd._core`: the PyO3 face of `lifd-core`. One file per core module; arguments are checked
//! here and raise `ValueError`/`TypeError` subclasses of `lifd.errors.LifdError`.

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
