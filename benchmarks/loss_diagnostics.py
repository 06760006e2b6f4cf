#!/usr/bin/env python
"""Why does depth degrade while the loss falls? Loss and gradient diagnostics of a run's saved epochs.

For each weights folder of a run (``weights_init``, ``weights_N``, ``weights_last``; ``--epochs`` picks some
``weights_N``), on the test split of a dataset whose test frames have depth GT (``gt_depths.npz``) and camera
poses (SCARED ``frame_data`` JSON), e.g.
``../shared/data/scenes/lit_seed11``::

    python benchmarks/loss_diagnostics.py --run runs/NAME --data ../shared/data/scenes/lit_seed11 --output_json d.json

it reports, averaged over the test samples (target + its two neighbours, no augmentation):

- ``pred/*`` and ``gt/*``: the EndoUFM loss terms (``L_ms``, ``L_a``, ``total``) with the network's depth and
  poses, and with the true depth and poses plugged in (same decomposition and Φ_L): if the true geometry does
  not score lower, the synthesis can explain the warp error away;
- ``static/*``: the same terms with the network's depth and no camera motion (identity poses): a network
  whose ``pred/raw_warp`` is no lower than ``static/raw_warp`` registers none of the frames' motion;
- with ``--true_motion_rows``, ``true_motion/*``: the network's depth under the true poses, and
  ``flat_true_motion/*``: a constant depth at the true mean under the true poses (both ×``--gt_scale``): how much
  the loss rewards the depth's relief once the motion is right (a run of ``train_with_true_poses.py``, whose
  pose net is untrained, reads its ``pred/*`` from that pose net; docs/training.md, "The depth under the true
  motion");
- ``pose_signal`` (with ``--true_motion_rows``): ``static/total`` − ``true_motion/total``, how much lower the
  training loss is under the true motion than under none, with the network's depth, decomposition and Φ_L; about
  0 means no gradient tells the pose net (or, through the warp, the depth) what the motion is (``--snapshots``
  reads it from step 0 on: docs/training.md, "No pose signal at the start");
- ``*/raw_warp``: the raw frames' warp error pe(I_0, warp(I_f)) (masked mean over sources, no decomposition);
  ``*/decomp_warp``: pe(I_0, warp(R_f)·warp(S_f)) (the decomposition without Φ_L); ``*/ms_no_phi``: L_ms with
  ΔS = 0; ``*/phi_abs``: mean |ΔS|; ``*/min_reproj``: the ``photometric`` selection criterion;
- ``pose/*`` against ``gt_pose/*``: the network's rotation per source frame (``rot_deg``, degrees) and
  translation over the mean depth (``t_over_d``), and the cosine between its translation and the true one
  (``pose/t_cos``). A lateral translation explained as a rotation, with the depth pushed to ``--max_depth``,
  shows as a ``pose/rot_deg`` above the true one by up to the translation's angle (``gt_pose/t_over_d``
  radians) with a ``pose/t_over_d`` near 0 (docs/training.md, "The rotation–translation ambiguity");
- ``grad/*``: the norm of the gradient reaching the disparity maps (all scales) from each weighted term —
  ``L_ms``, ``L_a`` and, for comparison, the monodepth2 reprojection loss on the raw frames — on a fixed set of
  training batches; ``grad/ms_through_phi``: the part of the L_ms gradient that flows through Φ_L's input;
- ``abs_rel``: the median-scaled AbsRel of the test frames, ``depth_cv`` / ``gt_depth_cv`` the predicted / true
  depth's std/mean per frame (near 0: a constant map), and ``val/*`` the loss and the ``photometric`` criterion
  on the val split.

Heavy-ish (a few seconds per epoch on 2 CPU cores): a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from benchmarks.common.motion import translation_over_depth, true_motion  # noqa: E402
from benchmarks.common.weights import add_run_arguments, data_and_splits, selected_weights  # noqa: E402
from endoufm.io.atomic import write_json  # noqa: E402


def _import_heavy_modules() -> None:
    """numpy, torch and endoufm, imported after the options are parsed (so ``--help`` loads no torch); the
    functions below use them as module globals."""
    global np, torch, geometry, losses, NETWORK_NAMES, load_networks, compute_losses, forward_networks
    global validation_photometric_error, monodepth2_losses, build_dataset, DepthEvaluator
    global eval_protocol, rotation_angle
    import numpy as np
    import torch

    from endoufm import geometry, losses
    from endoufm.checkpoints import NETWORK_NAMES, load_networks
    from endoufm.datasets import build_dataset
    from endoufm.evaluation.depth import DepthEvaluator, eval_protocol
    from endoufm.evaluation.pose import rotation_angle
    from endoufm.training.step import (
        compute_losses,
        forward_networks,
        monodepth2_losses,
        validation_photometric_error,
    )


def depth_to_disp(depth: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """The sigmoid disparity whose ``disp_to_depth`` is ``depth`` (inverse of ``geometry.disp_to_depth``)."""
    return (1.0 / depth - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


def gt_geometry(sample: Dict, gt_depth: np.ndarray, data_path: str, opts, height: int, width: int, scale: float):
    """(disparity B×1×H×W, poses {f: B×4×4}) of the true geometry, depth and translations ×``scale``."""
    d = torch.from_numpy(gt_depth)[None, None].float()
    d = torch.nn.functional.interpolate(d, (height, width), mode="nearest")
    d = torch.where(d > 0, d, d[d > 0].median()) * scale
    disp = depth_to_disp(d, opts.min_depth, opts.max_depth)
    motion = true_motion(data_path, sample["folder"], int(sample["frame_index"]), opts.frame_ids[1:], scale)
    return disp, {f: torch.from_numpy(T).float()[None] for f, T in motion.items()}


def pose_statistics(pred_poses: Dict, gt_poses: Dict, pred_depth, gt_depth: np.ndarray):
    """The network's motion against the true one, per source frame averaged: rotation angle (degrees),
    |t| / mean depth (each in its own units; ``pred_depth`` a 1×1×H×W tensor) and the cosine between the
    translation directions."""
    out: Dict[str, List[float]] = {k: [] for k in ("pose/rot_deg", "gt_pose/rot_deg", "pose/t_over_d",
                                                   "gt_pose/t_over_d", "pose/t_cos")}
    gt_mean = float(gt_depth[gt_depth > 0].mean())
    for f, T in pred_poses.items():
        P, G = T[0].double().numpy(), gt_poses[f][0].double().numpy()
        out["pose/rot_deg"].append(np.degrees(rotation_angle(P[:3, :3])))
        out["gt_pose/rot_deg"].append(np.degrees(rotation_angle(G[:3, :3])))
        tp, tg = P[:3, 3], G[:3, 3]
        out["pose/t_over_d"].append(translation_over_depth(T, pred_depth))
        out["gt_pose/t_over_d"].append(np.linalg.norm(tg) / gt_mean)
        out["pose/t_cos"].append(float(tp @ tg / max(np.linalg.norm(tp) * np.linalg.norm(tg), 1e-12)))
    return {k: float(np.mean(v)) for k, v in out.items()}


def warp_diagnostics(inputs: Dict, outputs: Dict, nets, opts) -> Dict[str, float]:
    """Scale-0 terms: raw warp error, decomposition without Φ_L, L_ms with / without ΔS, |ΔS|."""
    target = inputs[("color_aug", 0, 0)]
    K, inv_K = inputs[("K", 0)], inputs[("inv_K", 0)]
    h, w = target.shape[-2:]
    out: Dict[str, List[float]] = {k: [] for k in ("raw_warp", "decomp_warp", "ms_no_phi", "ms", "phi_abs")}
    for f in opts.frame_ids[1:]:
        terms = losses.source_terms(outputs[("disp", 0)], K, inv_K, outputs["poses"][f], target,
                                    outputs[("reflectance", 0)], inputs[("color_aug", f, 0)],
                                    outputs[("reflectance", f)], outputs[("shading", f)], nets["adjust"],
                                    opts.min_depth, opts.max_depth, opts.ssim_weight)
        valid = terms["valid"]
        out["raw_warp"].append(float(losses.synthesis_loss(target, terms["image_warped"], valid)))
        decomp = terms["reflectance_warped"] * terms["shading_warped"]
        out["decomp_warp"].append(float(losses.synthesis_loss(target, decomp.clamp(0, 1), valid)))
        out["ms"].append(float(terms["ms"]))
        out["phi_abs"].append(float((terms["delta_shading"].abs() * valid).sum() / valid.sum().clamp_min(1)))
        no_phi = terms["reflectance_warped"] * terms["shading_warped"].clamp(0, 1)
        out["ms_no_phi"].append(float(losses.synthesis_loss(target, no_phi, valid)))
    result = {k: float(np.mean(v)) for k, v in out.items()}
    result["min_reproj"] = float(validation_photometric_error(inputs, outputs, opts))
    return result


def gradient_norms(nets, batch: Dict, opts) -> Dict[str, float]:
    """‖∂(weighted term)/∂disp‖ over all scales for L_ms, L_a and the monodepth2 reprojection loss."""
    outputs = forward_networks(nets, batch, opts)
    disps = [outputs[("disp", s)] for s in opts.scales]
    for d in disps:
        d.retain_grad()
    result = {}
    S = len(opts.scales)

    def norm_of(loss):
        grads = torch.autograd.grad(loss, disps, retain_graph=True, allow_unused=True)
        return float(torch.sqrt(sum((g.float() ** 2).sum() for g in grads if g is not None)))

    # the per-term scalars with their graph (total_loss detaches its logged terms)
    target, K, inv_K = batch[("color_aug", 0, 0)], batch[("K", 0)], batch[("inv_K", 0)]
    ms, a, ms_phi = 0.0, 0.0, 0.0
    n = len(opts.frame_ids) - 1
    for s in opts.scales:
        for f in opts.frame_ids[1:]:
            args = (outputs[("disp", s)], K, inv_K, outputs["poses"][f], target, outputs[("reflectance", 0)],
                    batch[("color_aug", f, 0)], outputs[("reflectance", f)], outputs[("shading", f)],
                    nets["adjust"], opts.min_depth, opts.max_depth, opts.ssim_weight)
            t = losses.source_terms(*args, opts.detach_adjust_input)  # as the run trained
            ms = ms + opts.lambda_ms * t["ms"] / (n * S)
            a = a + opts.lambda_a * t["a"] / (n * S)
            # the same L_ms with Φ_L's input detached: the difference is the gradient through Φ_L's input
            ms_phi = ms_phi + opts.lambda_ms * losses.source_terms(*args, True)["ms"] / (n * S)
    result["grad/L_ms"] = norm_of(ms)
    result["grad/L_a"] = norm_of(a)
    result["grad/L_ms_phi_input_detached"] = norm_of(ms_phi)
    result["grad/ms_through_phi"] = norm_of(ms - ms_phi)  # gradients are linear: the Φ_L-input path alone
    control = copy.copy(opts)
    control.loss_variant = "monodepth2"
    total_md2, _ = monodepth2_losses(batch, outputs, control)
    result["grad/monodepth2"] = norm_of(total_md2)
    return result


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p, "dataset root with splits/ (test GT depth, frame_data poses)",
                      "split folder (default DATA/splits)")
    p.add_argument("--grad_batches", type=int, default=2, help="training batches (of 4) for the gradient norms")
    p.add_argument("--gt_scale", type=float, default=1.0,
                   help="scale applied to the true depth and translations (any scale is the same geometry; it "
                        "keeps the depth inside the disparity range)")
    p.add_argument("--true_motion_rows", action="store_true",
                   help="also the true_motion/* (network depth, true poses) and flat_true_motion/* (constant depth "
                        "at the true mean, true poses) rows: about twice the time")
    p.add_argument("--output_json", default=None)
    return p.parse_args(argv)


def _add_terms(rec: Dict[str, List[float]], prefix: str, nets, inputs, outputs, opts) -> None:
    """``prefix/L_ms``, ``/L_a``, ``/total`` and the warp diagnostics of one sample into ``rec``."""
    _, terms = compute_losses(nets, inputs, outputs, opts)
    for k in ("L_ms", "L_a", "total"):
        rec.setdefault(f"{prefix}/{k}", []).append(float(terms[k]))
    for k, v in warp_diagnostics(inputs, outputs, nets, opts).items():
        rec.setdefault(f"{prefix}/{k}", []).append(v)


def records_on_test_split(rec: Dict[str, List[float]], nets, opts, gt, data: str, gt_scale: float,
                          true_motion_rows: bool = False):
    """The test split: predicted vs true geometry's terms, depth relief; returns the depth evaluator."""
    test = build_dataset(opts, "test", is_train=False, check_depth=False)  # GT: gt_depths.npz
    evaluator = DepthEvaluator(eval_protocol("scared"), "median")
    for i in range(len(test)):
        sample = test[i]
        line = test.lines[i]
        inputs = torch.utils.data.default_collate([sample])
        outputs = forward_networks(nets, inputs, opts)
        _, depth = geometry.disp_to_depth(outputs[("disp", 0)], opts.min_depth, opts.max_depth)
        evaluator.add(1.0 / depth[0, 0].numpy(), gt[i], i)
        d = depth[0, 0].numpy()
        rec.setdefault("depth_cv", []).append(float(d.std() / d.mean()))  # near 0: a constant map
        g = gt[i][gt[i] > 0]
        rec.setdefault("gt_depth_cv", []).append(float(g.std() / g.mean()))
        _add_terms(rec, "pred", nets, inputs, outputs, opts)
        disp_gt, poses_gt = gt_geometry({"folder": line.folder, "frame_index": line.frame}, gt[i], data,
                                        opts, opts.height, opts.width, gt_scale)
        plugged = dict(outputs)
        for s in opts.scales:
            plugged[("disp", s)] = disp_gt
        plugged["poses"] = poses_gt
        _add_terms(rec, "gt", nets, inputs, plugged, opts)
        for k, v in pose_statistics(outputs["poses"], poses_gt, depth, gt[i]).items():
            rec.setdefault(k, []).append(v)
        static = dict(outputs)  # the network's depth, no camera motion: the level a geometry must beat
        static["poses"] = {f: torch.eye(4)[None] for f in opts.frame_ids[1:]}
        _add_terms(rec, "static", nets, inputs, static, opts)
        if true_motion_rows:
            moved = dict(outputs)
            moved["poses"] = poses_gt
            _add_terms(rec, "true_motion", nets, inputs, moved, opts)
            flat = dict(plugged)
            g_mean = float(gt[i][gt[i] > 0].mean()) * gt_scale
            flat_disp = depth_to_disp(torch.full_like(disp_gt, g_mean), opts.min_depth, opts.max_depth)
            for s in opts.scales:
                flat[("disp", s)] = flat_disp
            _add_terms(rec, "flat_true_motion", nets, inputs, flat, opts)
    return evaluator


def epoch_diagnostics(folder: str, data: str, splits: str, gt, args) -> Dict[str, float]:
    """Every diagnostic of one weights folder (means over the samples) and its test AbsRel."""
    opts, nets = load_networks(folder, NETWORK_NAMES)
    opts.loss_variant = "endoufm"  # the EndoUFM terms (a control run's decomposition is its untrained one)
    opts.data_path, opts.split, opts.eval_split = data, splits, splits
    opts.lambda_mes, opts.num_workers = 0.0, 0
    for net in nets.values():
        net.eval()
    rec: Dict[str, List[float]] = {}
    with torch.no_grad():
        evaluator = records_on_test_split(rec, nets, opts, gt, data, args.gt_scale, args.true_motion_rows)
        val = build_dataset(opts, "val", is_train=False)
        for i in range(len(val)):
            inputs = torch.utils.data.default_collate([val[i]])
            outputs = forward_networks(nets, inputs, opts)
            _, terms = compute_losses(nets, inputs, outputs, opts)
            rec.setdefault("val/total", []).append(float(terms["total"]))
            rec.setdefault("val/photometric", []).append(float(validation_photometric_error(inputs, outputs,
                                                                                              opts)))
    train = build_dataset(opts, "train", is_train=False)
    for b in range(args.grad_batches):
        idx = [(b * 4 + j) * 7 % len(train) for j in range(4)]
        batch = torch.utils.data.default_collate([train[j] for j in idx])
        for k, v in gradient_norms(nets, batch, opts).items():
            rec.setdefault(k, []).append(v)
    row = {k: float(np.mean(v)) for k, v in rec.items()}
    row["abs_rel"] = float(evaluator.finish().summary()["abs_rel"])
    if "true_motion/total" in row:  # > 0: the loss prefers the true motion to none, under the network's depth
        row["pose_signal"] = row["static/total"] - row["true_motion/total"]
    return row


def main(argv=None) -> int:
    args = parse_args(argv)
    data, splits = data_and_splits(args)
    models, names, error = selected_weights(args.run, args.epochs, args.snapshots)
    if error:
        print(error, file=sys.stderr)
        return 2
    _import_heavy_modules()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    gt = np.load(os.path.join(splits, "gt_depths.npz"))["data"]
    results = {}
    for name in names:
        row = epoch_diagnostics(os.path.join(models, name), data, splits, gt, args)
        results[name] = row
        print(name + ": " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()), flush=True)
    if args.output_json:
        write_json(args.output_json, results, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
