"""SAM's attention kernels: decomposed relative positions (MViTv2) and five ways to run the same attention.

``ATTENTION_IMPLS`` (what ``SAMImageEncoder.set_attention`` / ``--sam_attention`` choose from):
``"plain"`` SAM's own (materialises the N×N logits, their rel-pos sum and the softmax);
``"fused"`` the decomposed rel-pos term folded into augmented q/k so that ``F.scaled_dot_product_attention``
runs its fused (flash) kernel — exact in forward and backward, no N×N tensor kept, at (C + k_h + k_w) / C
times the attention FLOPs; ``"flex"`` compiled FlexAttention with a score modifier adding the rel-pos terms
(no extra FLOPs; its backward exists only on CUDA); ``"blocked"`` SAM's math in cache-sized blocks of
(heads × query rows), forward by the CPU flash kernel with each block's bias, backward by a hand-written exact
gradient from the saved log-sum-exp; ``"auto"`` ``"blocked"`` on the CPU, ``"fused"`` elsewhere (per call).
``KERNELS`` maps each name to its function ``(q, k, v, scale, rel_h, rel_w) → output``.
"""

from __future__ import annotations

import functools
from typing import Callable, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F

__all__ = [
    "ATTENTION_IMPLS",
    "BLOCKED_ATTENTION_ELEMENTS",
    "KERNELS",
    "get_rel_pos",
    "decomposed_rel_pos_terms",
    "attention_plain",
    "attention_fused",
    "attention_flex",
    "attention_blocked",
    "attention_auto",
]

ATTENTION_IMPLS = ("plain", "fused", "flex", "blocked", "auto")
# elements of one block's logits in the "blocked" kernel (4 MiB in fp32: it and its bias stay in cache)
BLOCKED_ATTENTION_ELEMENTS = 1 << 20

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
    from torch.nn.attention.flex_attention import flex_attention  # optional: torch >= 2.5 only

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


KERNELS: Dict[str, Callable] = {"plain": attention_plain, "fused": attention_fused, "flex": attention_flex,
                                "blocked": attention_blocked, "auto": attention_auto}
