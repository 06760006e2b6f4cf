"""Every loss term of EndoUFM, named after the paper's symbols (paper §III-C, eqs. (3)–(7)).

Symbols: I_t target frame, I_s source frame, R / S reflectance (``B×3×H×W``) / shading (``B×1×H×W``) from the
decomposition net, M_s the valid-projection mask of a source (``B×1×H×W`` float {0, 1}, detached), Φ_L the
shading adjustment net. All terms are computed at full resolution; a scalar is a 0-dim tensor.

The total as the authors' code computes it (docs/paper_vs_code.md), with S scales and the sources s ∈ {−1, +1}::

    total = (1/S) Σ_scale [λ_ms·L_ms(scale) + λ_a·L_a(scale) + λ_ds·L_ds] + c·λ_mes·L_mes,
    c = 1/S if mes_scale_by_num_scales else 1,

where L_ms(scale), L_a(scale) are means over the sources and L_ds (mean over the frames of a sample) does not
depend on the scale: compute it ONCE per step (ref recomputes the same value at every scale) and pass it to
:func:`total_loss`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Mapping, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from endoufm import distributed, geometry

__all__ = [
    "SSIM_C1",
    "SSIM_C2",
    "ssim_loss",
    "photometric_error",
    "decomposition_loss",
    "decomposition_loss_frames",
    "reflectance_alignment_loss",
    "synthesis_loss",
    "synthesize_target",
    "mean_over_sources",
    "source_terms",
    "edge_aware_smoothness",
    "mask_guided_smoothness",
    "MES_VARIANTS",
    "LossWeights",
    "total_loss",
    "LOSS_VARIANTS",
    "AUTOMASK_NOISE_STD",
    "reprojection_errors",
    "min_reprojection",
    "mean_normalized_smoothness",
    "monodepth2_loss",
]

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
MES_VARIANTS = ("reference", "paper")
MES_DISP_EPS = 1e-7  # d̄ = disp / (per-image mean + 1e-7), as the authors' code and monodepth2
LOSS_VARIANTS = ("endoufm", "monodepth2")
AUTOMASK_NOISE_STD = 1e-5  # monodepth2: identity errors + N(0, 1e-5²) break ties with the reprojections


# ----------------------------------------------------------------------------------------------------------
# Photometric error
# ----------------------------------------------------------------------------------------------------------

def ssim_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM dissimilarity ``clamp((1 − SSIM(x, y))/2, 0, 1)``, ``B×C×H×W`` → ``B×C×H×W``.

    monodepth2's SSIM: local statistics by 3×3 mean pooling on reflection-padded inputs
    (population variances), C1 = 0.01², C2 = 0.03² (images in [0, 1]). The ``(1 − SSIM)/2`` term of paper
    eqs. (4), (5).
    """
    if x.shape != y.shape:
        raise ValueError(f"ssim_loss: x and y must have the same shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """pe(pred, target) ``B×1×H×W`` = α·mean_c SSIM_loss + (1 − α)·mean_c |pred − target|, α = ``ssim_weight``.

    The per-pixel form of paper eqs. (4), (5) (α = 0.85): ``pe``. Inputs ``B×C×H×W``.
    """
    l1 = (pred - target).abs().mean(1, keepdim=True)
    if ssim_weight == 0:
        return l1
    return ssim_weight * ssim_loss(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def _over_global_batch(values: torch.Tensor) -> bool:
    """Whether a batch-pooled loss is pooled over every process's share of the batch: in a DDP training step
    (grad enabled, ``values`` in the graph, several processes). Then N processes compute what one process
    with the whole batch would; validation (no grad; ranks hold different val shares) pools its own share."""
    return torch.is_grad_enabled() and values.requires_grad and distributed.in_process_group()


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Σ(values·M)/ΣM over the whole batch (``B×1×H×W`` each; under DDP the global batch, both sums
    all-reduced: ``_over_global_batch``); 0 when no pixel is valid (ΣM = 0)."""
    if values.shape != mask.shape:
        raise ValueError(f"masked mean: values {tuple(values.shape)} and mask {tuple(mask.shape)} differ")
    total, count = (values * mask).sum(), mask.sum()
    if _over_global_batch(values):
        total, count = distributed.sum_over_processes(torch.stack([total, count.to(total.dtype)])).unbind()
    # M is binary, so clamping the count at 1 only changes the 0/0 case (then the result is 0, not NaN).
    return total / count.clamp_min(1.0)


# ----------------------------------------------------------------------------------------------------------
# L_ds, L_a, L_ms and the synthesis through Φ_L
# ----------------------------------------------------------------------------------------------------------

def decomposition_loss(image: torch.Tensor, reflectance: torch.Tensor, shading: torch.Tensor,
                       ssim_weight: float = 0.85) -> torch.Tensor:
    """L_ds of one frame (paper eq. (4)): ``mean(pe(I, R·S))``, unmasked (as the authors' code).

    ``image``, ``reflectance``: ``B×3×H×W``; ``shading``: ``B×1×H×W`` (broadcast over channels). Scalar.
    """
    return photometric_error(reflectance * shading, image, ssim_weight).mean()


def decomposition_loss_frames(images: Sequence[torch.Tensor], reflectances: Sequence[torch.Tensor],
                              shadings: Sequence[torch.Tensor], ssim_weight: float = 0.85) -> torch.Tensor:
    """L_ds of a sample (paper eq. (4), L_ds1 for the target and L_ds2 for the sources): the mean over the
    frames f ∈ {0, −1, +1} of :func:`decomposition_loss`. Scale-independent: compute it once per step."""
    if not (len(images) == len(reflectances) == len(shadings)) or not images:
        raise ValueError("decomposition_loss_frames: need the same non-zero number of images, reflectances "
                         f"and shadings, got {len(images)}, {len(reflectances)}, {len(shadings)}")
    terms = [decomposition_loss(i, r, s, ssim_weight) for i, r, s in zip(images, reflectances, shadings)]
    return torch.stack(terms).mean()


def reflectance_alignment_loss(R_t: torch.Tensor, R_s_warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L_a for one source (paper eq. (3), ‖R_t − R_{s→t}‖₁): ``Σ(mean_c|R_t − R̂_s|·M_s)/ΣM_s``.

    ``R_t``, ``R_s_warped``: ``B×3×H×W``; ``valid``: ``B×1×H×W``. Scalar (sums over the whole batch).
    """
    return _masked_mean((R_t - R_s_warped).abs().mean(1, keepdim=True), valid)


def synthesis_loss(I_t: torch.Tensor, I_hat: torch.Tensor, valid: torch.Tensor,
                   ssim_weight: float = 0.85) -> torch.Tensor:
    """L_ms for one source (paper eq. (5)): ``Σ(pe(I_t, Î_{s→t})·M_s)/ΣM_s``.

    ``I_t``, ``I_hat``: ``B×3×H×W``; ``valid``: ``B×1×H×W``. Scalar (sums over the whole batch).
    """
    return _masked_mean(photometric_error(I_hat, I_t, ssim_weight), valid)


def synthesize_target(R_s_warped: torch.Tensor, S_s_warped: torch.Tensor, I_t: torch.Tensor,
                      I_s_warped: torch.Tensor, valid: torch.Tensor,
                      adjust_net: Callable[[torch.Tensor], torch.Tensor],
                      detach_adjust_input: bool = False) -> Dict[str, torch.Tensor]:
    """Î_{s→t} through the shading adjustment Φ_L (paper §III-C, IID-SfMLearner's mapping synthesis).

    ``ΔS = Φ_L(|I_t − Î_s| ⊙ M_s)``, ``S' = clamp(Ŝ_s + ΔS, 0, 1)``, ``Î_{s→t} = R̂_s ⊙ S'`` (S broadcast over
    channels), with R̂_s, Ŝ_s, Î_s the source reflectance ``B×3×H×W``, shading ``B×1×H×W`` and image
    ``B×3×H×W`` warped into the target. Nothing is detached but M (already detached by ``valid_mask``), unless
    ``detach_adjust_input``: then Φ_L's input is detached, so no gradient reaches the depth and pose through the
    error map Φ_L is fed (``--detach_adjust_input``; docs/training.md).
    Returns ``dict(image=Î B×3×H×W, shading=S' B×1×H×W, delta_shading=ΔS B×1×H×W)``.
    """
    error = (I_t - I_s_warped).abs() * valid
    delta_shading = adjust_net(error.detach() if detach_adjust_input else error)
    shading = torch.clamp(S_s_warped + delta_shading, 0, 1)
    return {"image": R_s_warped * shading, "shading": shading, "delta_shading": delta_shading}


def mean_over_sources(values: Sequence[torch.Tensor]) -> torch.Tensor:
    """Mean of per-source scalars (L_ms(scale) and L_a(scale) average the sources; no min-reprojection)."""
    if not values:
        raise ValueError("mean_over_sources: no source terms given")
    return torch.stack(list(values)).mean()


def source_terms(disp: torch.Tensor, K: torch.Tensor, inv_K: torch.Tensor, T: torch.Tensor,
                 I_t: torch.Tensor, R_t: torch.Tensor, I_s: torch.Tensor, R_s: torch.Tensor, S_s: torch.Tensor,
                 adjust_net: Callable[[torch.Tensor], torch.Tensor], min_depth: float, max_depth: float,
                 ssim_weight: float = 0.85, detach_adjust_input: bool = False) -> Dict[str, torch.Tensor]:
    """One source at one scale, end to end (paper §III-C, eqs. (3), (5)): warp, valid mask, synthesis, L_ms, L_a.

    ``disp``: target disparity at the scale (``B×1×h×w``); ``K``, ``inv_K``: full-resolution ``B×4×4``;
    ``T``: target→source ``B×4×4``; ``I_t``, ``R_t``, ``I_s``, ``R_s``: ``B×3×H×W``; ``S_s``: ``B×1×H×W``.
    Returns ``dict(ms, a)`` (scalars) and the intermediate maps ``grid`` (``B×H×W×2``), ``depth``, ``valid``,
    ``reflectance_warped``, ``shading_warped``, ``image_warped``, ``image`` (Î_{s→t}), ``shading`` (S'),
    ``delta_shading`` (ΔS) for logging.
    """
    height, width = I_t.shape[-2:]
    grid, depth = geometry.source_grid(disp, K, inv_K, T, min_depth, max_depth, height, width)
    valid = geometry.valid_mask(grid)
    R_w = geometry.warp(R_s, grid)
    S_w = geometry.warp(S_s, grid)
    I_w = geometry.warp(I_s, grid)
    synth = synthesize_target(R_w, S_w, I_t, I_w, valid, adjust_net, detach_adjust_input)
    return {
        "ms": synthesis_loss(I_t, synth["image"], valid, ssim_weight),
        "a": reflectance_alignment_loss(R_t, R_w, valid),
        "grid": grid, "depth": depth, "valid": valid,
        "reflectance_warped": R_w, "shading_warped": S_w, "image_warped": I_w, **synth,
    }


# ----------------------------------------------------------------------------------------------------------
# Smoothness
# ----------------------------------------------------------------------------------------------------------

def normalize_disparity_per_image(disp: torch.Tensor) -> torch.Tensor:
    """``disp / (mean over H, W of that image + 1e-7)`` (monodepth2's convention; the authors' L_mes), ``B×1×H×W``."""
    return disp / (disp.mean(dim=(2, 3), keepdim=True) + MES_DISP_EPS)


def _gradient_terms(disp: torch.Tensor, image: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Edge-aware gradient terms ``|∂x d|·e^{−mean_c|∂x I|}`` (``B×1×H×(W−1)``) and the ∂y one
    (``B×1×(H−1)×W``); ∂x d(y, x) = d(y, x) − d(y, x+1)."""
    grad_disp_x = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    grad_disp_y = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    grad_img_x = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    grad_img_y = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return grad_disp_x * torch.exp(-grad_img_x), grad_disp_y * torch.exp(-grad_img_y)


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """monodepth2's ``get_smooth_loss``: mean(|∂x d|e^{−|∂x I|}) + mean(|∂y d|e^{−|∂y I|}), scalar.

    ``disp`` ``B×1×H×W`` as given (monodepth2 passes disp / per-image mean), ``image`` ``B×3×H×W``. Ref computes
    it but does not add it to the total (docs/paper_vs_code.md); kept for comparison and diagnostics.
    """
    term_x, term_y = _gradient_terms(disp, image)
    return term_x.mean() + term_y.mean()


def mask_guided_smoothness(disp: torch.Tensor, image: torch.Tensor, labels: torch.Tensor,
                           variant: str = "reference", min_pixels: int = 10) -> torch.Tensor:
    """L_mes, the mask-guided edge-aware smoothness (paper eq. (6)). Scalar.

    Inputs: ``disp`` ``B×1×H×W`` (the finest disparity, scale 0), ``image`` ``B×3×H×W`` (I_t), ``labels``
    ``B×H×W`` int64 label map (≥ 0; one region per value; from SAM's automatic mask generator).

    With d̄ = disp / (mean_{H,W}(disp) + 1e-7), the mean taken per image (the authors' code, monodepth2's
    ``disp.mean(2, True).mean(3, True)`` normalisation: one image's disparity scale does not change another's
    loss), and, at pixel p = (y, x) of image b,
    ``e_x(p) = |d̄(y,x) − d̄(y,x+1)|·e^{−mean_c|I(y,x) − I(y,x+1)|}`` (0 in the last column) and the same
    ``e_y(p)`` with the pixel below (0 in the last row) — a gradient pair belongs to its left / top pixel:

    - ``variant="reference"`` (the authors' code): with L = max(labels) + 1 over the whole batch and
      M_i the pixels of label i over the whole batch,
      ``L_mes = (1/L) Σ_{i<L, |M_i| ≥ min_pixels} (Σ_{p∈M_i} e_x(p) + e_y(p)) / |M_i|``. Labels with fewer than
      ``min_pixels`` pixels (including absent ones) contribute 0 but are still counted in L. Pairs that
      straddle a region border are smoothed (they count for the region of their left/top pixel).
    - ``variant="paper"`` (the paper's stated intent: no smoothing between different regions): the same, but
      e_x(p) (e_y(p)) is dropped when p and its right (lower) neighbour have different labels. |M_i|, the
      ``min_pixels`` test and L are unchanged.

    Under torchrun (a DDP training step), M_i and L are those of the global batch — the per-label sums and
    counts and the largest label all-reduced over the processes (``_over_global_batch``) — so N processes
    compute what one process with the whole batch would (tested).

    Vectorised over labels (``scatter_add`` / ``bincount``): no Python loop over regions.
    """
    if variant not in MES_VARIANTS:
        raise ValueError(f"mask_guided_smoothness: variant must be one of {MES_VARIANTS}, got '{variant}'")
    if disp.dim() != 4 or disp.shape[1] != 1:
        raise ValueError(f"mask_guided_smoothness: expected disp B×1×H×W, got shape {tuple(disp.shape)}")
    b, _, h, w = disp.shape
    if labels.shape != (b, h, w):
        raise ValueError(f"mask_guided_smoothness: expected labels {b}×{h}×{w} (the disparity's batch and "
                         f"size), got shape {tuple(labels.shape)}")
    if labels.dtype != torch.int64:
        raise ValueError(f"mask_guided_smoothness: labels must be int64, got {labels.dtype}")
    if image.shape[0] != b or image.shape[-2:] != (h, w):
        raise ValueError(f"mask_guided_smoothness: image {tuple(image.shape)} does not match disp {tuple(disp.shape)}")
    if labels.numel() and int(labels.min()) < 0:
        raise ValueError("mask_guided_smoothness: labels must be ≥ 0 (one non-negative id per region)")

    norm_disp = normalize_disparity_per_image(disp)

    term_x, term_y = _gradient_terms(norm_disp, image)                     # B×1×H×(W−1), B×1×(H−1)×W
    term_x, term_y = term_x[:, 0], term_y[:, 0]
    if variant == "paper":
        term_x = term_x * (labels[:, :, :-1] == labels[:, :, 1:]).to(term_x.dtype)
        term_y = term_y * (labels[:, :-1, :] == labels[:, 1:, :]).to(term_y.dtype)
    per_pixel = F.pad(term_x, (0, 1)) + F.pad(term_y, (0, 0, 0, 1))           # B×H×W, pair → left/top pixel

    flat_labels = labels.reshape(-1)
    num_labels = int(flat_labels.max()) + 1
    global_batch = _over_global_batch(disp)
    if global_batch:
        num_labels = distributed.max_over_processes(num_labels, disp.device)
    sums = torch.zeros(num_labels, device=disp.device, dtype=per_pixel.dtype)
    sums = sums.scatter_add(0, flat_labels, per_pixel.reshape(-1))
    counts = torch.bincount(flat_labels, minlength=num_labels).to(per_pixel.dtype)
    if global_batch:
        sums, counts = distributed.sum_over_processes(torch.stack([sums, counts])).unbind()  # one all-reduce
    keep = counts >= min_pixels
    per_label = torch.where(keep, sums / counts.clamp_min(1.0), torch.zeros_like(sums))
    return per_label.sum() / num_labels


# ----------------------------------------------------------------------------------------------------------
# Total
# ----------------------------------------------------------------------------------------------------------

@dataclass
class LossWeights:
    """The loss weights of paper eq. (7) (options ``--lambda_*``, ``--mes_scale_by_num_scales``)."""

    lambda_ms: float = 1.0
    lambda_a: float = 0.2
    lambda_ds: float = 0.2
    lambda_mes: float = 0.003
    mes_scale_by_num_scales: bool = True

    @classmethod
    def from_options(cls, opts) -> "LossWeights":
        return cls(lambda_ms=float(opts.lambda_ms), lambda_a=float(opts.lambda_a), lambda_ds=float(opts.lambda_ds),
                   lambda_mes=float(opts.lambda_mes), mes_scale_by_num_scales=bool(opts.mes_scale_by_num_scales))


def total_loss(per_scale: Sequence[Mapping[str, torch.Tensor]], ds: torch.Tensor, mes: Optional[torch.Tensor],
               weights: LossWeights) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """The training objective (paper eq. (7), as the authors' code weights it: docs/paper_vs_code.md).

    ``per_scale``: one ``dict(ms=L_ms(scale), a=L_a(scale))`` per scale (each the mean over the sources);
    ``ds``: L_ds (computed once; scale-independent); ``mes``: L_mes, or None when ``weights.lambda_mes == 0``
    (then the term is absent and no labels are needed); ``weights``: the :class:`LossWeights`
    (``LossWeights.from_options(opts)`` in training).

    ``total = (1/S) Σ_scale [λ_ms·L_ms + λ_a·L_a + λ_ds·L_ds] + c·λ_mes·L_mes``, c = 1/S if
    ``mes_scale_by_num_scales`` else 1. Returns ``(total, terms)``; ``terms`` holds detached scalars for
    logging: ``L_ms``, ``L_a`` (means over the scales), ``L_ms/scale{k}``, ``L_a/scale{k}``, ``L_ds``,
    ``L_mes`` (if used) and ``total``.
    """
    num_scales = len(per_scale)
    if num_scales == 0:
        raise ValueError("total_loss: no scales given")
    for k, scale_terms in enumerate(per_scale):
        missing = {"ms", "a"} - set(scale_terms)
        if missing:
            raise ValueError(f"total_loss: scale {k} lacks the terms {sorted(missing)} (expected keys 'ms', 'a')")
    lambda_mes = float(weights.lambda_mes)
    if lambda_mes != 0 and mes is None:
        raise ValueError(f"total_loss: lambda_mes = {lambda_mes} but no L_mes was given")

    total = sum(float(weights.lambda_ms) * t["ms"] + float(weights.lambda_a) * t["a"]
                + float(weights.lambda_ds) * ds for t in per_scale) / num_scales
    terms: Dict[str, torch.Tensor] = {}
    for k, t in enumerate(per_scale):
        terms[f"L_ms/scale{k}"] = t["ms"].detach()
        terms[f"L_a/scale{k}"] = t["a"].detach()
    terms["L_ms"] = torch.stack([t["ms"].detach() for t in per_scale]).mean()
    terms["L_a"] = torch.stack([t["a"].detach() for t in per_scale]).mean()
    terms["L_ds"] = ds.detach()
    if lambda_mes != 0:
        mes_factor = 1.0 / num_scales if weights.mes_scale_by_num_scales else 1.0
        total = total + mes_factor * lambda_mes * mes
        terms["L_mes"] = mes.detach()
    terms["total"] = total.detach()
    return total, terms


# ----------------------------------------------------------------------------------------------------------
# Depth consistency across frames (SC-SfMLearner), an option outside the paper: --lambda_gc
# ----------------------------------------------------------------------------------------------------------

def geometric_consistency(depth_t: torch.Tensor, depth_s: torch.Tensor, K: torch.Tensor, inv_K: torch.Tensor,
                          T: torch.Tensor) -> torch.Tensor:
    """SC-SfMLearner's depth inconsistency (Bian et al., NeurIPS 2019, eq. (4)), scalar.

    ``depth_t``, ``depth_s``: the predicted depths of the target and of one source, ``B×1×H×W`` (any unit, one
    scale: the network's); ``K``, ``inv_K``: ``B×4×4`` at that resolution; ``T``: target→source ``B×4×4``.
    The target's points ``X = depth_t·K⁻¹·p`` are moved into the source camera, ``z = (T·X)_z``, and compared
    with the source depth sampled where they land, ``D' = depth_s(π(K·T·X))`` (bilinear, align_corners=True):
    ``D_diff = |z − D'| / (z + D')`` ∈ [0, 1], averaged over the pixels that land inside the source image with
    ``z > 0``. Scale-free: 0 for any consistent depth pair and pose, whatever their common scale; gradients
    reach both depths and the pose.
    """
    b, _, h, w = depth_t.shape
    points = geometry.backproject(depth_t, inv_K)
    z = torch.matmul(T.to(points.dtype), points)[:, 2:3].reshape(b, 1, h, w)
    grid = geometry.project(points, K, T, h, w)
    sampled = geometry.warp(depth_s, grid)
    valid = geometry.valid_mask(grid) * (z.detach() > 0).to(z.dtype)
    diff = (z - sampled).abs() / (z + sampled).abs().clamp_min(1e-7)
    return _masked_mean(diff, valid)


# ----------------------------------------------------------------------------------------------------------
# The plain photometric control: monodepth2's loss on the raw frames (no decomposition, no Φ_L)
# ----------------------------------------------------------------------------------------------------------

def reprojection_errors(disp: torch.Tensor, K: torch.Tensor, inv_K: torch.Tensor, poses: Sequence[torch.Tensor],
                        I_t: torch.Tensor, sources: Sequence[torch.Tensor], min_depth: float, max_depth: float,
                        ssim_weight: float = 0.85) -> Tuple[list, list]:
    """pe(I_t, warp(I_s)) of every source under the predicted geometry (monodepth2's reprojection loss).

    ``disp``: target disparity ``B×1×h×w`` at any scale (upsampled to full size, as monodepth2 without
    ``v1_multiscale``); ``poses``: target→source ``B×4×4`` per source; ``I_t``, ``sources``: ``B×3×H×W``
    raw frames. The warp samples with border padding and no valid mask (monodepth2). Returns
    ``(errors, warped)``: per source ``B×1×H×W`` pe maps and the ``B×3×H×W`` warped sources.
    """
    height, width = I_t.shape[-2:]
    errors, warped = [], []
    for T, I_s in zip(poses, sources):
        grid, _ = geometry.source_grid(disp, K, inv_K, T, min_depth, max_depth, height, width)
        I_w = geometry.warp(I_s, grid)
        errors.append(photometric_error(I_w, I_t, ssim_weight))
        warped.append(I_w)
    return errors, warped


def min_reprojection(errors: Sequence[torch.Tensor], identity_errors: Optional[Sequence[torch.Tensor]] = None,
                     noise_std: float = AUTOMASK_NOISE_STD) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """monodepth2's per-pixel minimum reprojection, with auto-masking when ``identity_errors`` are given.

    ``errors``: per source ``B×1×H×W`` pe(I_t, warp(I_s)); ``identity_errors``: per source ``B×1×H×W``
    pe(I_t, I_s) (the unwarped source), to which ``noise_std``·N(0, 1) is added (monodepth2: 1e-5).
    At each pixel the loss is ``min(identity_1.., reproj_1..)``: where a source seen without any motion
    matches better than every reprojection (static camera, a moving object at the camera's speed), the
    pixel's loss is the identity error and no gradient reaches the geometry. Returns ``(per_pixel B×1×H×W,
    identity_selected B×1×H×W bool or None)``.
    """
    if not errors:
        raise ValueError("min_reprojection: no reprojection errors given")
    reprojection = torch.cat(list(errors), 1)
    if identity_errors is None:
        return reprojection.min(1, keepdim=True)[0], None
    identity = torch.cat(list(identity_errors), 1)
    if noise_std:
        identity = identity + torch.randn_like(identity) * noise_std
    per_pixel, index = torch.cat([identity, reprojection], 1).min(1, keepdim=True)
    return per_pixel, index < identity.shape[1]


def mean_normalized_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """monodepth2's smoothness term: :func:`edge_aware_smoothness` of ``disp / (mean_image(disp) + 1e-7)``.

    ``disp`` ``B×1×h×w`` (one scale), ``image`` ``B×3×h×w`` (the target at that scale). Scalar.
    """
    return edge_aware_smoothness(normalize_disparity_per_image(disp), image)


def monodepth2_loss(disps: Mapping[int, torch.Tensor], K: torch.Tensor, inv_K: torch.Tensor,
                    poses: Sequence[torch.Tensor], targets: Mapping[int, torch.Tensor],
                    sources: Sequence[torch.Tensor], min_depth: float, max_depth: float,
                    ssim_weight: float = 0.85, smoothness_weight: float = 1e-3, automask: bool = True,
                    maps: Optional[Dict[str, object]] = None) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """monodepth2's training objective on the raw frames (the ``--loss_variant monodepth2`` control).

    ``disps``: ``{scale s: B×1×H/2^s×W/2^s}`` target disparities; ``targets``: ``{s: I_t at scale s}`` (s = 0
    full size: the reprojection target; every s: the smoothness image); ``sources``: full-size source frames,
    in the order of ``poses`` (target→source ``B×4×4``). Per scale::

        L(s) = mean_p min(pe(I_t, I_s)+noise, pe(I_t, warp_s(I_s)))  +  λ_sm · smooth(d_s / mean(d_s), I_t^s) / 2^s

    and the total is the mean over the scales, ``λ_sm = smoothness_weight`` (1e-3). Returns ``(total, terms)``;
    ``terms``: ``L_reproj``, ``L_smooth`` (means over the scales), ``L_reproj/scale{k}``, ``automask`` (the
    fraction of pixels where the identity wins, scale 0), ``total``. ``maps``, when given, receives the scale-0
    ``warped`` sources (list of ``B×3×H×W``) and ``identity_selected`` (``B×1×H×W`` bool or None) for logging.
    """
    I_t = targets[0]
    identity = [photometric_error(I_s, I_t, ssim_weight) for I_s in sources] if automask else None
    totals, reproj_terms, smooth_terms = [], [], []
    terms: Dict[str, torch.Tensor] = {}
    for k, (s, disp) in enumerate(sorted(disps.items())):
        errors, warped = reprojection_errors(disp, K, inv_K, poses, I_t, sources, min_depth, max_depth,
                                             ssim_weight)
        per_pixel, identity_selected = min_reprojection(errors, identity)
        reproj = per_pixel.mean()
        smooth = mean_normalized_smoothness(disp, targets[s])
        totals.append(reproj + smoothness_weight * smooth / (2 ** s))
        reproj_terms.append(reproj.detach())
        smooth_terms.append(smooth.detach())
        terms[f"L_reproj/scale{k}"] = reproj.detach()
        if k == 0:
            if maps is not None:
                maps.update(warped=warped, identity_selected=identity_selected)
            if identity_selected is not None:
                terms["automask"] = identity_selected.float().mean()
    total = torch.stack(totals).mean()
    terms["L_reproj"] = torch.stack(reproj_terms).mean()
    terms["L_smooth"] = torch.stack(smooth_terms).mean()
    terms["total"] = total.detach()
    return total, terms
