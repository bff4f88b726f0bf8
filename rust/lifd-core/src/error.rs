//! The one error type of the core. Each variant is one way input can be wrong.

/// A failure of a `lifd-core` function. The binding crate maps every variant to a Python
/// exception under `lifd.errors.LifdError`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An array has the wrong number of dimensions or a dimension that does not match.
    #[error("{0}")]
    Shape(String),
    /// An array has no elements where at least one is needed.
    #[error("{name} is empty (shape {shape:?}); at least one element is needed along every axis")]
    Empty {
        /// Which argument.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// A NaN or infinite value where only finite numbers make sense.
    #[error("{name} holds a non-finite value (NaN or inf) at {location}")]
    NonFinite {
        /// Which argument.
        name: String,
        /// Where, e.g. `episode 0, step 3, token 5` or `row 2, column 7`.
        location: String,
    },
    /// A token whose Euclidean norm is zero, so its cosine with anything is undefined.
    #[error("{name} has a zero-norm token at {location}; cosine similarity is undefined for it")]
    ZeroNorm {
        /// Which argument.
        name: String,
        /// Where, e.g. `episode 0, step 3, token 5`.
        location: String,
    },
    /// A scalar argument outside its valid range or a set of arguments that do not fit together.
    #[error("{0}")]
    InvalidArgument(String),
    /// A file of an episode store could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file or directory.
        path: String,
        /// What the operating system said, and what was being done.
        message: String,
    },
    /// Stored bytes do not match their checksum.
    #[error("episode {episode}, field {field:?}: {detail}")]
    Corrupt {
        /// The affected episode.
        episode: u64,
        /// The affected field.
        field: String,
        /// What was found.
        detail: String,
    },
    /// A file of an episode store is damaged as a whole (its commit log, its schema, a missing
    /// segment), as opposed to one episode's bytes: the message says what was found and how to
    /// recover.
    #[error("{path}: {detail}")]
    Damaged {
        /// The damaged file.
        path: String,
        /// What was found, and what to do about it.
        detail: String,
    },
    /// A call that does not fit the store's state (append outside an episode, a second writer).
    #[error("{0}")]
    State(String),
    /// A store opened with a schema other than the one it was created with.
    #[error("{0}")]
    SchemaMismatch(String),
    /// The cost matrix admits no assignment of finite total cost.
    #[error("cost matrix is infeasible: no assignment avoids the +inf entries")]
    Infeasible,
    /// Bytes from an RTDE peer that break the wire protocol: a bad length field, an unknown
    /// package type, a payload of the wrong size for its type or recipe, malformed text.
    #[error("RTDE protocol violation: {0}")]
    Protocol(String),
    /// The controller answered `NOT_FOUND` for a variable of a recipe: the name is unknown, or
    /// not available in this direction or on this controller version.
    #[error(
        "the controller does not know RTDE {direction} variable {field:?} (NOT_FOUND: unknown \
         name, or not available as an {direction} on this controller version)"
    )]
    NotFound {
        /// The variable name as sent.
        field: String,
        /// `"input"` or `"output"`.
        direction: &'static str,
    },
    /// The controller answered `IN_USE` for an input variable: another RTDE session or a
    /// fieldbus adapter (EtherNet/IP, PROFINET, MODBUS) owns it.
    #[error(
        "RTDE input variable {field:?} is in use (IN_USE: owned by another RTDE session or by \
         a fieldbus adapter such as EtherNet/IP, PROFINET or MODBUS)"
    )]
    InUse {
        /// The variable name as sent.
        field: String,
    },
}

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;
