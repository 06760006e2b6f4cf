#!/usr/bin/env python
"""Export the depth GT of a test split to one ``gt_depths.npz`` (key ``data``, N×h×w float32 mm, 0 = invalid).

The maps are streamed into an uncompressed ``.npz`` one frame at a time (SCARED's 551 test frames are
551×1024×1280 float32 = 2.9 GB, never held in memory); ``endoufm.io.npz_stream.NpzStreamReader`` and
``np.load`` read it. Each frame is read as the dataset's ``get_depth`` reads it (SCARED: ``scene_points``
TIFF channel 0, left rows 0:1024, NaN → 0; Hamlyn: uint16 PNG mm; SERV-CT: uint16 / 256 mm, occlusions 0;
EndoNeRF: see docs/datasets.md). Default output: ``gt_depths.npz`` beside the split file.

    python scripts/export_gt_depth.py --data_path /data/scared --eval_split endovis
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import drop_option, parse_options  # noqa: E402


def _extra(p) -> None:
    drop_option(p, "--seed")  # exporting GT draws nothing at random
    g = p.add_argument_group("export")
    g.add_argument("--output", type=str, default=None,
                   help="output .npz (default: gt_depths.npz beside the split file)")
    g.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    g.add_argument("--quiet", action="store_true", help="no progress bar")


def main(argv: Optional[Sequence[str]] = None) -> int:
    opts = parse_options(argv, groups=("data",), description=__doc__, extra=_extra)
    from endoufm.datasets import DatasetError, build_dataset, export_gt_depths  # after parsing (fast --help)

    dataset = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=True)
    output = opts.output
    if output is None:
        if dataset.split_file.startswith("<"):
            raise DatasetError("the split has no file (--eval_split all): give --output")
        output = os.path.join(os.path.dirname(dataset.split_file), "gt_depths.npz")
    if os.path.exists(output) and not opts.overwrite:
        raise DatasetError(f"{output} exists: give --overwrite or another --output")
    path = export_gt_depths(dataset, output, progress=not opts.quiet)
    print(f"-> {len(dataset)} GT depth maps of {dataset.split_file} written to {path}")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
