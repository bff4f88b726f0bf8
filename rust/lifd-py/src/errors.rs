//! Maps `lifd_core::Error` onto the Python hierarchy defined in `lifd/errors.py`, by one table:
//! a single match over the domain (input, store, robot) and the variant.
//!
//! The classes live in Python so that they can inherit from both `LifdError` and the built-in
//! `ValueError`/`TypeError`/`OSError`/`ConnectionError`/`RuntimeError`; the binding imports them
//! lazily when it raises one.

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
import_exception!(lifd.errors, RobotConnectionError);
import_exception!(lifd.errors, RobotFaultError);

/// Newtype over the core error: the orphan rule forbids `From<lifd_core::Error> for PyErr` here.
pub struct PyLifdError(pub lifd_core::Error);

impl From<lifd_core::Error> for PyLifdError {
    fn from(e: lifd_core::Error) -> Self {
        Self(e)
    }
}

impl From<PyLifdError> for PyErr {
    fn from(e: PyLifdError) -> Self {
        use lifd_core::{Error as E, InputError as I, RobotError as R, StoreError as S};
        let msg = e.0.to_string();
        match e.0 {
            E::Input(I::Shape(_) | I::Empty { .. }) => ShapeError::new_err(msg),
            E::Input(I::NonFinite { .. }) => NonFiniteError::new_err(msg),
            E::Input(I::ZeroNorm { .. }) => ZeroNormError::new_err(msg),
            // A recipe variable the controller refuses is a bad argument of the caller's.
            E::Input(I::InvalidArgument(_)) | E::Robot(R::NotFound { .. } | R::InUse { .. }) => {
                InvalidInputError::new_err(msg)
            }
            E::Input(I::Infeasible) => InfeasibleAssignmentError::new_err(msg),
            E::Store(S::Io { .. }) => StoreIOError::new_err(msg),
            E::Store(S::Corrupt { .. } | S::Damaged { .. }) => CorruptDataError::new_err(msg),
            E::Store(S::State(_)) => StoreStateError::new_err(msg),
            E::Store(S::SchemaMismatch(_)) => SchemaMismatchError::new_err(msg),
            E::Robot(R::Connection { .. } | R::Protocol(_) | R::Priority { .. }) => {
                RobotConnectionError::new_err(msg)
            }
            E::Robot(R::Fault(_) | R::State(_)) => RobotFaultError::new_err(msg),
        }
    }
}

/// Shorthand used by every binding: core result to Python result.
pub fn raise<T>(r: lifd_core::Result<T>) -> Result<T, PyErr> {
    r.map_err(|e| PyLifdError(e).into())
}
