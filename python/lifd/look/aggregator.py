"""VGGT's aggregator: a DINOv2 patch embedding, then alternating frame and global attention.

State-dict keys follow the official VGGT release (``aggregator.*``), so its checkpoint loads
strictly. Shapes: B batch, S frames, C width, p patch size, h = H/p, w = W/p, and
P = 1 camera + R register + h*w patch tokens per frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lifd.layers.attention import Block

__all__ = ["Aggregator", "DinoBackbone", "patch_positions"]

# ImageNet statistics applied inside the model (the input is in [0, 1]).
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class _PatchProjection(nn.Module):
    """A strided convolution from pixels to patch tokens (key ``patch_embed.proj``)."""

    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        """Map (B, 3, H, W) to (B, h*w, C), patches in row-major order."""
        out: Tensor = self.proj(x).flatten(2).transpose(1, 2)
        return out


class DinoBackbone(nn.Module):
    """DINOv2-style ViT with register tokens: VGGT's ``aggregator.patch_embed``.

    Args:
        img_size: side of the square training resolution; fixes the positional table.
        patch_size: p.
        dim: width C.
        depth: blocks (VGGT-1B: 24).
        num_heads: attention heads.
        mlp_ratio: MLP width multiple.
        num_register_tokens: registers after the class token (no positional embedding).
    """

    def __init__(
        self,
        *,
        img_size: int,
        patch_size: int,
        dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        num_register_tokens: int,
    ) -> None:
        super().__init__()
        self.grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid**2, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        # Present in the checkpoint for masked pre-training; never used here, always frozen.
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)
        self.patch_embed = _PatchProjection(patch_size, dim)
        self.blocks = nn.ModuleList(
            Block(dim, num_heads, mlp_ratio=mlp_ratio, init_values=1.0, norm_eps=1e-6)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def _positional(self, h: int, w: int, dtype: torch.dtype) -> Tensor:
        """(1, 1 + h*w, C) positional table, resized from the training grid when needed."""
        if h * w == self.grid**2 and h == w:
            return self.pos_embed.to(dtype)
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        c = patch_pos.shape[-1]
        grid = patch_pos.float().reshape(1, self.grid, self.grid, c).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True, align_corners=False)
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h * w, c)  # (1, h*w, C)
        return torch.cat((cls_pos.float(), patch_pos), dim=1).to(dtype)

    def forward(self, x: Tensor) -> Tensor:
        """Embed normalised images.

        Args:
            x: (B, 3, H, W) ImageNet-normalised images, H and W multiples of p.

        Returns:
            (B, h*w, C) final-normed patch tokens (class and register tokens dropped).
        """
        b, _, height, width = x.shape
        p = self.patch_embed.proj.kernel_size[0]
        tokens = self.patch_embed(x)  # (B, h*w, C)
        tokens = torch.cat((self.cls_token.expand(b, -1, -1).to(tokens.dtype), tokens), dim=1)
        tokens = tokens + self._positional(height // p, width // p, tokens.dtype)
        registers = self.register_tokens.expand(b, -1, -1).to(tokens.dtype)
        tokens = torch.cat((tokens[:, :1], registers, tokens[:, 1:]), dim=1)  # (B, 1+R+h*w, C)
        for block in self.blocks:
            tokens = block(tokens)
        normed: Tensor = self.norm(tokens)
        return normed[:, 1 + registers.shape[1] :]


def patch_positions(h: int, w: int, specials: int, device: torch.device) -> Tensor:
    """RoPE positions of one frame: patches get (row + 1, col + 1), special tokens (0, 0).

    Args:
        h: patch rows.
        w: patch columns.
        specials: camera + register tokens before the patches.
        device: where to build the table.

    Returns:
        (specials + h*w, 2) int64 (y, x) positions.
    """
    rows = torch.arange(1, h + 1, device=device).repeat_interleave(w)
    cols = torch.arange(1, w + 1, device=device).repeat(h)
    grid = torch.stack((rows, cols), dim=-1)  # (h*w, 2)
    return torch.cat((torch.zeros(specials, 2, dtype=grid.dtype, device=device), grid))


class Aggregator(nn.Module):
    """Alternating-attention trunk of VGGT.

    Each of ``depth`` steps runs one frame block (attention within each frame) and one global
    block (attention across all frames of a sequence) and emits the concatenation of their
    outputs, so every layer output has width 2C. Frame 0 of each sequence gets its own camera
    and register tokens (slot 0), later frames share slot 1: VGGT's world frame is camera 0.

    Args:
        img_size: training resolution of the positional table.
        patch_size: p.
        dim: width C.
        depth: frame/global block pairs.
        num_heads: attention heads.
        mlp_ratio: MLP width multiple.
        num_register_tokens: registers per frame (and in the patch embedding).
        patch_embed_depth: blocks of the DINOv2 patch embedding.
        rope_base: 2-D RoPE frequency base (VGGT: 100).
    """

    mean: Tensor
    std: Tensor

    def __init__(
        self,
        *,
        img_size: int,
        patch_size: int,
        dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        num_register_tokens: int,
        patch_embed_depth: int,
        rope_base: float = 100.0,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.patch_start_idx = 1 + num_register_tokens
        self.patch_embed = DinoBackbone(
            img_size=img_size,
            patch_size=patch_size,
            dim=dim,
            depth=patch_embed_depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            num_register_tokens=num_register_tokens,
        )

        def block() -> Block:
            return Block(dim, num_heads, mlp_ratio=mlp_ratio, qk_norm=True, rope_base=rope_base)

        self.frame_blocks = nn.ModuleList(block() for _ in range(depth))
        self.global_blocks = nn.ModuleList(block() for _ in range(depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, dim) * 1e-6)
        self.reset_buffers()

    def reset_buffers(self) -> None:
        """(Re)create the ImageNet mean/std buffers, e.g. after building on the meta device.

        They are not in the checkpoint (``persistent=False``), so official weights load
        strictly, and a model materialised from a checkpoint must rebuild them.
        """
        device = self.camera_token.device
        if device.type == "meta":
            device = torch.device("cpu")
        for name, values in (("mean", _MEAN), ("std", _STD)):
            table = torch.tensor(values, device=device).reshape(1, 1, 3, 1, 1)
            self.register_buffer(name, table, persistent=False)

    def _special_tokens(self, b: int, s: int, dtype: torch.dtype) -> Tensor:
        """(B*S, 1+R, C): slot 0 for the first frame of each sequence, slot 1 for the rest."""
        tokens = torch.cat((self.camera_token, self.register_token), dim=2)  # (1, 2, 1+R, C)
        first, rest = tokens[:, :1], tokens[:, 1:].expand(1, s - 1, -1, -1)
        per_frame = torch.cat((first, rest), dim=1).expand(b, -1, -1, -1)  # (B, S, 1+R, C)
        return per_frame.reshape(b * s, *tokens.shape[2:]).to(dtype)

    def forward(self, images: Tensor) -> list[Tensor]:
        """Run the trunk.

        Args:
            images: (B, S, 3, H, W) in [0, 1], H and W multiples of p.

        Returns:
            ``depth`` layer outputs, each (B, S, P, 2C): [frame-block output | global-block
            output]. Patch tokens start at :attr:`patch_start_idx`.
        """
        b, s, _, height, width = images.shape
        h, w = height // self.patch_size, width // self.patch_size
        x = ((images - self.mean.to(images.dtype)) / self.std.to(images.dtype)).reshape(
            b * s, 3, height, width
        )
        patches = self.patch_embed(x)  # (B*S, h*w, C)
        tokens = torch.cat((self._special_tokens(b, s, patches.dtype), patches), dim=1)
        p, c = tokens.shape[1], tokens.shape[2]
        pos = patch_positions(h, w, self.patch_start_idx, images.device)  # (P, 2)
        frame_pos = pos.expand(b * s, -1, -1)
        global_pos = pos.repeat(s, 1).expand(b, -1, -1)  # (B, S*P, 2), frame-major
        outputs = []
        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks, strict=True):
            tokens = frame_block(tokens.reshape(b * s, p, c), frame_pos)
            frame_out = tokens.reshape(b, s, p, c)
            tokens = global_block(tokens.reshape(b, s * p, c), global_pos)
            outputs.append(torch.cat((frame_out, tokens.reshape(b, s, p, c)), dim=-1))
        return outputs
