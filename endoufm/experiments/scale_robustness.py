"""The scale-robustness study: the paper's Discussion (Fig. ``figtsne``, "feature manifold") as a number.

The paper rescales SCARED test frames by (1) interpolation resizing and (2) centre cropping and shows in a
t-SNE plot that RVLoRA keeps the variants of a frame close in feature space while LoRA lets them drift. Here:

- ``scale_variant(images, s, mode)``: ``"resize"`` shrinks a frame to s·H × s·W (bilinear, antialiased) and
  enlarges it back to H × W (detail lost as by a farther camera / blur); ``"crop"`` keeps the central
  s·H × s·W window and enlarges it to H × W (the zoom of a closer camera). Both keep the network's input size,
  so only the content changes. s ∈ (0, 1]; s = 1 is the frame itself.
- ``pooled_encoder_features(depth_net, images)``: the tapped ViT features that feed the DPT (the input of
  ``depth_net.depth_head``: 4 maps B×dim×h×w, after Res-DSC and the final norm), mean-pooled over the token
  grid: the last tap (``level="last"``, B×dim) or the four concatenated (``"all"``, B×4·dim).
- ``feature_drift(reference, variants)``: cosine distance 1 − cos(f_i, f_i^(s)) per frame and variant;
  ``summarize_drift`` averages it per mode and scale and divides by the mean cosine distance between
  *different* frames (``relative`` drift: a model whose features barely depend on the image would
  otherwise look perfectly robust). ``center=True`` subtracts the mean feature of the original frames first
  (pooled ViT features share a large common component that compresses all cosine distances).

``drift_report`` (``scripts/scale_robustness.py``; its command line: ``experiments.cli``) runs this for one or
more checkpoints (e.g. a LoRA and an RVLoRA run) on a folder of frames, writes JSON and optionally a 2-D PCA
embedding plot (each frame joined to its variants by grey dashed lines, like the paper's figure). The scales
here are *variant scales* (floats in (0, 1], ``--scales`` of that script only), unrelated to training's
``--scales`` (the integer output scales of the depth decoder).
"""

from __future__ import annotations

import argparse
import os
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..checkpoints import load_networks
from ..errors import InputNotFoundError
from ..io.atomic import write_json
from ..io.images import IMAGE_EXTENSIONS, read_rgb_uint8, resize_image
from .registry import VARIANT_MODES

__all__ = [
    "cosine_distance",
    "feature_drift",
    "mean_pairwise_distance",
    "summarize_drift",
    "scale_variant",
    "pooled_encoder_features",
    "compute_features",
    "load_frames",
    "pca_2d",
    "plot_embedding",
    "drift_report",
]


# ==================================================================================================
# the metric (plain tensors)
# ==================================================================================================


def cosine_distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """1 − cos(a, b) along the last dimension (broadcasting); in [0, 2]."""
    return 1.0 - F.cosine_similarity(a, b, dim=-1, eps=eps)


def feature_drift(reference: torch.Tensor, variants: torch.Tensor,
                  center: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Cosine distance between each frame's features and those of its variants.

    Args:
        reference: N×D features of the original frames.
        variants: N×V×D features of V variants of every frame.
        center: optional D vector subtracted from both first.
    Returns:
        N×V distances (0 where a variant's features equal the frame's).
    """
    if reference.dim() != 2 or variants.dim() != 3 or variants.shape[0] != reference.shape[0] \
            or variants.shape[2] != reference.shape[1]:
        raise ValueError(f"feature_drift expects reference N×D and variants N×V×D, got {tuple(reference.shape)} "
                         f"and {tuple(variants.shape)}")
    if center is not None:
        reference, variants = reference - center, variants - center
    return cosine_distance(reference.unsqueeze(1), variants)


def mean_pairwise_distance(features: torch.Tensor, center: Optional[torch.Tensor] = None) -> float:
    """Mean cosine distance between different rows of N×D ``features`` (N ≥ 2)."""
    if features.dim() != 2 or features.shape[0] < 2:
        raise ValueError(f"mean_pairwise_distance needs N×D features with N ≥ 2, got {tuple(features.shape)}")
    if center is not None:
        features = features - center
    unit = F.normalize(features.double(), dim=1, eps=1e-8)
    cos = unit @ unit.t()
    n = features.shape[0]
    off = cos.sum() - cos.diagonal().sum()
    return float(1.0 - off / (n * (n - 1)))


def summarize_drift(reference: torch.Tensor, variants: Mapping[str, torch.Tensor],
                    variant_scales: Sequence[float], center: bool = False) -> Dict[str, object]:
    """Drift statistics of features ``reference`` (N×D) and ``variants[mode]`` (N×len(variant_scales)×D).

    Returns ``{"num_frames", "feature_dim", "centered", "inter_frame_distance", "drift_mean",
    "relative_drift", "modes": {mode: {"scales", "drift_mean", "drift_std", "mean", "relative"}}}``:
    per-scale mean / std over frames, the mode's mean over scales, and drift / inter-frame distance.
    """
    ref = reference.double()
    mean_vec = ref.mean(dim=0) if center else None
    inter = mean_pairwise_distance(ref, mean_vec) if ref.shape[0] >= 2 else float("nan")
    out_modes: Dict[str, object] = {}
    all_d = []
    for mode, feats in variants.items():
        if feats.shape[1] != len(variant_scales):
            raise ValueError(f"variants[{mode!r}] has {feats.shape[1]} variants for {len(variant_scales)} scales")
        d = feature_drift(ref, feats.double(), mean_vec)
        all_d.append(d.flatten())
        m = float(d.mean())
        out_modes[mode] = {
            "scales": [float(s) for s in variant_scales],
            "drift_mean": [float(x) for x in d.mean(dim=0)],
            "drift_std": [float(x) for x in (d.std(dim=0, unbiased=False))],
            "mean": m,
            "relative": m / inter if inter > 0 else float("nan"),
        }
    overall = float(torch.cat(all_d).mean()) if all_d else float("nan")
    return {
        "num_frames": int(ref.shape[0]),
        "feature_dim": int(ref.shape[1]),
        "centered": bool(center),
        "inter_frame_distance": inter,
        "drift_mean": overall,
        "relative_drift": overall / inter if inter > 0 else float("nan"),
        "modes": out_modes,
    }


# ==================================================================================================
# variants and features
# ==================================================================================================


def scale_variant(images: torch.Tensor, scale: float, mode: str) -> torch.Tensor:
    """A rescaled variant of B×3×H×W ``images`` at the same size (see the module docstring)."""
    if mode not in VARIANT_MODES:
        raise ValueError(f"mode must be one of {VARIANT_MODES}, got {mode!r}")
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"scale must lie in (0, 1], got {scale}")
    if images.dim() != 4:
        raise ValueError(f"expected B×C×H×W images, got {tuple(images.shape)}")
    H, W = images.shape[-2:]
    h, w = max(1, round(H * scale)), max(1, round(W * scale))
    if (h, w) == (H, W):
        return images.clone()
    if mode == "resize":
        small = F.interpolate(images, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        return F.interpolate(small, size=(H, W), mode="bilinear", align_corners=False).clamp(0.0, 1.0)
    top, left = (H - h) // 2, (W - w) // 2
    crop = images[..., top:top + h, left:left + w]
    return F.interpolate(crop, size=(H, W), mode="bilinear", align_corners=False).clamp(0.0, 1.0)


def pooled_encoder_features(depth_net: nn.Module, images: torch.Tensor, level: str = "last",
                            batch_size: int = 8) -> torch.Tensor:
    """Mean-pooled tapped encoder features of ``depth_net`` (a ``DepthNet``) for B×3×H×W images in [0, 1].

    The features are the 4 maps ``depth_net.depth_head`` receives (captured with a forward pre-hook, so the
    network's own preprocessing, adapters and Res-DSC apply). Returns B×dim (``level="last"``) or B×4·dim
    (``"all"``), float32 on the CPU.
    """
    if level not in ("last", "all"):
        raise ValueError(f"level must be 'last' or 'all', got {level!r}")
    head = getattr(depth_net, "depth_head", None)
    if not isinstance(head, nn.Module):
        raise ValueError(f"{type(depth_net).__name__} has no 'depth_head' submodule whose input is the encoder's "
                         "tapped features (expected an endoufm DepthNet)")
    captured: List[List[torch.Tensor]] = []

    def hook(_module: nn.Module, args: Tuple) -> None:
        maps = args[0]
        if not isinstance(maps, (list, tuple)) or not all(torch.is_tensor(m) and m.dim() == 4 for m in maps):
            raise ValueError("depth_head input is not a list of B×C×h×w feature maps")
        captured.append([m.mean(dim=(2, 3)) for m in maps])

    device = next(depth_net.parameters()).device
    handle = head.register_forward_pre_hook(hook)
    out = []
    try:
        with torch.no_grad():
            for start in range(0, images.shape[0], batch_size):
                captured.clear()
                depth_net(images[start:start + batch_size].to(device))
                pooled = captured[-1]
                feats = pooled[-1] if level == "last" else torch.cat(pooled, dim=1)
                out.append(feats.float().cpu())
    finally:
        handle.remove()
    return torch.cat(out, dim=0)


def compute_features(depth_net: nn.Module, images: torch.Tensor, variant_scales: Sequence[float],
                     modes: Sequence[str] = VARIANT_MODES, level: str = "last", batch_size: int = 8
                     ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """Features of the frames (N×D) and of their variants ({mode: N×len(variant_scales)×D})."""
    reference = pooled_encoder_features(depth_net, images, level, batch_size)
    variants = {}
    for mode in modes:
        per_scale = [pooled_encoder_features(depth_net, scale_variant(images, s, mode), level, batch_size)
                     for s in variant_scales]
        variants[mode] = torch.stack(per_scale, dim=1)
    return reference, variants


def load_frames(folder: str, height: int, width: int, max_frames: Optional[int] = None,
                every: int = 1) -> Tuple[torch.Tensor, List[str]]:
    """Every ``every``-th image of ``folder`` (sorted by name; at most ``max_frames``), RGB in [0, 1], resized
    to height×width (cv2 INTER_AREA): (N×3×H×W float32, file names)."""
    if not os.path.isdir(folder):
        raise InputNotFoundError(f"frames folder not found: {folder}")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(IMAGE_EXTENSIONS))
    if not names:
        raise InputNotFoundError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in {folder}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    names = names[::every]
    if max_frames:
        names = names[:max_frames]
    frames = []
    for name in names:
        path = os.path.join(folder, name)
        rgb = read_rgb_uint8(path)
        if rgb is None:
            raise ValueError(f"cannot read image {path}")
        rgb = np.ascontiguousarray(resize_image(rgb, width, height, mode="area"))
        frames.append(torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0)
    return torch.stack(frames), names


# ==================================================================================================
# embedding plot
# ==================================================================================================


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Project M×D rows onto their first two principal components (M×2; zero-padded if rank < 2)."""
    x = np.asarray(x, dtype=np.float64)
    centered = x - x.mean(axis=0, keepdims=True)
    _, _, vt = np.linalg.svd(centered, full_matrices=False)
    proj = centered @ vt[:2].T
    if proj.shape[1] < 2:
        proj = np.pad(proj, ((0, 0), (0, 2 - proj.shape[1])))
    return proj


def plot_embedding(entries: Sequence[Tuple[str, torch.Tensor, Mapping[str, torch.Tensor]]], path: str) -> str:
    """One panel per (label, reference N×D, variants {mode: N×V×D}): 2-D PCA of all features, originals in
    black, variants coloured by mode, grey dashed lines from each frame to its variants."""
    import matplotlib  # matplotlib: only --plot needs it, and choosing its backend must not happen on import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib: as above

    fig, axes = plt.subplots(1, len(entries), figsize=(5 * len(entries), 4.5), squeeze=False)
    colours = {"resize": "tab:blue", "crop": "tab:orange"}
    for ax, (label, ref, variants) in zip(axes[0], entries):
        blocks = [ref.numpy()] + [v.reshape(-1, v.shape[-1]).numpy() for v in variants.values()]
        emb = pca_2d(np.concatenate(blocks, axis=0))
        n = ref.shape[0]
        ref2, offset = emb[:n], n
        for mode, v in variants.items():
            count = v.shape[0] * v.shape[1]
            var2 = emb[offset:offset + count].reshape(v.shape[0], v.shape[1], 2)
            offset += count
            for i in range(n):
                for j in range(v.shape[1]):
                    ax.plot([ref2[i, 0], var2[i, j, 0]], [ref2[i, 1], var2[i, j, 1]], "--", color="0.7", lw=0.6)
            ax.scatter(var2[..., 0].ravel(), var2[..., 1].ravel(), s=10, color=colours.get(mode, None), label=mode)
        ax.scatter(ref2[:, 0], ref2[:, 1], s=18, color="black", label="original")
        ax.set_title(label)
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
        ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ==================================================================================================
# the report of scripts/scale_robustness.py
# ==================================================================================================


def drift_report(args: argparse.Namespace) -> Dict[str, object]:
    """The drift of every ``args.weights`` checkpoint (parsed by ``experiments.cli``; its variant scales in
    ``args.variant_scales``): prints a summary per checkpoint, writes ``--output_json`` / ``--plot``."""
    labels = args.labels or [os.path.basename(os.path.dirname(os.path.dirname(os.path.normpath(w)))) or w
                             for w in args.weights]
    if len(labels) != len(args.weights):
        raise SystemExit(f"--labels: {len(labels)} labels for {len(args.weights)} weights folders")
    variant_scales = list(args.variant_scales)
    for s in variant_scales:
        if not 0.0 < s <= 1.0:
            raise SystemExit(f"--scales: {s} is not in (0, 1]")
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    report: Dict[str, object] = {"frames": os.path.abspath(args.frames), "scales": variant_scales,
                                 "modes": list(args.modes), "level": args.level, "checkpoints": []}
    entries = []
    for label, folder in zip(labels, args.weights):
        opts, nets = load_networks(folder, ("depth",), device=device)
        height, width = args.height or opts.height, args.width or opts.width
        images, names = load_frames(args.frames, height, width, args.max_frames or None, args.every)
        ref, variants = compute_features(nets["depth"], images, variant_scales, args.modes, args.level,
                                         args.batch_size)
        summary = summarize_drift(ref, variants, variant_scales, center=args.center)
        summary.update({"label": label, "weights": os.path.abspath(folder), "height": height, "width": width,
                        "depth_adapter": getattr(opts, "depth_adapter", None),
                        "adapter_rank": getattr(opts, "adapter_rank", None)})
        report["checkpoints"].append(summary)
        entries.append((label, ref, variants))
        print(f"{label}: drift {summary['drift_mean']:.5f} (relative {summary['relative_drift']:.4f}; "
              f"inter-frame {summary['inter_frame_distance']:.5f}) over {len(names)} frames")
        for mode, m in summary["modes"].items():
            per = ", ".join(f"{s:g}: {d:.5f}" for s, d in zip(m["scales"], m["drift_mean"]))
            print(f"    {mode:6s} {per}")
    if args.output_json:
        write_json(args.output_json, report, indent=2)
        print(f"wrote {args.output_json}")
    if args.plot:
        plot_embedding(entries, args.plot)
        print(f"wrote {args.plot}")
    return report
