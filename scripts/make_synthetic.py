#!/usr/bin/env python
"""Render the synthetic SCARED-layout dataset (demo and tests): frames, scene_points, frame_data, splits, GT.

    python scripts/make_synthetic.py --out demo_data --num_sequences 4 --frames 100 --seed 0

then train on it with ``--data_path demo_data --split demo_data/splits --eval_split demo_data/splits``
(evaluation finds ``gt_depths.npz`` / ``gt_poses_sequence1.npz`` beside the split files; pose evaluation
with ``--eval_split demo_data/splits/test_files_sequence1.txt``). See endoufm/datasets/synthetic.py.
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import new_parser, unify_booleans  # noqa: E402


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = new_parser(__doc__)
    p.add_argument("--out", required=True, help="output folder (becomes --data_path)")
    p.add_argument("--num_sequences", type=int, default=4, help="sequences; the last one is the test sequence")
    p.add_argument("--frames", type=int, default=100, help="frames per sequence")
    p.add_argument("--seed", type=int, default=0, help="everything is deterministic from this seed")
    p.add_argument("--height", type=int, default=256, help="frame height (px)")
    p.add_argument("--width", type=int, default=320, help="frame width (px)")
    p.add_argument("--test_stride", type=int, default=2, help="test lines every N-th frame of the test sequence")
    p.add_argument("--scene_points", choices=["test", "all"], default="test",
                   help="write scene_points TIFFs for the test frames only or for every frame")
    p.add_argument("--lighting", choices=["endoscope", "uniform"], default="endoscope",
                   help="endoscope: a point light at the camera with inverse-square falloff and specular "
                        "highlights; uniform: Lambertian shading without falloff or highlights")
    p.add_argument("--no_export", action="store_true", help="skip gt_depths.npz / gt_poses_sequence1.npz")
    args = unify_booleans(p).parse_args(argv)
    if args.num_sequences < 1 or args.frames < 4:
        p.error("need --num_sequences >= 1 and --frames >= 4")
    from endoufm.datasets.synthetic import make_synthetic_dataset  # after parsing (fast --help)

    print(f"rendering {args.num_sequences}×{args.frames} frames of {args.width}×{args.height} into {args.out}",
          flush=True)
    result = make_synthetic_dataset(args.out, args.num_sequences, args.frames, height=args.height,
                                    width=args.width, seed=args.seed, test_stride=args.test_stride,
                                    export_gt=not args.no_export, scene_points=args.scene_points,
                                    progress=True, lighting=args.lighting)
    lines = ", ".join(f"{k} {v}" for k, v in result["lines"].items())
    print(f"-> {result['num_frames']} frames in {result['seconds']:.1f} s; split {result['split_dir']} ({lines})")
    if result["gt_depths"]:
        print(f"-> GT: {result['gt_depths']}, {result['gt_poses_sequence1']}")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
