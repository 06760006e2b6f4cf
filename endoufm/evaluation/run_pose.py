"""``evaluate_pose.py``: a pose network's (or a file's) relative poses against SCARED's GT pose sequences with
the protocol of ``evaluation.pose`` (docs/evaluation.md).

It owns the GT file a split names, running the pose
network on the split's frame pairs, and the outputs (printed table, JSON, saved poses, trajectory plot). The
checkpoint's options overlaid with the command line's come from ``evaluation.stored_options``.

The command's options are ``options.add_evaluate_pose_options``; ``evaluate_pose.py`` imports this module (and
so torch) only after its command line is parsed, so that ``--help`` stays fast.
"""

from __future__ import annotations

import os
from typing import Dict, Optional, Tuple

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..checkpoints import load_networks
from ..datasets import build_dataset
from ..datasets.splits import split_file_path
from ..geometry import transformation_from_parameters
from ..options import apply_num_threads, resolve_device
from .figures import plot_trajectories
from .pose import (
    POSE_UNITS,
    PoseEvalError,
    evaluate_relative_poses,
    format_pose_table,
    load_relative_poses,
    save_relative_poses,
)
from .stored_options import default_predictions_path, overlay_options

__all__ = ["resolve_pose_files", "predict_relative_poses", "run_pose_evaluation"]


def _split_name(split_file: str) -> str:
    base = os.path.splitext(os.path.basename(split_file))[0]
    return base[len("test_files_"):] if base.startswith("test_files_") else base


def resolve_pose_files(eval_split: Optional[str], gt_poses_file: Optional[str]
                       ) -> Tuple[Optional[str], str]:
    """(split file or None, GT pose file) from ``--eval_split`` (sequence1 | sequence2 | a split file) and
    ``--gt_poses_file``; the default GT file is ``gt_poses_<name>.npz`` beside ``test_files_<name>.txt``."""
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
    ``frame_ids [0, 1]``), without inversion (docs/evaluation.md) → ``N×4×4`` relative poses camera f → f+1."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    out = []
    iterator = tqdm(loader, desc="pose", unit="batch") if progress else loader
    with torch.no_grad():
        for inputs in iterator:
            a = inputs[("color", 0, 0)].to(device)
            b = inputs[("color", 1, 0)].to(device)
            axisangle, translation = pose_net(a, b)
            out.append(transformation_from_parameters(axisangle, translation, invert=False).cpu().double().numpy())
    return np.concatenate(out, axis=0)


def _model_poses(opts, split_file: Optional[str], gt_file: str, num_gt: int) -> np.ndarray:
    """The model path: the pose network of ``--load_weights_folder`` on the split's frame pairs (saved with
    ``--save_pred_poses``, by default inside the weights folder)."""
    if split_file is None:
        raise PoseEvalError("the model path needs --eval_split sequence1|sequence2|<split file> (the frames)")

    device = resolve_device(opts)
    apply_num_threads(opts)
    stored, nets = load_networks(opts.load_weights_folder, ("pose",), device=device)
    data_opts = overlay_options(opts, stored, frame_ids=[0, 1])
    if not data_opts.data_path:
        raise PoseEvalError("the model path needs the frames: give --data_path")
    # pose evaluation reads frames only: a pose split of any name needs no depth GT
    dataset = build_dataset(data_opts, "test", is_train=False, frame_ids=[0, 1], check_depth=False)
    if len(dataset) != num_gt:
        raise PoseEvalError(f"{split_file} has {len(dataset)} lines but {gt_file} holds {num_gt} poses")
    pred = predict_relative_poses(nets["pose"], dataset, device, opts.batch_size,
                                  getattr(data_opts, "num_workers", 0))
    if opts.save_pred_poses is not None:
        path = opts.save_pred_poses or default_predictions_path(
            opts.load_weights_folder, f"pred_poses_{_split_name(split_file)}.npz", beside_weights=False)
        print(f"-> saved predicted poses to {save_relative_poses(path, pred)}")
    return pred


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
        pred = _model_poses(opts, split_file, gt_file, gt.shape[0])
        pred_name = f"poses predicted by {opts.load_weights_folder}"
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
        plot_trajectories(result.gt_centres, result.pred_centres_aligned, opts.plot,
                          title=f"{os.path.basename(gt_file)}: trajectory RMSE {result.metrics.trajectory_rmse:.3f} "
                                f"{POSE_UNITS} (prediction Sim(3)-aligned)", units=POSE_UNITS)
        print(f"-> wrote {opts.plot}")
    return result.metrics.as_dict()
