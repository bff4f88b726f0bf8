"""VGGT's DPT head: dense depth or point maps (with confidence) from four aggregator layers.

Also used, with ``feature_only``, as the track head's feature extractor. State-dict keys follow
VGGT (``projects``, ``resize_layers``, ``scratch.*``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

__all__ = ["DPTHead", "uv_embedding"]

# Frames per chunk through the dense decoder; chunking bounds memory and leaves values unchanged.
_FRAME_CHUNK = 8


def uv_embedding(gw: int, gh: int, aspect: float, channels: int) -> Tensor:
    """Sin-cos embedding of normalised image coordinates, VGGT's dense positional embedding.

    Coordinates span the image with unit diagonal: x in ``+-(a/d)(gw-1)/gw``, y in
    ``+-(1/d)(gh-1)/gh`` with ``d = sqrt(a^2 + 1)``. The first half of the channels encodes x, the
    second y, each as ``[sin(pos w), cos(pos w)]`` with ``w_j = 100 ** (-j / (channels / 4))``.
    Built in float64 and cast to float32; scaled by 0.1 as VGGT adds it.

    Args:
        gw: grid columns.
        gh: grid rows.
        aspect: image width / height.
        channels: embedding width, divisible by 4.

    Returns:
        (channels, gh, gw) float32.
    """
    diag = math.sqrt(aspect**2 + 1.0)
    span_x = (aspect / diag) * (gw - 1) / gw
    span_y = (1.0 / diag) * (gh - 1) / gh
    xs = torch.linspace(-span_x, span_x, gw, dtype=torch.float64)
    ys = torch.linspace(-span_y, span_y, gh, dtype=torch.float64)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (gh, gw) each
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    parts = []
    for coord in (grid_x, grid_y):
        angles = coord[..., None] * omega  # (gh, gw, channels/4)
        parts += [angles.sin(), angles.cos()]
    emb = torch.cat(parts, dim=-1).to(torch.float32)  # (gh, gw, channels)
    return 0.1 * emb.permute(2, 0, 1)


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class _ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(x)))) + relu(x)``.

    VGGT applies the first ReLU in place, so its skip branch carries relu(x), not x; we write
    that out explicitly.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        out: Tensor = self.conv2(F.relu(self.conv1(x))) + x
        return out


class _FusionBlock(nn.Module):
    """``out_conv(resize(rcu2(prev + rcu1(skip))))``; the deepest block has no skip input."""

    def __init__(self, features: int, *, has_skip: bool) -> None:
        super().__init__()
        if has_skip:
            self.resConfUnit1 = _ResidualConvUnit(features)
        self.resConfUnit2 = _ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: Tensor, skip: Tensor | None, size: tuple[int, int]) -> Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        out: Tensor = self.out_conv(_resize(self.resConfUnit2(x), size))
        return out


class _Scratch(nn.Module):
    """Container whose attribute names match VGGT's ``scratch.*`` keys."""

    def __init__(self, features: int, out_channels: tuple[int, ...], head_dim: int | None) -> None:
        super().__init__()

        def rn(ch: int) -> nn.Conv2d:
            return nn.Conv2d(ch, features, 3, padding=1, bias=False)

        self.layer1_rn, self.layer2_rn = rn(out_channels[0]), rn(out_channels[1])
        self.layer3_rn, self.layer4_rn = rn(out_channels[2]), rn(out_channels[3])
        self.refinenet1 = _FusionBlock(features, has_skip=True)
        self.refinenet2 = _FusionBlock(features, has_skip=True)
        self.refinenet3 = _FusionBlock(features, has_skip=True)
        self.refinenet4 = _FusionBlock(features, has_skip=False)
        self.output_conv2: nn.Module | None = None
        if head_dim is None:  # feature extractor: keep the full width
            self.output_conv1 = nn.Conv2d(features, features, 3, padding=1)
        else:
            self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
            self.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, head_dim, 1)
            )

    def fuse(self, maps: list[Tensor]) -> Tensor:
        """Four projected maps (finest first) -> (F, features, 2 h0, 2 w0) after output_conv1."""
        rn = [self.layer1_rn(maps[0]), self.layer2_rn(maps[1])]
        rn += [self.layer3_rn(maps[2]), self.layer4_rn(maps[3])]
        out = self.refinenet4(rn[3], None, _hw(rn[2]))
        out = self.refinenet3(out, rn[2], _hw(rn[1]))
        out = self.refinenet2(out, rn[1], _hw(rn[0]))
        out = self.refinenet1(out, rn[0], (2 * rn[0].shape[-2], 2 * rn[0].shape[-1]))
        fused: Tensor = self.output_conv1(out)
        return fused


def _hw(x: Tensor) -> tuple[int, int]:
    return (x.shape[-2], x.shape[-1])


class DPTHead(nn.Module):
    """Dense prediction head over four aggregator layers.

    Args:
        dim_in: aggregator token width 2C.
        patch_size: p.
        features: fusion width (VGGT-1B: 256 dense, 128 for tracking).
        out_channels: per-layer projection widths (4 values).
        layers: the four aggregator layers read.
        output_dim: predicted channels including confidence (depth 2, points 4); ignored with
            ``feature_only``.
        activation: ``"exp"`` (depth) or ``"inv_log"`` (points: ``sign(c)(exp|c| - 1)``).
        pos_embed: add the UV embedding after the projections and before the output conv.
        feature_only: return the fused feature map instead of predictions.
        down_ratio: output resolution divisor (2 for the track features).
    """

    def __init__(
        self,
        *,
        dim_in: int,
        patch_size: int,
        features: int,
        out_channels: tuple[int, ...],
        layers: tuple[int, ...],
        output_dim: int = 2,
        activation: str = "exp",
        pos_embed: bool = True,
        feature_only: bool = False,
        down_ratio: int = 1,
    ) -> None:
        super().__init__()
        if activation not in ("exp", "inv_log"):
            raise ValueError(f"activation must be 'exp' or 'inv_log', got {activation!r}")
        self.patch_size = patch_size
        self.layers = tuple(layers)
        self.activation = activation
        self.pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, ch, 1) for ch in out_channels)
        oc = out_channels
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(features, tuple(out_channels), None if feature_only else output_dim)

    def _add_pos(self, x: Tensor, aspect: float) -> Tensor:
        if not self.pos_embed:
            return x
        emb = uv_embedding(x.shape[-1], x.shape[-2], aspect, x.shape[1]).to(x)
        return x + emb

    def _decode(self, layers: list[Tensor], patch_start: int, height: int, width: int) -> Tensor:
        """Fused map for a chunk: layers are (F, P, 2C); returns (F, ch, H', W')."""
        h, w = height // self.patch_size, width // self.patch_size
        aspect = width / height
        maps = []
        for k, layer in enumerate(self.layers):
            x = self.norm(layers[layer][:, patch_start:])  # (F, h*w, 2C)
            x = x.transpose(1, 2).reshape(x.shape[0], -1, h, w)  # (F, 2C, h, w)
            x = self._add_pos(self.projects[k](x), aspect)
            maps.append(self.resize_layers[k](x))
        out = self.scratch.fuse(maps)
        size = (height // self.down_ratio, width // self.down_ratio)
        out = self._add_pos(_resize(out, size), aspect)
        head = self.scratch.output_conv2
        if head is None:
            return out
        pred: Tensor = head(out)
        return pred

    def forward(self, layers: list[Tensor], image_hw: tuple[int, int], patch_start: int) -> Tensor:
        """Decode dense outputs.

        Args:
            layers: aggregator outputs, each (B, S, P, 2C).
            image_hw: (H, W) of the input images.
            patch_start: index of the first patch token in P.

        Returns:
            With ``feature_only``: (B, S, features, H/r, W/r) feature maps. Otherwise
            (B, S, H, W, output_dim) with the activation applied to the first ``output_dim - 1``
            channels and ``1 + exp(c)`` to the last (the confidence).
        """
        b, s = layers[0].shape[:2]
        height, width = image_hw
        used = [layer.reshape(b * s, *layer.shape[2:]) for layer in layers]  # (B*S, P, 2C)
        chunks = []
        for start in range(0, b * s, _FRAME_CHUNK):
            chunk = [layer[start : start + _FRAME_CHUNK] for layer in used]
            chunks.append(self._decode(chunk, patch_start, height, width))
        out = torch.cat(chunks).reshape(b, s, *chunks[0].shape[1:])  # (B, S, ch, H', W')
        if self.feature_only:
            return out
        out = out.permute(0, 1, 3, 4, 2)  # (B, S, H, W, output_dim): channels last
        values, conf = out[..., :-1], out[..., -1:]
        if self.activation == "exp":
            values = values.exp()
        else:
            values = values.sign() * torch.expm1(values.abs())
        return torch.cat((values, 1 + conf.exp()), dim=-1)
