"""The Look encoder E (GeoVGGT-R): GeoVGGT + LoRA adapters + the Local Sense Token projection.

Two faces:

- ``encoder(images, query_points)`` runs the whole VGGT multi-frame (cameras, depth, point maps,
  tracks): the geometric adaptation of stage 1 (paper eq. 9-11).
- ``encoder.encode(images)`` produces Local Sense Tokens, the E of every later stage: each image
  runs **on its own** as a one-frame sequence (docs/design.md §2: the teacher's inputs and the
  deployed encoder's inputs come from the same function), its final-layer patch tokens (width 2C,
  frame and global halves) are projected to ``lst_dim`` by a linear layer.

After adaptation E is frozen (:meth:`LookEncoder.freeze`).
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterator
from typing import Any

from torch import Tensor, nn

from lifd.config import EncoderConfig
from lifd.errors import ShapeError
from lifd.layers.lora import LoRA, LoRAConfig
from lifd.look.provenance import encoder_record
from lifd.look.registry import resolve_weights
from lifd.look.vggt import HEADS, GeometryOutput, GeoVGGT, check_images
from lifd.look.weights import load_vggt_weights

__all__ = ["LORA_SCOPE", "LookEncoder"]

# Adapters go on the backbone only; the heads are trained in full.
LORA_SCOPE = "aggregator."


class LookEncoder(nn.Module):
    """E: a VGGT-compatible backbone with LoRA adapters and a projection to LST width ``d``.

    Submodules: ``vggt`` (:class:`GeoVGGT`, state dict identical to VGGT's), ``lora`` (the
    adapters, or None when ``lora_rank`` is 0) and ``lst_proj`` (Linear 2C -> d).

    Args:
        config: encoder sizes and LoRA settings.
        heads: VGGT heads to build (all by default; ``()`` for an encode-only model).
    """

    def __init__(self, config: EncoderConfig, heads: Collection[str] = HEADS) -> None:
        super().__init__()
        self.config = config
        self.vggt = GeoVGGT(config, heads)
        self.lst_proj = nn.Linear(2 * config.embed_dim, config.lst_dim)
        self.lora: LoRA | None = None
        # Where the weights came from (lifd.look.provenance): random init until loaded.
        self.origin: dict[str, Any] = encoder_record("")
        if config.lora_rank > 0:
            self.lora = LoRA(
                self.vggt,
                LoRAConfig(
                    rank=config.lora_rank,
                    alpha=config.lora_alpha,
                    targets=config.lora_targets,
                    scope=LORA_SCOPE,
                    dropout=config.lora_dropout,
                ),
            )

    def load_backbone(self, path: str | os.PathLike[str]) -> None:
        """Load a VGGT checkpoint into ``vggt`` strictly (adapters stay as they are).

        Args:
            path: a file (an official VGGT checkpoint, a pretraining run's
                ``backbone.safetensors``) or a shipped name (:mod:`lifd.look.registry`,
                e.g. ``"lifd-tiny-geo"``), as ``encoder.weights`` holds it.

        Raises:
            ConfigError: a bare name that is neither shipped nor a file (shipped names listed).
            CheckpointError: the file does not fit (keys listed), or a shipped file's SHA-256
                differs from its record.
        """
        weights = os.fspath(path)
        resolved = resolve_weights(weights)
        load_vggt_weights(self.vggt, resolved.path if resolved is not None else weights)
        self.origin = encoder_record(weights)

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> GeometryOutput:
        """Multi-frame geometry, as VGGT: see :meth:`GeoVGGT.forward`.

        Args:
            images: (S, 3, H, W) or (B, S, 3, H, W) in [0, 1].
            query_points: (N, 2) or (B, N, 2) pixels in frame 0, or None.
        """
        out: GeometryOutput = self.vggt(images, query_points)
        return out

    def encode(self, images: Tensor) -> Tensor:
        """Local Sense Tokens of every image, each encoded on its own.

        Args:
            images: (B, 3, H, W) or (B, V, 3, H, W) in [0, 1]; H, W multiples of the patch size.

        Returns:
            (B, N, d) or (B, V, N, d), N = (H/p)(W/p) patch tokens in row-major order,
            d = ``lst_dim``.
        """
        if images.ndim not in (4, 5):
            shape = tuple(images.shape)
            raise ShapeError(f"images must be (B, 3, H, W) or (B, V, 3, H, W), got {shape}")
        lead = images.shape[:-3]
        frames = check_images(images.reshape(-1, 1, *images.shape[-3:]), self.config.patch_size)
        dtype = self.lst_proj.weight.dtype
        layers = self.vggt.aggregator(frames.to(dtype))  # each (B*V, 1, P, 2C)
        patches = layers[-1][:, 0, self.vggt.aggregator.patch_start_idx :]  # (B*V, N, 2C)
        tokens: Tensor = self.lst_proj(patches)  # (B*V, N, d)
        return tokens.reshape(*lead, *tokens.shape[-2:])

    def freeze(self) -> None:
        """Freeze every parameter and switch to eval mode (E after stage 1)."""
        self.requires_grad_(False)
        self.eval()

    def adaptation_parameters(self, *, full: bool = False) -> Iterator[nn.Parameter]:
        """What stage 1 trains: the LoRA adapters and every head (the backbone stays frozen).

        Args:
            full: train the backbone too (patch embedding, frame and global blocks), with the
                heads and any adapters: geometry pretraining from scratch, the part VGGT's
                own pretraining plays (``lifd train look --recipe pretrain``). The LST
                projection is never trained here (no geometry loss reaches it).

        Yields:
            Parameters with ``requires_grad`` set to True by this call.
        """
        self.vggt.requires_grad_(False)
        heads = (self.vggt.camera_head, self.vggt.depth_head, self.vggt.point_head)
        for module in (*heads, self.vggt.track_head, self.lora):
            if module is None:
                continue
            for param in module.parameters():
                param.requires_grad_(True)
                yield param
        # Without adapters the backbone would learn nothing; train it in full then.
        if full or self.lora is None:
            for param in self.vggt.aggregator.parameters():
                if param is not self.vggt.aggregator.patch_embed.mask_token:
                    param.requires_grad_(True)
                    yield param
