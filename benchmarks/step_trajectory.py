#!/usr/bin/env python
"""The learning curve inside an epoch: evaluate every ``models/step_<S>`` of a run (``train.py
--snapshot_every_steps N``), depth and pose. A diagnostic, not a unit test (docs/training.md, "What the demo's
40 steps sample").

The demo trains two epochs (78 steps), so ``benchmarks/learning_check.py`` (one row per epoch) sees two points; this
sees one per snapshot::

    python train.py --config configs/tiny_standin.yaml --data_path D --split D/splits --eval_split D/splits \\
        --max_steps 80 --num_epochs 1000 --snapshot_every_steps 10 --log_dir runs --model_name curve
    python benchmarks/step_trajectory.py --run runs/curve --pose_split D/splits/test_files_sequence1.txt

(``benchmarks/train_with_true_poses.py`` takes the same ``--snapshot_every_steps``: the curve under the true
motion.) Per snapshot: the median-scaled AbsRel and δ<1.25 on the run's test split (``evaluate_depth.py``), and
with ``--pose_split``, ``evaluate_pose.py``'s ATE and median translation-direction cosine plus the **direction
spread** of the predicted translations, 1 − |mean of their unit vectors| over the split's pairs: 0 when the pose
net predicts one direction for every pair (it does not read the motion), about 1 when the directions are spread
out (the GT's own spread is printed beside it).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
from typing import Dict, List, Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json  # noqa: E402
from endoufm.options import EVAL_POSE_GROUPS, add_evaluate_pose_options, new_parser, parse_options  # noqa: E402
from endoufm.training.run_folder import RunFolder, step_folders  # noqa: E402


def direction_spread(relative_poses) -> float:
    """1 − |mean unit translation| of ``N×4×4`` relative poses (0: one direction for all; pairs with no
    translation are left out)."""
    import numpy as np

    t = np.asarray(relative_poses, dtype=np.float64)[:, :3, 3]
    norm = np.linalg.norm(t, axis=1)
    keep = norm > 0
    if not keep.any():
        return float("nan")
    return float(1.0 - np.linalg.norm((t[keep] / norm[keep, None]).mean(axis=0)))


def pose_row(folder: str, pose_split: str, gt_poses: Optional[str]) -> Dict[str, float]:
    """``evaluate_pose.py`` on one weights folder (in-process) plus the direction spread of its predictions."""
    from endoufm.evaluation.pose import load_relative_poses
    from endoufm.evaluation.run_pose import run_pose_evaluation

    with tempfile.TemporaryDirectory() as tmp:
        saved = os.path.join(tmp, "pred.npz")
        argv = ["--load_weights_folder", folder, "--eval_split", pose_split, "--save_pred_poses", saved,
                "--num_threads", "1"] + (["--gt_poses_file", gt_poses] if gt_poses else [])
        cli = parse_options(argv, groups=EVAL_POSE_GROUPS, extra=add_evaluate_pose_options)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):  # its bars
            metrics = run_pose_evaluation(cli)
        spread = direction_spread(load_relative_poses(saved))
    return {"ate_mean": metrics["ate_mean"], "direction_cosine_median": metrics["direction_cosine_median"],
            "direction_spread": spread}


def gt_spread(pose_split: str, gt_poses: Optional[str]) -> float:
    """The direction spread of the GT relative poses the pose split is scored against."""
    from endoufm.evaluation.pose import load_relative_poses
    from endoufm.evaluation.run_pose import resolve_pose_files

    return direction_spread(load_relative_poses(resolve_pose_files(pose_split, gt_poses)[1]))


def table(rows: Dict[str, Dict[str, float]], with_pose: bool) -> str:
    """Markdown: one row per snapshot."""
    heads = ["step", "AbsRel", "δ<1.25"] + (["ATE", "direction cosine", "direction spread"] if with_pose else [])
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for name, r in rows.items():
        cells = [name.replace("step_", ""), f"{r['abs_rel']:.3f}", f"{r['a1']:.3f}"]
        if with_pose:
            cells += [f"{r['ate_mean']:.3f}", f"{r['direction_cosine_median']:+.3f}", f"{r['direction_spread']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = new_parser(__doc__)
    p.add_argument("--run", required=True, help="a run folder trained with --snapshot_every_steps")
    p.add_argument("--data_path", default=None, help="depth: the dataset (default: the run's)")
    p.add_argument("--eval_split", default=None, help="depth: the split folder or file (default: the run's)")
    p.add_argument("--pose_split", default=None,
                   help="pose: evaluate_pose.py's --eval_split (e.g. DATA/splits/test_files_sequence1.txt); "
                        "none: depth only")
    p.add_argument("--gt_poses", default=None, help="pose: --gt_poses_file (default: found beside --pose_split)")
    p.add_argument("--output_json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    models = RunFolder(os.path.abspath(args.run)).models_dir
    names: List[str] = step_folders(models)
    if not names:
        raise SystemExit(f"step_trajectory: {models} holds no step_<S> folders (train with "
                         "--snapshot_every_steps N)")
    from benchmarks.learning_check import evaluate_folders  # loads torch: not at --help

    depth = evaluate_folders(models, args.data_path, args.eval_split, names)
    rows = {n: {"abs_rel": depth[n]["abs_rel"], "a1": depth[n]["a1"]} for n in names}
    summary: Dict = {"run": os.path.abspath(args.run), "steps": rows}
    if args.pose_split:
        for n in names:
            rows[n].update(pose_row(os.path.join(models, n), args.pose_split, args.gt_poses))
        summary["gt_direction_spread"] = gt_spread(args.pose_split, args.gt_poses)
    print(table(rows, bool(args.pose_split)))
    if args.pose_split:
        print(f"GT direction spread: {summary['gt_direction_spread']:.3f}")
    if args.output_json:
        write_json(args.output_json, summary)
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
