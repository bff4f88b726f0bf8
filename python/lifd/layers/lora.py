"""Low-rank adapters (LoRA) on chosen ``nn.Linear`` layers of a frozen base model.

The Look encoder is obtained by LoRA-adapting a pretrained VGGT backbone (paper §III-A). An
adapted layer computes ``y = x W^T + b + scale * dropout(x) A^T B^T`` with ``A: (r, in)``,
``B: (out, r)`` and ``scale = alpha / r``; ``B`` starts at zero, so at init the adapted model
computes exactly what the base model does.

The adapters live in their own module (:class:`LoRA`) and reach the base layers through forward
hooks, never by replacing or wrapping them. The base model's ``state_dict()`` therefore keeps its
keys and shapes, and official VGGT checkpoints still load strictly into it after the adapters
are attached. The adapters are saved and loaded on their own, as a safetensors file whose keys are
``<layer name>.lora_A`` / ``<layer name>.lora_B`` and whose metadata holds rank, alpha, targets,
scope and dropout.

Example::

    config = LoRAConfig(rank=8, alpha=16.0, scope="aggregator.")
    lora = LoRA(vggt, config)         # freezes the adapted Linear weights and biases
    opt = torch.optim.AdamW(lora.parameters(), lr=1e-4)
    ...
    lora.save("runs/encoder/lora.safetensors")
    lora.merge()                      # inference: fold scale * B @ A into the weights
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
import weakref
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from safetensors.torch import load_file, save_file
from torch import nn

from lifd.errors import CheckpointError, ConfigError, InvalidInputError

__all__ = [
    "DEFAULT_TARGETS",
    "LoRA",
    "LoRAAdapter",
    "LoRAConfig",
    "read_lora_config",
]

DEFAULT_TARGETS: tuple[str, ...] = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
"""The projections of a VGGT / DINOv2 block: fused qkv, attention output, both MLP layers."""

# Tag written in the file metadata, so that loading a file that is not an adapter file fails
# with a clear message instead of a list of unexpected keys.
_FORMAT = "lifd.lora"
_FORMAT_VERSION = "1"
# Separator that replaces "." in layer names used as ModuleDict keys ("." is not allowed there).
_KEY_SEP = "-"
# Longest key list an error message spells out; the rest is counted.
_MAX_LISTED = 8
# A safetensors header larger than this is not one we wrote (ours are a few hundred kB at most).
_MAX_HEADER_BYTES = 100 * 1024 * 1024

# Linear modules that carry adapters, whichever LoRA attached them: attaching twice is an error.
_ATTACHED: weakref.WeakSet[nn.Module] = weakref.WeakSet()


@dataclass(frozen=True, kw_only=True)
class LoRAConfig:
    """Which layers get adapters, and their rank, scale and dropout.

    A layer is adapted when it is an ``nn.Linear``, its dotted module name lies inside ``scope``
    and ends with one of ``targets`` at a name boundary (``"attn.qkv"`` matches
    ``"aggregator.frame_blocks.0.attn.qkv"`` but not ``"...attn.xqkv"``).

    Attributes:
        rank: r > 0, the inner width of each adapter.
        alpha: > 0; the adapter output is scaled by ``alpha / rank``.
        targets: module-name suffixes to adapt, e.g. ``("attn.qkv", "mlp.fc2")``.
        scope: module-name prefix that limits the search, e.g. ``"aggregator."``; ``""`` searches
            the whole model. A trailing ``"."`` is optional.
        dropout: in [0, 1), dropout on the adapter input (only the adapter path; only while the
            adapted layer is in training mode).
    """

    rank: int
    alpha: float
    targets: tuple[str, ...] = DEFAULT_TARGETS
    scope: str = ""
    dropout: float = 0.0

    def __post_init__(self) -> None:
        """Check every field; raise :class:`lifd.errors.ConfigError` naming the bad one."""
        rank: Any = self.rank
        if isinstance(rank, bool) or not isinstance(rank, int) or rank <= 0:
            raise ConfigError(f"LoRA rank must be an int > 0, got {rank!r}")
        if not math.isfinite(self.alpha) or self.alpha <= 0:
            raise ConfigError(f"LoRA alpha must be finite and > 0, got {self.alpha!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"LoRA dropout must be in [0, 1), got {self.dropout!r}")
        targets: Any = self.targets
        # A bare string would otherwise be iterated character by character.
        object.__setattr__(
            self, "targets", (targets,) if isinstance(targets, str) else tuple(targets)
        )
        if not self.targets:
            raise ConfigError("LoRA targets must name at least one module-name suffix")
        bad = [t for t in self.targets if not t or t.startswith(".") or t.endswith(".")]
        if bad:
            raise ConfigError(f"LoRA targets must be non-empty dotted suffixes, got {bad!r}")

    @property
    def scale(self) -> float:
        """``alpha / rank``, the factor on the adapter output."""
        return self.alpha / self.rank

    def matches(self, name: str) -> bool:
        """Whether the dotted module ``name`` is inside the scope and ends with a target."""
        scope = self.scope.rstrip(".")
        if scope and name != scope and not name.startswith(scope + "."):
            return False
        return any(_ends_with(name, t) for t in self.targets)


def _ends_with(name: str, suffix: str) -> bool:
    """``name`` ends with the dotted ``suffix`` at a name boundary."""
    return name == suffix or name.endswith("." + suffix)


class LoRAAdapter(nn.Module):
    """One rank-r adapter ``scale * B A`` for a Linear of shape ``(out, in)``.

    Args:
        in_features: the adapted layer's input width.
        out_features: its output width.
        rank: r > 0.
        scale: ``alpha / rank``.
        dropout: probability in [0, 1) on the adapter input.
        device: where the parameters live (the base weight's device).
        dtype: the parameters' dtype.

    Attributes:
        lora_A: ``(r, in)``, initialised like ``nn.Linear``'s weight (Kaiming uniform).
        lora_B: ``(out, r)``, initialised to zero, so the adapter starts as the zero map.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        rank: int,
        *,
        scale: float,
        dropout: float = 0.0,
        device: torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        """Create A (random) and B (zero); see the class docstring for the arguments."""
        super().__init__()
        self.scale = scale
        self.dropout = dropout
        self.lora_A = nn.Parameter(torch.empty(rank, in_features, device=device, dtype=dtype))
        self.lora_B = nn.Parameter(torch.zeros(out_features, rank, device=device, dtype=dtype))
        # Same init as nn.Linear's weight, so A's rows start with the scale of a fresh layer.
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    def forward(self, x: torch.Tensor, *, training: bool = False) -> torch.Tensor:
        """The adapter's contribution to the layer output.

        Args:
            x: ``(..., in)`` the adapted layer's input; the adapter computes in ``x.dtype``.
            training: apply dropout (the adapted layer's ``training`` flag).

        Returns:
            ``(..., out)`` ``scale * dropout(x) A^T B^T`` in ``x.dtype``.
        """
        a = self.lora_A.to(x.dtype)
        b = self.lora_B.to(x.dtype)
        if self.dropout > 0.0:
            x = F.dropout(x, p=self.dropout, training=training)
        return F.linear(F.linear(x, a), b) * self.scale

    def weight_delta(self) -> torch.Tensor:
        """``(out, in)`` ``scale * B @ A``, in at least float32 (what :meth:`LoRA.merge` adds)."""
        dtype = torch.promote_types(self.lora_A.dtype, torch.float32)
        return (self.lora_B.to(dtype) @ self.lora_A.to(dtype)) * self.scale

    def extra_repr(self) -> str:
        """Shapes, scale and dropout, for ``print(module)``."""
        r, d_in = self.lora_A.shape
        return f"in={d_in}, out={self.lora_B.shape[0]}, rank={r}, scale={self.scale:g}, " + (
            f"dropout={self.dropout:g}"
        )


class LoRA(nn.Module):
    """Rank-r adapters attached by forward hooks to the matching Linear layers of ``model``.

    Attaching freezes the adapted layers' weight and bias (``requires_grad = False``); nothing
    else in ``model`` changes, and its ``state_dict()`` keys stay exactly as they were. The adapter
    parameters are this module's own (``lora.parameters()``), not the base model's, so pass
    them to the optimiser and save them with :meth:`save`. The hooks run only when a layer is
    called as a module (``layer(x)``); code that reads ``layer.weight`` directly (for example
    ``nn.MultiheadAttention``'s ``out_proj``) bypasses them, so do not target such layers.

    Adapter parameters are created on the base weight's device, and move there again if the
    base model is moved later (checked on each call). Their dtype is ``dtype`` if given, else
    the base weight's dtype, except that 16-bit bases get float32 adapters (optimiser steps on
    16-bit weights lose small updates). The adapter path computes in the input's dtype and its
    result is added in the base output's dtype (which differs from the input's under autocast).

    Args:
        model: the base model; it is not registered as a submodule of this module.
        config: which layers, rank, alpha, dropout.
        dtype: dtype of the adapter parameters (see above).

    Raises:
        ConfigError: no Linear inside ``config.scope`` matches one of the targets (the message
            names the targets that matched nothing), or a matched layer name contains ``"-"``.
        InvalidInputError: a matched layer already carries adapters.
    """

    def __init__(
        self, model: nn.Module, config: LoRAConfig, *, dtype: torch.dtype | None = None
    ) -> None:
        """Find the target layers, create the adapters and attach the hooks."""
        super().__init__()
        self.config = config
        found: dict[str, nn.Linear] = {}
        hits: dict[str, int] = dict.fromkeys(config.targets, 0)
        for name, module in model.named_modules():
            if not isinstance(module, nn.Linear) or not config.matches(name):
                continue
            for t in config.targets:
                if _ends_with(name, t):
                    hits[t] += 1
            found[name] = module
        unmatched = [t for t, n in hits.items() if n == 0]
        if unmatched:
            where = f"inside scope {config.scope!r}" if config.scope else "in the model"
            raise ConfigError(
                f"LoRA targets {unmatched!r} match no nn.Linear {where} "
                f"(targets {list(config.targets)!r}; {len(found)} layers matched the others)"
            )
        for name, module in found.items():
            if _KEY_SEP in name:
                raise ConfigError(f"LoRA cannot adapt layer {name!r}: its name contains '-'")
            if module in _ATTACHED:
                raise InvalidInputError(f"layer {name!r} already carries LoRA adapters")

        self.adapters = nn.ModuleDict()
        # Plain containers: the base layers must not become submodules of this module.
        self._layers: dict[str, nn.Linear] = found
        self._requires_grad: dict[str, tuple[bool, bool | None]] = {}
        self._handles: list[torch.utils.hooks.RemovableHandle] = []
        self._merged = False
        self._removed = False
        for name, layer in found.items():
            weight = layer.weight
            adapter_dtype = dtype if dtype is not None else _adapter_dtype(weight.dtype)
            self.adapters[name.replace(".", _KEY_SEP)] = LoRAAdapter(
                layer.in_features,
                layer.out_features,
                config.rank,
                scale=config.scale,
                dropout=config.dropout,
                device=weight.device,
                dtype=adapter_dtype,
            )
            bias: torch.Tensor | None = layer.bias
            self._requires_grad[name] = (
                weight.requires_grad,
                None if bias is None else bias.requires_grad,
            )
            weight.requires_grad_(False)
            if bias is not None:
                bias.requires_grad_(False)
            hook = functools.partial(self._hook, name)
            self._handles.append(layer.register_forward_hook(hook, with_kwargs=True))
            _ATTACHED.add(layer)

    # ---- introspection ------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        """Dotted names (in the base model) of the adapted layers, in module order."""
        return tuple(self._layers)

    @property
    def scale(self) -> float:
        """``alpha / rank``."""
        return self.config.scale

    @property
    def merged(self) -> bool:
        """Whether the adapters are currently folded into the base weights."""
        return self._merged

    def adapter(self, name: str) -> LoRAAdapter:
        """The adapter of base layer ``name`` (a dotted name from :attr:`names`)."""
        if name not in self._layers:
            raise InvalidInputError(f"no LoRA adapter on layer {name!r}")
        return self._adapter(name)

    def _adapter(self, name: str) -> LoRAAdapter:
        adapter = self.adapters[name.replace(".", _KEY_SEP)]
        assert isinstance(adapter, LoRAAdapter)
        return adapter

    def _items(self) -> Iterator[tuple[str, nn.Linear, LoRAAdapter]]:
        for name, layer in self._layers.items():
            yield name, layer, self._adapter(name)

    def extra_repr(self) -> str:
        """Rank, scale, targets and layer count, for ``print(module)``."""
        c = self.config
        return (
            f"rank={c.rank}, alpha={c.alpha:g}, scale={c.scale:g}, targets={list(c.targets)}, "
            f"scope={c.scope!r}, layers={len(self._layers)}, merged={self._merged}"
        )

    # ---- the hook -----------------------------------------------------------------------------

    def _hook(
        self,
        name: str,
        layer: nn.Module,
        args: tuple[Any, ...],
        kwargs: dict[str, Any],
        output: torch.Tensor,
    ) -> torch.Tensor | None:
        """Add the adapter output to ``layer``'s output (nothing while merged)."""
        if self._merged:
            return None
        x = args[0] if args else kwargs["input"]
        adapter = self._adapter(name)
        weight = self._layers[name].weight
        if adapter.lora_A.device != weight.device:
            # The base model was moved after attaching: follow it (in place, so optimisers
            # keep their references to the same Parameter objects).
            adapter.to(weight.device)
        delta: torch.Tensor = adapter(x, training=layer.training)
        return output + delta.to(output.dtype)

    # ---- merge / remove -----------------------------------------------------------------------

    def _check_attached(self, what: str) -> None:
        if self._removed:
            raise InvalidInputError(f"cannot {what}: these LoRA adapters were removed")

    @torch.no_grad()
    def merge(self) -> None:
        """Fold ``scale * B @ A`` into each adapted weight; the hooks then add nothing.

        For inference: the merged model costs the same as the base model. Do not train or load
        adapters while merged (:meth:`unmerge` subtracts the current adapters). A no-op when
        already merged.
        """
        self._check_attached("merge")
        if self._merged:
            return
        for _, layer, adapter in self._items():
            w = layer.weight
            w.add_(adapter.weight_delta().to(device=w.device, dtype=w.dtype))
        self._merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        """Subtract what :meth:`merge` added, restoring the base weights; a no-op if not merged.

        The restore is exact up to the weight dtype's rounding of ``W + delta - delta``.
        """
        self._check_attached("unmerge")
        if not self._merged:
            return
        for _, layer, adapter in self._items():
            w = layer.weight
            w.sub_(adapter.weight_delta().to(device=w.device, dtype=w.dtype))
        self._merged = False

    def remove(self) -> None:
        """Detach from the base model: unmerge, drop the hooks, restore ``requires_grad``.

        The base model then computes exactly as before attaching. The adapter parameters stay
        in this module (they can still be saved); merge, unmerge and load then raise.
        """
        if self._removed:
            return
        self.unmerge()
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        for name, layer in self._layers.items():
            weight_rg, bias_rg = self._requires_grad[name]
            layer.weight.requires_grad_(weight_rg)
            bias: torch.Tensor | None = layer.bias
            if bias is not None and bias_rg is not None:
                bias.requires_grad_(bias_rg)
            _ATTACHED.discard(layer)
        self._removed = True

    # ---- files --------------------------------------------------------------------------------

    def adapter_state(self) -> dict[str, torch.Tensor]:
        """The adapters under their file keys.

        Returns:
            ``{"<layer>.lora_A": (r, in), "<layer>.lora_B": (out, r)}`` for every adapted layer,
            detached (they share memory with the parameters).
        """
        state: dict[str, torch.Tensor] = {}
        for name, _, adapter in self._items():
            state[f"{name}.lora_A"] = adapter.lora_A.detach()
            state[f"{name}.lora_B"] = adapter.lora_B.detach()
        return state

    def metadata(self) -> dict[str, str]:
        """The safetensors metadata :meth:`save` writes (all values are strings)."""
        c = self.config
        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "rank": str(c.rank),
            "alpha": repr(float(c.alpha)),
            "targets": json.dumps(list(c.targets)),
            "scope": c.scope,
            "dropout": repr(float(c.dropout)),
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the adapters (and only them) as a safetensors file with :meth:`metadata`."""
        tensors = {k: v.contiguous().cpu() for k, v in self.adapter_state().items()}
        save_file(tensors, os.fspath(path), metadata=self.metadata())

    @torch.no_grad()
    def load(self, path: str | os.PathLike[str]) -> None:
        """Copy adapters from a file written by :meth:`save` into these adapters.

        The file must hold exactly this module's keys with the same shapes, and the same alpha
        (rank is checked by the shapes). Values are cast to the parameters' dtype and device.

        Raises:
            CheckpointError: not an adapter file, a different alpha, or keys that do not fit;
                the message lists the missing, unexpected and mis-shaped keys.
            InvalidInputError: the adapters are merged or removed.
        """
        self._check_attached("load adapters")
        if self._merged:
            raise InvalidInputError("cannot load LoRA adapters while merged; call unmerge() first")
        path = os.fspath(path)
        meta, shapes = _read_header(path)
        file_alpha = meta.get("alpha")
        if file_alpha is not None and float(file_alpha) != float(self.config.alpha):
            raise CheckpointError(
                f"LoRA file {path!r} was trained with alpha={file_alpha}, these adapters use "
                f"alpha={self.config.alpha!r}"
            )
        own = self.adapter_state()
        _check_keys(path, {k: tuple(v.shape) for k, v in own.items()}, shapes)
        tensors = load_file(path)
        for key, param in own.items():
            param.copy_(tensors[key])

    @classmethod
    def from_file(
        cls,
        model: nn.Module,
        path: str | os.PathLike[str],
        *,
        dropout: float | None = None,
        dtype: torch.dtype | None = None,
    ) -> LoRA:
        """Attach adapters to ``model`` as described by a saved file, and load them.

        Args:
            model: the base model (same architecture as when the file was saved).
            path: a file written by :meth:`save`.
            dropout: overrides the saved dropout (e.g. 0.0 for inference).
            dtype: dtype of the adapter parameters (see :class:`LoRA`).

        Returns:
            The attached, loaded adapters.
        """
        config = read_lora_config(path)
        if dropout is not None:
            config = LoRAConfig(
                rank=config.rank,
                alpha=config.alpha,
                targets=config.targets,
                scope=config.scope,
                dropout=dropout,
            )
        lora = cls(model, config, dtype=dtype)
        try:
            lora.load(path)
        except BaseException:
            lora.remove()
            raise
        return lora


def _adapter_dtype(weight_dtype: torch.dtype) -> torch.dtype:
    """Adapter parameter dtype for a base weight dtype: 16-bit floats become float32."""
    if weight_dtype in (torch.float16, torch.bfloat16) or not weight_dtype.is_floating_point:
        return torch.float32
    return weight_dtype


def read_lora_config(path: str | os.PathLike[str]) -> LoRAConfig:
    """The :class:`LoRAConfig` recorded in an adapter file's metadata.

    Raises:
        CheckpointError: the file is not a lifd adapter file or its metadata is incomplete.
    """
    path = os.fspath(path)
    meta, _ = _read_header(path)
    try:
        targets = json.loads(meta["targets"])
        return LoRAConfig(
            rank=int(meta["rank"]),
            alpha=float(meta["alpha"]),
            targets=tuple(str(t) for t in targets),
            scope=meta.get("scope", ""),
            dropout=float(meta.get("dropout", "0.0")),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"LoRA file {path!r} has incomplete metadata: {exc}") from exc


def _read_header(path: str) -> tuple[dict[str, str], dict[str, tuple[int, ...]]]:
    """Metadata and tensor shapes of a safetensors file, read from its header only.

    The format starts with a little-endian u64 header length and a JSON header mapping each
    tensor name to its dtype, shape and offsets, plus an optional ``__metadata__`` entry.
    """
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise CheckpointError(f"{path!r} is not a safetensors file (too short)")
        (size,) = struct.unpack("<Q", head)
        if size > _MAX_HEADER_BYTES:
            raise CheckpointError(f"{path!r} is not a safetensors file (header of {size} B)")
        raw = f.read(size)
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path!r} is not a safetensors file: {exc}") from exc
    if not isinstance(header, dict):
        raise CheckpointError(f"{path!r} is not a safetensors file (header is not a table)")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        raise CheckpointError(
            f"{path!r} is not a lifd LoRA file (its metadata has no format {_FORMAT!r})"
        )
    try:
        shapes = {str(k): tuple(int(n) for n in v["shape"]) for k, v in header.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path!r} has a malformed safetensors header: {exc!r}") from exc
    return {str(k): str(v) for k, v in meta.items()}, shapes


def _listed(keys: Sequence[str]) -> str:
    """At most ``_MAX_LISTED`` keys, then a count of the rest."""
    shown = ", ".join(keys[:_MAX_LISTED])
    more = len(keys) - _MAX_LISTED
    return shown + (f", ... and {more} more" if more > 0 else "")


def _check_keys(
    path: str,
    expected: Mapping[str, tuple[int, ...]],
    found: Mapping[str, tuple[int, ...]],
) -> None:
    """Raise one error listing every missing, unexpected and mis-shaped key."""
    missing = sorted(k for k in expected if k not in found)
    unexpected = sorted(k for k in found if k not in expected)
    misshaped = sorted(
        f"{k} (file {list(found[k])}, expected {list(v)})"
        for k, v in expected.items()
        if k in found and found[k] != v
    )
    parts = []
    if missing:
        parts.append(f"missing keys: {_listed(missing)}")
    if unexpected:
        parts.append(f"unexpected keys: {_listed(unexpected)}")
    if misshaped:
        parts.append(f"mis-shaped keys: {_listed(misshaped)}")
    if parts:
        raise CheckpointError(
            f"LoRA file {path!r} does not fit these adapters; " + "; ".join(parts)
        )
