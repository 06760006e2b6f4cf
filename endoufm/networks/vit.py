"""DINOv2 vision transformer as vendored by Depth Anything (V1 and V2), with DINOv2's key names.

Keys (relative to the module): ``cls_token`` (1,1,dim), ``pos_embed`` (1, 1+37·37, dim), ``mask_token``
(1,dim), ``patch_embed.proj`` (Conv2d 3→dim, k14 s14), ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma,
norm2, mlp.fc1, mlp.fc2, ls2.gamma}``, ``norm``. Exactly the ``pretrained.*`` part of an official Depth
Anything checkpoint.

Attention runs in one of two implementations, chosen at run time with ``Attention.impl`` (or
``set_attention_impl(model, impl)`` for a whole model): ``"plain"`` computes softmax(q·kᵀ/√d)·v explicitly
as DINOv2 / the authors do, ``"fused"`` calls ``F.scaled_dot_product_attention`` (same math, less memory).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "ViTConfig",
    "VIT_PRESETS",
    "ATTENTION_IMPLS",
    "Attention",
    "Mlp",
    "LayerScale",
    "Block",
    "PatchEmbed",
    "DinoVisionTransformer",
    "set_attention_impl",
]

ATTENTION_IMPLS = ("plain", "fused")


@dataclass(frozen=True)
class ViTConfig:
    """Size of a DINOv2 ViT. ``pos_grid`` = side of the stored pos-embed grid (518 px / 14 = 37)."""

    dim: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_grid: int = 37


VIT_PRESETS: Dict[str, ViTConfig] = {
    "vits": ViTConfig(dim=384, depth=12, heads=6),
    "vitb": ViTConfig(dim=768, depth=12, heads=12),
    "vitl": ViTConfig(dim=1024, depth=24, heads=16),
    # test-size model on the same code path (pos-embed still 1 + 37×37)
    "tiny": ViTConfig(dim=64, depth=4, heads=2),
    # the stand-in Depth Anything of scripts/pretrain_standin.py (docs/standin.md)
    "standin": ViTConfig(dim=128, depth=6, heads=4),
}


class Attention(nn.Module):
    """Multi-head self-attention, DINOv2 names ``qkv`` (dim→3·dim) and ``proj`` (dim→dim).

    ``impl``: ``"plain"`` (explicit softmax, the authors' execution) or ``"fused"``
    (``F.scaled_dot_product_attention``). forward: B×N×dim → B×N×dim.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 impl: str = "plain") -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"Attention: dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.impl = impl

    @property
    def impl(self) -> str:
        return self._impl

    @impl.setter
    def impl(self, value: str) -> None:
        if value not in ATTENTION_IMPLS:
            raise ValueError(f"attention impl must be one of {ATTENTION_IMPLS}, got {value!r}")
        self._impl = value

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # B×heads×N×head_dim
        if self._impl == "fused":
            out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        else:
            attn = (q * self.scale) @ k.transpose(-2, -1)
            attn = attn.softmax(dim=-1)
            out = attn @ v
        out = out.transpose(1, 2).reshape(B, N, C)
        return self.proj(out)


class Mlp(nn.Module):
    """fc1 (dim→hidden) → GELU (exact) → fc2 (hidden→dim)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """x · gamma (per channel)."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x)). LayerNorm eps 1e-6."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, layerscale_init: float,
                 attention_impl: str = "plain") -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads, impl=attention_impl)
        self.ls1 = LayerScale(dim, layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layerscale_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x


class PatchEmbed(nn.Module):
    """Conv2d(3→dim, kernel = stride = patch) as ``proj``; B×3×H×W → (B×(h·w)×dim, (h, w))."""

    def __init__(self, dim: int, patch_size: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, Tuple[int, int]]:
        x = self.proj(x)
        h, w = x.shape[-2:]
        return x.flatten(2).transpose(1, 2), (h, w)


# called after block i with (i, tokens B×(1+h·w)×dim, (h, w)); returns the tokens for the next block
AfterBlockFn = Callable[[int, torch.Tensor, Tuple[int, int]], torch.Tensor]


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT (no register tokens), as Depth Anything builds it: patch 14, pos-embed for 518 px.

    ``layerscale_init``: LayerScale start value (DINOv2 training: 1e-5; a checkpoint overrides it).
    ``interpolate_offset`` / ``interpolate_antialias``: pos-embed resizing as Depth Anything's dinov2
    (0.1, False).
    """

    def __init__(self, config: ViTConfig, layerscale_init: float = 1e-5, interpolate_offset: float = 0.1,
                 interpolate_antialias: bool = False, attention_impl: str = "plain") -> None:
        super().__init__()
        self.config = config
        self.embed_dim = config.dim
        self.patch_size = config.patch_size
        self.interpolate_offset = interpolate_offset
        self.interpolate_antialias = interpolate_antialias
        self.patch_embed = PatchEmbed(config.dim, config.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, config.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + config.pos_grid ** 2, config.dim))
        self.mask_token = nn.Parameter(torch.zeros(1, config.dim))
        self.blocks = nn.ModuleList(
            Block(config.dim, config.heads, config.mlp_ratio, layerscale_init, attention_impl)
            for _ in range(config.depth))
        self.norm = nn.LayerNorm(config.dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DINOv2's init: pos-embed trunc-normal(0.02), cls normal(1e-6), Linear trunc-normal(0.02), bias 0."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.zeros_(self.mask_token)
        for m in self.blocks.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def interpolate_pos_encoding(self, grid: Tuple[int, int]) -> torch.Tensor:
        """Pos-embed for an h×w token grid: 1×(1+h·w)×dim, bicubic as DINOv2.

        DINOv2 passes ``scale_factor = (grid + offset) / 37`` (not a size) to ``F.interpolate``; the
        kernel then samples with that factor, so this is reproduced exactly.
        """
        h, w = grid
        n = self.pos_embed.shape[1] - 1
        if h * w == n and h == w:
            return self.pos_embed
        pos = self.pos_embed if self.pos_embed.dtype == torch.float64 else self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        side = int(math.sqrt(n))
        dim = pos.shape[-1]
        sy = (h + self.interpolate_offset) / math.sqrt(n)
        sx = (w + self.interpolate_offset) / math.sqrt(n)
        patch_pos = F.interpolate(patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2),
                                  scale_factor=(sy, sx), mode="bicubic", align_corners=False,
                                  antialias=self.interpolate_antialias)
        if tuple(patch_pos.shape[-2:]) != (h, w):
            raise RuntimeError(f"pos-embed interpolation gave {tuple(patch_pos.shape[-2:])}, expected {(h, w)}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, dim)
        return torch.cat((cls_pos, patch_pos), dim=1).to(self.pos_embed.dtype)

    def prepare_tokens(self, x: torch.Tensor, masks: Optional[torch.Tensor] = None
                       ) -> Tuple[torch.Tensor, Tuple[int, int]]:
        """B×3×H×W (H, W multiples of 14) → tokens B×(1+h·w)×dim (cls first) and the grid (h, w).

        ``masks`` (B×h·w bool): patches replaced by ``mask_token`` (DINOv2 pre-training; unused here).
        """
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"DinoVisionTransformer expects B×3×H×W, got {tuple(x.shape)}")
        if x.shape[-2] % self.patch_size or x.shape[-1] % self.patch_size:
            raise ValueError(f"DinoVisionTransformer: input {tuple(x.shape[-2:])} is not a multiple of the "
                             f"patch size {self.patch_size}")
        tokens, grid = self.patch_embed(x)
        if masks is not None:
            tokens = torch.where(masks.unsqueeze(-1), self.mask_token.to(tokens.dtype).unsqueeze(0), tokens)
        tokens = torch.cat((self.cls_token.expand(tokens.shape[0], -1, -1), tokens), dim=1)
        tokens = tokens + self.interpolate_pos_encoding(grid)
        return tokens, grid

    def get_intermediate_layers(self, x: torch.Tensor, taps: Sequence[int],
                                after_block: Optional[AfterBlockFn] = None
                                ) -> Tuple[List[torch.Tensor], Tuple[int, int]]:
        """Outputs of blocks ``taps`` (0-based), after the final ``norm``, patch tokens only.

        Returns ([B×(h·w)×dim per tap, in the order of ``taps``], (h, w)). ``after_block(i, tokens, grid)``
        runs after every block i and replaces its output (Res-DSC); a tap sees the replaced output.
        Blocks after the last tap are not run.
        """
        taps = list(taps)
        bad = [t for t in taps if not 0 <= t < self.depth]
        if bad or not taps:
            raise ValueError(f"taps {taps}: block indices must lie in 0..{self.depth - 1}")
        tokens, grid = self.prepare_tokens(x)
        kept: Dict[int, torch.Tensor] = {}
        for i, blk in enumerate(self.blocks[: max(taps) + 1]):
            tokens = blk(tokens)
            if after_block is not None:
                tokens = after_block(i, tokens, grid)
            if i in taps:
                kept[i] = tokens
        return [self.norm(kept[t])[:, 1:] for t in taps], grid

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """B×3×H×W → normalised tokens of the last block, B×(1+h·w)×dim."""
        tokens, _ = self.prepare_tokens(x)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)


def set_attention_impl(model: nn.Module, impl: str) -> int:
    """Set ``impl`` ("plain" or "fused") on every ``Attention`` in ``model``; returns how many were set."""
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"attention impl must be one of {ATTENTION_IMPLS}, got {impl!r}")
    count = 0
    for m in model.modules():
        if isinstance(m, Attention):
            m.impl = impl
            count += 1
    return count
