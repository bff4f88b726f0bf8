"""Load official VGGT checkpoints (``model.safetensors`` or ``model.pt``) strictly and safely.

``.pt`` files are read with ``torch.load(weights_only=True)``, which refuses pickled code, and
memory-mapped so a 5 GB checkpoint is not read twice. The paper-sized model is built on the meta
device and the checkpoint's tensors are assigned to it, so loading VGGT-1B needs about one copy of
the weights in memory, not two.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor

from lifd.config import EncoderConfig
from lifd.errors import CheckpointError
from lifd.look.vggt import HEADS, GeoVGGT

__all__ = ["check_keys", "load_vggt", "load_vggt_weights", "read_state_dict"]

# Longest key list an error message spells out; the rest is counted.
_LISTED = 10


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Read a state dict from a ``.safetensors`` or ``.pt``/``.pth`` file without running code.

    A ``.pt`` file may hold the state dict itself or wrap it under ``"model"`` or
    ``"state_dict"`` (training checkpoints do).

    Args:
        path: the checkpoint file.

    Returns:
        Name -> tensor, on the CPU.

    Raises:
        CheckpointError: missing file, unknown suffix, unreadable or unsafe content, or a file
            that does not hold a mapping of names to tensors.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        try:
            return load_file(path)
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"cannot read safetensors file {str(path)!r}: {exc}") from exc
    if suffix not in (".pt", ".pth", ".bin"):
        raise CheckpointError(
            f"checkpoint {str(path)!r}: unknown format {suffix!r}; use .safetensors or .pt"
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"checkpoint {str(path)!r} holds objects other than tensors and plain containers; "
            f"refusing to unpickle it ({exc})"
        ) from exc
    except (RuntimeError, OSError, EOFError, ValueError) as exc:
        raise CheckpointError(f"cannot read checkpoint {str(path)!r}: {exc}") from exc
    for wrapper in ("model", "state_dict"):
        if isinstance(obj, Mapping) and isinstance(obj.get(wrapper), Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in obj.items()
    ):
        raise CheckpointError(f"checkpoint {str(path)!r} is not a mapping of names to tensors")
    return dict(obj)


def _listed(keys: list[str]) -> str:
    shown = ", ".join(keys[:_LISTED])
    more = len(keys) - _LISTED
    return shown + (f", ... ({more} more)" if more > 0 else "")


def check_keys(
    expected: Mapping[str, tuple[int, ...]], found: Mapping[str, tuple[int, ...]], source: str
) -> None:
    """Raise unless ``found`` has exactly the keys and shapes of ``expected``.

    Args:
        expected: name -> shape the model needs.
        found: name -> shape the file holds.
        source: what the file is, for the message.

    Raises:
        CheckpointError: listing missing, unexpected and mis-shaped keys (with both shapes).
    """
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    misshaped = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
    if not (missing or unexpected or misshaped):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing: {_listed(missing)}")
    if unexpected:
        hint = ""
        if all(k.startswith("module.") for k in unexpected):
            hint = " (saved from a DistributedDataParallel wrapper? strip 'module.')"
        parts.append(f"{len(unexpected)} unexpected: {_listed(unexpected)}{hint}")
    if misshaped:
        shapes = [f"{k} {list(found[k])} (model {list(expected[k])})" for k in misshaped]
        parts.append(f"{len(misshaped)} mis-shaped: {_listed(shapes)}")
    raise CheckpointError(f"{source} does not fit the model: " + "; ".join(parts))


def load_vggt_weights(model: GeoVGGT, path: str | os.PathLike[str]) -> None:
    """Copy a VGGT checkpoint into ``model`` strictly (every key, every shape).

    Args:
        model: a built :class:`GeoVGGT` (with every head the checkpoint has).
        path: ``.safetensors`` or ``.pt`` file.

    Raises:
        CheckpointError: unreadable file or keys that do not fit (all listed).
    """
    state = read_state_dict(path)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    check_keys(expected, {k: tuple(v.shape) for k, v in state.items()}, f"checkpoint {path}")
    model.load_state_dict(state, strict=True)


def load_vggt(
    config: EncoderConfig,
    path: str | os.PathLike[str],
    *,
    dtype: torch.dtype | None = None,
    device: str | torch.device = "cpu",
) -> GeoVGGT:
    """Build a :class:`GeoVGGT` from a checkpoint without allocating a second copy of it.

    Args:
        config: the architecture (``preset("paper").encoder`` for VGGT-1B).
        path: ``.safetensors`` or ``.pt`` file with every head's weights.
        dtype: cast the weights, e.g. ``torch.bfloat16`` or ``torch.float16`` to halve memory.
        device: where the model lives.

    Returns:
        The model in eval mode.

    Raises:
        CheckpointError: unreadable file or keys that do not fit (all listed).
    """
    state = read_state_dict(path)
    with torch.device("meta"):
        model = GeoVGGT(config, HEADS)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    check_keys(expected, {k: tuple(v.shape) for k, v in state.items()}, f"checkpoint {path}")
    model.load_state_dict(state, strict=True, assign=True)
    _rebuild_buffers(model)
    # assign=True takes the file's requires_grad (True); the mask token stays frozen.
    model.aggregator.patch_embed.mask_token.requires_grad_(False)
    return model.to(device=device, dtype=dtype).eval()


def _rebuild_buffers(model: torch.nn.Module) -> None:
    """Recreate the non-persistent buffers a meta-built model has no values for.

    Every module that owns such a buffer provides ``reset_buffers()``; a buffer left on the meta
    device afterwards is a bug in that module, reported as such.
    """
    for module in model.modules():
        reset = getattr(module, "reset_buffers", None)
        if callable(reset):
            reset()
    left = [name for name, buf in model.named_buffers() if buf.device.type == "meta"]
    if left:
        raise RuntimeError(f"buffers without a reset_buffers() rebuild: {', '.join(left)}")
