//! Maps `lifd_core::Error` onto the Python hierarchy defined in `lifd/errors.py`.
//!
//! The classes live in Python so that they can inherit from both `LifdError` and the built-in
//! `ValueError`/`TypeError`; the binding imports them lazily when it raises one.

use pyo3::import_exception;
use pyo3::PyErr;

import_exception!(lifd.errors, ShapeError);
import_exception!(lifd.errors, NonFiniteError);
import_exception!(lifd.errors, ZeroNormError);
import_exception!(lifd.errors, InvalidInputError);
import_exception!(lifd.errors, InvalidDtypeError);
import_exception!(lifd.errors, InfeasibleAssignmentError);
import_exception!(lifd.errors, StoreIOError);
import_exception!(lifd.errors, CorruptDataError);
import_exception!(lifd.errors, StoreStateError);
import_exception!(lifd.errors, SchemaMismatchError);

/// Newtype over the core error: the orphan rule forbids `From<lifd_core::Error> for PyErr` here.
pub struct PyLifdError(pub lifd_core::Error);

impl From<lifd_core::Error> for PyLifdError {
    fn from(e: lifd_core::Error) -> Self {
        Self(e)
    }
}

impl From<PyLifdError> for PyErr {
    fn from(e: PyLifdError) -> Self {
        use lifd_core::Error as E;
        let msg = e.0.to_string();
        match e.0 {
            E::Shape(_) | E::Empty { .. } => ShapeError::new_err(msg),
            E::NonFinite { .. } => NonFiniteError::new_err(msg),
            E::ZeroNorm { .. } => ZeroNormError::new_err(msg),
            E::InvalidArgument(_) | E::Protocol(_) | E::NotFound { .. } | E::InUse { .. } => {
                InvalidInputError::new_err(msg)
            }
            E::Infeasible => InfeasibleAssignmentError::new_err(msg),
            E::Io { .. } => StoreIOError::new_err(msg),
            E::Corrupt { .. } | E::Damaged { .. } => CorruptDataError::new_err(msg),
            E::State(_) => StoreStateError::new_err(msg),
            E::SchemaMismatch(_) => SchemaMismatchError::new_err(msg),
        }
    }
}

/// Shorthand used by every binding: core result to Python result.
pub fn raise<T>(r: lifd_core::Result<T>) -> Result<T, PyErr> {
    r.map_err(|e| PyLifdError(e).into())
}
