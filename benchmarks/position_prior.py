#!/usr/bin/env python
"""Does the depth network read the image, or the pixel's position in it? A diagnostic of a run's epochs.

For each weights folder of a run (``weights_init``, ``weights_N``, ``weights_last``; ``--epochs`` picks some
``weights_N``), on the test split of a dataset with depth GT (``gt_depths.npz``), the depth is predicted for each
test frame three ways, the GT transformed the same way:

- ``as_is``: the frame as it is;
- ``mirrored``: the frame mirrored left–right;
- ``upside_down``: the frame turned upside down (flipped top–bottom).

It reports, per view, the mean over frames of the Pearson correlation between the predicted and the true depth
(``corr``, valid GT pixels) and the median-scaled AbsRel of ``evaluate_depth.py``'s protocol for the run's
``--dataset`` (``abs_rel``). A network that reads the depth from the
image keeps its correlation in all three views. One that has learned a ramp in image position (say "farther
to the right", the layout of the training frames) keeps it where the view leaves that direction alone and turns
it negative where the view reverses it (docs/training.md, "What the heads learn: a ramp in image position")::

    python benchmarks/position_prior.py --run runs/NAME --data ../shared/data/scenes/lit_seed11
    python benchmarks/position_prior.py --run demo/runs/endoufm_standin --data demo/data --splits demo/data/splits

Light (a few seconds per weights folder on 2 CPU cores), but a benchmark of a run, not a test.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.weights import add_run_arguments, data_and_splits, selected_weights  # noqa: E402
from endoufm.io.atomic import write_json  # noqa: E402

VIEWS = {"as_is": (), "mirrored": (-1,), "upside_down": (-2,)}
"""The views, as the tensor dimensions flipped (image and GT alike)."""


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p, "dataset root (the test frames)",
                      "split folder with test_files.txt, gt_depths.npz (default DATA/splits)")
    p.add_argument("--num_threads", type=int, default=2)
    p.add_argument("--output_json", default=None)
    return p.parse_args(argv)


def depth_correlation(pred_depth, gt_depth) -> float:
    """Pearson's correlation between a predicted depth map (H×W array, any positive units), resized to the GT's
    size (bilinear), and its GT (h×w array, 0 = no GT) over the valid GT pixels."""
    import cv2
    import numpy as np

    pred = cv2.resize(np.asarray(pred_depth, np.float64), gt_depth.shape[::-1], interpolation=cv2.INTER_LINEAR)
    valid = gt_depth > 0
    return float(np.corrcoef(pred[valid], gt_depth[valid].astype(np.float64))[0, 1])


def folder_statistics(folder: str, data: str, splits: str, gt, num_threads: int) -> Dict[str, float]:
    """``VIEW/corr`` and ``VIEW/abs_rel`` (means over the test frames) of one weights folder."""
    import numpy as np
    import torch

    from endoufm import geometry
    from endoufm.checkpoints import load_networks
    from endoufm.datasets import build_dataset
    from endoufm.evaluation.depth import DepthEvaluator, eval_protocol

    torch.set_num_threads(num_threads)
    opts, nets = load_networks(folder, ["depth"])
    opts.data_path, opts.split, opts.eval_split, opts.lambda_mes, opts.num_workers = data, splits, splits, 0.0, 0
    net = nets["depth"].eval()
    test = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=False)
    if len(test) != len(gt):
        raise SystemExit(f"position_prior: {splits}: {len(test)} test lines but {len(gt)} GT maps in gt_depths.npz")
    evaluators = {view: DepthEvaluator(eval_protocol(opts.dataset), "median") for view in VIEWS}
    corr: Dict[str, List[float]] = {view: [] for view in VIEWS}
    with torch.no_grad():
        for i in range(len(test)):
            image = test[i][("color", 0, 0)][None]
            for view, dims in VIEWS.items():
                x = image.flip(dims) if dims else image
                _, depth = geometry.disp_to_depth(net(x)[("disp", 0)], opts.min_depth, opts.max_depth)
                g = gt[i]
                for d in dims:
                    g = np.flip(g, axis=d)
                g = np.ascontiguousarray(g)
                d = depth[0, 0].numpy()
                corr[view].append(depth_correlation(d, g))
                evaluators[view].add(1.0 / d, g, i)
    row = {}
    for view in VIEWS:
        row[f"{view}/corr"] = float(np.mean(corr[view]))
        row[f"{view}/abs_rel"] = float(evaluators[view].finish().summary()["abs_rel"])
    return row


def main(argv=None) -> int:
    args = parse_args(argv)
    data, splits = data_and_splits(args)
    gt_file = os.path.join(splits, "gt_depths.npz")
    models, names, error = selected_weights(args.run, args.epochs, args.snapshots)
    if error:
        print(error, file=sys.stderr)
        return 2
    if not os.path.isfile(gt_file):
        print(f"error: {gt_file}: not found (the test split's depth GT)", file=sys.stderr)
        return 2
    import numpy as np

    gt = np.load(gt_file)["data"]
    results = {}
    for name in names:
        row = folder_statistics(os.path.join(models, name), data, splits, gt, args.num_threads)
        results[name] = row
        print(f"{name}: " + ", ".join(f"{k} {v:+.3f}" if k.endswith("corr") else f"{k} {v:.3f}"
                                      for k, v in row.items()), flush=True)
    if args.output_json:
        write_json(args.output_json, results, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
