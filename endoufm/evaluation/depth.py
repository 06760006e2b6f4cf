"""Depth evaluation: the protocol of AF-SfMLearner / IID-SfMLearner / EndoDAC / ref (REFERENCE §8).

Per image (``evaluate_frame``):

1. the predicted *scaled* disparity (``disp_to_depth(sigmoid, min_depth, max_depth)[0]``, 0.1 … 150 by default,
   at the network's resolution) is resized to the GT size with ``cv2.resize(..., INTER_LINEAR)``;
2. ``depth = 1 / disp``;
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
import os
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..errors import EndoUFMError, disk_error
from ..io.atomic import atomic_write, write_text

__all__ = [
    "METRIC_NAMES",
    "SUMMARY_KEYS",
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
    "write_visualization_summary",
]

METRIC_NAMES: Tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "abs_diff")
SUMMARY_KEYS: Tuple[str, ...] = METRIC_NAMES + ("num_images", "ratio_median", "ratio_std")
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
    return cv2.resize(disp, (int(shape[1]), int(shape[0])), interpolation=cv2.INTER_LINEAR)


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


def evaluate_frame(pred_disp: np.ndarray, gt_depth: np.ndarray, protocol: EvalProtocol,
                   alignment: str = "median", index: int = 0, name: str = "",
                   keep_maps: bool = False) -> FrameEvaluation:
    """The REFERENCE §8 protocol on one frame.

    ``pred_disp``: ``h×w`` disparity (the network's scaled disparity = 1/depth up to scale, or a baseline's
    relative inverse depth), any resolution. ``gt_depth``: ``H×W`` depth (GT units; 0 / NaN / inf = invalid).
    ``alignment``: ``median`` (ratio of medians), ``lstsq`` (scale and shift in inverse depth) or ``none``.
    ``keep_maps``: also return the full-size aligned depth and the Abs Rel map (for pictures).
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
    if alignment != "lstsq" and np.any(pred_disp <= 0):
        n = int(np.count_nonzero(pred_disp <= 0))
        raise DepthEvalError(f"{where}: the predicted disparity has {n} non-positive value(s) (min "
                             f"{float(pred_disp.min()):.4g}): disparities must be > 0 (an all-zero or "
                             "wrongly-signed prediction?)")
    if protocol.gt_rescale_max:
        finite = gt[np.isfinite(gt)]
        top = float(finite.max()) if finite.size else 0.0
        gt = gt * np.float32(protocol.gt_rescale_max / top) if top > 0 else np.zeros_like(gt)

    disp = resize_disparity(pred_disp, gt.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        mask = (gt > protocol.min_depth) & (gt < protocol.max_depth)
    num_valid = int(mask.sum())
    if num_valid == 0:
        return FrameEvaluation(index, name, "no_valid_gt", 0,
                               gt_depth=gt if keep_maps else None)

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
            pred_v = 1.0 / disp_v
            if alignment == "median":
                ratio = float(np.median(gt_v) / np.median(pred_v))
                scale = ratio
                pred_v = pred_v * ratio
    pred_v = np.clip(pred_v, protocol.min_depth, protocol.max_depth)
    result = FrameEvaluation(index, name, "ok", num_valid, compute_depth_metrics(gt_v, pred_v), ratio, scale,
                             shift if alignment == "lstsq" else 0.0)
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
        return out

    def write_json(self, path: str) -> None:
        """The summary, written atomically; non-finite metrics are an error (never NaN or null in the file)."""
        raw = self.summary()
        bad = [k for k in METRIC_NAMES if raw.get(k) is None or not math.isfinite(raw[k])]
        if bad:
            raise DepthEvalError(f"refusing to write {path}: non-finite metrics {bad}")
        summary = {k: _json_number(v) if k != "num_images" else v for k, v in raw.items()}
        with atomic_write(path) as tmp, open(tmp, "w") as f:
            json.dump(summary, f, indent=2)
            f.write("\n")

    def write_csv(self, path: str) -> None:
        """One row per frame: index, name, status, num_valid, ratio, scale, shift, the eight metrics."""
        columns = ["index", "name", "status", "num_valid", "ratio", "scale", "shift", *METRIC_NAMES]
        with atomic_write(path) as tmp, open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(columns)
            for fr in self.frames:
                values = fr.metrics.as_dict() if fr.metrics is not None else {}
                writer.writerow([fr.index, fr.name, fr.status, fr.num_valid,
                                 *("" if not math.isfinite(v) else repr(float(v)) for v in (fr.ratio, fr.scale, fr.shift)),
                                 *(repr(values[n]) if n in values else "" for n in METRIC_NAMES)])


class DepthEvaluator:
    """Accumulates frames one by one (GT is never held whole) and produces a ``DepthEvaluation``."""

    def __init__(self, protocol: EvalProtocol, alignment: str = "median", min_valid_pixels: int = 0) -> None:
        if alignment not in ALIGNMENTS:
            raise DepthEvalError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
        self.protocol = protocol
        self.alignment = alignment
        self.min_valid_pixels = int(min_valid_pixels)
        self.frames: List[FrameEvaluation] = []

    def add(self, pred_disp: np.ndarray, gt_depth: np.ndarray, index: int, name: str = "",
            keep_maps: bool = False) -> FrameEvaluation:
        """Evaluate one frame; one with fewer than ``min_valid_pixels`` valid GT pixels gets status
        ``few_valid_gt`` and no metrics (reported, left out of the means)."""
        result = evaluate_frame(pred_disp, gt_depth, self.protocol, self.alignment, index, name, keep_maps)
        if result.status == "ok" and result.num_valid < self.min_valid_pixels:
            result = dataclasses.replace(result, status="few_valid_gt", metrics=None)
        light = dataclasses.replace(result, pred_depth=None, abs_rel_map=None, gt_depth=None)
        self.frames.append(light)
        return result

    def finish(self) -> DepthEvaluation:
        ev = DepthEvaluation(list(self.frames), self.protocol, self.alignment)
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
    lines = [head, row, f"images: {summary['num_images']}"]
    if summary.get("ratio_median") is not None:
        lines.append(f"scaling ratios | median: {summary['ratio_median']:.3f} | std (relative): "
                     f"{summary['ratio_std']:.3f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# command line (evaluate_depth.py)
# --------------------------------------------------------------------------------------------------

# data options that, left unset on the command line, take the checkpoint's stored value
_DATA_KEYS = ("data_path", "dataset", "layout", "img_ext", "height", "width", "eval_split", "num_workers",
              "hamlyn_crop", "hamlyn_intrinsics", "endonerf_depth_scaling", "endonerf_mask_tools")


def add_evaluate_depth_options(parser) -> None:
    """The options of ``evaluate_depth.py`` beyond the general, data, depth and eval groups."""
    parser.set_defaults(**{k: None for k in _DATA_KEYS})
    g = parser.add_argument_group("evaluate_depth")
    g.add_argument("--load_weights_folder", type=str, default=None,
                   help="weights_N folder (opts.json + depth.pth); its options rebuild the model, and the data "
                        "options not given here (--data_path, --dataset, --layout, --height, ...) default to its own")
    g.add_argument("--gt_depths", type=str, default=None,
                   help="GT depths .npz (key 'data', N×h×w, read frame by frame); default: gt_depths.npz beside "
                        "the split file if it exists, else the dataset's GT files under --data_path")
    g.add_argument("--ext_disp_to_eval", type=str, default=None,
                   help="precomputed disparities (.npy N×h×w, or .npz key 'data') in split order; no model and no "
                        "images are needed")
    g.add_argument("--save_pred_disps", type=str, nargs="?", const="", default=None, metavar="FILE",
                   help="save the evaluated disparities (N×h×w float32 .npy, the network's scaled disparities; "
                        "written to a temporary file, renamed when complete); without a value: "
                        "<folder of load_weights_folder>/predictions/<weights name>_pred_disps_<split>.npy "
                        "(outside the weights folder, which a later save replaces)")
    g.add_argument("--output_json", type=str, default=None,
                   help="write the summary JSON here and the per-image CSV beside it (<name>_per_image.csv)")
    g.add_argument("--visualize_dir", type=str, default=None,
                   help="write per image a montage (input | predicted depth | GT | Abs Rel), the single "
                        "pictures with colour bars (depth in mm, Abs Rel on 0–0.2), the raw .npy arrays, and "
                        "summary.md (metrics and the best / median / worst frames)")
    g.add_argument("--visualize_every", type=int, default=1, help="visualise every N-th image")
    g.add_argument("--baseline", type=str, default=None, choices=["depth_anything"],
                   help="zero-shot baseline: a plain Depth Anything checkpoint (--depth_anything_ckpt, "
                        "--depth_encoder, --depth_anything_version), whose output is relative inverse depth")
    g.add_argument("--baseline_alignment", type=str, default="median", choices=["median", "lstsq"],
                   help="baseline alignment: median scaling of 1/output, or least-squares scale and shift "
                        "in inverse depth")
    g.add_argument("--baseline_size", type=int, default=518,
                   help="baseline input: shorter side (multiples of 14), as Depth Anything's preprocessing")
    g.add_argument("--gt_rescale_max", type=float, default=-1.0,
                   help="rescale each GT frame to this maximum before masking (-1: the dataset default, 150 for "
                        "EndoNeRF, none otherwise; 0: never)")
    g.add_argument("--on_missing_gt", type=str, default="report", choices=["report", "error"],
                   help="a frame without valid GT in the range: list it and leave it out of the means, or stop")
    g.add_argument("--allow_aspect_change", action="store_true",
                   help="accept predictions (--ext_disp_to_eval maps, or the frames the model sees) whose aspect "
                        "ratio differs from the GT's (stretched)")
    g.add_argument("--min_valid_pixels", type=int, default=10,
                   help="a frame with fewer valid GT pixels (in the depth range) is reported and left out of the "
                        "means, like a frame without GT (--on_missing_gt); 1 = every frame with any valid pixel, "
                        "as the authors' code")
    g.add_argument("--batch_size", type=int, default=8, help="images per forward pass")


class _NpyWriter:
    """An ``.npy`` of known shape written frame by frame to a temporary file, renamed into place by
    ``close()`` (an error or a kill leaves any earlier file of that name as it was)."""

    def __init__(self, path: str, shape: Tuple[int, ...]) -> None:
        self.path, self.shape, self.count = path, tuple(int(s) for s in shape), 0
        self._atomic = atomic_write(path)
        self.tmp = self._atomic.__enter__()
        self._file = open(self.tmp, "wb")
        try:
            np.lib.format.write_array_header_1_0(self._file, {"descr": np.lib.format.dtype_to_descr(
                np.dtype(np.float32)), "fortran_order": False, "shape": self.shape})
        except OSError as exc:
            self._abort(exc)

    def discard(self) -> None:
        """Remove the temporary file (an earlier file at ``path`` stays as it was)."""
        try:
            self._file.close()
        except OSError:
            pass
        if os.path.exists(self.tmp):
            os.remove(self.tmp)

    def _abort(self, exc: BaseException) -> None:
        self.discard()
        raise disk_error(self.path, exc) from exc

    def write(self, frame: np.ndarray) -> None:
        try:
            self._file.write(np.ascontiguousarray(frame, dtype=np.float32).tobytes())
        except OSError as exc:
            self._abort(exc)
        self.count += 1

    def close(self) -> None:
        if self.count != self.shape[0]:
            raise DepthEvalError(f"{self.path}: {self.count} frames written, {self.shape[0]} expected")
        try:
            self._file.close()
        except OSError as exc:
            self._abort(exc)
        self._atomic.__exit__(None, None, None)


class _NpyFrames:
    """Frames of an ``N×h×w`` array on disk (.npy memory-mapped, or .npz key ``data`` streamed)."""

    def __init__(self, path: str) -> None:
        if not os.path.isfile(path):
            raise DepthEvalError(f"--ext_disp_to_eval: file not found: {path}")
        self.path = path
        if path.endswith(".npz"):
            from ..io.npz_stream import NpzStreamReader

            self._arr = NpzStreamReader(path, key="data")
            shape = tuple(self._arr.shape)
        else:
            try:
                self._arr = np.load(path, mmap_mode="r")
            except ValueError as exc:
                raise DepthEvalError(f"--ext_disp_to_eval {path}: not a .npy array ({exc})") from None
            shape = self._arr.shape
        if len(shape) == 4 and shape[1] == 1:
            self._squeeze = True
            shape = (shape[0],) + tuple(shape[2:])
        else:
            self._squeeze = False
        if len(shape) != 3:
            raise DepthEvalError(f"--ext_disp_to_eval {path}: expected disparities N×h×w, got shape {shape}")
        self.shape = shape

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, i: int) -> np.ndarray:
        frame = np.asarray(self._arr[i], dtype=np.float32)
        return frame[0] if self._squeeze else frame


def _stored_options(cli, weights_folder: Optional[str]):
    """The checkpoint's options (model path) or the defaults of every group, then the data options given."""
    import copy

    from ..options import load_options, options_from_dict

    stored = load_options(weights_folder) if weights_folder else options_from_dict({})
    opts = copy.copy(stored)
    defaults = options_from_dict({})
    for key in _DATA_KEYS:
        value = getattr(cli, key, None)
        if value is not None:
            setattr(opts, key, value)
        elif getattr(opts, key, None) is None:
            setattr(opts, key, getattr(defaults, key))
    if cli.baseline:
        for key in ("depth_encoder", "depth_anything_version", "depth_anything_ckpt"):
            setattr(opts, key, getattr(cli, key))
    opts.frame_ids = [0]
    opts.lambda_mes = 0.0  # no SAM label maps are needed for evaluation
    opts.device = cli.device
    return opts


def _csv_path(json_path: str) -> str:
    stem, _ = os.path.splitext(json_path)
    return stem + "_per_image.csv"


def _check_aspect(pred_shape, gt_shape, index: int, name: str, pred_file: str, gt_file: str,
                  what: str = "disparity") -> None:
    ar_pred = pred_shape[1] / pred_shape[0]
    ar_gt = gt_shape[1] / gt_shape[0]
    if abs(ar_pred / ar_gt - 1.0) > 0.01:
        raise DepthEvalError(
            f"frame {index} ({name}): {what} {pred_shape[0]}×{pred_shape[1]} from {pred_file} does not have "
            f"the aspect ratio of the GT {gt_shape[0]}×{gt_shape[1]} from {gt_file} (transposed, or another "
            f"split?); pass --allow_aspect_change if the stretch is intended")


def _depth_units(protocol: EvalProtocol) -> str:
    """Units of the pictures' depth colour bars: the GT's (mm), or rescaled units where GT is rescaled."""
    return f"GT rescaled to max {protocol.gt_rescale_max:g}" if protocol.gt_rescale_max else "mm"


def _visualize(folder: str, index: int, result: FrameEvaluation, image: Optional[np.ndarray],
               protocol: EvalProtocol, alignment: str) -> Optional[str]:
    """The pictures and raw arrays of one frame (docs/evaluation.md); returns the montage's path (None for a
    frame without valid GT)."""
    from .. import viz

    stem = os.path.join(folder, f"{index:05d}")
    os.makedirs(folder, exist_ok=True)
    img = None
    gt = result.gt_depth
    if image is not None:
        img = viz.to_uint8_image(image)
        if img.shape[:2] != gt.shape:
            img = cv2.resize(img, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR)
        viz.save_png(stem + "_input.png", img)
    np.save(stem + "_gt.npy", gt.astype(np.float32))
    if result.pred_depth is None:
        return None
    np.save(stem + "_depth.npy", result.pred_depth.astype(np.float32))
    np.save(stem + "_abs_rel.npy", result.abs_rel_map.astype(np.float32))
    units = _depth_units(protocol)
    lo, hi = viz.depth_display_range(np.where(np.isfinite(result.abs_rel_map), gt, 0))  # the evaluated GT
    label = f"frame {index}" + (f" ({result.name})" if result.name else "")
    scaled = {"median": f", median-scaled ×{result.scale:.3g}", "lstsq": ", scale-and-shift aligned",
              "none": ""}[alignment]
    viz.save_figure(viz.depth_figure(result.pred_depth, f"{label}: predicted depth{scaled}", lo, hi, units),
                    stem + "_depth.png")
    viz.save_figure(viz.depth_figure(gt, f"{label}: GT depth", lo, hi, units), stem + "_gt.png")
    viz.save_figure(viz.abs_rel_figure(result.abs_rel_map, f"{label}: Abs Rel {result.metrics.abs_rel:.4f}"),
                    stem + "_abs_rel.png")
    return viz.save_figure(viz.depth_montage(img, result.pred_depth, gt, result.abs_rel_map,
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


def _predictions(cli, opts, dataset, device):
    """Yield ``(disparity h×w float32, input image 3×H×W or None)`` per split line, in order."""
    import torch
    from torch.utils.data import DataLoader

    if cli.ext_disp_to_eval:
        frames = _NpyFrames(cli.ext_disp_to_eval)
        for i in range(len(frames)):
            yield frames[i], None
        return
    from ..geometry import disp_to_depth

    if cli.baseline:
        from ..networks.depth_anything import load_depth_anything_relative, preprocess_for_depth_anything

        if not opts.depth_anything_ckpt:
            raise DepthEvalError("--baseline depth_anything needs --depth_anything_ckpt (an official "
                                 "Depth Anything V1/V2 .pth)")
        net = load_depth_anything_relative(opts.depth_anything_ckpt, opts.depth_encoder,
                                           opts.depth_anything_version).to(device).eval()

        def forward(x):
            return net(preprocess_for_depth_anything(x, cli.baseline_size))
    else:
        from ..checkpoints import load_networks

        _, nets = load_networks(cli.load_weights_folder, ("depth",), device=device)
        depth_net = nets["depth"].for_inference()  # adapters merged: a plain ViT's latency

        def forward(x):  # the finest disparity only: the three coarser heads are not run
            return disp_to_depth(depth_net(x, scales=(0,))[("disp", 0)], opts.min_depth, opts.max_depth)[0]

    from tqdm import tqdm

    loader = DataLoader(dataset, batch_size=cli.batch_size, shuffle=False, num_workers=opts.num_workers)
    with torch.no_grad():
        for inputs in tqdm(loader, desc="depth", unit="batch"):
            images = inputs[("color", 0, 0)].to(device)
            disp = forward(images)[:, 0].float().cpu().numpy()
            for k in range(disp.shape[0]):
                yield disp[k], inputs[("color", 0, 0)][k]


def run_depth_evaluation(cli) -> Dict[str, Optional[float]]:
    """``evaluate_depth.py``: predictions (model, baseline or file) vs GT, frame by frame (REFERENCE §8)."""
    from ..datasets.splits import read_split_file, split_file_path
    from ..options import apply_num_threads, resolve_device

    modes = [m for m, on in (("--load_weights_folder", cli.load_weights_folder),
                             ("--ext_disp_to_eval", cli.ext_disp_to_eval), ("--baseline", cli.baseline)) if on]
    if len(modes) != 1:
        raise DepthEvalError("give exactly one of --load_weights_folder, --ext_disp_to_eval, --baseline"
                             + (f" (got {', '.join(modes)})" if modes else ""))
    if cli.visualize_every < 1:
        raise DepthEvalError(f"--visualize_every must be >= 1, got {cli.visualize_every}")
    opts = _stored_options(cli, cli.load_weights_folder)
    device = resolve_device(opts)
    apply_num_threads(cli)
    alignment = "none" if cli.disable_median_scaling else (cli.baseline_alignment if cli.baseline else "median")
    protocol = eval_protocol(opts.dataset, cli.eval_min_depth, cli.eval_max_depth, cli.gt_rescale_max)
    if protocol.gt_rescale_max and alignment == "none":
        print(f"WARNING: {opts.dataset} GT is rescaled per frame (max {protocol.gt_rescale_max}): metrics without "
              "median scaling are not meaningful")

    split_file = split_file_path(opts.eval_split, "test")
    lines = read_split_file(split_file) if split_file else None

    # ground truth, read one frame at a time: an .npz (given, or gt_depths.npz beside the split file) or
    # the dataset's own GT files
    gt_file = cli.gt_depths
    if gt_file is None and split_file is not None:
        candidate = os.path.join(os.path.dirname(split_file), "gt_depths.npz")
        gt_file = candidate if os.path.isfile(candidate) else None
    if gt_file is not None and not os.path.isfile(gt_file):
        raise DepthEvalError(f"--gt_depths: file not found: {gt_file}")

    dataset = None
    if not cli.ext_disp_to_eval or opts.data_path:
        if not opts.data_path:
            raise DepthEvalError("the model and baseline paths need the frames: give --data_path")
        from ..datasets import build_dataset

        dataset = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=gt_file is None)
        lines = list(dataset.lines)
    names = [ln.text() for ln in lines] if lines is not None else None

    if gt_file is not None:
        from ..io.npz_stream import NpzStreamReader

        gt_reader = NpzStreamReader(gt_file, key="data")
        num_gt = len(gt_reader)
        gt_name = gt_file

        def gt_frame(i):
            return np.asarray(gt_reader[i], dtype=np.float32)
    elif dataset is not None:
        num_gt = len(dataset)
        gt_name = f"the {opts.dataset} GT files under {opts.data_path}"

        def gt_frame(i):
            return dataset.get_depth(i)
    else:
        raise DepthEvalError("no GT depths: give --gt_depths FILE.npz (scripts/export_gt_depth.py), or --data_path "
                             f"to read the dataset's GT files (split {split_file})")

    num_lines = len(names) if names is not None else None
    if num_lines is not None and num_gt != num_lines:
        raise DepthEvalError(f"{gt_name} holds {num_gt} GT frames but the split {split_file} has {num_lines} lines")
    if cli.ext_disp_to_eval:
        num_pred = len(_NpyFrames(cli.ext_disp_to_eval))
        if num_pred != num_gt:
            raise DepthEvalError(f"--ext_disp_to_eval {cli.ext_disp_to_eval} holds {num_pred} disparities but "
                                 f"{gt_name} holds {num_gt} GT frames (split {split_file}): they must be the same "
                                 "frames in split order")
    if names is None:
        names = [f"frame {i}" for i in range(num_gt)]

    save_path = None
    if cli.save_pred_disps is not None:
        if cli.save_pred_disps:
            save_path = cli.save_pred_disps
        elif cli.load_weights_folder:
            tag = os.path.splitext(os.path.basename(split_file))[0] if split_file else "all"
            weights = os.path.abspath(cli.load_weights_folder.rstrip("/"))
            save_path = os.path.join(os.path.dirname(weights), "predictions",
                                     f"{os.path.basename(weights)}_pred_disps_{tag}.npy")
        else:
            raise DepthEvalError("--save_pred_disps needs a file name here (no --load_weights_folder)")
    saved = None

    evaluator = DepthEvaluator(protocol, alignment, getattr(cli, "min_valid_pixels", 0))
    montages: Dict[int, str] = {}
    count = 0
    try:
        for i, (disp, image) in enumerate(_predictions(cli, opts, dataset, device)):
            if i >= num_gt:
                raise DepthEvalError(f"more predictions than the {num_gt} GT frames of {gt_name}")
            gt = gt_frame(i)
            if gt.ndim != 2:
                raise DepthEvalError(f"{gt_name}, frame {i} ({names[i]}): expected an h×w depth map, got {gt.shape}")
            if cli.ext_disp_to_eval and not cli.allow_aspect_change:
                _check_aspect(disp.shape, gt.shape, i, names[i], cli.ext_disp_to_eval, gt_name)
            elif dataset is not None and not cli.allow_aspect_change:  # the frame the network saw, before resizing
                _check_aspect(dataset.source_size(i), gt.shape, i, names[i], dataset.frame_path(dataset.lines[i], 0),
                              gt_name, what="frame")
            if save_path is not None:
                if saved is None:
                    saved = _NpyWriter(save_path, (num_gt,) + disp.shape)
                saved.write(disp)
            show = cli.visualize_dir is not None and i % cli.visualize_every == 0
            if image is None and show and dataset is not None:
                image = dataset[i][("color", 0, 0)]
            result = evaluator.add(disp, gt, i, names[i], keep_maps=show)
            if show:
                montage = _visualize(cli.visualize_dir, i, result, image, protocol, alignment)
                if montage is not None:
                    montages[i] = montage
            count += 1
        if count != num_gt:
            raise DepthEvalError(f"{count} predictions for the {num_gt} GT frames of {gt_name}")
    except BaseException:
        if saved is not None:  # an earlier file at save_path stays as it was
            saved.discard()
        raise
    if saved is not None:
        saved.close()
        print(f"-> saved disparities ({num_gt} frames) to {save_path}")

    evaluation = evaluator.finish()
    missing = evaluation.frames_without_gt
    if missing:
        def listing(frames: List[FrameEvaluation], pixels: bool = False) -> str:
            return "; ".join(f"{f.index} ({f.name}{f', {f.num_valid} px' if pixels else ''})" for f in frames[:20]) \
                + (" ..." if len(frames) > 20 else "")

        none = [f for f in missing if f.status == "no_valid_gt"]
        few = [f for f in missing if f.status == "few_valid_gt"]
        parts = []
        if none:
            parts.append(f"{len(none)} of {num_gt} frames have no valid GT in ({protocol.min_depth}, "
                         f"{protocol.max_depth}) in {gt_name}: {listing(none)}")
        if few:
            parts.append(f"{len(few)} of {num_gt} frames have fewer than --min_valid_pixels "
                         f"{evaluator.min_valid_pixels} valid GT pixels in ({protocol.min_depth}, "
                         f"{protocol.max_depth}) in {gt_name}: {listing(few, True)}")
        message = "; ".join(parts)
        if cli.on_missing_gt == "error":
            raise DepthEvalError(message)
        print(f"WARNING: {message} (left out of the means, listed in the CSV)")
    summary = evaluation.summary()
    context = (f"{opts.dataset}, split {split_file}, range ({protocol.min_depth}, {protocol.max_depth}), "
               f"alignment {alignment}")
    print(f"-> {context}")
    print(format_depth_table(summary))
    if cli.output_json:
        evaluation.write_json(cli.output_json)
        evaluation.write_csv(_csv_path(cli.output_json))
        print(f"-> wrote {cli.output_json} and {_csv_path(cli.output_json)}")
    if cli.visualize_dir is not None:
        source = cli.load_weights_folder or cli.ext_disp_to_eval or f"baseline {cli.baseline}"
        md = write_visualization_summary(cli.visualize_dir, summary, montages, evaluation.frames,
                                         f"{source}: {context}.")
        print(f"-> pictures in {cli.visualize_dir}: open {md} first (metrics and the best / median / worst "
              f"frames); then NNNNN_montage.png per frame (input | depth | GT | Abs Rel), raw arrays in NNNNN_*.npy")
    return summary
