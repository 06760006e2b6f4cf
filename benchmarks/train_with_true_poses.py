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

``--true_motion_form`` asks how exact the pose has to be: ``full`` (the default) is the true motion;
``no_rotation`` keeps its translation and drops its rotation; ``translation_fit`` replaces it with the motion
without rotation that moves the target frame's pixels (its true depth, ``scene_points`` of every training and
validation frame: ``scripts/make_synthetic.py --scene_points all``) closest to where the true motion moves them
(``benchmarks.common.motion.translation_fit``), the best a pose that reads no rotation can do. The fits are made
before training, and their mean pixel distance to the true motion is printed (docs/training.md, "What the pose
must get right").
"""

from __future__ import annotations

import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.motion import (  # noqa: E402
    MOTION_FORMS,
    frame_points,
    motion_in_form,
    pixel_motion_error,
    true_motion,
)
from endoufm.options import parse_options  # noqa: E402

MIRROR = (-1.0, 1.0, 1.0, 1.0)
"""A horizontal flip mirrors x: the flipped clip's motion is F·T·F with F = diag(MIRROR)."""


class WithTrueMotion:
    """A dataset whose samples also hold ``("true_pose", f)``: 4×4 float32, frame-0 camera → frame-f camera."""

    def __init__(self, dataset, data_path: str, scale: float, form: str = "full"):
        self.dataset, self.data_path, self.scale, self.form = dataset, data_path, scale, form
        self.offsets = [f for f in dataset.frame_ids if f != 0]
        self.motions: Dict = {}  # (folder, frame) → {f: 4×4 in the form, mm}
        self.fit_errors: List[float] = []  # mean pixel distance of each motion in the form to the true one
        self.no_motion_errors: List[float] = []  # … and of no motion

    def motion(self, folder: str, frame: int) -> Dict:
        """``{f: 4×4}`` of the line's frame in ``form``, translation ×``scale`` (computed once per frame)."""
        if (folder, frame) not in self.motions:
            import numpy as np

            true = true_motion(self.data_path, folder, frame, self.offsets)
            if self.form == "full":
                formed = true
            else:  # the frame's true points, read once for the fit and for its error
                points, K = frame_points(self.data_path, folder, frame)
                formed = {f: motion_in_form(T, self.form, points, K) for f, T in true.items()}
                self.fit_errors += [pixel_motion_error(formed[f], true[f], points, K) for f in true]
                self.no_motion_errors += [pixel_motion_error(np.eye(4), true[f], points, K) for f in true]
            self.motions[(folder, frame)] = formed
        out = {}
        for f, T in self.motions[(folder, frame)].items():
            T = T.copy()
            T[:3, 3] *= self.scale
            out[f] = T
        return out

    def prepare(self) -> None:
        """Every line's motion now, before training: a missing ``frame_data`` or ``scene_points`` file is one
        error line here, not a traceback in the first epoch."""
        for line in self.dataset.lines:
            try:
                self.motion(line.folder, line.frame)
            except FileNotFoundError as exc:
                raise SystemExit(f"train_with_true_poses: {exc} (--true_motion_form {self.form})") from None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Dict:
        import numpy as np
        import torch

        sample = self.dataset[index]
        line = self.dataset.lines[index]
        F = np.diag(MIRROR)
        for f, T in self.motion(line.folder, line.frame).items():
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
    form = "full"
    if "--true_motion_form" in argv:
        i = argv.index("--true_motion_form")
        form = argv[i + 1] if i + 1 < len(argv) else ""
        if form not in MOTION_FORMS:
            raise SystemExit(f"train_with_true_poses: --true_motion_form needs one of {', '.join(MOTION_FORMS)}")
        del argv[i:i + 2]
    opts = parse_options(argv, description=__doc__)
    from endoufm.datasets import build_dataset
    from endoufm.training import step
    from endoufm.training.trainer import Trainer

    data = os.path.abspath(opts.data_path)
    datasets = {"train": WithTrueMotion(build_dataset(opts, "train", is_train=True), data, scale, form),
                "val": WithTrueMotion(build_dataset(opts, "val", is_train=False), data, scale, form)}
    for ds in datasets.values():
        ds.prepare()
    if form != "full":
        import numpy as np

        errors = datasets["train"].fit_errors + datasets["val"].fit_errors
        none = datasets["train"].no_motion_errors + datasets["val"].no_motion_errors
        print(f"--true_motion_form {form}: {len(errors)} motions, mean pixel distance to the true motion "
              f"{np.mean(errors):.3f} px (median {np.median(errors):.3f}; no motion: {np.mean(none):.2f} px) at the "
              "depth maps' resolution", flush=True)
    step.predict_poses = true_poses
    Trainer(opts, datasets=datasets).train()
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
