#!/usr/bin/env python
"""SAM automatic masks → one lossless label map per frame, for every frame the chosen splits touch.

Runs segment-anything's ``SamAutomaticMaskGenerator`` (no prompts) on a MedSAM (``medsam_vit_b.pth``) or SAM
checkpoint (loaded strictly), flattens each frame's masks (larger masks first, smaller ones win where they
overlap; label 0 = no mask; labels 1..K) and writes ``<mask_dir>/<frame path relative to data_path>.png``
(16-bit; ``.npy`` above 65535 labels). Resumable: frames whose map exists and reads as a complete label map are
skipped (broken ones are made again). ``--degrade`` writes
degraded maps (random dilation/erosion + block noise, seeded per frame) for the robustness study, from SAM
or, with ``--source_mask_dir``, from maps made earlier.

    python scripts/generate_masks.py --data_path /data/scared --split endovis --checkpoint medsam_vit_b.pth
    python scripts/generate_masks.py --data_path /data/scared --degrade --source_mask_dir /data/scared/sam_masks \\
        --mask_dir /data/scared/sam_masks_degraded --seed 1
"""

from __future__ import annotations

import os
import sys
from typing import Any, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import MASK_GROUPS, OptionsError, parse_options, resolve_device  # noqa: E402


def _extra(p) -> None:
    g = p.add_argument_group("masks")
    g.add_argument("--splits", nargs="+", default=["train", "val"], choices=["train", "val", "test"],
                   help="splits whose frames (with --frame_ids neighbours) get label maps")
    g.add_argument("--method", type=str, default="sam", choices=["sam", "slic"],
                   help="'sam': SAM's automatic generator on --checkpoint (the paper); 'slic': scikit-image SLIC "
                        "superpixels, a stand-in when no SAM checkpoint is at hand (demo, tests)")
    g.add_argument("--slic_segments", type=int, default=64, help="--method slic: approximate number of regions")
    g.add_argument("--checkpoint", type=str, default=None, help="MedSAM / SAM checkpoint (.pth)")
    g.add_argument("--model_type", type=str, default="vit_b", help="segment-anything model type of the checkpoint")
    g.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="run SAM on frames resized to H×W (maps stored at that size); default: native size")
    g.add_argument("--points_per_side", type=int, default=32,
                   help="SAM automatic generator: prompt points per image side")
    g.add_argument("--points_per_batch", type=int, default=64, help="SAM: prompt points run together")
    g.add_argument("--pred_iou_thresh", type=float, default=0.88, help="SAM: keep masks above this predicted IoU")
    g.add_argument("--stability_score_thresh", type=float, default=0.95,
                   help="SAM: keep masks above this stability score")
    g.add_argument("--min_mask_region_area", type=int, default=0,
                   help="SAM: remove holes and islands smaller than this area (px; 0 = off)")
    g.add_argument("--degrade", action="store_true", help="write degraded maps (robustness study)")
    g.add_argument("--degrade_morph_prob", type=float, default=1.0, help="share of regions dilated or eroded")
    g.add_argument("--degrade_max_radius", type=int, default=5, help="largest dilation/erosion radius (px)")
    g.add_argument("--degrade_block_fraction", type=float, default=0.05, help="image share covered by noise blocks")
    g.add_argument("--degrade_block_size", type=int, default=16, help="side of a noise block (px)")
    g.add_argument("--source_mask_dir", type=str, default=None,
                   help="read existing maps from here instead of running SAM (with --degrade)")
    g.add_argument("--overwrite", action="store_true", help="recompute maps that exist")
    g.add_argument("--quiet", action="store_true", help="no progress bar")


def main(argv: Optional[Sequence[str]] = None, generator: Any = None) -> int:
    """``generator``: an object with ``generate(rgb)`` used instead of SAM (tests)."""
    opts = parse_options(argv, groups=MASK_GROUPS, description=__doc__, extra=_extra)
    # after parsing: --help does not load torch
    from endoufm.datasets import dataset_from_lines, split_lines
    from endoufm.masks import (
        SLICMaskGenerator,
        build_sam_generator,
        frames_of_lines,
        generate_label_maps,
        require_segment_anything,
    )

    # an OptionsError / DatasetError / MaskError is the one error line (endoufm.cli.run_cli)
    if opts.data_path is None:
        raise OptionsError("give --data_path")
    if opts.method == "sam" and opts.source_mask_dir is None and generator is None:
        require_segment_anything()  # before any long work: SAM is an optional extra
    mask_dir = opts.mask_dir or os.path.join(opts.data_path, "sam_masks")
    if opts.source_mask_dir and os.path.abspath(opts.source_mask_dir) == os.path.abspath(mask_dir):
        raise OptionsError("--source_mask_dir and --mask_dir must differ")
    frames = []
    for which in opts.splits:
        path, lines = split_lines(opts, which)
        ids = [0] if which == "test" else list(opts.frame_ids)
        ds = dataset_from_lines(opts, lines, path, False, frame_ids=ids)
        ds.check()
        frames += frames_of_lines(ds.frame_path, lines, ids)
    frames = list(dict.fromkeys(frames))
    if generator is None and opts.source_mask_dir is None and opts.method == "slic":
        generator = SLICMaskGenerator(n_segments=opts.slic_segments, seed=opts.seed)
    if generator is None and opts.source_mask_dir is None:
        if opts.checkpoint is None:
            raise OptionsError("give --checkpoint (MedSAM / SAM .pth) or --source_mask_dir")
        generator = build_sam_generator(
            opts.checkpoint, opts.model_type, str(resolve_device(opts)), points_per_side=opts.points_per_side,
            points_per_batch=opts.points_per_batch, pred_iou_thresh=opts.pred_iou_thresh,
            stability_score_thresh=opts.stability_score_thresh, min_mask_region_area=opts.min_mask_region_area)
    degrade = None
    if opts.degrade:
        degrade = {"morph_prob": opts.degrade_morph_prob, "max_radius": opts.degrade_max_radius,
                   "block_fraction": opts.degrade_block_fraction, "block_size": opts.degrade_block_size}
    print(f"{len(frames)} frames of split(s) {', '.join(opts.splits)} -> {mask_dir}", flush=True)
    counts = generate_label_maps(frames, opts.data_path, mask_dir, generator,
                                 size=tuple(opts.size) if opts.size else None, degrade=degrade,
                                 seed=opts.seed, source_mask_dir=opts.source_mask_dir,
                                 overwrite=opts.overwrite, progress=not opts.quiet)
    redone = f" (of them {counts['redone']} broken maps redone)" if counts.get("redone") else ""
    print(f"-> {counts['written']} maps written{redone}, {counts['skipped']} already there; largest label "
          f"{counts['max_label']}")
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
