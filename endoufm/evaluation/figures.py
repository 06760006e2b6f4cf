"""The pictures of the evaluation and prediction commands: figures with colour bars, montages, trajectory plots,
and the per-frame pictures and ``summary.md`` of ``evaluate_depth.py --visualize_dir`` (docs/evaluation.md).

Images are ``H×W×3`` uint8 RGB arrays (``save_png`` writes them with OpenCV, converting to BGR). Matplotlib is
used with the Agg backend only (no display needed), imported where a figure is drawn (it is slow to import and
the commands' ``--help`` must stay fast).

Figures meant to be looked at (``depth_figure``, ``abs_rel_figure``, ``depth_montage``,
``decomposition_figure``, ``plot_trajectories``) carry a title and, for every colour-mapped panel, a colour
bar with units: depth in mm (near = bright, ``magma_r``), Abs Rel on the paper's fixed 0–0.2 scale
(``jet``, larger errors saturate), pixels without GT grey. ``save_figure`` writes one atomically.
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import matplotlib
import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from ..io.atomic import atomic_write, write_text
from ..io.images import resize_image
from .depth import METRIC_NAMES, EvalProtocol, FrameEvaluation

__all__ = [
    "to_uint8_image",
    "save_png",
    "ABS_REL_MAX",
    "depth_display_range",
    "depth_figure",
    "abs_rel_figure",
    "depth_montage",
    "disparity_figure",
    "decomposition_figure",
    "save_figure",
    "plot_trajectories",
    "depth_units",
    "visualize_frame",
    "write_visualization_summary",
]

def to_uint8_image(image: np.ndarray) -> np.ndarray:
    """``H×W×3`` (or ``3×H×W``, or ``H×W``) float in [0, 1] or uint8 → ``H×W×3`` uint8 RGB."""
    img = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)  # torch or numpy
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = np.transpose(img, (1, 2, 0))
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an H×W×3 image, got shape {tuple(image.shape)}")
    if img.dtype == np.uint8:
        return img
    return (np.clip(img.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def save_png(path: str, rgb: np.ndarray) -> str:
    """Write an ``H×W×3`` uint8 RGB (or ``H×W``) image as PNG; creates the folder."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    img = np.asarray(rgb)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_write(path) as tmp:
        if not cv2.imwrite(tmp, img):
            raise OSError(f"could not write {path}")
    return path


# --------------------------------------------------------------------------------------------------
# figures with colour bars
# --------------------------------------------------------------------------------------------------

ABS_REL_MAX = 0.2
"""Upper end of the Abs Rel colour scale (the paper's figures): the same error has the same colour in every
picture, errors above it saturate."""

DEPTH_CMAP = "magma_r"   # depth: near (small) bright, far dark, as the disparity pictures
ERROR_CMAP = "jet"
NO_GT_COLOR = "0.55"     # grey: pixels without valid GT


def _new_figure(ncols: int, aspect: float, panel_width: float = 3.6, extra_height: float = 0.7):
    matplotlib.use("Agg", force=False)

    return Figure(figsize=(panel_width * ncols, panel_width * aspect + extra_height), dpi=100)


def _panel(fig, ax, data: np.ndarray, title: str, cmap: Optional[str] = None, vmin: Optional[float] = None,
           vmax: Optional[float] = None, label: Optional[str] = None, extend: str = "neither") -> None:
    """One panel: an RGB image (``cmap`` None) or an ``H×W`` map (NaN = grey) with a colour bar ``label``."""
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    if cmap is None:
        ax.imshow(to_uint8_image(data), interpolation="nearest")
        return
    colors = colormaps[cmap].with_extremes(bad=NO_GT_COLOR)
    values = np.ma.masked_invalid(np.asarray(data, dtype=np.float64))
    im = ax.imshow(values, cmap=colors, vmin=vmin, vmax=vmax, interpolation="nearest")
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=extend)
    bar.set_label(label or "", fontsize=8)
    bar.ax.tick_params(labelsize=7)


def depth_display_range(gt_depth: np.ndarray, low: float = 2.0, high: float = 98.0) -> Tuple[float, float]:
    """``(vmin, vmax)`` of the depth colour bar: the ``low``–``high`` percentiles of the valid (finite, > 0)
    GT depths, shared by the prediction and the GT pictures of a frame."""
    d = np.asarray(gt_depth, dtype=np.float64)
    v = d[np.isfinite(d) & (d > 0)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(np.percentile(v, low)), float(np.percentile(v, high))
    return (lo, hi) if hi > lo else (lo, lo + 1e-6)


def _valid_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def depth_figure(depth: np.ndarray, title: str, vmin: float, vmax: float, units: str = "mm",
                 cmap: str = DEPTH_CMAP):
    """A depth map (``H×W``, ``units``; ≤ 0 / NaN grey) with a colour bar ``depth (units)``; returns the
    matplotlib Figure (``save_figure`` writes it)."""
    d = _valid_depth(depth)
    fig = _new_figure(1, d.shape[0] / d.shape[1])
    _panel(fig, fig.add_subplot(1, 1, 1), d, title, cmap, vmin, vmax, f"depth ({units})", "both")
    fig.tight_layout()
    return fig


def abs_rel_figure(abs_rel: np.ndarray, title: str, vmax: float = ABS_REL_MAX):
    """A per-pixel Abs Rel map ``|pred − gt| / gt`` (``H×W``, NaN = no GT, grey) on the fixed 0–``vmax``
    scale with its colour bar; returns the Figure."""
    e = np.asarray(abs_rel, dtype=np.float64)
    fig = _new_figure(1, e.shape[0] / e.shape[1])
    _panel(fig, fig.add_subplot(1, 1, 1), e, title, ERROR_CMAP, 0.0, vmax,
           f"Abs Rel |pred − GT| / GT (0–{vmax:g}, no GT grey)", "max")
    fig.tight_layout()
    return fig


def depth_montage(image: Optional[np.ndarray], pred_depth: np.ndarray, gt_depth: np.ndarray,
                  abs_rel: np.ndarray, title: str, units: str = "mm", vmax: float = ABS_REL_MAX,
                  depth_range: Optional[Tuple[float, float]] = None):
    """The paper's view of one frame: ``input | predicted depth | GT depth | Abs Rel`` in one row, the two
    depth panels on one colour scale (``depth_range``, default from the GT), Abs Rel on 0–``vmax``. Each map
    has its colour bar. ``image`` (``H×W×3`` / ``3×H×W``, [0, 1] or uint8; resized to the GT size) may be None
    (no input panel). Returns the Figure."""
    gt = _valid_depth(gt_depth)
    h, w = gt.shape
    lo, hi = depth_range if depth_range is not None else depth_display_range(gt)
    panels = []
    if image is not None:
        img = to_uint8_image(image)
        if img.shape[:2] != (h, w):
            img = resize_image(img, w, h, mode="linear")
        panels.append((img, "input", None, None, None, None, "neither"))
    panels += [(_valid_depth(pred_depth), "predicted depth", DEPTH_CMAP, lo, hi, f"depth ({units})", "both"),
               (gt, "GT depth", DEPTH_CMAP, lo, hi, f"depth ({units})", "both"),
               (np.asarray(abs_rel, dtype=np.float64), f"Abs Rel (0–{vmax:g})", ERROR_CMAP, 0.0, vmax,
                "|pred − GT| / GT", "max")]
    fig = _new_figure(len(panels), h / w, extra_height=0.9)
    for k, (data, name, cmap, a, b, label, extend) in enumerate(panels):
        _panel(fig, fig.add_subplot(1, len(panels), k + 1), data, name, cmap, a, b, label, extend)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def disparity_figure(depth: np.ndarray, title: str, units: str, percentile: float = 95.0,
                     cmap: str = DEPTH_CMAP):
    """A predicted depth map without GT: colour bar ``depth (units)`` over the depths of the
    ``100 − percentile`` … ``percentile`` range (near bright with ``magma_r``). Returns the Figure."""
    d = _valid_depth(depth)
    v = d[np.isfinite(d)]
    lo, hi = (float(np.percentile(v, 100 - percentile)), float(np.percentile(v, percentile))) if v.size else (0, 1)
    return depth_figure(d, title, lo, hi if hi > lo else lo + 1e-6, units, cmap)


def decomposition_figure(image: np.ndarray, reflectance: np.ndarray, shading: np.ndarray, title: str = ""):
    """``input | reflectance R | shading S | R·S`` with titles; S (one channel, 0–1) with a colour bar.
    Inputs ``H×W×3`` / ``3×H×W`` in [0, 1] (S ``H×W``, ``1×H×W`` or ``H×W×1``). Returns the Figure."""
    img = to_uint8_image(image)
    refl = to_uint8_image(reflectance).astype(np.float64) / 255.0
    shad = np.asarray(shading.detach().cpu().numpy() if hasattr(shading, "detach") else shading, np.float64)
    shad = np.squeeze(shad)
    if shad.ndim == 3:  # a 3-channel shading: its mean
        shad = shad.mean(axis=0 if shad.shape[0] == 3 else -1)
    if not (img.shape[:2] == refl.shape[:2] == shad.shape):
        raise ValueError(f"decomposition_figure: sizes differ: image {img.shape}, R {refl.shape}, S {shad.shape}")
    fig = _new_figure(4, img.shape[0] / img.shape[1], extra_height=0.9)
    _panel(fig, fig.add_subplot(1, 4, 1), img, "input")
    _panel(fig, fig.add_subplot(1, 4, 2), refl, "reflectance R (RGB, 0–1)")
    _panel(fig, fig.add_subplot(1, 4, 3), shad, "shading S", "gray", 0.0, 1.0, "S (0–1)")
    _panel(fig, fig.add_subplot(1, 4, 4), np.clip(refl * shad[..., None], 0.0, 1.0), "reconstruction R·S")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def save_figure(fig, path: str, dpi: int = 100) -> str:
    """Write a matplotlib Figure as PNG atomically (temporary file, then rename); creates the folder."""
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def plot_trajectories(gt_xyz: np.ndarray, pred_xyz: np.ndarray, path: str, title: str = "",
                      units: str = "mm") -> str:
    """Plot the GT and (aligned) predicted camera centres ``N×3``: a 3-D view and the x–z, x–y projections."""
    matplotlib.use("Agg", force=False)

    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    fig = Figure(figsize=(15, 5), dpi=100)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax3.plot(*gt_xyz.T, color="tab:blue", label="ground truth")
    ax3.plot(*pred_xyz.T, color="tab:orange", label="prediction (aligned)")
    ax3.scatter(*gt_xyz[0], color="black", s=20, label="start")
    ax3.set_xlabel(f"x ({units})")
    ax3.set_ylabel(f"y ({units})")
    ax3.set_zlabel(f"z ({units})")
    ax3.legend(loc="upper left", fontsize=8)
    for k, (a, b) in enumerate([(0, 2), (0, 1)]):
        ax = fig.add_subplot(1, 3, k + 2)
        ax.plot(gt_xyz[:, a], gt_xyz[:, b], color="tab:blue", label="ground truth")
        ax.plot(pred_xyz[:, a], pred_xyz[:, b], color="tab:orange", label="prediction (aligned)")
        ax.scatter(gt_xyz[0, a], gt_xyz[0, b], color="black", s=20)
        ax.set_xlabel(f"{'xyz'[a]} ({units})")
        ax.set_ylabel(f"{'xyz'[b]} ({units})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------------
# the pictures of evaluate_depth.py --visualize_dir
# --------------------------------------------------------------------------------------------------


def depth_units(protocol: EvalProtocol) -> str:
    """Units of the pictures' depth colour bars: the GT's (mm), or rescaled units where GT is rescaled."""
    return f"GT rescaled to max {protocol.gt_rescale_max:g}" if protocol.gt_rescale_max else "mm"


def visualize_frame(folder: str, index: int, result: FrameEvaluation, image: Optional[np.ndarray],
                    protocol: EvalProtocol, alignment: str) -> Optional[str]:
    """The pictures and raw arrays of one frame (docs/evaluation.md); returns the montage's path (None for a
    frame without valid GT)."""
    stem = os.path.join(folder, f"{index:05d}")
    os.makedirs(folder, exist_ok=True)
    img = None
    gt = result.gt_depth
    if image is not None:
        img = to_uint8_image(image)
        if img.shape[:2] != gt.shape:
            img = resize_image(img, gt.shape[1], gt.shape[0], mode="linear")
        save_png(stem + "_input.png", img)
    np.save(stem + "_gt.npy", gt.astype(np.float32))
    if result.pred_depth is None:
        return None
    np.save(stem + "_depth.npy", result.pred_depth.astype(np.float32))
    np.save(stem + "_abs_rel.npy", result.abs_rel_map.astype(np.float32))
    units = depth_units(protocol)
    lo, hi = depth_display_range(np.where(np.isfinite(result.abs_rel_map), gt, 0))  # the evaluated GT
    label = f"frame {index}" + (f" ({result.name})" if result.name else "")
    scaled = {"median": f", median-scaled ×{result.scale:.3g}", "lstsq": ", scale-and-shift aligned",
              "none": ""}[alignment]
    save_figure(depth_figure(result.pred_depth, f"{label}: predicted depth{scaled}", lo, hi, units),
                    stem + "_depth.png")
    save_figure(depth_figure(gt, f"{label}: GT depth", lo, hi, units), stem + "_gt.png")
    save_figure(abs_rel_figure(result.abs_rel_map, f"{label}: Abs Rel {result.metrics.abs_rel:.4f}"),
                    stem + "_abs_rel.png")
    return save_figure(depth_montage(img, result.pred_depth, gt, result.abs_rel_map,
                                             f"{label}: Abs Rel {result.metrics.abs_rel:.4f}{scaled}",
                                             units, depth_range=(lo, hi)), stem + "_montage.png")


def write_visualization_summary(folder: str, summary: Dict[str, Optional[float]], montages: Dict[int, str],
                                frames: Sequence[FrameEvaluation], context: str, max_frames: int = 3) -> str:
    """``<folder>/summary.md``: what was evaluated, the metrics table and the montages of the best, median and
    worst visualised frames (by Abs Rel), so the run can be judged without opening every file."""
    by_error = sorted((f for f in frames if f.index in montages and f.metrics is not None),
                      key=lambda f: f.metrics.abs_rel)
    picks: List[Tuple[str, FrameEvaluation]] = []
    if by_error:
        candidates = [("best", by_error[0]), ("median", by_error[len(by_error) // 2]), ("worst", by_error[-1])]
        seen = set()
        for tag, fr in candidates[:max_frames]:
            if fr.index not in seen:
                seen.add(fr.index)
                picks.append((tag, fr))
    lines = ["# Depth evaluation", "", context, "", "| " + " | ".join(METRIC_NAMES) + " |",
             "|" + "---|" * len(METRIC_NAMES), "| " + " | ".join(f"{summary[n]:.4f}" for n in METRIC_NAMES) + " |",
             "", f"{summary['num_images']} images; Abs Rel, Sq Rel, RMSE, RMSE log and abs diff in GT units (mm) "
             "after alignment; δ thresholds as fractions."]
    if summary.get("ratio_median") is not None:
        lines.append(f"Median-scaling ratios: median {summary['ratio_median']:.3f}, relative std "
                     f"{summary['ratio_std']:.3f}.")
    lines += ["", "Each montage: input | predicted depth | GT depth (one colour scale, mm, near = bright) | "
              "Abs Rel per pixel on the fixed 0–0.2 scale (grey: no GT).", ""]
    for tag, fr in picks:
        rel = os.path.relpath(montages[fr.index], folder)
        lines += [f"## {tag} frame: {fr.index} ({fr.name}), Abs Rel {fr.metrics.abs_rel:.4f}", "", f"![{tag}]({rel})", ""]
    lines += ["Per frame in this folder: `NNNNN_montage.png`, `NNNNN_depth.png`, `NNNNN_gt.png`, `NNNNN_abs_rel.png`, "
              "`NNNNN_input.png`, and the raw arrays `NNNNN_depth.npy` (aligned prediction), `NNNNN_gt.npy`, "
              "`NNNNN_abs_rel.npy` (float32, GT size, NaN = no GT)."]
    return write_text(os.path.join(folder, "summary.md"), "\n".join(lines) + "\n")
