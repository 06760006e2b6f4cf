#!/usr/bin/env python
"""``train.py`` with the camera's true motion in place of the pose network: a diagnostic, not a recipe.

Does the depth network learn when the pose is right? On a SCARED-layout dataset whose frames carry
``frame_data`` JSONs (the lit scene, ``../shared/data/scenes/lit_seed11``), every training and validation sample
gets the true transform to each source frame (``benchmarks.common.motion.true_motion``, mirrored for a flipped
sample), and the step's ``predict_poses`` returns it instead of the pose net's output. Everything else is
``train.py``: the same options, run folder, losses, schedule and ``weights_N``. The pose net is built and stays
untouched (no loss reaches it). docs/training.md, "The depth under the true motion", reports the runs::

    python benchmarks/train_with_true_poses.py --config configs/tiny_standin.yaml --data_path $S \\
        --split $S/splits --eval_split $S/splits --log_dir runs --model_name true_pose --max_steps 500 \\
        --num_epochs 100000 --save_frequency 1 --mask_dir MASKS
    python benchmarks/learning_check.py --eval_run runs/true_pose --data $S      # AbsRel of every epoch

The true translation is in the dataset's units (mm); ``--true_pose_scale`` multiplies it (the depth the
network must then predict scales with it; it has to fit in ``--min_depth`` … ``--max_depth``).
"""

from __future__ import annotations

import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.motion import true_motion  # noqa: E402
from endoufm.options import parse_options  # noqa: E402

MIRROR = (-1.0, 1.0, 1.0, 1.0)
"""A horizontal flip mirrors x: the flipped clip's motion is F·T·F with F = diag(MIRROR)."""


class WithTrueMotion:
    """A dataset whose samples also hold ``("true_pose", f)``: 4×4 float32, frame-0 camera → frame-f camera."""

    def __init__(self, dataset, data_path: str, scale: float):
        self.dataset, self.data_path, self.scale = dataset, data_path, scale
        self.offsets = [f for f in dataset.frame_ids if f != 0]

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Dict:
        import numpy as np
        import torch

        sample = self.dataset[index]
        line = self.dataset.lines[index]
        F = np.diag(MIRROR)
        for f, T in true_motion(self.data_path, line.folder, line.frame, self.offsets, self.scale).items():
            sample[("true_pose", f)] = torch.from_numpy(F @ T @ F if sample["do_flip"] else T).float()
        return sample


def true_poses(pose_net, inputs: Dict, frame_ids: List[int]) -> Dict:
    """``endoufm.training.step.predict_poses``'s replacement: the batch's true motion (the pose net unused)."""
    return {f: inputs[("true_pose", f)] for f in frame_ids[1:]}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    scale = 1.0
    if "--true_pose_scale" in argv:
        i = argv.index("--true_pose_scale")
        try:
            scale = float(argv[i + 1])
        except (IndexError, ValueError):
            scale = -1.0
        if not scale > 0:
            raise SystemExit("train_with_true_poses: --true_pose_scale needs a positive number (the factor on the "
                             "true translations)")
        del argv[i:i + 2]
    opts = parse_options(argv, description=__doc__)
    from endoufm.datasets import build_dataset
    from endoufm.training import step
    from endoufm.training.trainer import Trainer

    data = os.path.abspath(opts.data_path)
    datasets = {"train": WithTrueMotion(build_dataset(opts, "train", is_train=True), data, scale),
                "val": WithTrueMotion(build_dataset(opts, "val", is_train=False), data, scale)}
    step.predict_poses = true_poses
    Trainer(opts, datasets=datasets).train()
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
