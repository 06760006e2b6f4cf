"""SAM / MedSAM ViT image encoder with segment-anything's parameter names (``image_encoder.*`` minus prefix):
the modules (patch embedding, windows, MLP, attention, blocks, neck); the attention kernels are in ``sam_attention``.

Same math as ``segment_anything.modeling.ImageEncoderViT`` (ViTDet backbone): patch embedding 16×16,
absolute position embedding stored at the pretraining grid (1×64×64×C for 1024² inputs), windowed attention
(window 14) except in the global blocks, decomposed relative positions (MViTv2) and a neck to 256 channels.

Differences in execution only (same outputs):

- inputs other than the pretraining size: the absolute position embedding is resized to the token grid
  H/16×W/16 with **bicubic, align_corners=False** interpolation — ViTDet's ``get_abs_pos``, the code SAM's
  encoder was adapted from (and DINOv2's choice for its own pos-embed); the relative-position tables of
  the global blocks are interpolated on the fly exactly as SAM's ``get_rel_pos`` does; windowed blocks pad
  their input as SAM does;
- ``forward`` returns the raw outputs of the requested blocks (``B×h×w×C``) and computes the neck only
  when asked; it stops after the last block needed;
- leading blocks without any parameter that requires grad, fed an input that does not require grad, run
  under ``torch.no_grad`` (no autograd graph is built for them);
- attention implementation selectable at runtime (``set_attention``): ``"plain"`` (SAM's own), ``"fused"``,
  ``"flex"``, ``"blocked"`` or ``"auto"``, the kernels of ``sam_attention`` (the same math);
- with ``recompute_mlp_activation`` the MLPs keep neither their GELU output nor their LayerNorm'd input for
  backward: both are recomputed there from tensors kept anyway (``call_recomputing_input``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from .sam_attention import ATTENTION_IMPLS, KERNELS, decomposed_rel_pos_terms

__all__ = [
    "SAMEncoderConfig",
    "SAM_PRESETS",
    "SAMImageEncoder",
    "SAMEncoderOutput",
    "call_recomputing_input",
    "window_partition",
    "window_unpartition",
]



@dataclass(frozen=True)
class SAMEncoderConfig:
    """Shape of a SAM image encoder. ``pretrain_img_size``: the square input its pos-embed was trained for."""

    embed_dim: int
    depth: int
    num_heads: int
    window_size: int
    global_attn_indexes: Tuple[int, ...]
    patch_size: int = 16
    pretrain_img_size: int = 1024
    mlp_ratio: float = 4.0
    out_chans: int = 256

    @property
    def pretrain_grid(self) -> int:
        return self.pretrain_img_size // self.patch_size


SAM_PRESETS: Dict[str, SAMEncoderConfig] = {
    # segment_anything.build_sam_vit_b (MedSAM uses the same encoder)
    "sam_vit_b": SAMEncoderConfig(embed_dim=768, depth=12, num_heads=12, window_size=14,
                                  global_attn_indexes=(2, 5, 8, 11)),
    # test-size model on the same code paths (windowed + global blocks, rel-pos, neck)
    "tiny": SAMEncoderConfig(embed_dim=64, depth=4, num_heads=2, window_size=4, global_attn_indexes=(1, 3),
                             pretrain_img_size=128, out_chans=32),
    # the stand-in MedSAM of scripts/pretrain_standin.py (docs/standin.md)
    "standin": SAMEncoderConfig(embed_dim=96, depth=6, num_heads=3, window_size=4, global_attn_indexes=(2, 5),
                                pretrain_img_size=128, out_chans=32),
}


class SAMEncoderOutput(NamedTuple):
    """``blocks``: raw outputs ``B×h×w×C`` of the requested blocks (in request order); ``neck``: ``B×256×h×w``
    or None when not asked for."""

    blocks: List[torch.Tensor]
    neck: Optional[torch.Tensor]



# --------------------------------------------------------------------------------------------------
# modules (segment-anything's names)
# --------------------------------------------------------------------------------------------------


def window_partition(x: torch.Tensor, window_size: int) -> Tuple[torch.Tensor, Tuple[int, int]]:
    """``B×H×W×C`` → ``(B·n_windows)×ws×ws×C`` windows (zero-padded as SAM) and the padded (Hp, Wp)."""
    B, H, W, C = x.shape
    pad_h = (window_size - H % window_size) % window_size
    pad_w = (window_size - W % window_size) % window_size
    if pad_h > 0 or pad_w > 0:
        x = F.pad(x, (0, 0, 0, pad_w, 0, pad_h))
    Hp, Wp = H + pad_h, W + pad_w
    x = x.view(B, Hp // window_size, window_size, Wp // window_size, window_size, C)
    windows = x.permute(0, 1, 3, 2, 4, 5).contiguous().view(-1, window_size, window_size, C)
    return windows, (Hp, Wp)


def window_unpartition(windows: torch.Tensor, window_size: int, pad_hw: Tuple[int, int],
                       hw: Tuple[int, int]) -> torch.Tensor:
    """Inverse of ``window_partition``: back to ``B×H×W×C`` without the padding."""
    Hp, Wp = pad_hw
    H, W = hw
    B = windows.shape[0] // (Hp * Wp // window_size // window_size)
    x = windows.view(B, Hp // window_size, Wp // window_size, window_size, window_size, -1)
    x = x.permute(0, 1, 3, 2, 4, 5).contiguous().view(B, Hp, Wp, -1)
    if Hp > H or Wp > W:
        x = x[:, :H, :W, :].contiguous()
    return x


class PatchEmbed(nn.Module):
    """``B×3×H×W`` → ``B×H/16×W/16×C`` (conv ``proj``)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).permute(0, 2, 3, 1)


_RECOMPUTE = object()  # marks a saved tensor stored as "recompute from its source"


@torch.compiler.disable  # saved-tensor hooks with per-call closures: --compile would recompile at every call
def call_recomputing_input(module: nn.Module, x: torch.Tensor, source: torch.Tensor,
                           fn: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``module(x)``, where ``x = fn(source)``, with every tensor autograd saves that aliases ``x``
    stored as a recipe and recomputed (``fn(source)``, bitwise the same) when backward needs it.

    Used for SAM's MLP: GELU's backward keeps its input ``h`` anyway, so the adapted ``lin2`` need not keep
    the GELU output ``x`` as well (``4·N·C`` floats per block). ``x`` must be contiguous with storage offset 0.
    """
    # the hooks live as long as the graph: they must not reference x itself (that would keep it alive)
    ptr, dtype, device = x.untyped_storage().data_ptr(), x.dtype, x.device

    def pack(t: torch.Tensor):
        if t.device == device and t.dtype == dtype and t.untyped_storage().data_ptr() == ptr:
            return (_RECOMPUTE, tuple(t.shape), t.stride(), t.storage_offset())
        return t

    def unpack(packed):
        if isinstance(packed, tuple) and packed and packed[0] is _RECOMPUTE:
            _, shape, stride, offset = packed
            with torch.no_grad():
                return fn(source).as_strided(shape, stride, offset)
        return packed

    with torch.autograd.graph.saved_tensors_hooks(pack, unpack):
        return module(x)


class MLPBlock(nn.Module):
    """``lin2(GELU(lin1(x)))`` (segment-anything's names).

    ``recompute_activation`` (set by the encoder): when ``lin2`` builds an autograd graph, the GELU output
    it saves is recomputed from ``lin1``'s output in backward instead of being kept (same values, less
    memory; ``call_recomputing_input``).
    """

    def __init__(self, embedding_dim: int, mlp_dim: int) -> None:
        super().__init__()
        self.lin1 = nn.Linear(embedding_dim, mlp_dim)
        self.lin2 = nn.Linear(mlp_dim, embedding_dim)
        self.act = nn.GELU()
        self.recompute_activation = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.lin1(x)
        g = self.act(h)
        if (self.recompute_activation and torch.is_grad_enabled() and g.requires_grad and g.is_contiguous()
                and g.storage_offset() == 0):
            return call_recomputing_input(self.lin2, g, h, self.act)
        return self.lin2(g)


class LayerNorm2d(nn.Module):
    """Channels-first LayerNorm of SAM's neck (eps 1e-6)."""

    def __init__(self, num_channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        x = (x - u) / torch.sqrt(s + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class Attention(nn.Module):
    """Multi-head attention with decomposed relative positions on a ``B×H×W×C`` token grid.

    ``rel_pos_h``/``rel_pos_w``: ``(2·input_size − 1)×head_dim`` (zero-initialised, as SAM).
    ``impl``: one of ``ATTENTION_IMPLS``.
    """

    def __init__(self, dim: int, num_heads: int, input_size: Tuple[int, int], impl: str = "fused") -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.scale = head_dim ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.rel_pos_h = nn.Parameter(torch.zeros(2 * input_size[0] - 1, head_dim))
        self.rel_pos_w = nn.Parameter(torch.zeros(2 * input_size[1] - 1, head_dim))
        self.impl = impl

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, W, _ = x.shape
        qkv = self.qkv(x).reshape(B, H * W, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.reshape(3, B * self.num_heads, H * W, -1).unbind(0)
        rel_h, rel_w = decomposed_rel_pos_terms(q, self.rel_pos_h, self.rel_pos_w, (H, W), (H, W))
        try:
            kernel = KERNELS[self.impl]
        except KeyError:
            raise ValueError(f"unknown SAM attention implementation {self.impl!r}; "
                             f"expected one of {ATTENTION_IMPLS}") from None
        x = kernel(q, k, v, self.scale, rel_h, rel_w)
        x = x.view(B, self.num_heads, H, W, -1).permute(0, 2, 3, 1, 4).reshape(B, H, W, -1)
        return self.proj(x)


class Block(nn.Module):
    """SAM transformer block: (windowed or global) attention and MLP, pre-norm, residual. ``B×H×W×C``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, window_size: int,
                 input_size: Tuple[int, int], impl: str = "fused") -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads,
                              input_size=input_size if window_size == 0 else (window_size, window_size),
                              impl=impl)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = MLPBlock(dim, int(dim * mlp_ratio))
        self.window_size = window_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x
        x = self.norm1(x)
        if self.window_size > 0:
            H, W = x.shape[1], x.shape[2]
            x, pad_hw = window_partition(x, self.window_size)
        x = self.attn(x)
        if self.window_size > 0:
            x = window_unpartition(x, self.window_size, pad_hw, (H, W))
        x = shortcut + x
        y = self.norm2(x)
        if (self.mlp.recompute_activation and x.requires_grad and torch.is_grad_enabled() and y.is_contiguous()
                and y.storage_offset() == 0):
            # norm2 keeps x for its backward anyway: the adapted lin1 need not keep norm2(x) as well
            return x + call_recomputing_input(self.mlp, y, x, self.norm2)
        return x + self.mlp(y)


def _needs_graph(module: nn.Module, x: torch.Tensor) -> bool:
    """Whether running ``module`` on ``x`` must record autograd (grad mode on and something needs grad)."""
    return torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in module.parameters()))


class SAMImageEncoder(nn.Module):
    """SAM ViT image encoder (``config`` a ``SAMEncoderConfig`` or a ``SAM_PRESETS`` name).

    Parameters ``patch_embed.proj``, ``pos_embed`` (1×G×G×C, G = pretraining grid), ``blocks.N.*``,
    ``neck.0..3``: the key names of segment-anything's ``image_encoder``.
    ``attention``: implementation of every block (``set_attention`` changes it at runtime).
    ``checkpoint_blocks``: activation checkpointing of the blocks that build an autograd graph.
    ``recompute_mlp_activation``: the MLPs recompute their GELU output and their LayerNorm'd input in
    backward instead of keeping them (``MLPBlock``, ``Block``; not combined with ``checkpoint_blocks``, which
    keeps nothing inside a block anyway).
    """

    def __init__(self, config: Union[SAMEncoderConfig, str] = "sam_vit_b", attention: str = "fused",
                 checkpoint_blocks: bool = False) -> None:
        super().__init__()
        if isinstance(config, str):
            if config not in SAM_PRESETS:
                raise ValueError(f"unknown SAM encoder preset {config!r}; expected one of {sorted(SAM_PRESETS)}")
            config = SAM_PRESETS[config]
        self.config = config
        grid = config.pretrain_grid
        self.patch_embed = PatchEmbed(config.patch_size, 3, config.embed_dim)
        self.pos_embed = nn.Parameter(torch.zeros(1, grid, grid, config.embed_dim))
        self.blocks = nn.ModuleList(
            Block(config.embed_dim, config.num_heads, config.mlp_ratio,
                  window_size=0 if i in config.global_attn_indexes else config.window_size,
                  input_size=(grid, grid), impl=attention)
            for i in range(config.depth))
        self.neck = nn.Sequential(
            nn.Conv2d(config.embed_dim, config.out_chans, kernel_size=1, bias=False),
            LayerNorm2d(config.out_chans),
            nn.Conv2d(config.out_chans, config.out_chans, kernel_size=3, padding=1, bias=False),
            LayerNorm2d(config.out_chans),
        )
        self.checkpoint_blocks = checkpoint_blocks
        self.recompute_mlp_activation = False
        self.set_attention(attention)

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim

    @property
    def depth(self) -> int:
        return self.config.depth

    def set_attention(self, impl: str) -> None:
        """Select the attention implementation of every block: ``"plain"``, ``"fused"`` or ``"flex"``."""
        if impl not in ATTENTION_IMPLS:
            raise ValueError(f"unknown SAM attention implementation {impl!r}; expected one of {ATTENTION_IMPLS}")
        for blk in self.blocks:
            blk.attn.impl = impl
        self.attention = impl

    def resized_pos_embed(self, h: int, w: int) -> torch.Tensor:
        """The absolute position embedding at an ``h×w`` token grid: ``1×h×w×C`` (bicubic,
        align_corners=False, as ViTDet's get_abs_pos; unchanged at the pretraining grid)."""
        pos = self.pos_embed
        if pos.shape[1] == h and pos.shape[2] == w:
            return pos
        pos = F.interpolate(pos.permute(0, 3, 1, 2), size=(h, w), mode="bicubic", align_corners=False)
        return pos.permute(0, 2, 3, 1)

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.patch_embed(x)
        return tokens + self.resized_pos_embed(tokens.shape[1], tokens.shape[2])

    def forward(self, x: torch.Tensor, block_indices: Sequence[int] = (), compute_neck: bool = False,
                after_block: Optional[Mapping[int, Callable[[torch.Tensor], torch.Tensor]]] = None
                ) -> SAMEncoderOutput:
        """``x``: ``B×3×H×W`` (H, W multiples of 16; SAM/MedSAM expect 1024×1024 in [0, 1] for MedSAM).

        ``block_indices``: blocks whose raw outputs ``B×H/16×W/16×C`` are returned (negative indices
        count from the end). ``compute_neck``: also run all blocks and the neck (``B×out_chans×H/16×W/16``).
        ``after_block``: optional modules applied to the ``B×h×w×C`` tokens after the named blocks
        (e.g. Res-DSC); a returned block output is taken after it.
        """
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"SAM image encoder expects B×3×H×W images, got shape {tuple(x.shape)}")
        p = self.config.patch_size
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"SAM image encoder input {x.shape[-2]}x{x.shape[-1]} is not a multiple of the "
                             f"patch size {p} (set sam_input_size accordingly)")
        depth = len(self.blocks)
        wanted = []
        for i in block_indices:
            j = i + depth if i < 0 else i
            if not 0 <= j < depth:
                raise ValueError(f"block index {i} out of range for a {depth}-block SAM encoder")
            wanted.append(j)
        hooks = {(k + depth if k < 0 else k): m for k, m in (after_block or {}).items()}
        last = depth - 1 if compute_neck else max(wanted, default=-1)

        embed_params = [self.pos_embed, *self.patch_embed.parameters()]
        track = torch.is_grad_enabled() and (x.requires_grad or any(q.requires_grad for q in embed_params))
        with torch.set_grad_enabled(track):
            h = self._embed(x)
        outputs: Dict[int, torch.Tensor] = {}
        recompute = bool(self.recompute_mlp_activation) and not self.checkpoint_blocks
        for i in range(last + 1):
            blk = self.blocks[i]
            blk.mlp.recompute_activation = recompute
            if _needs_graph(blk, h):
                if self.checkpoint_blocks:
                    h = checkpoint(blk, h, use_reentrant=False)
                else:
                    h = blk(h)
            else:
                with torch.no_grad():
                    h = blk(h)
            if i in hooks:
                hook = hooks[i]
                with torch.set_grad_enabled(_needs_graph(hook, h) if isinstance(hook, nn.Module)
                                            else torch.is_grad_enabled()):
                    h = hook(h)
            if i in wanted:
                outputs[i] = h
        neck = None
        if compute_neck:
            with torch.set_grad_enabled(_needs_graph(self.neck, h)):
                neck = self.neck(h.permute(0, 3, 1, 2))
        return SAMEncoderOutput([outputs[j] for j in wanted], neck)
