#!/usr/bin/env python
"""Export SCARED GT relative poses of pose-sequence split files: ``gt_poses_<name>.npz`` (key ``data``,
N×4×4 float32, translation in mm).

For the line with split frame f: T = P(f) · pinv(P(f−1)), P(k) = the "camera-pose" (world-to-camera) of
``frame_data{k:06d}.json`` (k 0-based = split frame k+1): the motion from split frame f to f+1, mapping
frame-f camera points into frame f+1 (docs/datasets.md; the published ``gt_poses_sequence{1,2}.npz``).
``--eval_split`` takes ``sequence1``, ``sequence2`` or a split file (several allowed). Default output:
``gt_poses_<name>.npz`` beside each split file (``name`` = the file name without ``test_files_``).

    python scripts/export_gt_pose.py --data_path /data/scared --eval_split sequence1 sequence2 --output_dir out/
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import new_parser, unify_booleans  # noqa: E402


def pose_split_name(split_file: str) -> str:
    base = os.path.splitext(os.path.basename(split_file))[0]
    return base[len("test_files_"):] if base.startswith("test_files_") else base


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = new_parser(__doc__)
    p.add_argument("--data_path", required=True, help="SCARED folder holding datasetN/keyframeM/data/frame_data")
    p.add_argument("--eval_split", nargs="+", default=["sequence1", "sequence2"],
                   help="pose split(s): sequence1, sequence2 or split files")
    p.add_argument("--layout", default="af", help="frame layout (decides where frame_data is looked for first)")
    p.add_argument("--output_dir", default=None, help="folder of the outputs (default: beside each split file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    args = unify_booleans(p).parse_args(argv)
    from endoufm.datasets.scared import SCAREDDataset, export_gt_poses  # after parsing (fast --help)
    from endoufm.datasets.splits import DatasetError, read_split_file, split_file_path

    for value in args.eval_split:  # a DatasetError is the one error line (endoufm.cli.run_cli)
        split_file = split_file_path(value, "test")
        if split_file is None:
            raise DatasetError("--eval_split all has no pose lines")
        lines = read_split_file(split_file)
        dataset = SCAREDDataset(args.data_path, lines, split_file, 32, 32, [0], False, layout=args.layout)
        folder = args.output_dir or os.path.dirname(split_file)
        target = os.path.join(folder, f"gt_poses_{pose_split_name(split_file)}.npz")
        if os.path.exists(target) and not args.overwrite:
            raise DatasetError(f"{target} exists (splits/endovis ships the published ones): give "
                               f"--output_dir, or --overwrite")
        out = export_gt_poses(dataset, target)
        print(f"-> {len(lines)} GT relative poses of {split_file} written to {out}")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
