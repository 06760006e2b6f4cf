"""Pose evaluation on SCARED's pose sequences (REFERENCE §7, §8).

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


# --------------------------------------------------------------------------------------------------
# command line (evaluate_pose.py)
# --------------------------------------------------------------------------------------------------


# data options that, left unset on the command line, take the checkpoint's stored value
_POSE_DATA_KEYS = ("eval_split", "data_path", "dataset", "layout", "img_ext", "height", "width", "num_workers",
                   "hamlyn_crop", "hamlyn_intrinsics", "endonerf_depth_scaling", "endonerf_mask_tools")


def add_evaluate_pose_options(parser) -> None:
    """The options of ``evaluate_pose.py`` beyond the general and data groups (``parse_options(extra=...)``).

    Data options left unset (``--data_path``, ``--dataset``, ``--layout``, ``--img_ext``, ``--height``,
    ``--width``, ``--num_workers``) take the checkpoint's stored values.
    """
    parser.set_defaults(**{k: None for k in _POSE_DATA_KEYS})
    g = parser.add_argument_group("evaluate_pose")
    g.add_argument("--load_weights_folder", type=str, default=None,
                   help="weights_N folder with opts.json and pose.pth (the model path)")
    g.add_argument("--gt_poses_file", type=str, default=None,
                   help="GT relative poses (.npz, key 'data', N×4×4); default: gt_poses_<name>.npz beside the "
                        "split file test_files_<name>.txt (the shipped splits/endovis/gt_poses_sequence{1,2}.npz)")
    g.add_argument("--pred_poses_file", type=str, default=None,
                   help="evaluate saved relative poses (.npz key 'data' or .npy, N×4×4, same convention as the "
                        "GT: camera f → camera f+1) without a model")
    g.add_argument("--save_pred_poses", type=str, nargs="?", const="", default=None, metavar="FILE",
                   help="save the predicted relative poses (.npz, key 'data'); without a value: "
                        "<load_weights_folder>/pred_poses_<split>.npz")
    g.add_argument("--output_json", type=str, default=None, help="write the summary JSON here")
    g.add_argument("--plot", type=str, default=None, metavar="FILE.png",
                   help="draw the Sim(3)-aligned predicted and GT trajectories")
    g.add_argument("--track_length", type=int, default=5, help="poses per ATE snippet (SfMLearner: 5)")
    g.add_argument("--batch_size", type=int, default=8, help="frame pairs per forward pass (model path)")


def _split_name(split_file: str) -> str:
    base = os.path.splitext(os.path.basename(split_file))[0]
    return base[len("test_files_"):] if base.startswith("test_files_") else base


def resolve_pose_files(eval_split: Optional[str], gt_poses_file: Optional[str]
                       ) -> Tuple[Optional[str], str]:
    """(split file or None, GT pose file) from ``--eval_split`` (sequence1 | sequence2 | a split file) and
    ``--gt_poses_file``; the default GT file is ``gt_poses_<name>.npz`` beside ``test_files_<name>.txt``."""
    from ..datasets.splits import split_file_path

    split_file = split_file_path(eval_split, "test") if eval_split else None
    if gt_poses_file:
        return split_file, gt_poses_file
    if split_file is None:
        raise PoseEvalError("no GT poses: give --eval_split sequence1|sequence2|<split file> or --gt_poses_file")
    candidate = os.path.join(os.path.dirname(split_file), f"gt_poses_{_split_name(split_file)}.npz")
    if not os.path.isfile(candidate):
        raise PoseEvalError(f"--eval_split {eval_split}: no GT pose file {candidate} beside the split file "
                            f"{split_file}; give --gt_poses_file")
    return split_file, candidate


def predict_relative_poses(pose_net, dataset, device, batch_size: int = 8, num_workers: int = 0,
                           progress: bool = True) -> np.ndarray:
    """Run ``pose_net`` on ``[I_f, I_{f+1}]`` for every sample (frames 0 and 1 of a dataset built with
    ``frame_ids [0, 1]``), without inversion (REFERENCE §8) → ``N×4×4`` relative poses camera f → f+1."""
    import torch
    from torch.utils.data import DataLoader

    from ..geometry import transformation_from_parameters

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    out = []
    iterator = loader
    if progress:
        from tqdm import tqdm

        iterator = tqdm(loader, desc="pose", unit="batch")
    with torch.no_grad():
        for inputs in iterator:
            a = inputs[("color", 0, 0)].to(device)
            b = inputs[("color", 1, 0)].to(device)
            axisangle, translation = pose_net(a, b)
            out.append(transformation_from_parameters(axisangle, translation, invert=False).cpu().double().numpy())
    return np.concatenate(out, axis=0)


def _model_dataset_options(cli, stored):
    """The checkpoint's options with the data options given on the command line, for pose pairs."""
    import copy

    opts = copy.copy(stored)
    for key in _POSE_DATA_KEYS:
        if key == "eval_split":
            continue
        value = getattr(cli, key, None)
        if value is not None:
            setattr(opts, key, value)
    opts.eval_split = cli.eval_split
    opts.frame_ids = [0, 1]
    opts.lambda_mes = 0.0  # no SAM masks needed for evaluation
    if not opts.data_path:
        raise PoseEvalError("the model path needs the frames: give --data_path")
    return opts


def run_pose_evaluation(opts) -> Dict[str, Optional[float]]:
    """``evaluate_pose.py``: model or ``--pred_poses_file`` → printed table, JSON, optional saved poses/plot."""
    if (opts.pred_poses_file is None) == (opts.load_weights_folder is None):
        raise PoseEvalError("give exactly one of --load_weights_folder (run the pose network) or "
                            "--pred_poses_file (evaluate saved poses)")
    if opts.save_pred_poses is not None and opts.pred_poses_file is not None:
        raise PoseEvalError("--save_pred_poses needs the model path (--load_weights_folder)")
    split_file, gt_file = resolve_pose_files(opts.eval_split, opts.gt_poses_file)
    gt = load_relative_poses(gt_file)
    if opts.pred_poses_file is not None:
        pred = load_relative_poses(opts.pred_poses_file)
        pred_name = opts.pred_poses_file
    else:
        if split_file is None:
            raise PoseEvalError("the model path needs --eval_split sequence1|sequence2|<split file> (the frames)")
        from ..checkpoints import load_networks
        from ..datasets import build_dataset
        from ..options import apply_num_threads, resolve_device

        device = resolve_device(opts)
        apply_num_threads(opts)
        stored, nets = load_networks(opts.load_weights_folder, ("pose",), device=device)
        data_opts = _model_dataset_options(opts, stored)
        dataset = build_dataset(data_opts, "test", is_train=False, frame_ids=[0, 1])
        if len(dataset) != gt.shape[0]:
            raise PoseEvalError(f"{split_file} has {len(dataset)} lines but {gt_file} holds {gt.shape[0]} poses")
        pred = predict_relative_poses(nets["pose"], dataset, device, opts.batch_size,
                                      getattr(data_opts, "num_workers", 0))
        pred_name = f"poses predicted by {opts.load_weights_folder}"
        if opts.save_pred_poses is not None:
            path = opts.save_pred_poses or os.path.join(opts.load_weights_folder,
                                                        f"pred_poses_{_split_name(split_file)}.npz")
            print(f"-> saved predicted poses to {save_relative_poses(path, pred)}")
    result = evaluate_relative_poses(gt, pred, opts.track_length, gt_name=gt_file, pred_name=pred_name)
    print(f"-> {pred_name} vs {gt_file}")
    print(format_pose_table(result.metrics, opts.track_length))
    if result.metrics.direction_cosine_median < 0:
        print("   WARNING: the predicted translations point against the GT ones (median cosine < 0): "
              "the predictions probably use the inverse convention (camera f+1 → f)")
    if opts.output_json:
        result.write_json(opts.output_json)
        print(f"-> wrote {opts.output_json}")
    if opts.plot:
        from ..viz import plot_trajectories

        plot_trajectories(result.gt_centres, result.pred_centres_aligned, opts.plot,
                          title=f"{os.path.basename(gt_file)}: trajectory RMSE {result.metrics.trajectory_rmse:.3f} "
                                f"{POSE_UNITS} (prediction Sim(3)-aligned)", units=POSE_UNITS)
        print(f"-> wrote {opts.plot}")
    return result.metrics.as_dict()
