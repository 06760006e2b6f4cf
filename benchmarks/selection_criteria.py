#!/usr/bin/env python
"""Which GT-free val criterion would have picked the epochs with the best depth? Post hoc, over a run's epochs.

For each ``weights_N`` of a run folder, on the **val split** (no depth GT used), it computes candidate selection
criteria (lower = better), then compares them with the test AbsRel of each epoch (``learning_check.py
--output_json`` of the same run, or any JSON with ``abs_rel_per_epoch``)::

    python benchmarks/selection_criteria.py --run RUN --data ../shared/data/scenes/lit_seed11 \\
        --abs_rel_json check.json [--from_epoch 16] [--output_json crit.json]

Criteria (all on the val samples, target + its neighbours, no augmentation):

- ``val_loss``: the training loss of the run's ``--loss_variant`` (what ``--selection_metric val_loss`` uses);
- ``photometric``: the per-pixel minimum over the sources of pe(I_0, warp(I_f)) on the raw frames under the
  predicted depth and poses (``--selection_metric photometric``);
- ``photometric_wide``: the same with sources ``±--wide`` frames away (the pose net predicts those poses
  directly): a longer baseline, so the depth matters more relative to what a pose can compensate (val lines
  whose ±wide neighbours do not exist are left out of this one and the next, not of the others);
- ``photometric_composed``: the same sources, with ``T_{0→±wide}`` the product of the adjacent-frame poses;
- ``depth_consistency``: SC-SfMLearner's geometric consistency, ``|z(T_{0→f}·X_0) − D_f(p')| / (z + D_f(p'))``
  averaged over the valid pixels and the ±1 sources, with ``D_f`` the depth net's prediction on frame f sampled
  where the target's points land (scale-free: both depths and the translation share the network's scale);
- ``photometric_consistency``: ``photometric + depth_consistency`` (the trainer's ``auto`` choice without GT).

``relief`` (the predicted depth's std/mean, not a criterion) is reported beside them: near 0 is a flat map;
so is ``saturated``, the share of pixels whose sigmoid disparity is within 0.01 of 0 or 1 (a depth pinned at
``--max_depth`` or ``--min_depth``, where the sigmoid passes almost no gradient: docs/training.md), with
``disp_mean`` (the sigmoid's mean) and ``translation_over_depth`` (``|t_{0→1}|`` / the mean predicted depth: the
per-frame motion the network explains the video with, to hold against the camera's, e.g. 0.056 on the lit scene).

It prints, per criterion, the epoch it picks and that epoch's AbsRel, and the Spearman rank correlation with
AbsRel over the epochs ``>= --from_epoch`` (a criterion that tracks depth has a correlation near +1).
A benchmark (seconds per epoch), not a test.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
from typing import Dict, List

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.motion import translation_over_depth  # noqa: E402
from endoufm.io.atomic import write_json  # noqa: E402
from endoufm.training.run_folder import RunFolder, epoch_folders  # noqa: E402

CRITERIA = ("val_loss", "photometric", "photometric_wide", "photometric_composed", "depth_consistency",
            "photometric_consistency")
DIAGNOSTICS = ("relief", "saturated", "disp_mean", "translation_over_depth")  # reported, not criteria


def _spearman(a, b) -> float:
    def ranks(x):
        x = np.asarray(x, float)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):  # average ranks of ties
            r[x == v] = r[x == v].mean()
        return r

    if len(a) < 3:
        return float("nan")
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def composed_poses(pose_net, inputs, wide: int):
    """``T_{0→±wide}`` as the product of the pose net's adjacent-frame poses (the pairs it was trained on)."""
    import torch  # kept out of --help

    from endoufm import geometry

    poses = {}
    for sign in (-1, 1):
        T = torch.eye(4)[None]
        for k in range(1, wide + 1):
            a, b = sign * (k - 1), sign * k  # T_{a→b}: the pose net's pair (earlier frame, later frame)
            first, second = (inputs[("color_aug", b, 0)], inputs[("color_aug", a, 0)]) if sign < 0 else \
                (inputs[("color_aug", a, 0)], inputs[("color_aug", b, 0)])
            axisangle, translation = pose_net(first, second)
            T = geometry.transformation_from_parameters(axisangle, translation, invert=sign < 0) @ T
        poses[sign * wide] = T
    return poses


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run folder (holds models/weights_N)")
    p.add_argument("--data", required=True, help="dataset root (SCARED AF layout) with splits/")
    p.add_argument("--splits", default=None, help="split folder (default DATA/splits)")
    p.add_argument("--abs_rel_json", default=None,
                   help="JSON with abs_rel_per_epoch {weights_N: AbsRel} (learning_check.py --output_json)")
    p.add_argument("--wide", type=int, default=2, help="photometric_wide: sources this many frames away")
    p.add_argument("--from_epoch", type=int, default=0, help="correlations over the epochs >= this one")
    p.add_argument("--output_json", default=None)
    return p.parse_args(argv)


def wide_photometric(nets, opts, outputs, winputs, wide: int) -> Dict[str, float]:
    """``photometric_wide`` (direct poses) and ``photometric_composed`` (products of adjacent poses) of one
    val line, sources ``±wide`` frames away."""
    from endoufm import losses  # torch: kept out of --help
    from endoufm.training.step import at_least_fp32, predict_poses

    direct = predict_poses(nets["pose"], winputs, [0, -wide, wide])
    composed = composed_poses(nets["pose"], winputs, wide)
    values = {}
    for key, poses in (("photometric_wide", direct), ("photometric_composed", composed)):
        errors, _ = losses.reprojection_errors(
            at_least_fp32(outputs[("disp", 0)]), winputs[("K", 0)], winputs[("inv_K", 0)],
            [poses[f] for f in (-wide, wide)], winputs[("color", 0, 0)],
            [winputs[("color", f, 0)] for f in (-wide, wide)], opts.min_depth,
            opts.max_depth, opts.ssim_weight)
        values[key] = float(losses.min_reprojection(errors)[0].mean())
    return values


def saturated_share(disp, margin: float = 0.01) -> float:
    """Share of the sigmoid disparities (any shape, values in [0, 1]) within ``margin`` of 0 or 1."""
    return float(((disp <= margin) | (disp >= 1.0 - margin)).float().mean())


def epoch_criteria(folder: str, data: str, splits: str, wide_frames: int) -> Dict[str, float]:
    """Every criterion and diagnostic (``CRITERIA``, ``DIAGNOSTICS``) of one weights folder, averaged over the val
    lines."""
    import torch  # kept out of --help

    from endoufm import geometry
    from endoufm.checkpoints import NETWORK_NAMES, load_networks
    from endoufm.datasets import build_dataset
    from endoufm.training.step import (
        compute_losses,
        forward_networks,
        validation_depth_consistency,
        validation_photometric_error,
    )

    opts, nets = load_networks(folder, NETWORK_NAMES)
    opts.data_path, opts.split, opts.eval_split, opts.num_workers = data, splits, splits, 0
    opts.lambda_mes = 0.0 if not getattr(opts, "lambda_mes", 0) else opts.lambda_mes
    for net in nets.values():
        net.eval()
    rec: Dict[str, List[float]] = {k: [] for k in CRITERIA + DIAGNOSTICS}
    wide = copy.copy(opts)
    wide.frame_ids = [0] + [f for k in range(1, wide_frames + 1) for f in (-k, k)]
    with torch.no_grad():
        val = build_dataset(opts, "val", is_train=False)
        val_wide = build_dataset(wide, "val", is_train=False, check=False)  # lines near an end: skipped
        for i in range(len(val)):
            inputs = torch.utils.data.default_collate([val[i]])
            outputs = forward_networks(nets, inputs, opts)
            _, terms = compute_losses(nets, inputs, outputs, opts)
            rec["val_loss"].append(float(terms["total"]))
            rec["photometric"].append(float(validation_photometric_error(inputs, outputs, opts)))
            rec["depth_consistency"].append(float(validation_depth_consistency(nets["depth"], inputs, outputs,
                                                                               opts)))
            if all(os.path.isfile(p) for p in val_wide.frame_paths(i).values()):  # else no wide term here
                winputs = torch.utils.data.default_collate([val_wide[i]])
                for key, value in wide_photometric(nets, opts, outputs, winputs, wide_frames).items():
                    rec[key].append(value)
            _, d = geometry.disp_to_depth(outputs[("disp", 0)], opts.min_depth, opts.max_depth)
            rec["relief"].append(float(d.std() / d.mean()))
            rec["saturated"].append(saturated_share(outputs[("disp", 0)]))
            rec["disp_mean"].append(float(outputs[("disp", 0)].mean()))
            rec["translation_over_depth"].append(translation_over_depth(outputs["poses"][1], d))
    rec.pop("photometric_consistency")
    row = {k: float(np.mean(v)) for k, v in rec.items() if v}  # no val line with ±wide neighbours: no wide terms
    row["wide_lines"] = len(rec["photometric_wide"])
    row["photometric_consistency"] = row["photometric"] + row["depth_consistency"]  # as the trainer's
    return row


def summarize(names: List[str], results: Dict[str, Dict[str, float]], from_epoch: int) -> Dict[str, Dict]:
    """Per criterion: the epoch it picks, that epoch's AbsRel, its Spearman correlation with AbsRel."""
    summary: Dict[str, Dict[str, float]] = {}
    scored = [n for n in names if "abs_rel" in results[n] and int(n[8:]) >= from_epoch]
    if not scored:
        return summary
    ar = [results[n]["abs_rel"] for n in scored]
    best = min(scored, key=lambda n: results[n]["abs_rel"])
    print(f"\nepochs {scored[0][8:]}-{scored[-1][8:]}: best test AbsRel {results[best]['abs_rel']:.4f} "
          f"at epoch {best[8:]}")
    for c in CRITERIA:
        if any(c not in results[n] for n in scored):  # photometric_wide / _composed: no line had ±wide frames
            print(f"{c:18s} not measured (no val line has neighbours ±--wide frames away)")
            continue
        pick = min(scored, key=lambda n: results[n][c])
        rho = _spearman([results[n][c] for n in scored], ar)
        summary[c] = {"picks_epoch": int(pick[8:]), "abs_rel_of_pick": results[pick]["abs_rel"],
                      "spearman_with_abs_rel": rho}
        print(f"{c:18s} picks epoch {pick[8:]:>3s} (AbsRel {results[pick]['abs_rel']:.4f}); "
              f"Spearman with AbsRel {rho:+.2f}")
    return summary


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch  # after parsing: --help does not load torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    data = os.path.abspath(args.data)
    splits = os.path.abspath(args.splits or os.path.join(data, "splits"))
    models = RunFolder(args.run).models_dir
    names = epoch_folders(models)
    abs_rel = {}
    if args.abs_rel_json:
        with open(args.abs_rel_json) as f:
            abs_rel = json.load(f)["abs_rel_per_epoch"]
    results: Dict[str, Dict[str, float]] = {}
    for name in names:
        row = epoch_criteria(os.path.join(models, name), data, splits, args.wide)
        if name in abs_rel:
            row["abs_rel"] = float(abs_rel[name])
        results[name] = row
        print(name + ": " + ", ".join(f"{k} {v:.5g}" for k, v in row.items()), flush=True)
    summary = summarize(names, results, args.from_epoch)
    if args.output_json:
        write_json(args.output_json, {"per_epoch": results, "from_epoch": args.from_epoch, "criteria": summary},
                   indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
