"""The one exception hierarchy of lifd.

Every error lifd raises on purpose is a :class:`LifdError`. Errors about bad arguments also
derive from the built-in :class:`ValueError` or :class:`TypeError`, so code written against the
standard exceptions keeps working. The native core (``lifd._core``) raises these same classes.

::

    LifdError
    ├── InvalidInputError (ValueError)      a value is wrong
    │   ├── ShapeError                      wrong rank, mismatched or empty dimensions
    │   ├── NonFiniteError                  NaN or inf where a finite number is needed
    │   ├── ZeroNormError                   a token with zero norm (cosine undefined)
    │   ├── UnknownFieldError (KeyError)    a field name the store does not have
    │   ├── RtdeWireError                   bytes that break the RTDE wire format
    │   └── ConfigError                     an unknown, mistyped or out-of-range config field
    │       └── MetaWorldUnavailableError   the optional ``metaworld`` package is missing
    ├── InvalidDtypeError (TypeError)       an array of the wrong dtype
    ├── InfeasibleAssignmentError (ValueError)  no finite-cost assignment exists
    ├── CheckpointError (ValueError)        weights that do not fit the model they are loaded into
    ├── StoreError                          the episode store
    │   ├── StoreIOError (OSError)          a store file cannot be read or written
    │   ├── CorruptDataError                stored bytes fail their checksum
    │   ├── StoreStateError                 a call that does not fit the store's state
    │   └── SchemaMismatchError (ValueError)  a store opened with another schema
    ├── GenerationError (RuntimeError)     demo generation stopped (finished episodes kept)
    ├── GLUnavailableError (RuntimeError)  no OpenGL context for offscreen rendering
    ├── RobotError                          the robot connection or the control loop
    │   ├── RobotConnectionError (ConnectionError)  unreachable, protocol broken, link lost
    │   └── RobotFaultError (RuntimeError)  the loop is faulted or closed
    ├── CameraError (ConnectionError)       the image source cannot be opened or stopped
    └── GripperError (ConnectionError)      the gripper's RTDE session broke

Every class lives here; modules that raise one import it from here.
"""

from __future__ import annotations

__all__ = [
    "CameraError",
    "CheckpointError",
    "ConfigError",
    "CorruptDataError",
    "GLUnavailableError",
    "GenerationError",
    "GripperError",
    "InfeasibleAssignmentError",
    "InvalidDtypeError",
    "InvalidInputError",
    "LifdError",
    "MetaWorldUnavailableError",
    "NonFiniteError",
    "RobotConnectionError",
    "RobotError",
    "RobotFaultError",
    "RtdeWireError",
    "SchemaMismatchError",
    "ShapeError",
    "StoreError",
    "StoreIOError",
    "StoreStateError",
    "UnknownFieldError",
    "ZeroNormError",
]


class LifdError(Exception):
    """Base class of every error lifd raises on purpose."""


class InvalidInputError(LifdError, ValueError):
    """An argument has a wrong value."""


class ShapeError(InvalidInputError):
    """An array has the wrong rank, mismatched dimensions or an empty axis."""


class NonFiniteError(InvalidInputError):
    """An array holds NaN or inf where only finite numbers make sense."""


class ZeroNormError(InvalidInputError):
    """A token has zero Euclidean norm, so its cosine similarity is undefined."""


class UnknownFieldError(InvalidInputError, KeyError):
    """A field name the episode store does not have (also a KeyError, for mappings)."""

    def __str__(self) -> str:
        """The message itself (KeyError would quote it)."""
        return str(self.args[0]) if self.args else ""


class ConfigError(InvalidInputError):
    """A configuration is invalid: an unknown key, a wrong type or a value out of range."""


class InvalidDtypeError(LifdError, TypeError):
    """An array has a dtype the operation does not accept."""


class InfeasibleAssignmentError(LifdError, ValueError):
    """A cost matrix admits no assignment of finite total cost."""


class StoreError(LifdError):
    """A failure of the episode store."""


class StoreIOError(StoreError, OSError):
    """A file of the episode store cannot be read or written."""


class CorruptDataError(StoreError):
    """Stored bytes do not match their checksum; the message names the episode and field."""


class StoreStateError(StoreError):
    """A call that does not fit the store's state (append outside an episode, second writer)."""


class SchemaMismatchError(StoreError, ValueError):
    """A store opened with a schema other than the one it was created with."""


class CheckpointError(LifdError, ValueError):
    """Weights that do not fit their model (missing, unexpected, mis-shaped keys) or unsafe."""


class RtdeWireError(InvalidInputError):
    """Bytes that break the RTDE wire format (bad size field, short payload, bad recipe)."""


class MetaWorldUnavailableError(ConfigError):
    """The ``metaworld`` package cannot be imported (install ``requirements-nodeps.txt``)."""


class GenerationError(LifdError, RuntimeError):
    """Demo generation stopped (a worker died, the disk is full); finished episodes are kept."""


class GLUnavailableError(LifdError, RuntimeError):
    """No OpenGL context can be created (no display, no EGL/OSMesa driver)."""


class RobotError(LifdError):
    """A failure of the robot connection or the control loop."""


class RobotConnectionError(RobotError, ConnectionError):
    """The controller cannot be reached, breaks the protocol, or the connection was lost."""


class RobotFaultError(RobotError, RuntimeError):
    """The loop is faulted (protective stop, program stopped, stream silent, ...) or closed.

    `lifd.control.robot.UR5eController.rearm` clears a fault once the robot is ready.
    """


class CameraError(LifdError, ConnectionError):
    """The image source cannot be opened or stopped delivering frames."""


class GripperError(LifdError, ConnectionError):
    """The gripper's RTDE session cannot be set up or broke."""
