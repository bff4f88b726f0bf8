//! The error type of the core: one enum per domain, nested in [`Error`].
//!
//! - [`InputError`]: an argument is wrong (shape, emptiness, NaN, zero norm, range, an
//!   infeasible assignment). Every domain returns these.
//! - [`StoreError`]: the episode store (`buffer`): file I/O with the file's path, corrupt or
//!   damaged bytes, a call that does not fit the store's state, a schema mismatch.
//! - [`RobotError`]: the controller and the control loop (`control`): RTDE protocol violations,
//!   refused recipe variables, connections (with the peer's address), the real-time priority,
//!   faults and the loop's state.
//!
//! Each domain enum converts into [`Error`] with `From`, so `?` works on either and
//! `Err(InputError::InvalidArgument(msg).into())` builds one. [`Error`] displays exactly its
//! inner message. The binding crate (`lifd-py`) maps every variant to a class of `lifd.errors`
//! in one table.

/// A failure of a `lifd-core` function, by domain.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An argument is wrong.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The episode store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The robot connection or the control loop failed.
    #[error(transparent)]
    Robot(#[from] RobotError),
}

/// An argument that is wrong: each variant is one way input can be wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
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
    /// The cost matrix admits no assignment of finite total cost.
    #[error("cost matrix is infeasible: no assignment avoids the +inf entries")]
    Infeasible,
}

/// A failure of the episode store.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StoreError {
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
}

/// A failure of the robot connection or the control loop.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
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
    /// A connection to the controller could not be made, broke, or timed out.
    #[error("{addr}: {message}")]
    Connection {
        /// The peer, `host:port`.
        addr: String,
        /// What the operating system said or what was missing, and what was being done.
        message: String,
    },
    /// The kernel refused to run the loop thread under `SCHED_FIFO`.
    #[error(
        "the lifd-rtde-loop thread: cannot run at SCHED_FIFO priority {priority} ({why}): the \
         process needs CAP_SYS_NICE (e.g. `setcap cap_sys_nice+ep` on the interpreter, or root) \
         or an rtprio limit >= {priority} (`ulimit -r {priority}`, /etc/security/limits.conf); \
         or connect with rt_priority=None for normal scheduling"
    )]
    Priority {
        /// The priority asked for (1..=99).
        priority: i32,
        /// Why it was refused.
        why: String,
    },
    /// The robot is faulted (protective or emergency stop, program stopped, stream silent) and
    /// must be rearmed, or rearming it failed.
    #[error("{0}")]
    Fault(String),
    /// A call that does not fit the state of the session or the loop (closed, dead, queue
    /// full, not set up, a request the controller refused).
    #[error("{0}")]
    State(String),
}

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every input variant, with the message the flat enum displayed for it.
    fn input_variants() -> Vec<(Error, &'static str)> {
        let s = String::from;
        vec![
            (
                InputError::Shape(s("a must be 2-D")).into(),
                "a must be 2-D",
            ),
            (
                InputError::Empty {
                    name: s("cost"),
                    shape: vec![0, 3],
                }
                .into(),
                "cost is empty (shape [0, 3]); at least one element is needed along every axis",
            ),
            (
                InputError::NonFinite {
                    name: s("g"),
                    location: s("row 2, column 7"),
                }
                .into(),
                "g holds a non-finite value (NaN or inf) at row 2, column 7",
            ),
            (
                InputError::ZeroNorm {
                    name: s("t"),
                    location: s("episode 0, step 3"),
                }
                .into(),
                "t has a zero-norm token at episode 0, step 3; cosine similarity is undefined \
                 for it",
            ),
            (
                InputError::InvalidArgument(s("k must be > 0")).into(),
                "k must be > 0",
            ),
            (
                InputError::Infeasible.into(),
                "cost matrix is infeasible: no assignment avoids the +inf entries",
            ),
        ]
    }

    /// Every store variant, with the message the flat enum displayed for it.
    fn store_variants() -> Vec<(Error, &'static str)> {
        let s = String::from;
        vec![
            (
                StoreError::Io {
                    path: s("/s/log"),
                    message: s("opening: denied"),
                }
                .into(),
                "/s/log: opening: denied",
            ),
            (
                StoreError::Corrupt {
                    episode: 4,
                    field: s("rgb"),
                    detail: s("crc"),
                }
                .into(),
                "episode 4, field \"rgb\": crc",
            ),
            (
                StoreError::Damaged {
                    path: s("/s/schema.json"),
                    detail: s("torn"),
                }
                .into(),
                "/s/schema.json: torn",
            ),
            (
                StoreError::State(s("no open episode")).into(),
                "no open episode",
            ),
            (
                StoreError::SchemaMismatch(s("other schema")).into(),
                "other schema",
            ),
        ]
    }

    /// Every robot variant, with the message the flat enum displayed for it (`Connection` was
    /// `Io` with the address as its path; `Fault` and `State` were both `State`).
    fn robot_variants() -> Vec<(Error, &'static str)> {
        let s = String::from;
        vec![
            (
                RobotError::Protocol(s("bad size 2")).into(),
                "RTDE protocol violation: bad size 2",
            ),
            (
                RobotError::NotFound {
                    field: s("x"),
                    direction: "output",
                }
                .into(),
                "the controller does not know RTDE output variable \"x\" (NOT_FOUND: unknown \
                 name, or not available as an output on this controller version)",
            ),
            (
                RobotError::InUse { field: s("x") }.into(),
                "RTDE input variable \"x\" is in use (IN_USE: owned by another RTDE session or \
                 by a fieldbus adapter such as EtherNet/IP, PROFINET or MODBUS)",
            ),
            (
                RobotError::Connection {
                    addr: s("10.0.0.2:30004"),
                    message: s("refused"),
                }
                .into(),
                "10.0.0.2:30004: refused",
            ),
            (
                RobotError::Priority {
                    priority: 80,
                    why: s("permission denied"),
                }
                .into(),
                "the lifd-rtde-loop thread: cannot run at SCHED_FIFO priority 80 (permission \
                 denied): the process needs CAP_SYS_NICE (e.g. `setcap cap_sys_nice+ep` on the \
                 interpreter, or root) or an rtprio limit >= 80 (`ulimit -r 80`, \
                 /etc/security/limits.conf); or connect with rt_priority=None for normal \
                 scheduling",
            ),
            (
                RobotError::Fault(s("robot fault: stop")).into(),
                "robot fault: stop",
            ),
            (
                RobotError::State(s("the loop is closed")).into(),
                "the loop is closed",
            ),
        ]
    }

    /// The variant's name; exhaustive, so a new variant fails to compile until it is listed.
    fn variant(e: &Error) -> &'static str {
        use InputError as I;
        use RobotError as R;
        use StoreError as S;
        match e {
            Error::Input(I::Shape(_)) => "Input::Shape",
            Error::Input(I::Empty { .. }) => "Input::Empty",
            Error::Input(I::NonFinite { .. }) => "Input::NonFinite",
            Error::Input(I::ZeroNorm { .. }) => "Input::ZeroNorm",
            Error::Input(I::InvalidArgument(_)) => "Input::InvalidArgument",
            Error::Input(I::Infeasible) => "Input::Infeasible",
            Error::Store(S::Io { .. }) => "Store::Io",
            Error::Store(S::Corrupt { .. }) => "Store::Corrupt",
            Error::Store(S::Damaged { .. }) => "Store::Damaged",
            Error::Store(S::State(_)) => "Store::State",
            Error::Store(S::SchemaMismatch(_)) => "Store::SchemaMismatch",
            Error::Robot(R::Protocol(_)) => "Robot::Protocol",
            Error::Robot(R::NotFound { .. }) => "Robot::NotFound",
            Error::Robot(R::InUse { .. }) => "Robot::InUse",
            Error::Robot(R::Connection { .. }) => "Robot::Connection",
            Error::Robot(R::Priority { .. }) => "Robot::Priority",
            Error::Robot(R::Fault(_)) => "Robot::Fault",
            Error::Robot(R::State(_)) => "Robot::State",
        }
    }

    #[test]
    fn every_domain_variant_converts_and_displays_its_old_message() {
        let all: Vec<_> = [input_variants(), store_variants(), robot_variants()].concat();
        let mut names: Vec<_> = all.iter().map(|(e, _)| variant(e)).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), 18, "each of the 18 variants once: {names:?}");
        for (e, want) in all {
            assert_eq!(e.to_string(), want, "{e:?}");
            let inner = match &e {
                Error::Input(i) => i.to_string(),
                Error::Store(s) => s.to_string(),
                Error::Robot(r) => r.to_string(),
            };
            assert_eq!(inner, want, "the domain error displays the same text");
        }
    }

    #[test]
    fn question_mark_converts_each_domain() {
        fn input() -> Result<()> {
            Err(InputError::Infeasible)?
        }
        fn store() -> Result<()> {
            Err(StoreError::State("s".into()))?
        }
        fn robot() -> Result<()> {
            Err(RobotError::Fault("f".into()))?
        }
        assert!(matches!(input(), Err(Error::Input(InputError::Infeasible))));
        assert!(matches!(store(), Err(Error::Store(StoreError::State(_)))));
        assert!(matches!(robot(), Err(Error::Robot(RobotError::Fault(_)))));
    }
}
