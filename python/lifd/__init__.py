"""lifd: anchored diffusion for 3D-aware scene memory in robotic manipulation.

The package keeps its import cheap: the neural stages load lazily from their subpackages. The
native core is ``lifd._core`` (Rust); its Python face for the Scene Contradiction Index is
:mod:`lifd.sci`. Every deliberate error is a :class:`lifd.errors.LifdError`.
"""

from __future__ import annotations

from lifd import _core
from lifd.errors import LifdError

__version__: str = _core.__version__

__all__ = ["LifdError", "__version__"]
