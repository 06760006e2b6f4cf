"""The depth evaluation protocol of AF-SfMLearner / IID-SfMLearner / EndoDAC / the authors' code (paper §IV-A;
docs/evaluation.md): the metrics, the per-dataset ranges, the alignments, one frame, a whole evaluation.

``evaluation.run_depth`` is the command (``evaluate_depth.py``) around it, ``evaluation.figures`` its pictures.

Per image (``evaluate_frame``):

1. the predicted *scaled* disparity (``disp_to_depth(sigmoid, min_depth, max_depth)[0]``, 0.1 … 150 by default,
   at the network's resolution) is resized to the GT size with ``cv2.resize(..., INTER_LINEAR)``;
2. ``depth = 1 / disp`` (a zero disparity of a baseline or an external file is an infinite depth, ``max_depth``
   after step 5; a checkpoint's zero is an error: ``allow_zero_disp``);
3. valid pixels: ``min_depth < gt < max_depth`` (the evaluation range: SCARED 1e-3–150 mm, Hamlyn 1–150,
   SERV-CT 1–180, EndoNeRF 1e-3–150 after rescaling each GT frame to a maximum of 150);
4. median scaling ``ratio = median(gt) / median(pred)`` over the valid pixels (or none, or a least-squares
   scale-and-shift fit in inverse-depth space for relative-depth baselines);
5. clamp the prediction to ``[min_depth, max_depth]``;
6. the metrics of that image.

The metrics are averaged over images (not over pixels). The ratios are reported as monodepth2 prints them:
``ratio_median = median(ratios)``, ``ratio_std = std(ratios / ratio_median)`` (a relative spread).

Frames whose GT has no valid pixel in the range are not silently dropped: they are listed
(``DepthEvaluation.frames_without_gt``, the CSV's ``status`` column, a printed warning) and excluded from the
averages; an evaluation in which no frame has valid GT is an error.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import EndoUFMError
from ..io.atomic import atomic_write
from ..io.images import resize_image

__all__ = [
    "METRIC_NAMES",
    "SUMMARY_KEYS",
    "COUNT_KEYS",
    "ALIGNMENTS",
    "DepthEvalError",
    "DepthMetrics",
    "EvalProtocol",
    "DATASET_PROTOCOLS",
    "eval_protocol",
    "compute_depth_metrics",
    "resize_disparity",
    "fit_scale_shift_inverse_depth",
    "FrameEvaluation",
    "evaluate_frame",
    "DepthEvaluation",
    "DepthEvaluator",
    "format_depth_table",
]

METRIC_NAMES: Tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "abs_diff")
SUMMARY_KEYS: Tuple[str, ...] = METRIC_NAMES + ("num_images", "ratio_median", "ratio_std", "zero_disp_frames",
                                                 "zero_disp_pixels", "zero_disp_valid_pixels", "negative_scale_frames",
                                                 "ci95", "bootstrap")
COUNT_KEYS: Tuple[str, ...] = ("num_images", "zero_disp_frames", "zero_disp_pixels", "zero_disp_valid_pixels",
                               "negative_scale_frames")
CI_LEVEL = 0.95


def bootstrap_ci(values: np.ndarray, samples: int, seed: int, level: float = CI_LEVEL,
                 chunk: int = 200) -> Tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap interval of the column means of ``values`` (frames × metrics): ``samples``
    resamplings of the frames with replacement (``numpy.random.default_rng(seed)``), the ``(1 − level) / 2`` and
    ``(1 + level) / 2`` quantiles of their means. Returns ``(low, high)``, one entry per column."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    if samples < 1 or n == 0:
        raise DepthEvalError(f"bootstrap needs at least one sample and one frame (got {samples}, {n})")
    rng = np.random.default_rng(seed)
    means = []
    for start in range(0, samples, chunk):
        idx = rng.integers(0, n, size=(min(chunk, samples - start), n))
        means.append(values[idx].mean(axis=1))
    means = np.concatenate(means, axis=0)
    tail = (1.0 - level) / 2.0
    return np.quantile(means, tail, axis=0), np.quantile(means, 1.0 - tail, axis=0)
ALIGNMENTS: Tuple[str, ...] = ("median", "lstsq", "none")


class DepthEvalError(EndoUFMError, ValueError):
    """Predictions or GT are not what the evaluation expects (the message names the file and the frame)."""


# --------------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthMetrics:
    """The depth metrics of one image or their mean over images (depth units of the GT, e.g. mm).

    abs_rel = mean|g−p|/g, sq_rel = mean (g−p)²/g, rmse = sqrt(mean (g−p)²), rmse_log = sqrt(mean (ln g − ln p)²),
    a_k = mean(max(g/p, p/g) < 1.25^k), abs_diff = mean|g−p| (ref prints it).
    """

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    a1: float
    a2: float
    a3: float
    abs_diff: float

    def as_dict(self) -> Dict[str, float]:
        return {name: float(getattr(self, name)) for name in METRIC_NAMES}

    @staticmethod
    def mean(items: Sequence["DepthMetrics"]) -> "DepthMetrics":
        """The per-metric mean over images."""
        if len(items) == 0:
            raise DepthEvalError("no image to average the depth metrics over")
        values = np.array([[getattr(m, n) for n in METRIC_NAMES] for m in items], dtype=np.float64)
        return DepthMetrics(*[float(v) for v in values.mean(axis=0)])


def compute_depth_metrics(gt: np.ndarray, pred: np.ndarray) -> DepthMetrics:
    """Metrics between valid GT depths and predicted depths (1-D arrays of the same length, all > 0)."""
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.shape != pred.shape:
        raise DepthEvalError(f"compute_depth_metrics: {gt.size} GT values vs {pred.size} predictions")
    if gt.size == 0:
        raise DepthEvalError("compute_depth_metrics: no valid pixel")
    if np.any(gt <= 0) or np.any(pred <= 0):
        raise DepthEvalError("compute_depth_metrics: depths must be > 0 (mask and clamp first)")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(diff) / gt)),
        sq_rel=float(np.mean(diff ** 2 / gt)),
        rmse=float(np.sqrt(np.mean(diff ** 2))),
        rmse_log=float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        a1=float(np.mean(thresh < 1.25)),
        a2=float(np.mean(thresh < 1.25 ** 2)),
        a3=float(np.mean(thresh < 1.25 ** 3)),
        abs_diff=float(np.mean(np.abs(diff))),
    )


# --------------------------------------------------------------------------------------------------
# protocol per dataset
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalProtocol:
    """Valid GT range ``min_depth < gt < max_depth`` (GT units) and the clamp of predictions.

    ``gt_rescale_max``: if set, each GT frame is first multiplied by ``gt_rescale_max / max(gt)`` (EndoNeRF, whose
    stereo depth has no known scale; ref rescales each frame to a maximum of 150 and median-scales).
    """

    min_depth: float
    max_depth: float
    gt_rescale_max: Optional[float] = None

    def __post_init__(self) -> None:
        if not (0 < self.min_depth < self.max_depth):
            raise DepthEvalError(f"evaluation range: expected 0 < min < max, got {self.min_depth}, {self.max_depth}")


DATASET_PROTOCOLS: Dict[str, EvalProtocol] = {
    "scared": EvalProtocol(1e-3, 150.0),
    "hamlyn": EvalProtocol(1.0, 150.0),
    "servct": EvalProtocol(1.0, 180.0),
    "endonerf": EvalProtocol(1e-3, 150.0, gt_rescale_max=150.0),
}


def eval_protocol(dataset: str, min_depth: Optional[float] = None, max_depth: Optional[float] = None,
                  gt_rescale_max: Optional[float] = -1.0) -> EvalProtocol:
    """The dataset's default protocol with ``min_depth`` / ``max_depth`` overriding the range when given.

    ``gt_rescale_max=-1`` keeps the dataset default; ``None`` or ``0`` disables per-frame GT rescaling.
    """
    if dataset not in DATASET_PROTOCOLS:
        raise DepthEvalError(f"no evaluation protocol for dataset {dataset!r}; known: {sorted(DATASET_PROTOCOLS)}")
    base = DATASET_PROTOCOLS[dataset]
    rescale = base.gt_rescale_max if gt_rescale_max is not None and gt_rescale_max < 0 else (gt_rescale_max or None)
    return EvalProtocol(base.min_depth if min_depth is None else float(min_depth),
                        base.max_depth if max_depth is None else float(max_depth), rescale)


# --------------------------------------------------------------------------------------------------
# one frame
# --------------------------------------------------------------------------------------------------


def resize_disparity(disp: np.ndarray, shape: Tuple[int, int]) -> np.ndarray:
    """``h×w`` disparity → ``shape`` = (H, W) with ``cv2.resize`` bilinear (monodepth2; float32)."""
    disp = np.asarray(disp, dtype=np.float32)
    if disp.shape == tuple(shape):
        return disp
    return resize_image(disp, int(shape[1]), int(shape[0]), mode="linear")


def fit_scale_shift_inverse_depth(pred_disp: np.ndarray, gt_depth: np.ndarray) -> Tuple[float, float]:
    """Least-squares ``(s, t)`` minimising ``Σ (s·pred_disp + t − 1/gt)²`` over the given (valid) pixels.

    The alignment of relative inverse-depth predictions (MiDaS / Depth Anything evaluations): the fit is made
    in inverse-depth space, where such models are affine-invariant, and the metrics in depth space.
    """
    x = np.asarray(pred_disp, dtype=np.float64).ravel()
    y = 1.0 / np.asarray(gt_depth, dtype=np.float64).ravel()
    if x.size < 2:
        raise DepthEvalError("scale-and-shift alignment needs at least 2 valid pixels")
    A = np.stack([x, np.ones_like(x)], axis=1)
    (s, t), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(s), float(t)


def _median_ratio(gt_v: np.ndarray, pred_v: np.ndarray, where: str) -> float:
    """``median(gt) / median(pred)`` over the valid pixels; ``pred`` may hold inf (zero disparities), but not at
    the median (half the valid pixels or more: the ratio would be 0 and the scaled depths NaN)."""
    ratio = float(np.median(gt_v) / np.median(pred_v))
    if not (math.isfinite(ratio) and ratio > 0):
        n = int(np.count_nonzero(np.isinf(pred_v)))
        raise DepthEvalError(f"{where}: {n} of the {pred_v.size} valid pixels have zero disparity (half or more): "
                             "the median-scaling ratio is undefined (a broken prediction)")
    return ratio


@dataclass
class FrameEvaluation:
    """Result of one frame. ``status`` is ``"ok"`` or ``"no_valid_gt"`` (then ``metrics`` is None)."""

    index: int
    name: str
    status: str
    num_valid: int
    metrics: Optional[DepthMetrics] = None
    ratio: float = float("nan")       # median-scaling ratio (median alignment only)
    scale: float = float("nan")       # the factor applied (ratio, s of lstsq, or 1)
    shift: float = float("nan")       # t of lstsq (inverse-depth units), else 0
    pred_depth: Optional[np.ndarray] = field(default=None, repr=False)   # H×W at GT size, aligned + clamped
    abs_rel_map: Optional[np.ndarray] = field(default=None, repr=False)  # H×W, NaN outside the mask
    gt_depth: Optional[np.ndarray] = field(default=None, repr=False)     # H×W (after any rescaling)
    num_zero_disp: int = 0    # zero disparities in the prediction as given (its resolution)
    num_zero_valid: int = 0   # valid GT pixels whose resized disparity is 0 (infinite depth: max_depth)


def _check_disparity_signs(pred_disp: np.ndarray, alignment: str, allow_zero_disp: bool, num_zero: int,
                           where: str) -> None:
    """Disparities for ``median`` / ``none``: > 0, or ≥ 0 and not all zero with ``allow_zero_disp``."""
    if alignment == "lstsq":
        return
    if not allow_zero_disp and np.any(pred_disp <= 0):
        n = int(np.count_nonzero(pred_disp <= 0))
        raise DepthEvalError(f"{where}: the predicted disparity has {n} non-positive value(s) (min "
                             f"{float(pred_disp.min()):.4g}): disparities must be > 0 (an all-zero or "
                             "wrongly-signed prediction?)")
    if np.any(pred_disp < 0):
        n = int(np.count_nonzero(pred_disp < 0))
        raise DepthEvalError(f"{where}: the predicted disparity has {n} negative value(s) (min "
                             f"{float(pred_disp.min()):.4g}): disparities must be >= 0 (a wrongly-signed "
                             "prediction?)")
    if num_zero == pred_disp.size:
        raise DepthEvalError(f"{where}: the predicted disparity is zero everywhere ({num_zero} pixels): a broken "
                             "prediction")


def evaluate_frame(pred_disp: np.ndarray, gt_depth: np.ndarray, protocol: EvalProtocol,
                   alignment: str = "median", index: int = 0, name: str = "",
                   keep_maps: bool = False, allow_zero_disp: bool = False) -> FrameEvaluation:
    """The protocol of the module docstring on one frame.

    ``pred_disp``: ``h×w`` disparity (the network's scaled disparity = 1/depth up to scale, or a baseline's
    relative inverse depth), any resolution. ``gt_depth``: ``H×W`` depth (GT units; 0 / NaN / inf = invalid).
    ``alignment``: ``median`` (ratio of medians), ``lstsq`` (scale and shift in inverse depth) or ``none``.
    ``keep_maps``: also return the full-size aligned depth and the Abs Rel map (for pictures).
    ``allow_zero_disp`` (baselines and external files; ``median`` / ``none``): a zero disparity is an infinite
    depth, which the clamp after scaling makes ``max_depth``; the frame's counts are ``num_zero_disp`` and
    ``num_zero_valid``. Zero everywhere, or half the valid pixels or more (no median ratio), is an error.
    """
    if alignment not in ALIGNMENTS:
        raise DepthEvalError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    where = f"frame {index}" + (f" ({name})" if name else "")
    pred_disp = np.asarray(pred_disp)
    gt = np.asarray(gt_depth, dtype=np.float32)
    if pred_disp.ndim != 2:
        raise DepthEvalError(f"{where}: expected a 2-D disparity map, got shape {pred_disp.shape}")
    if gt.ndim != 2:
        raise DepthEvalError(f"{where}: expected a 2-D GT depth map, got shape {gt.shape}")
    if not np.all(np.isfinite(pred_disp)):
        raise DepthEvalError(f"{where}: the predicted disparity has non-finite values")
    num_zero = int(np.count_nonzero(pred_disp == 0)) if alignment != "lstsq" else 0
    _check_disparity_signs(pred_disp, alignment, allow_zero_disp, num_zero, where)
    if protocol.gt_rescale_max:
        finite = gt[np.isfinite(gt)]
        top = float(finite.max()) if finite.size else 0.0
        gt = gt * np.float32(protocol.gt_rescale_max / top) if top > 0 else np.zeros_like(gt)

    disp = resize_disparity(pred_disp, gt.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        mask = (gt > protocol.min_depth) & (gt < protocol.max_depth)
    num_valid = int(mask.sum())
    if num_valid == 0:
        return FrameEvaluation(index, name, "no_valid_gt", 0, gt_depth=gt if keep_maps else None,
                               num_zero_disp=num_zero)

    gt_v = gt[mask].astype(np.float64)
    disp_v = disp[mask].astype(np.float64)
    ratio, shift, scale = float("nan"), 0.0, 1.0
    with np.errstate(divide="ignore"):
        if alignment == "lstsq":
            scale, shift = fit_scale_shift_inverse_depth(disp_v, gt_v)
            # disparities at or below 1/max_depth become max_depth: a negative fitted disparity is "very far"
            aligned = np.maximum(scale * disp_v + shift, 1.0 / protocol.max_depth)
            pred_v = 1.0 / aligned
        else:
            pred_v = 1.0 / disp_v  # inf where the disparity is 0: max_depth after the clamp
            if alignment == "median":
                ratio = _median_ratio(gt_v, pred_v, where)
                scale = ratio
                pred_v = pred_v * ratio
    pred_v = np.clip(pred_v, protocol.min_depth, protocol.max_depth)
    result = FrameEvaluation(index, name, "ok", num_valid, compute_depth_metrics(gt_v, pred_v), ratio, scale,
                             shift if alignment == "lstsq" else 0.0, num_zero_disp=num_zero,
                             num_zero_valid=int(np.count_nonzero(disp_v == 0)) if alignment != "lstsq" else 0)
    if keep_maps:
        with np.errstate(divide="ignore", invalid="ignore"):
            d = disp.astype(np.float64)
            full = 1.0 / np.maximum(scale * d + shift, 1.0 / protocol.max_depth) if alignment == "lstsq" \
                else scale / d
        full = np.clip(np.nan_to_num(full, nan=protocol.max_depth, posinf=protocol.max_depth),
                       protocol.min_depth, protocol.max_depth).astype(np.float32)
        err = np.full(gt.shape, np.nan, dtype=np.float32)
        err[mask] = np.abs(gt[mask] - full[mask]) / gt[mask]
        result.pred_depth, result.abs_rel_map, result.gt_depth = full, err, gt
    return result


# --------------------------------------------------------------------------------------------------
# a whole evaluation
# --------------------------------------------------------------------------------------------------


def _json_number(x: float) -> Optional[float]:
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else float(x)


@dataclass
class DepthEvaluation:
    """All frames of one evaluation and their summary."""

    frames: List[FrameEvaluation]
    protocol: EvalProtocol
    alignment: str
    bootstrap_samples: int = 0  # 95 % intervals of the means over frames (0: none)
    seed: int = 0

    @property
    def evaluated(self) -> List[FrameEvaluation]:
        return [f for f in self.frames if f.status == "ok"]

    @property
    def frames_without_gt(self) -> List[FrameEvaluation]:
        return [f for f in self.frames if f.status != "ok"]

    @property
    def metrics(self) -> DepthMetrics:
        return DepthMetrics.mean([f.metrics for f in self.evaluated])

    @property
    def ratios(self) -> np.ndarray:
        return np.array([f.ratio for f in self.evaluated if math.isfinite(f.ratio)], dtype=np.float64)

    def summary(self) -> Dict[str, Optional[float]]:
        """The JSON summary: exactly ``SUMMARY_KEYS`` (ratios are null without median scaling)."""
        out: Dict[str, Optional[float]] = dict(self.metrics.as_dict())
        out["num_images"] = len(self.evaluated)
        ratios = self.ratios
        if ratios.size:
            med = float(np.median(ratios))
            out["ratio_median"] = med
            out["ratio_std"] = float(np.std(ratios / med))
        else:
            out["ratio_median"] = None
            out["ratio_std"] = None
        out["zero_disp_frames"] = sum(1 for f in self.evaluated if f.num_zero_disp)
        out["zero_disp_pixels"] = sum(f.num_zero_disp for f in self.evaluated)
        out["zero_disp_valid_pixels"] = sum(f.num_zero_valid for f in self.evaluated)
        # lstsq: a negative scale fits an inverted relief (near where the scene is far), docs/evaluation.md
        out["negative_scale_frames"] = sum(1 for f in self.evaluated if f.scale < 0)
        out["ci95"], out["bootstrap"] = None, None
        if self.bootstrap_samples > 0:
            table = np.array([[f.metrics.as_dict()[n] for n in METRIC_NAMES] for f in self.evaluated])
            low, high = bootstrap_ci(table, self.bootstrap_samples, self.seed)
            out["ci95"] = {n: [float(lo), float(hi)] for n, lo, hi in zip(METRIC_NAMES, low, high)}
            out["bootstrap"] = {"level": CI_LEVEL, "samples": int(self.bootstrap_samples), "seed": int(self.seed),
                                "over": "test frames (percentile bootstrap of the per-frame means)"}
        return out

    def write_json(self, path: str) -> None:
        """The summary, written atomically; non-finite metrics are an error (never NaN or null in the file)."""
        raw = self.summary()
        bad = [k for k in METRIC_NAMES if raw.get(k) is None or not math.isfinite(raw[k])]
        if bad:
            raise DepthEvalError(f"refusing to write {path}: non-finite metrics {bad}")
        summary = {k: v if k in COUNT_KEYS + ("ci95", "bootstrap") else _json_number(v) for k, v in raw.items()}
        with atomic_write(path) as tmp, open(tmp, "w") as f:
            json.dump(summary, f, indent=2)
            f.write("\n")

    def write_csv(self, path: str) -> None:
        """One row per frame: index, name, status, num_valid, ratio, scale, shift, the eight metrics, zero_disp,
        zero_disp_valid."""
        columns = ["index", "name", "status", "num_valid", "ratio", "scale", "shift", *METRIC_NAMES, "zero_disp",
                   "zero_disp_valid"]
        with atomic_write(path) as tmp, open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(columns)
            for fr in self.frames:
                values = fr.metrics.as_dict() if fr.metrics is not None else {}
                writer.writerow([fr.index, fr.name, fr.status, fr.num_valid,
                                 *("" if not math.isfinite(v) else repr(float(v)) for v in (fr.ratio, fr.scale, fr.shift)),
                                 *(repr(values[n]) if n in values else "" for n in METRIC_NAMES),
                                 fr.num_zero_disp, fr.num_zero_valid])


class DepthEvaluator:
    """Accumulates frames one by one (GT is never held whole) and produces a ``DepthEvaluation``."""

    def __init__(self, protocol: EvalProtocol, alignment: str = "median", min_valid_pixels: int = 0,
                 allow_zero_disp: bool = False) -> None:
        if alignment not in ALIGNMENTS:
            raise DepthEvalError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
        self.protocol = protocol
        self.allow_zero_disp = bool(allow_zero_disp)
        self.alignment = alignment
        self.min_valid_pixels = int(min_valid_pixels)
        self.frames: List[FrameEvaluation] = []

    def add(self, pred_disp: np.ndarray, gt_depth: np.ndarray, index: int, name: str = "",
            keep_maps: bool = False) -> FrameEvaluation:
        """Evaluate one frame; one with fewer than ``min_valid_pixels`` valid GT pixels gets status
        ``few_valid_gt`` and no metrics (reported, left out of the means)."""
        result = evaluate_frame(pred_disp, gt_depth, self.protocol, self.alignment, index, name, keep_maps,
                                self.allow_zero_disp)
        if result.status == "ok" and result.num_valid < self.min_valid_pixels:
            result = dataclasses.replace(result, status="few_valid_gt", metrics=None)
        light = dataclasses.replace(result, pred_depth=None, abs_rel_map=None, gt_depth=None)
        self.frames.append(light)
        return result

    def finish(self, bootstrap_samples: int = 0, seed: int = 0) -> DepthEvaluation:
        """The evaluation; ``bootstrap_samples`` > 0 adds 95 % intervals of the means (seeded by ``seed``)."""
        ev = DepthEvaluation(list(self.frames), self.protocol, self.alignment, int(bootstrap_samples), int(seed))
        if not ev.evaluated:
            few = f" (or at least --min_valid_pixels {self.min_valid_pixels})" if self.min_valid_pixels > 1 else ""
            raise DepthEvalError(
                f"no frame has valid GT{few} in ({self.protocol.min_depth}, {self.protocol.max_depth}) "
                f"({len(self.frames)} frames): check --gt_depths, --eval_min_depth / --eval_max_depth and the GT units")
        return ev


def format_depth_table(summary: Dict[str, Optional[float]]) -> str:
    """A monodepth2-style table of the metrics, plus counts and ratios."""
    head = " | ".join(f"{n:>8}" for n in METRIC_NAMES)
    row = " | ".join(f"{summary[n]:8.4f}" for n in METRIC_NAMES)
    lines = [head, row]
    if summary.get("ci95"):
        ci = summary["ci95"]
        lines.append(" | ".join(f"{ci[n][0]:8.4f}" for n in METRIC_NAMES) + "   <- 95 % interval, low")
        lines.append(" | ".join(f"{ci[n][1]:8.4f}" for n in METRIC_NAMES) + "   <- 95 % interval, high")
        lines.append(f"(bootstrap over the {summary['num_images']} frames: {summary['bootstrap']['samples']} "
                     f"resamplings, seed {summary['bootstrap']['seed']})")
    lines.append(f"images: {summary['num_images']}")
    if summary.get("zero_disp_pixels"):
        lines.append(f"zero disparities (depth max_depth after the clamp): {summary['zero_disp_pixels']} pixels in "
                     f"{summary['zero_disp_frames']} images, {summary['zero_disp_valid_pixels']} of them at valid GT")
    if summary.get("negative_scale_frames"):
        lines.append(f"negative scale (an inverted relief, fitted by the scale-and-shift alignment): "
                     f"{summary['negative_scale_frames']} of the {summary['num_images']} images")
    if summary.get("ratio_median") is not None:
        lines.append(f"scaling ratios | median: {summary['ratio_median']:.3f} | std (relative): "
                     f"{summary['ratio_std']:.3f}")
    return "\n".join(lines)
