#!/usr/bin/env python
"""Can the pose net learn to read the motion at all, and at which learning rate? Supervised, on source-domain pairs.

The demo's pose net is trained from scratch and predicts one translation for every pair (docs/training.md, "No
pose signal at the start"). This removes the self-supervision from the question: the pose net (``PoseNet``, the
config's preset and output factor) is trained on rendered source-domain view pairs with their true relative
motion (``endoufm.datasets.source_pairs``: other surfaces, textures, light and cameras than the demo's), one
run per learning rate from the same initialisation and the same batches, Adam as ``train.py``. A diagnostic, not
a test (docs/training.md, "The pose net at the demo's learning rate")::

    python benchmarks/pose_supervised.py --pairs 2000 --steps 2000 --learning_rates 1e-3 1e-4 \\
        --output_json pose_supervised.json --save_dir pose_supervised

Loss per pair, on the pose net's ``T_{0→1}`` for the input ``[first, second]``: ``1 − cos(t̂, t)`` (the
translation's direction) + 0.3·``|log‖t̂‖ − log‖t‖|`` (its length) + ``--rotation_weight``·``‖r̂ − r‖₁ / 0.02``
(axis-angle, radians; 0.02 rad ≈ 1.1°, the demo's rotation per frame); or, with ``--loss flow``, the mean
pixel distance between where the predicted and the true motion move ``--flow_points`` pixels of the first view
(its true depth and K): what the warp of training needs, whichever mix of rotation and translation makes it.
The true translation (and depth) is taken ×``--translation_scale`` (mm → about the units of the stand-in
depth network's first depth). Augmented as ``train.py`` augments: a horizontal flip (the motion mirrored,
``F·T·F``) and the pair in either order (the inverse motion). Reported every ``--eval_every`` steps on the
held-out pairs (the first ``--val_fraction``), in evaluation mode: the median cosine of the predicted and the
true translation directions, the median rotation error (degrees) beside that of predicting no rotation, the
median flow error (pixels) beside that of predicting no motion, and the training loss. ``--pairs_cache F.npz``
keeps the rendered pairs for the next run; ``--save_dir`` keeps each learning rate's last pose net
(``pose_lr<LR>.pth``, ``PoseNet`` state dict).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json  # noqa: E402

MIRROR = (-1.0, 1.0, 1.0)
"""A horizontal flip mirrors x: translation ``F·t``, axis-angle ``−F·r`` (an axial vector), F = diag(MIRROR)."""


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=2000, help="source-domain pairs rendered (held-out ones included)")
    p.add_argument("--val_fraction", type=float, default=0.1, help="share of the pairs held out")
    p.add_argument("--data_seed", type=int, default=0, help="seed of the rendered pairs")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose net's initialisation and the batches")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument("--learning_rates", type=float, nargs="+", default=[1e-3, 1e-4])
    p.add_argument("--pose_encoder", default="tiny", help="PoseNet preset (configs/tiny_standin.yaml: tiny)")
    p.add_argument("--pose_output_scale", type=float, default=0.01,
                   help="the pose decoder's output factor (configs/tiny_standin.yaml: 0.01)")
    p.add_argument("--translation_scale", type=float, default=0.003,
                   help="the true translation (mm) is taken times this")
    p.add_argument("--loss", choices=["motion", "flow"], default="motion",
                   help="motion: direction, length and axis-angle terms; flow: the pixel motion the pose makes "
                        "with the first view's true depth against the true one's")
    p.add_argument("--rotation_weight", type=float, default=1.0, help="--loss motion: the rotation term's weight")
    p.add_argument("--flow_points", type=int, default=256, help="--loss flow: pixels per pair (valid depth)")
    p.add_argument("--pairs_cache", default=None,
                   help="an .npz of the rendered pairs: read if it exists (same --pairs and --data_seed), else written")
    p.add_argument("--eval_every", type=int, default=200)
    p.add_argument("--num_threads", type=int, default=2)
    p.add_argument("--save_dir", default=None, help="keep each learning rate's last pose net here")
    p.add_argument("--output_json", default=None)
    args = p.parse_args(argv)
    n_val = int(args.pairs * args.val_fraction)
    if n_val < 1 or args.pairs - n_val < 1:
        p.error(f"--pairs {args.pairs} with --val_fraction {args.val_fraction}: needs at least one held-out and "
                "one training pair")
    if args.steps < 1 or args.batch_size < 1 or args.eval_every < 1 or min(args.learning_rates) <= 0:
        p.error("--steps, --batch_size, --eval_every and every --learning_rates must be positive")
    return args


def axis_angle(R):
    """Axis-angle vectors ``N×3`` (radians) of rotations ``N×3×3`` (numpy; angles below π)."""
    import numpy as np

    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.sin(angle)
    factor = np.where(s > 1e-9, angle / (2.0 * np.where(s > 1e-9, s, 1.0)), 0.5)
    return w * factor[:, None]


def augment(first, second, rot, trans, flip, swap):
    """The batch as ``train.py`` sees it: ``flip`` (B bool) mirrors both views and the motion; ``swap`` (B bool)
    feeds ``[second, first]`` with the inverse motion. Returns (a, b, rot, trans) for the pose net's ``T_{0→1}``
    on ``[a, b]``."""
    import torch

    from endoufm import geometry

    F = torch.tensor(MIRROR)
    f4 = flip[:, None, None, None]
    first, second = torch.where(f4, first.flip(3), first), torch.where(f4, second.flip(3), second)
    rot = torch.where(flip[:, None], -F * rot, rot)
    trans = torch.where(flip[:, None], F * trans, trans)
    inverse = torch.linalg.inv(geometry.transformation_from_parameters(rot[:, None], trans[:, None]))
    s4 = swap[:, None, None, None]
    a, b = torch.where(s4, second, first), torch.where(s4, first, second)
    return a, b, torch.where(swap[:, None], -rot, rot), torch.where(swap[:, None], inverse[:, :3, 3], trans)


def pose_loss(rot_pred, trans_pred, rot, trans, rotation_weight: float):
    """The loss of the module docstring, averaged over the batch."""
    import torch

    cos = torch.nn.functional.cosine_similarity(trans_pred, trans, dim=1)
    length = (torch.log(trans_pred.norm(dim=1) + 1e-8) - torch.log(trans.norm(dim=1) + 1e-8)).abs()
    rotation = (rot_pred - rot).abs().sum(1) / 0.02
    return ((1 - cos) + 0.3 * length + rotation_weight * rotation).mean()


def moved_points(points, rot, trans):
    """``points`` (B×M×3) under the motion ``(rot, trans)`` (axis-angle, translation B×3): ``R·X + t``."""
    from endoufm import geometry

    T = geometry.transformation_from_parameters(rot[:, None], trans[:, None])
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def augment_points(points, K, rot, trans, flip, swap, width: int):
    """The first view's points (B×M×3, its camera) and K (B×3×3) for the augmented pair of :func:`augment`
    (``rot``, ``trans``: the motion before augmentation): a swap starts from the second camera (``T·X``), a flip
    mirrors x and the principal point (``cx → W − 1 − cx``)."""
    import torch

    points = torch.where(swap[:, None, None], moved_points(points, rot, trans), points)
    points = torch.where(flip[:, None, None], points * torch.tensor(MIRROR), points)
    K_flip = K.clone()
    K_flip[:, 0, 2] = width - 1 - K[:, 0, 2]
    return points, torch.where(flip[:, None, None], K_flip, K)


def pixel_motion(points, K, rot, trans):
    """Pixel positions (B×M×2) of ``points`` (B×M×3, the input-first camera) in the other camera under the
    motion ``(rot, trans)`` (the pose net's ``T_{0→1}``)."""
    p = moved_points(points, rot, trans) @ K.transpose(1, 2)
    return p[..., :2] / p[..., 2:].clamp(min=1e-6)


def flow_error(points, K, rot_pred, trans_pred, rot, trans):
    """Mean pixel distance (per pair, B) between where the predicted and the true motion move the points."""
    return (pixel_motion(points, K, rot_pred, trans_pred) - pixel_motion(points, K, rot, trans)).norm(dim=-1).mean(1)


def held_out_scores(net, first, second, rot, trans, points=None, K=None) -> Dict[str, float]:
    """Median direction cosine and rotation errors (degrees) on the held-out pairs, evaluation mode."""
    import math

    import torch

    was_training = net.training
    net.eval()
    with torch.no_grad():
        rot_pred, trans_pred = net(first, second)
    net.train(was_training)
    rot_pred, trans_pred = rot_pred.reshape(-1, 3), trans_pred.reshape(-1, 3)
    cos = torch.nn.functional.cosine_similarity(trans_pred, trans, dim=1)
    deg = 180.0 / math.pi
    scores = {"direction_cosine": float(cos.median()),
              "rotation_error_deg": float((rot_pred - rot).norm(dim=1).median() * deg),
              "no_rotation_error_deg": float(rot.norm(dim=1).median() * deg)}
    if points is not None:
        zero = torch.zeros_like(rot)
        scores["flow_error_px"] = float(flow_error(points, K, rot_pred, trans_pred, rot, trans).median())
        scores["no_motion_flow_px"] = float(flow_error(points, K, zero, zero, rot, trans).median())
    return scores


def train_one(args, lr: float, data: Dict) -> List[Dict[str, float]]:
    """One learning rate: the seeded pose net trained ``--steps`` steps; the held-out rows."""
    import torch

    from endoufm.networks.pose import PoseNet

    torch.manual_seed(args.seed)
    net = PoseNet(args.pose_encoder, output_scale=args.pose_output_scale)
    optimizer = torch.optim.Adam(net.parameters(), lr=lr, betas=(0.9, 0.999))
    batches = torch.Generator().manual_seed(args.seed + 1)  # the same batches for every learning rate
    n_val, n = data["n_val"], data["first"].shape[0]
    rows, start = [], time.time()
    for step in range(1, args.steps + 1):
        idx = torch.randint(n_val, n, (args.batch_size,), generator=batches)
        flip, swap = torch.rand(2, args.batch_size, generator=batches) < 0.5
        a, b, rot, trans = augment(data["first"][idx], data["second"][idx], data["rot"][idx], data["trans"][idx],
                                   flip, swap)
        rot_pred, trans_pred = net(a, b)
        rot_pred, trans_pred = rot_pred.reshape(-1, 3), trans_pred.reshape(-1, 3)
        if args.loss == "flow":
            points, K = augment_points(data["points"][idx], data["K"][idx], data["rot"][idx], data["trans"][idx],
                                       flip, swap, a.shape[-1])
            loss = flow_error(points, K, rot_pred, trans_pred, rot, trans).mean()
        else:
            loss = pose_loss(rot_pred, trans_pred, rot, trans, args.rotation_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % args.eval_every == 0 or step == args.steps:
            row = {"learning_rate": lr, "step": step, "train_loss": float(loss.detach())}
            row.update(held_out_scores(net, *(data[k][:n_val] for k in ("first", "second", "rot", "trans", "points",
                                                                          "K"))))
            row["seconds"] = time.time() - start
            rows.append(row)
            print(f"lr {lr:g} step {step}: loss {row['train_loss']:.3f}, held-out direction cosine "
                  f"{row['direction_cosine']:+.3f}, rotation error {row['rotation_error_deg']:.2f}° "
                  f"(none: {row['no_rotation_error_deg']:.2f}°), flow error {row['flow_error_px']:.2f} px (no motion: "
                  f"{row['no_motion_flow_px']:.2f} px)", flush=True)
    if args.save_dir:
        from endoufm.io.atomic import atomic_write

        with atomic_write(os.path.join(args.save_dir, f"pose_lr{lr:g}.pth")) as tmp:
            torch.save(net.state_dict(), tmp)
    return rows


def rendered_pairs(args):
    """The pairs of ``--pairs`` / ``--data_seed``: rendered (``source_pairs``), or read from ``--pairs_cache``."""
    import numpy as np

    from endoufm.datasets.source_domain import SourceDomain
    from endoufm.datasets.source_pairs import SourceMotion, SourcePairs, render_source_pairs

    cache = args.pairs_cache
    if cache and os.path.isfile(cache):
        z = np.load(cache)
        if [int(v) for v in z["meta"]] != [args.pairs, args.data_seed]:
            raise SystemExit(f"pose_supervised: {cache} holds pairs of --pairs {int(z['meta'][0])} --data_seed "
                             f"{int(z['meta'][1])}, not {args.pairs} / {args.data_seed} (remove it or name another)")
        return SourcePairs(z["first"], z["second"], z["motion"], z["K"], z["depth"], float(z["seconds"]))
    pairs = render_source_pairs(SourceDomain(), SourceMotion(), args.pairs, args.data_seed)
    print(f"rendered {len(pairs)} source-domain pairs in {pairs.seconds:.0f} s", flush=True)
    if cache:
        from endoufm.io.atomic import atomic_write

        with atomic_write(cache) as tmp:
            np.savez(tmp, first=pairs.first, second=pairs.second, motion=pairs.motion, K=pairs.K, depth=pairs.depth,
                     seconds=pairs.seconds, meta=np.array([args.pairs, args.data_seed]))
    return pairs


def first_view_points(pairs, count: int, seed: int, scale: float):
    """``count`` random pixels with depth per pair, back-projected into the first camera: N×count×3 (mm × scale)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    n, h, w = pairs.depth.shape
    points = np.zeros((n, count, 3))
    for i in range(n):
        valid = np.flatnonzero(np.isfinite(pairs.depth[i]))
        if valid.size == 0:
            raise SystemExit(f"pose_supervised: rendered pair {i} has no pixel with depth")
        pick = rng.choice(valid, count, replace=valid.size < count)
        v, u = np.divmod(pick, w)
        rays = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.linalg.inv(pairs.K[i]).T
        points[i] = rays * pairs.depth[i].reshape(-1)[pick, None] * scale
    return points


def load_pairs(args) -> Dict:
    """The pairs as tensors in the pose net's layout and the loss's units (translations and points × scale)."""
    import torch

    pairs = rendered_pairs(args)

    def images(x):
        return torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0

    points = first_view_points(pairs, args.flow_points, args.data_seed, args.translation_scale)
    return {"first": images(pairs.first), "second": images(pairs.second),
            "rot": torch.from_numpy(axis_angle(pairs.motion[:, :3, :3])).float(),
            "trans": torch.from_numpy(pairs.motion[:, :3, 3] * args.translation_scale).float(),
            "points": torch.from_numpy(points).float(), "K": torch.from_numpy(pairs.K).float(),
            "n_val": int(args.pairs * args.val_fraction), "seconds": pairs.seconds}


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import torch

    torch.set_num_threads(args.num_threads)
    data = load_pairs(args)
    rows = [row for lr in args.learning_rates for row in train_one(args, lr, data)]
    print("\n| learning rate | step | held-out direction cosine | rotation error (°) | no rotation (°) | "
          "flow error (px) | no motion (px) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['learning_rate']:g} | {r['step']} | {r['direction_cosine']:+.3f} | "
              f"{r['rotation_error_deg']:.2f} | {r['no_rotation_error_deg']:.2f} | {r['flow_error_px']:.2f} | "
              f"{r['no_motion_flow_px']:.2f} |")
    if args.output_json:
        settings = {k: v for k, v in vars(args).items() if k not in ("output_json", "save_dir", "pairs_cache")}
        write_json(args.output_json, {"settings": settings, "render_seconds": data["seconds"], "rows": rows},
                   indent=2)
    return 0


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
