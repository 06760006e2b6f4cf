"""The pose evaluation protocol on SCARED's pose sequences (paper §IV-A and §IV-E; docs/evaluation.md): the
snippets, ATE, RE, the Sim(3) alignment and the metrics. ``evaluation.run_pose`` is the command around it.

Convention of the relative poses (GT and predictions alike): ``T_f`` (4×4, translation in the GT's units, mm)
maps camera-``f`` points into camera ``f+1`` (AF-SfMLearner / EndoDAC; a monodepth2 pose net on
``[I_f, I_{f+1}]`` without inversion produces it).

- 5-frame-snippet ATE (SfMLearner's formula, as AF / EndoDAC compute it): for every ``i = 0 … N−2`` the
  transforms ``T_i … T_{i+3}`` (fewer at the end) are accumulated from the identity by right-multiplication
  (``C_0 = I, C_{k+1} = C_k · T_{i+k}``); the positions ``C_k[:3, 3]`` of the prediction are aligned to the GT
  by the first position, scaled by ``s = Σ g·p / Σ p²`` and ``ate = sqrt(Σ ‖s·p − g‖²) / n`` with ``n`` the
  number of poses of the snippet (RMSE/√n, not the RMSE). Mean and std over the snippets.
- RE: the mean over the snippet's poses of the rotation angle of ``R_gt · R_predᵀ`` (radians).
- Whole-trajectory error: camera centres in the first camera's frame (``W_0 = I, W_{k+1} = W_k · inv(T_k)``) for GT and prediction, a Umeyama similarity (rotation, translation, scale)
  aligning the predicted centres to the GT ones, then the RMSE of the aligned centres (GT units).
- Direction: the cosine between predicted and GT translations of every relative pose, its median. The
  snippet ATE fits a scale that may be negative, so it cannot see an inverted convention; this cosine does.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from ..errors import EndoUFMError
from ..io.atomic import atomic_write

__all__ = [
    "POSE_SUMMARY_KEYS",
    "PoseEvalError",
    "load_relative_poses",
    "save_relative_poses",
    "accumulate_snippet",
    "snippet_ate",
    "rotation_angle",
    "snippet_re",
    "camera_centres",
    "umeyama_alignment",
    "direction_cosines",
    "PoseMetrics",
    "PoseEvaluation",
    "evaluate_relative_poses",
    "format_pose_table",
    "POSE_UNITS",
]

POSE_SUMMARY_KEYS = ("ate_mean", "ate_std", "re_mean", "re_std", "num_snippets", "direction_cosine_median",
                     "trajectory_rmse")


class PoseEvalError(EndoUFMError, ValueError):
    """Pose files or arrays are not what the evaluation expects (the message names the file)."""


def _check_poses(poses: np.ndarray, where: str) -> np.ndarray:
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise PoseEvalError(f"{where}: expected relative poses N×4×4, got shape {poses.shape}")
    if poses.shape[0] == 0:
        raise PoseEvalError(f"{where}: holds no pose")
    if not np.all(np.isfinite(poses)):
        bad = int(np.nonzero(~np.isfinite(poses).all(axis=(1, 2)))[0][0])
        raise PoseEvalError(f"{where}: pose {bad} has non-finite values")
    return poses.astype(np.float64)


def load_relative_poses(path: str, key: str = "data") -> np.ndarray:
    """``N×4×4`` float64 relative poses from ``path`` (.npz with ``key``, or .npy)."""
    if not os.path.isfile(path):
        raise PoseEvalError(f"pose file not found: {path}")
    if path.endswith(".npy"):
        arr = np.load(path)
    else:
        with np.load(path) as data:
            if key not in data.files:
                raise PoseEvalError(f"{path}: no array {key!r} (arrays: {data.files})")
            arr = data[key]
    return _check_poses(arr, path)


def save_relative_poses(path: str, poses: np.ndarray) -> str:
    """Write ``N×4×4`` poses as ``.npz`` under the key ``data`` (the GT files' format)."""
    poses = _check_poses(poses, "save_relative_poses")
    path = path if path.endswith(".npz") else path + ".npz"
    with atomic_write(path) as tmp:
        np.savez(tmp, data=poses.astype(np.float32))
    return path


def accumulate_snippet(relative: np.ndarray) -> np.ndarray:
    """``K×4×4`` relative transforms → ``(K+1)×4×4``: ``C_0 = I``, ``C_{k+1} = C_k · T_k`` (SfMLearner's dump)."""
    out = [np.eye(4)]
    for T in relative:
        out.append(out[-1] @ T)
    return np.stack(out)


def snippet_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """SfMLearner's ATE of one snippet: first-position alignment, LS scale, ``sqrt(Σ‖s·p − g‖²) / n``."""
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    pred = pred_xyz + (gt_xyz[0] - pred_xyz[0])[None, :]
    denom = float(np.sum(pred ** 2))
    scale = float(np.sum(gt_xyz * pred) / denom) if denom > 0 else 0.0
    return float(np.sqrt(np.sum((pred * scale - gt_xyz) ** 2)) / gt_xyz.shape[0])


def rotation_angle(R: np.ndarray) -> float:
    """Angle (radians, 0 … π) of a rotation matrix, ``atan2(‖skew‖, tr − 1)`` (SfMLearner; stable near 0)."""
    s = np.linalg.norm([R[0, 1] - R[1, 0], R[1, 2] - R[2, 1], R[0, 2] - R[2, 0]])
    c = np.trace(R) - 1.0
    return float(np.arctan2(s, c))


def snippet_re(gt_rot: np.ndarray, pred_rot: np.ndarray) -> float:
    """Mean over the snippet's poses of the angle of ``R_gt · R_predᵀ`` (radians)."""
    return float(np.mean([rotation_angle(g @ p.T) for g, p in zip(gt_rot, pred_rot)]))


def camera_centres(relative: np.ndarray) -> np.ndarray:
    """Camera centres ``(N+1)×3`` in the first camera's frame from ``N`` transforms camera f → camera f+1.

    ``W_0 = I``, ``W_{k+1} = W_k · T_k⁻¹`` (camera-to-first-camera); the centre of camera k is ``W_k[:3, 3]``.
    """
    W = np.eye(4)
    centres = [W[:3, 3].copy()]
    for T in relative:
        W = W @ np.linalg.inv(T)
        centres.append(W[:3, 3].copy())
    return np.stack(centres)


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True
                      ) -> Tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R, t)`` minimising ``Σ‖s·R·src_i + t − dst_i‖²`` (Umeyama 1991). ``src``, ``dst``: N×3."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise PoseEvalError(f"umeyama_alignment: expected two N×3 arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(np.mean(np.sum(xs ** 2, axis=1)))
    cov = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - scale * R @ mu_s
    return scale, R, t


def direction_cosines(gt: np.ndarray, pred: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Cosine between GT and predicted translations of every relative pose (NaN where one is zero)."""
    g = np.asarray(gt, dtype=np.float64)[:, :3, 3]
    p = np.asarray(pred, dtype=np.float64)[:, :3, 3]
    ng, npred = np.linalg.norm(g, axis=1), np.linalg.norm(p, axis=1)
    cos = np.sum(g * p, axis=1) / np.maximum(ng * npred, eps)
    cos[(ng < eps) | (npred < eps)] = np.nan
    return cos


@dataclass(frozen=True)
class PoseMetrics:
    ate_mean: float
    ate_std: float
    re_mean: float
    re_std: float
    num_snippets: int
    direction_cosine_median: float
    trajectory_rmse: float

    def as_dict(self) -> Dict[str, Optional[float]]:
        out: Dict[str, Optional[float]] = {}
        for k in POSE_SUMMARY_KEYS:
            v = getattr(self, k)
            out[k] = int(v) if k == "num_snippets" else (float(v) if math.isfinite(v) else None)
        return out


@dataclass
class PoseEvaluation:
    metrics: PoseMetrics
    ates: np.ndarray            # per snippet
    res: np.ndarray             # per snippet (radians)
    cosines: np.ndarray         # per relative pose
    gt_centres: np.ndarray      # (N+1)×3
    pred_centres_aligned: np.ndarray  # (N+1)×3, after the similarity alignment
    alignment: Tuple[float, np.ndarray, np.ndarray]

    def write_json(self, path: str) -> None:
        metrics = self.metrics.as_dict()
        bad = [k for k in ("ate_mean", "ate_std", "re_mean", "re_std") if metrics.get(k) is None]
        if bad:
            raise PoseEvalError(f"refusing to write {path}: non-finite metrics {bad} (non-finite poses?)")
        with atomic_write(path) as tmp, open(tmp, "w") as f:
            json.dump(metrics, f, indent=2)
            f.write("\n")


def evaluate_relative_poses(gt: np.ndarray, pred: np.ndarray, track_length: int = 5,
                            gt_name: str = "GT poses", pred_name: str = "predicted poses") -> PoseEvaluation:
    """Every figure of the module docstring for ``N×4×4`` GT and predicted relative poses (same convention)."""
    gt = _check_poses(gt, gt_name)
    pred = _check_poses(pred, pred_name)
    if gt.shape[0] != pred.shape[0]:
        raise PoseEvalError(f"{pred_name} holds {pred.shape[0]} poses but {gt_name} holds {gt.shape[0]}: "
                            "they must be the relative poses of the same split lines, in order")
    if track_length < 2:
        raise PoseEvalError(f"track_length must be at least 2 poses, got {track_length}")
    n = gt.shape[0]
    if n < 2:
        raise PoseEvalError(f"{gt_name}: at least 2 relative poses are needed for snippets, got {n}")
    ates, res = [], []
    for i in range(n - 1):
        g = accumulate_snippet(gt[i:i + track_length - 1])
        p = accumulate_snippet(pred[i:i + track_length - 1])
        ates.append(snippet_ate(g[:, :3, 3], p[:, :3, 3]))
        res.append(snippet_re(g[:, :3, :3], p[:, :3, :3]))
    ates_a, res_a = np.array(ates), np.array(res)
    cos = direction_cosines(gt, pred)
    gt_c, pred_c = camera_centres(gt), camera_centres(pred)
    s, R, t = umeyama_alignment(pred_c, gt_c)
    aligned = (s * (R @ pred_c.T)).T + t
    traj_rmse = float(np.sqrt(np.mean(np.sum((aligned - gt_c) ** 2, axis=1))))
    finite_cos = cos[np.isfinite(cos)]
    metrics = PoseMetrics(
        ate_mean=float(ates_a.mean()), ate_std=float(ates_a.std()),
        re_mean=float(res_a.mean()), re_std=float(res_a.std()),
        num_snippets=int(ates_a.size),
        direction_cosine_median=float(np.median(finite_cos)) if finite_cos.size else float("nan"),
        trajectory_rmse=traj_rmse)
    return PoseEvaluation(metrics, ates_a, res_a, cos, gt_c, aligned, (s, R, t))


POSE_UNITS = "mm"
"""Units of the GT translations and so of ATE and the trajectory RMSE (SCARED's poses and the exported
``gt_poses_*.npz`` are in mm; the prediction is scaled to the GT before either is measured)."""


def format_pose_table(metrics: PoseMetrics, track_length: int = 5, units: str = POSE_UNITS) -> str:
    """The printed pose results, each with its unit: ATE and trajectory RMSE in ``units`` (the GT's), RE in
    radians (and degrees), the direction cosine unitless."""
    return "\n".join([
        f"   ATE ({track_length}-frame snippets): {metrics.ate_mean:.4f} ± {metrics.ate_std:.4f} {units}   "
        f"({metrics.num_snippets} snippets)",
        f"   RE:                     {metrics.re_mean:.4f} ± {metrics.re_std:.4f} rad "
        f"({math.degrees(metrics.re_mean):.3f}° ± {math.degrees(metrics.re_std):.3f}°)",
        f"   trajectory RMSE (Sim(3)-aligned): {metrics.trajectory_rmse:.4f} {units}",
        f"   median translation-direction cosine: {metrics.direction_cosine_median:.4f} (unitless, 1 = same "
        "direction)",
    ])
