#!/usr/bin/env python
"""Does a Depth Anything checkpoint read the image? Its zero-shot disparity on the test frames and on inputs
with the content taken out.

The relative disparity of ``evaluate_depth.py --baseline depth_anything`` (the checkpoint's own head, Depth
Anything's preprocessing at ``--baseline_size``) is computed for each test frame of a dataset with depth GT and
for five variants of it:

- ``frames``: the frame as it is; ``mirrored`` / ``upside_down``: flipped left–right / top–bottom (the GT
  alike);
- ``mean_colour``: every pixel the frame's mean colour (no content, the frame's colour kept);
- ``grey``: every pixel 0.5 (nothing of the frame);
- ``shuffled_blocks``: the frame's 8×8-pixel blocks in a random order (its colours and textures, not its
  layout).

Every output is compared in the frame's orientation (the flipped views' outputs flipped back). Per input it
reports the mean over frames of ``corr_gt`` (Pearson's correlation of the disparity with the true
one, 1/depth, on valid GT pixels; the three views of the frame only), ``corr_frames`` (with the disparity of the
untouched frame, pixel by pixel: ~1 means the output does not depend on what the variant removed) and the fit
of a plane a + b·x + c·y to the disparity (``x_slope``, ``y_slope``: b and c in units of the disparity's
standard deviation, x and y in [-1, 1] left→right and top→bottom; ``plane_r2``: the share of the disparity's
variance the plane explains). A network that reads depth from the image keeps ``corr_gt`` and ``corr_frames`` near 1 in
the flipped views and loses its relief on ``mean_colour`` and ``grey``; one that outputs a fixed plane gives the
same plane on every input, so ``corr_frames`` is ~1 on the content-free ones and its sign flips with the view
(docs/standin.md, "What the stand-ins output")::

    python benchmarks/content_probe.py --depth_anything_ckpt pretrained/standin_depth_anything_vit_standin.pth \\
        --data ../shared/data/scenes/lit_seed11

Light (seconds on 2 CPU cores), a benchmark of a checkpoint, not a test.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.weights import data_and_splits  # noqa: E402
from endoufm.io.atomic import write_json  # noqa: E402

BLOCK = 8
"""Side in pixels of the blocks ``shuffled_blocks`` permutes."""


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--depth_anything_ckpt", required=True, help="official-layout Depth Anything checkpoint")
    p.add_argument("--depth_encoder", default="standin", help="its ViT preset (vits, vitb, vitl, standin, ...)")
    p.add_argument("--depth_anything_version", default="v1", choices=["v1", "v2"])
    p.add_argument("--baseline_size", type=int, default=112, help="Depth Anything preprocessing's shorter side")
    p.add_argument("--data", required=True, help="dataset root (the test frames)")
    p.add_argument("--splits", default=None, help="split folder with test_files.txt, gt_depths.npz "
                                                  "(default DATA/splits)")
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "tiny_standin.yaml"),
                   help="config giving the dataset, layout and frame size the test frames are read at")
    p.add_argument("--seed", type=int, default=0, help="seed of the block order")
    p.add_argument("--num_threads", type=int, default=2)
    p.add_argument("--output_json", default=None)
    return p.parse_args(argv)


def plane_fit(disp) -> Dict[str, float]:
    """Least-squares plane a + b·x + c·y through an H×W map (x, y in [-1, 1]): b and c over the map's standard
    deviation, and the share of its variance the plane explains."""
    import numpy as np

    h, w = disp.shape
    y, x = np.meshgrid(np.linspace(-1.0, 1.0, h), np.linspace(-1.0, 1.0, w), indexing="ij")
    design = np.stack([np.ones(h * w), x.ravel(), y.ravel()], 1)
    values = np.asarray(disp, np.float64).ravel()
    std = values.std()
    if std <= 1e-5 * max(abs(values.mean()), 1e-12):  # constant to float32 rounding: no relief, no plane
        return {"x_slope": 0.0, "y_slope": 0.0, "plane_r2": 0.0}
    coef = np.linalg.lstsq(design, values, rcond=None)[0]
    residual = values - design @ coef
    return {"x_slope": float(coef[1] / std), "y_slope": float(coef[2] / std),
            "plane_r2": float(1.0 - residual.var() / values.var())}


def shuffle_blocks(image, generator):
    """``image`` (1×3×H×W) with its BLOCK×BLOCK blocks permuted (H, W multiples of BLOCK)."""
    import torch

    _, c, h, w = image.shape
    rows, cols = h // BLOCK, w // BLOCK
    blocks = image.reshape(c, rows, BLOCK, cols, BLOCK).permute(1, 3, 0, 2, 4).reshape(rows * cols, c, BLOCK, BLOCK)
    blocks = blocks[torch.randperm(rows * cols, generator=generator)]
    return blocks.reshape(rows, cols, c, BLOCK, BLOCK).permute(2, 0, 3, 1, 4).reshape(1, c, h, w)


def variants(generator) -> Dict[str, Callable]:
    """Input name → (frame 1×3×H×W → (input, the image dimensions flipped, so the GT is flipped alike))."""
    return {
        "frames": lambda x: (x, ()),
        "mirrored": lambda x: (x.flip(-1), (-1,)),
        "upside_down": lambda x: (x.flip(-2), (-2,)),
        "mean_colour": lambda x: (x.mean((2, 3), keepdim=True).expand_as(x).contiguous(), None),
        "grey": lambda x: (x.new_full(x.shape, 0.5), None),
        "shuffled_blocks": lambda x: (shuffle_blocks(x, generator), None),
    }


def correlation(a, b, valid=None) -> float:
    """Pearson's correlation of two maps (over ``valid``); 0 where either is constant."""
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if valid is not None:
        a, b = a[valid], b[valid]
    if min(a.std() / max(abs(a.mean()), 1e-12), b.std() / max(abs(b.mean()), 1e-12)) <= 1e-5:
        return 0.0  # a map constant to float32 rounding has no relief to correlate
    a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def probe(args, data: str, splits: str, gt) -> Dict[str, Dict[str, float]]:
    """Mean statistics per input variant (see the module docstring) on the test frames of ``data``."""
    import cv2
    import numpy as np
    import torch

    from endoufm.datasets import build_dataset
    from endoufm.networks.depth_anything import load_depth_anything_relative, preprocess_for_depth_anything
    from endoufm.options import parse_options

    torch.set_num_threads(args.num_threads)
    opts = parse_options(["--config", args.config, "--data_path", data, "--split", splits,
                          "--eval_split", splits, "--lambda_mes", "0", "--num_workers", "0"])
    test = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=False)
    if len(test) != len(gt):
        raise SystemExit(f"content_probe: {splits}: {len(test)} test lines but {len(gt)} GT maps in gt_depths.npz")
    if opts.height % BLOCK or opts.width % BLOCK:
        raise SystemExit(f"content_probe: {args.config}: height and width must be multiples of {BLOCK}")
    net = load_depth_anything_relative(args.depth_anything_ckpt, args.depth_encoder, args.depth_anything_version)
    generator = torch.Generator().manual_seed(args.seed)
    rows: Dict[str, List[Dict[str, float]]] = {name: [] for name in variants(generator)}
    with torch.no_grad():
        for i in range(len(test)):
            frame = test[i][("color", 0, 0)][None]
            reference = None
            for name, make in variants(generator).items():
                x, dims = make(frame)
                disp = net(preprocess_for_depth_anything(x, args.baseline_size))[0, 0].double().numpy()
                for d in dims or ():
                    disp = np.flip(disp, axis=d)  # back to the frame's orientation, to compare with it
                disp = np.ascontiguousarray(disp)
                reference = disp if name == "frames" else reference
                row = plane_fit(disp)
                row["corr_frames"] = correlation(disp, reference)
                if dims is not None:
                    g = gt[i]
                    valid = g > 0
                    resized = cv2.resize(disp, g.shape[::-1], interpolation=cv2.INTER_LINEAR)
                    row["corr_gt"] = correlation(resized, 1.0 / np.where(valid, g, 1.0), valid)
                rows[name].append(row)
    return {name: {k: float(np.mean([r[k] for r in values])) for k in values[0]} for name, values in rows.items()}


def main(argv=None) -> int:
    args = parse_args(argv)
    data, splits = data_and_splits(args)
    gt_file = os.path.join(splits, "gt_depths.npz")
    for path, what in ((args.depth_anything_ckpt, "the checkpoint"), (gt_file, "the test split's depth GT")):
        if not os.path.isfile(path):
            print(f"error: {path}: not found ({what})", file=sys.stderr)
            return 2
    import numpy as np

    results = probe(args, data, splits, np.load(gt_file)["data"])
    for name, row in results.items():
        print(f"{name:16s} " + ", ".join(f"{k} {v:+.3f}" for k, v in row.items()), flush=True)
    if args.output_json:
        write_json(args.output_json, results, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
