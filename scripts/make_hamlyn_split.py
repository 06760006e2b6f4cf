#!/usr/bin/env python
"""Write a leave-sequences-out Hamlyn split from a rectified-release folder and print its counts.

No published split matches the paper's 12,796 / 2,076 / 2,319 frames (the authors' splits/hamlyn is not
released), so this one is ours: whole sequences go to test and val (no frame of a test sequence is seen in
training). Defaults: test = sequences 1, 4, 11, 17, 26 (one per intrinsics group: 1,6,8,9 / 4,5 / 11,12 /
14–24 / 25–27), val = 8, 20; every other sequence found trains. Train/val lines need frames i−1 and i+1
(``--frame_ids``); test lines need a depth01 PNG. Lines: ``rectifiedXX<TAB>i<TAB>l``.

    python scripts/make_hamlyn_split.py --data_path /data/hamlyn_rectified --out splits/hamlyn
"""

from __future__ import annotations

import os
import re
import sys
from typing import Dict, List, Optional, Sequence, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import new_parser, unify_booleans  # noqa: E402

# the repository's splits/ folder (endoufm.datasets.splits.SPLITS_ROOT, without importing the datasets here)
SPLITS_ROOT = os.path.join(ROOT, "splits")

_FRAME = re.compile(r"^(\d+)\.(jpg|png)$")


def sequence_frames(data_path: str, folder: str) -> Tuple[List[int], set]:
    from endoufm.datasets.hamlyn import sequence_root

    root = sequence_root(data_path, folder)
    frames = sorted(int(m.group(1)) for m in map(_FRAME.match, os.listdir(os.path.join(root, "image01"))) if m)
    depth_dir = os.path.join(root, "depth01")
    depths = set()
    if os.path.isdir(depth_dir):
        depths = {int(m.group(1)) for m in map(_FRAME.match, os.listdir(depth_dir)) if m and m.group(2) == "png"}
    return frames, depths


def make_split(data_path: str, test: Sequence[int], val: Sequence[int], exclude: Sequence[int] = (),
               frame_ids: Sequence[int] = (0, -1, 1), step: int = 1, test_step: int = 1
               ) -> Dict[str, List[Tuple[str, int, str]]]:
    from endoufm.datasets.hamlyn import find_sequences, sequence_number
    from endoufm.datasets.splits import DatasetError

    sequences = find_sequences(data_path)
    if not sequences:
        raise DatasetError(f"no Hamlyn sequences (rectifiedXX/image01) under {data_path}")
    out: Dict[str, List[Tuple[str, int, str]]] = {"train": [], "val": [], "test": []}
    lo, hi = min(frame_ids), max(frame_ids)
    for folder in sequences:
        num = sequence_number(folder)
        if num in exclude:
            continue
        role = "test" if num in test else "val" if num in val else "train"
        frames, depths = sequence_frames(data_path, folder)
        present = set(frames)
        if role == "test":
            chosen = [f for f in frames if f in depths][::max(1, test_step)]
        else:
            chosen = [f for f in frames if all(f + o in present for o in range(lo, hi + 1))][::max(1, step)]
        out[role] += [(folder, f, "l") for f in chosen]
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = new_parser(__doc__)
    p.add_argument("--data_path", required=True, help="Hamlyn rectified folder (rectifiedXX/...)")
    p.add_argument("--out", default=os.path.join(SPLITS_ROOT, "hamlyn"),
                   help="output folder of train_files.txt, val_files.txt, test_files.txt")
    p.add_argument("--test_sequences", type=int, nargs="+", default=[1, 4, 11, 17, 26],
                   help="sequence numbers whose frames with depth01 GT form the test split")
    p.add_argument("--val_sequences", type=int, nargs="*", default=[8, 20],
                   help="sequence numbers of the val split (none: an empty list)")
    p.add_argument("--exclude", type=int, nargs="*", default=[], help="sequences to leave out entirely")
    p.add_argument("--frame_ids", type=int, nargs="+", default=[0, -1, 1],
                   help="neighbours every train/val line needs")
    p.add_argument("--step", type=int, default=1, help="keep every N-th train/val frame")
    p.add_argument("--test_step", type=int, default=1, help="keep every N-th test frame")
    p.add_argument("--overwrite", action="store_true", help="replace existing split files")
    args = unify_booleans(p).parse_args(argv)
    from endoufm.datasets.hamlyn import find_sequences  # after parsing (fast --help)
    from endoufm.datasets.splits import DatasetError, write_split_file

    overlap = set(args.test_sequences) & set(args.val_sequences)
    if overlap:
        p.error(f"sequences {sorted(overlap)} are both test and val")
    # a DatasetError is the one error line (endoufm.cli.run_cli)
    split = make_split(args.data_path, args.test_sequences, args.val_sequences, args.exclude,
                       args.frame_ids, args.step, args.test_step)
    targets = {k: os.path.join(args.out, f"{k}_files.txt") for k in split}
    existing = [t for t in targets.values() if os.path.exists(t)]
    if existing and not args.overwrite:
        raise DatasetError(f"{', '.join(existing)} exist: give --overwrite")
    for name, lines in split.items():
        if not lines:
            raise DatasetError(f"the {name} split is empty (sequences found: "
                               f"{', '.join(find_sequences(args.data_path))})")
    for name, lines in split.items():
        write_split_file(targets[name], lines)
        per_seq: Dict[str, int] = {}
        for folder, _, _ in lines:
            per_seq[folder] = per_seq.get(folder, 0) + 1
        detail = ", ".join(f"{k} {v}" for k, v in per_seq.items())
        print(f"{name}: {len(lines)} frames from {len(per_seq)} sequences ({detail}) -> {targets[name]}")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
