"""SAM / MedSAM ViT image encoder with segment-anything's parameter names (``image_encoder.*`` minus prefix).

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
- attention implementation selectable at runtime (``set_attention``):
  ``"plain"`` SAM's own (materialises the N×N logits, their rel-pos sum and the softmax),
  ``"fused"`` the decomposed rel-pos term folded into augmented q/k so that
  ``F.scaled_dot_product_attention`` runs its fused (flash) kernel — exact in forward and backward, no
  N×N tensor kept, at (C + k_h + k_w) / C times the attention FLOPs,
  ``"flex"`` compiled FlexAttention with a score modifier adding the rel-pos terms (no extra FLOPs; its
  backward exists only on CUDA: on the CPU it runs without gradients only),
  ``"blocked"`` SAM's math (no extra FLOPs) in cache-sized blocks of (heads × query rows): forward by
  the CPU flash kernel with each block's bias, backward by a hand-written exact gradient that recomputes
  each block's probabilities from the saved log-sum-exp — no N×N tensor, fastest on the CPU,
  ``"auto"`` ``"blocked"`` on the CPU, ``"fused"`` on other devices (chosen per call);
- with ``recompute_mlp_activation`` the MLPs keep neither their GELU output nor their LayerNorm'd input for
  backward: both are recomputed there from tensors kept anyway (``call_recomputing_input``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

__all__ = [
    "SAMEncoderConfig",
    "SAM_PRESETS",
    "ATTENTION_IMPLS",
    "SAMImageEncoder",
    "SAMEncoderOutput",
    "get_rel_pos",
    "decomposed_rel_pos_terms",
    "attention_plain",
    "attention_fused",
    "attention_flex",
    "attention_blocked",
    "call_recomputing_input",
    "window_partition",
    "window_unpartition",
]

ATTENTION_IMPLS = ("plain", "fused", "flex", "blocked", "auto")
# elements of one block's logits in the "blocked" kernel (4 MiB in fp32: it and its bias stay in cache)
BLOCKED_ATTENTION_ELEMENTS = 1 << 20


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
}


class SAMEncoderOutput(NamedTuple):
    """``blocks``: raw outputs ``B×h×w×C`` of the requested blocks (in request order); ``neck``: ``B×256×h×w``
    or None when not asked for."""

    blocks: List[torch.Tensor]
    neck: Optional[torch.Tensor]


# --------------------------------------------------------------------------------------------------
# relative positions and attention kernels
# --------------------------------------------------------------------------------------------------


def get_rel_pos(q_size: int, k_size: int, rel_pos: torch.Tensor) -> torch.Tensor:
    """SAM's ``get_rel_pos``: ``(q_size, k_size, C)`` embeddings of the relative positions q − k.

    ``rel_pos`` (L×C) is linearly interpolated (align_corners=False, as SAM) to ``2·max(q,k) − 1`` rows
    when its length differs.
    """
    max_rel_dist = int(2 * max(q_size, k_size) - 1)
    if rel_pos.shape[0] != max_rel_dist:
        resized = F.interpolate(rel_pos.reshape(1, rel_pos.shape[0], -1).permute(0, 2, 1), size=max_rel_dist,
                                mode="linear", align_corners=False)
        resized = resized.reshape(-1, max_rel_dist).permute(1, 0)
    else:
        resized = rel_pos
    q_coords = torch.arange(q_size, device=rel_pos.device)[:, None] * max(k_size / q_size, 1.0)
    k_coords = torch.arange(k_size, device=rel_pos.device)[None, :] * max(q_size / k_size, 1.0)
    relative_coords = (q_coords - k_coords) + (k_size - 1) * max(q_size / k_size, 1.0)
    return resized[relative_coords.long()]


def decomposed_rel_pos_terms(q: torch.Tensor, rel_pos_h: torch.Tensor, rel_pos_w: torch.Tensor,
                             q_size: Tuple[int, int], k_size: Tuple[int, int]
                             ) -> Tuple[torch.Tensor, torch.Tensor]:
    """The two factors of SAM's decomposed relative-position bias (MViTv2).

    ``q``: ``B×(q_h·q_w)×C`` (unscaled queries). Returns ``rel_h`` ``B×q_h×q_w×k_h`` and ``rel_w``
    ``B×q_h×q_w×k_w``; the bias of query (i, j) and key (a, b) is ``rel_h[i, j, a] + rel_w[i, j, b]``.
    """
    q_h, q_w = q_size
    k_h, k_w = k_size
    Rh = get_rel_pos(q_h, k_h, rel_pos_h)
    Rw = get_rel_pos(q_w, k_w, rel_pos_w)
    B, _, dim = q.shape
    r_q = q.reshape(B, q_h, q_w, dim)
    rel_h = torch.einsum("bhwc,hkc->bhwk", r_q, Rh)
    rel_w = torch.einsum("bhwc,wkc->bhwk", r_q, Rw)
    return rel_h, rel_w


def attention_plain(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
                    rel_h: Optional[torch.Tensor], rel_w: Optional[torch.Tensor]) -> torch.Tensor:
    """SAM's attention: ``softmax(q·kᵀ·scale + rel_h + rel_w) @ v`` with every N×N tensor materialised.

    ``q, k, v``: ``B×N×C`` (B = batch·windows·heads); ``rel_h``/``rel_w`` from ``decomposed_rel_pos_terms``
    (the key grid must be ``k_h×k_w = N``). Returns ``B×N×C``.
    """
    attn = (q * scale) @ k.transpose(-2, -1)
    if rel_h is not None:
        B, q_h, q_w, k_h = rel_h.shape
        k_w = rel_w.shape[-1]
        attn = (attn.view(B, q_h, q_w, k_h, k_w) + rel_h[:, :, :, :, None] + rel_w[:, :, :, None, :]
                ).view(B, q_h * q_w, k_h * k_w)
    attn = attn.softmax(dim=-1)
    return attn @ v


def _round_up(n: int, multiple: int) -> int:
    return (n + multiple - 1) // multiple * multiple


def attention_fused(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
                    rel_h: Optional[torch.Tensor], rel_w: Optional[torch.Tensor],
                    head_multiple: int = 8) -> torch.Tensor:
    """The same attention through ``F.scaled_dot_product_attention`` without an N×N bias tensor.

    With ``q' = [q·scale, rel_h, rel_w, 0]`` and ``k' = [k, onehot(key row), onehot(key column), 0]``,
    ``q'·k'ᵀ = q·kᵀ·scale + rel_h[a] + rel_w[b]`` for the key at (a, b): exactly SAM's logits. ``v`` is
    zero-padded to the same head width (the fused kernels need equal widths) and the padding dropped from
    the output. Autograd flows through the concatenations, so gradients w.r.t. q, k, v and the rel-pos
    tables are exact. Widths are padded to a multiple of ``head_multiple`` (CUDA kernels want 8).
    Shapes as ``attention_plain``.
    """
    dim = q.shape[-1]
    if rel_h is None:
        return F.scaled_dot_product_attention(q, k, v, scale=scale)
    B, q_h, q_w, k_h = rel_h.shape
    k_w = rel_w.shape[-1]
    n_q, n_k = q_h * q_w, k.shape[-2]
    if n_k != k_h * k_w:
        raise ValueError(f"key count {n_k} does not match the rel-pos key grid {k_h}x{k_w}")
    width = _round_up(dim + k_h + k_w, head_multiple)
    extra = width - dim - k_h - k_w
    eye_h = torch.eye(k_h, dtype=k.dtype, device=k.device)
    eye_w = torch.eye(k_w, dtype=k.dtype, device=k.device)
    # key n = a·k_w + b carries onehot(a) in the row block and onehot(b) in the column block
    key_pos = torch.cat([eye_h.repeat_interleave(k_w, dim=0), eye_w.repeat(k_h, 1),
                         k.new_zeros(n_k, extra)], dim=1)                                  # N_k×(k_h+k_w+extra)
    q_aug = torch.cat([q * scale, rel_h.reshape(B, n_q, k_h), rel_w.reshape(B, n_q, k_w),
                       q.new_zeros(B, n_q, extra)], dim=-1)
    k_aug = torch.cat([k, key_pos.expand(B, n_k, key_pos.shape[-1])], dim=-1)
    v_aug = F.pad(v, (0, width - dim))
    out = F.scaled_dot_product_attention(q_aug.unsqueeze(1), k_aug.unsqueeze(1), v_aug.unsqueeze(1), scale=1.0)
    return out.squeeze(1)[..., :dim]


@functools.lru_cache(maxsize=1)
def _compiled_flex_attention() -> Callable:
    from torch.nn.attention.flex_attention import flex_attention

    return torch.compile(flex_attention, dynamic=False)


def attention_flex(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
                   rel_h: Optional[torch.Tensor], rel_w: Optional[torch.Tensor]) -> torch.Tensor:
    """FlexAttention with a score modifier adding ``rel_h[key row] + rel_w[key column]`` (no extra FLOPs).

    Compiled (``torch.compile``, one compilation per shape, cached). On the CPU FlexAttention has no backward:
    there it runs only without gradients (evaluation, inference, frozen blocks; a clear error otherwise).
    Shapes as ``attention_plain``.
    """
    try:
        from torch.nn.attention.flex_attention import flex_attention  # noqa: F401 (availability check)
    except ImportError as exc:  # pragma: no cover - old torch
        raise RuntimeError("attention 'flex' needs torch.nn.attention.flex_attention (torch >= 2.5)") from exc
    needs_grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (q, k, v, rel_h, rel_w))
    if q.device.type == "cpu" and needs_grad:
        raise RuntimeError("option --sam_attention flex: FlexAttention has no backward on the CPU; train there "
                           "with 'auto', 'blocked', 'fused' or 'plain'")
    fn = _compiled_flex_attention()
    q4, k4, v4 = q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)
    if rel_h is None:
        return fn(q4, k4, v4, scale=scale).squeeze(1)
    B, q_h, q_w, k_h = rel_h.shape
    k_w = rel_w.shape[-1]
    rel_h_flat = rel_h.reshape(B, q_h * q_w, k_h)
    rel_w_flat = rel_w.reshape(B, q_h * q_w, k_w)

    def score_mod(score, b, h, q_idx, kv_idx):
        return score + rel_h_flat[b, q_idx, kv_idx // k_w] + rel_w_flat[b, q_idx, kv_idx % k_w]

    return fn(q4, k4, v4, score_mod=score_mod, scale=scale).squeeze(1)


def _attention_blocks(n_bh: int, n_q: int, n_k: int, max_elements: int) -> List[Tuple[int, int, int, int]]:
    """(b0, b1, r0, r1) blocks covering batch·heads × query rows with at most ``max_elements`` logits each:
    several whole heads per block when a head's n_q·n_k logits fit, else row ranges of one head."""
    per_head = n_q * n_k
    if per_head <= max_elements:
        step = max(1, max_elements // per_head)
        return [(b, min(b + step, n_bh), 0, n_q) for b in range(0, n_bh, step)]
    rows = max(1, max_elements // n_k)
    return [(b, b + 1, r, min(r + rows, n_q)) for b in range(n_bh) for r in range(0, n_q, rows)]


def _block_bias(rel_h: torch.Tensor, rel_w: torch.Tensor, b0: int, b1: int, r0: int, r1: int,
                buffer: torch.Tensor) -> torch.Tensor:
    """``rel_h[a] + rel_w[b]`` for the keys (a, b) of queries ``r0:r1`` of heads ``b0:b1``:
    ``(b1−b0)×(r1−r0)×(k_h·k_w)``, written into ``buffer`` (rel_h ``BH×n_q×k_h``, rel_w ``BH×n_q×k_w``)."""
    k_h, k_w = rel_h.shape[-1], rel_w.shape[-1]
    bias = buffer[: (b1 - b0) * (r1 - r0) * k_h * k_w].view(b1 - b0, r1 - r0, k_h * k_w)
    torch.add(rel_h[b0:b1, r0:r1, :, None], rel_w[b0:b1, r0:r1, None, :],
              out=bias.view(b1 - b0, r1 - r0, k_h, k_w))
    return bias


def _blocked_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, rel_h: torch.Tensor,
                     rel_w: torch.Tensor, max_elements: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Output ``BH×N×C`` and the log-sum-exp of each query's logits ``BH×N`` (fp32 for reduced precision)."""
    n_bh, n_q, _ = q.shape
    n_k = k.shape[1]
    out = q.new_empty(n_bh, n_q, v.shape[-1])
    lse = q.new_empty(n_bh, n_q, dtype=torch.float32 if q.dtype in (torch.float16, torch.bfloat16) else q.dtype)
    blocks = _attention_blocks(n_bh, n_q, n_k, max_elements)
    buffer = q.new_empty(max((b1 - b0) * (r1 - r0) * n_k for b0, b1, r0, r1 in blocks))
    # the CPU flash kernel takes the bias block and returns the log-sum-exp; elsewhere plain ops per block
    flash = q.device.type == "cpu" and q.dtype in (torch.float32, torch.bfloat16)
    for b0, b1, r0, r1 in blocks:
        bias = _block_bias(rel_h, rel_w, b0, b1, r0, r1, buffer)
        if flash:
            o, lse_blk = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(
                q[b0:b1, None, r0:r1], k[b0:b1, None], v[b0:b1, None], attn_mask=bias[:, None], scale=scale)
            out[b0:b1, r0:r1] = o[:, 0]
            lse[b0:b1, r0:r1] = lse_blk[:, 0]
        else:
            logits = torch.baddbmm(bias, q[b0:b1, r0:r1], k[b0:b1].transpose(1, 2), alpha=scale).to(lse.dtype)
            lse_blk = torch.logsumexp(logits, dim=-1, keepdim=True)
            probs = logits.sub_(lse_blk).exp_().to(v.dtype)
            out[b0:b1, r0:r1] = torch.bmm(probs, v[b0:b1])
            lse[b0:b1, r0:r1] = lse_blk[..., 0]
    return out, lse


class _BlockedRelPosAttention(torch.autograd.Function):
    """softmax(q·kᵀ·scale + bias)·v with SAM's decomposed bias, block by block, and its exact gradient.

    Backward per block: P = exp(q·kᵀ·scale + bias − lse), dV += Pᵀ·dO, dS = P ⊙ (dO·Vᵀ − rowsum(dO ⊙ O)),
    dQ = dS·K·scale, dK += dSᵀ·Q·scale, d rel_h[i, a] = Σ_b dS[i, (a, b)], d rel_w[i, b] = Σ_a dS[i, (a, b)].
    """

    @staticmethod
    def forward(ctx, q, k, v, rel_h, rel_w, scale, max_elements):
        out, lse = _blocked_forward(q, k, v, scale, rel_h, rel_w, max_elements)
        ctx.save_for_backward(q, k, v, rel_h, rel_w, out, lse)
        ctx.scale, ctx.max_elements = scale, max_elements
        return out

    @staticmethod
    def backward(ctx, grad_out):
        q, k, v, rel_h, rel_w, out, lse = ctx.saved_tensors
        scale = ctx.scale
        n_bh, n_q, _ = q.shape
        n_k = k.shape[1]
        k_h, k_w = rel_h.shape[-1], rel_w.shape[-1]
        grad_out = grad_out.contiguous()
        dq, dk, dv = torch.empty_like(q), torch.zeros_like(k), torch.zeros_like(v)
        d_rel_h, d_rel_w = torch.empty_like(rel_h), torch.empty_like(rel_w)
        delta = (grad_out * out).sum(-1, keepdim=True)  # rowsum(dO ⊙ O) = Σ_j P_ij dP_ij
        blocks = _attention_blocks(n_bh, n_q, n_k, ctx.max_elements)
        buffer = q.new_empty(max((b1 - b0) * (r1 - r0) * n_k for b0, b1, r0, r1 in blocks))
        for b0, b1, r0, r1 in blocks:
            q_blk, d_out = q[b0:b1, r0:r1], grad_out[b0:b1, r0:r1]
            bias = _block_bias(rel_h, rel_w, b0, b1, r0, r1, buffer)
            probs = torch.baddbmm(bias, q_blk, k[b0:b1].transpose(1, 2), alpha=scale)
            probs = probs.sub_(lse[b0:b1, r0:r1, None].to(probs.dtype)).exp_()
            dv[b0:b1].baddbmm_(probs.transpose(1, 2), d_out)
            d_scores = torch.baddbmm(delta[b0:b1, r0:r1].neg(), d_out, v[b0:b1].transpose(1, 2)).mul_(probs)
            del probs
            torch.bmm(d_scores, k[b0:b1], out=dq[b0:b1, r0:r1])
            dk[b0:b1].baddbmm_(d_scores.transpose(1, 2), q_blk)
            grid = d_scores.view(b1 - b0, r1 - r0, k_h, k_w)
            torch.sum(grid, dim=-1, out=d_rel_h[b0:b1, r0:r1])
            torch.sum(grid, dim=-2, out=d_rel_w[b0:b1, r0:r1])
        dq.mul_(scale)
        dk.mul_(scale)
        return dq, dk, dv, d_rel_h, d_rel_w, None, None


@torch.compiler.disable  # hand-written kernel and autograd.Function: kept out of --compile's graphs
def attention_blocked(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
                      rel_h: Optional[torch.Tensor], rel_w: Optional[torch.Tensor],
                      max_elements: Optional[int] = None) -> torch.Tensor:
    """SAM's attention computed in blocks of at most ``max_elements`` logits (default
    ``BLOCKED_ATTENTION_ELEMENTS``): the same FLOPs as ``attention_plain``, no N×N tensor in forward or
    backward (exact gradients w.r.t. q, k, v, rel_h, rel_w). Shapes as ``attention_plain``."""
    if rel_h is None:
        return F.scaled_dot_product_attention(q, k, v, scale=scale)
    B, q_h, q_w, k_h = rel_h.shape
    k_w = rel_w.shape[-1]
    if k.shape[-2] != k_h * k_w:
        raise ValueError(f"key count {k.shape[-2]} does not match the rel-pos key grid {k_h}x{k_w}")
    limit = int(max_elements or BLOCKED_ATTENTION_ELEMENTS)
    q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
    rel_h = rel_h.reshape(B, q_h * q_w, k_h).contiguous()
    rel_w = rel_w.reshape(B, q_h * q_w, k_w).contiguous()
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v, rel_h, rel_w))
    if not needs_grad:
        return _blocked_forward(q, k, v, scale, rel_h, rel_w, limit)[0]
    return _BlockedRelPosAttention.apply(q, k, v, rel_h, rel_w, scale, limit)


def attention_auto(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float,
                   rel_h: Optional[torch.Tensor], rel_w: Optional[torch.Tensor]) -> torch.Tensor:
    """``attention_blocked`` on the CPU, ``attention_fused`` elsewhere (CUDA flash kernels)."""
    kernel = attention_blocked if q.device.type == "cpu" else attention_fused
    return kernel(q, k, v, scale, rel_h, rel_w)


_KERNELS: Dict[str, Callable] = {"plain": attention_plain, "fused": attention_fused, "flex": attention_flex,
                                 "blocked": attention_blocked, "auto": attention_auto}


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
            kernel = _KERNELS[self.impl]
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
