"""The pose stand-in: the pose network pretrained with supervision on source-domain view pairs (docs/standin.md).

The paper starts its pose encoder from ImageNet's ResNet-18; there is no such file for the small pose nets of
the stand-in configs, and a pose net from scratch reads no motion within the demo's steps (docs/training.md,
"The pose net at the demo's learning rate"). This trains the whole ``PoseNet`` (encoder and decoder) on
``datasets.source_pairs`` — two views of a source scene (the stand-ins' surfaces, textures, light and cameras,
unlike the targets) with their true relative motion — and writes it in the ``weights_N/pose.pth`` layout, which
``--pose_ckpt`` loads strictly.

Loss per pair, on the pose net's ``T_{0→1}`` for the input ``[first, second]``: with ``loss="flow"`` (the shipped
file) the mean pixel distance between where the predicted and the true motion move ``flow_points`` pixels of the
first view (its true depth and K) — what the warp of training needs, whichever mix of rotation and translation
makes it; with ``loss="motion"`` ``1 − cos(t̂, t)`` + 0.3·``|log‖t̂‖ − log‖t‖|`` + ``rotation_weight``·``‖r̂ −
r‖₁ / 0.02`` (axis-angle radians; 0.02 rad ≈ 1.1°). The true translation and depth are taken ×
``translation_scale`` (mm → about the units of the stand-in depth network's first depth). Batches are augmented
as ``train.py`` augments: a horizontal flip (the motion mirrored, ``F·T·F``) and the pair in either order (the
inverse motion).
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Dict, List

import numpy as np
import torch

from .. import geometry
from ..datasets.source_pairs import SourcePairs
from ..io.atomic import write_json
from ..io.checksum import sha256_of
from ..networks.pose import PoseNet
from .standin import save_state

__all__ = ["PoseStandinSettings", "POSE_LOSSES", "POSE_STANDIN_MANIFEST", "axis_angle", "augment", "pose_loss",
           "moved_points", "augment_points", "pixel_motion", "flow_error", "held_out_scores", "first_view_points",
           "pairs_as_tensors", "train_pose_on_pairs", "pretrain_pose_standin", "scores_line"]

MIRROR = (-1.0, 1.0, 1.0)
"""A horizontal flip mirrors x: translation ``F·t``, axis-angle ``−F·r`` (an axial vector), F = diag(MIRROR)."""
POSE_LOSSES = ("motion", "flow")
POSE_STANDIN_MANIFEST = "standin_pose.json"
"""The manifest beside the pose stand-in: settings, log, time, SHA-256 of the file."""


@dataclass(frozen=True)
class PoseStandinSettings:
    """What the pose stand-in is made with: ``scripts/pretrain_pose_standin.py``'s options, whose defaults (the
    shipped build: ``endoufm.options.pose_pretraining`` and the script) are the only ones; no field has a default
    here."""

    pairs: int
    val_fraction: float
    data_seed: int
    seed: int
    steps: int
    batch_size: int
    learning_rate: float
    pose_encoder: str
    pose_output_scale: float
    translation_scale: float
    loss: str
    rotation_weight: float
    flow_points: int
    eval_every: int
    num_threads: int

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


def axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``N×3`` (radians) of rotations ``N×3×3`` (angles below π)."""
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.sin(angle)
    factor = np.where(s > 1e-9, angle / (2.0 * np.where(s > 1e-9, s, 1.0)), 0.5)
    return w * factor[:, None]


def augment(first, second, rot, trans, flip, swap):
    """The batch as ``train.py`` sees it: ``flip`` (B bool) mirrors both views and the motion; ``swap`` (B bool)
    feeds ``[second, first]`` with the inverse motion. Returns (a, b, rot, trans) for the pose net's ``T_{0→1}``
    on ``[a, b]``."""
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
    """The ``motion`` loss of the module docstring, averaged over the batch."""
    cos = torch.nn.functional.cosine_similarity(trans_pred, trans, dim=1)
    length = (torch.log(trans_pred.norm(dim=1) + 1e-8) - torch.log(trans.norm(dim=1) + 1e-8)).abs()
    rotation = (rot_pred - rot).abs().sum(1) / 0.02
    return ((1 - cos) + 0.3 * length + rotation_weight * rotation).mean()


def moved_points(points, rot, trans):
    """``points`` (B×M×3) under the motion ``(rot, trans)`` (axis-angle, translation B×3): ``R·X + t``."""
    T = geometry.transformation_from_parameters(rot[:, None], trans[:, None])
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def augment_points(points, K, rot, trans, flip, swap, width: int):
    """The first view's points (B×M×3, its camera) and K (B×3×3) for the augmented pair of :func:`augment`
    (``rot``, ``trans``: the motion before augmentation): a swap starts from the second camera (``T·X``), a flip
    mirrors x and the principal point (``cx → W − 1 − cx``)."""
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
    """Median direction cosine, rotation error (degrees) and, with ``points``, flow error (pixels) on held-out
    pairs, in evaluation mode, each beside predicting no rotation / no motion."""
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


def first_view_points(pairs: SourcePairs, count: int, seed: int, scale: float) -> np.ndarray:
    """``count`` random pixels with depth per pair, back-projected into the first camera: N×count×3 (mm × scale)."""
    rng = np.random.default_rng(seed)
    n, h, w = pairs.depth.shape
    points = np.zeros((n, count, 3))
    for i in range(n):
        valid = np.flatnonzero(np.isfinite(pairs.depth[i]))
        if valid.size == 0:
            raise ValueError(f"source pair {i} has no pixel with depth")
        pick = rng.choice(valid, count, replace=valid.size < count)
        v, u = np.divmod(pick, w)
        rays = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ np.linalg.inv(pairs.K[i]).T
        points[i] = rays * pairs.depth[i].reshape(-1)[pick, None] * scale
    return points


def pairs_as_tensors(pairs: SourcePairs, flow_points: int, data_seed: int, translation_scale: float,
                     n_val: int) -> Dict[str, Any]:
    """The pairs in the pose net's layout and the loss's units (translations and points × scale); the first
    ``n_val`` are the held-out ones."""
    def images(x):
        return torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0

    points = first_view_points(pairs, flow_points, data_seed, translation_scale)
    return {"first": images(pairs.first), "second": images(pairs.second),
            "rot": torch.from_numpy(axis_angle(pairs.motion[:, :3, :3])).float(),
            "trans": torch.from_numpy(pairs.motion[:, :3, 3] * translation_scale).float(),
            "points": torch.from_numpy(points).float(), "K": torch.from_numpy(pairs.K).float(),
            "n_val": int(n_val), "seconds": pairs.seconds}


def train_pose_on_pairs(data: Dict[str, Any], steps: int, learning_rate: float, batch_size: int, seed: int,
                        pose_encoder: str, pose_output_scale: float, loss: str, rotation_weight: float,
                        eval_every: int, report: Callable[[Dict[str, float]], None] = lambda row: None
                        ) -> "tuple[PoseNet, List[Dict[str, float]]]":
    """A seeded ``PoseNet`` trained ``steps`` Adam steps on the training pairs of ``data``
    (:func:`pairs_as_tensors`); the batches come from a generator seeded ``seed + 1``, so runs that differ only
    in the learning rate see the same batches. Every ``eval_every`` steps and at the end: a row of
    :func:`held_out_scores` and the batch loss, passed to ``report``. Returns (net, rows)."""
    if loss not in POSE_LOSSES:
        raise ValueError(f"pose loss {loss!r} is not one of {POSE_LOSSES}")
    torch.manual_seed(seed)
    net = PoseNet(pose_encoder, output_scale=pose_output_scale)
    optimizer = torch.optim.Adam(net.parameters(), lr=learning_rate, betas=(0.9, 0.999))
    batches = torch.Generator().manual_seed(seed + 1)
    n_val, n = data["n_val"], data["first"].shape[0]
    rows, start = [], time.time()
    for step in range(1, steps + 1):
        idx = torch.randint(n_val, n, (batch_size,), generator=batches)
        flip, swap = torch.rand(2, batch_size, generator=batches) < 0.5
        a, b, rot, trans = augment(data["first"][idx], data["second"][idx], data["rot"][idx], data["trans"][idx],
                                   flip, swap)
        rot_pred, trans_pred = net(a, b)
        rot_pred, trans_pred = rot_pred.reshape(-1, 3), trans_pred.reshape(-1, 3)
        if loss == "flow":
            points, K = augment_points(data["points"][idx], data["K"][idx], data["rot"][idx], data["trans"][idx],
                                       flip, swap, a.shape[-1])
            value = flow_error(points, K, rot_pred, trans_pred, rot, trans).mean()
        else:
            value = pose_loss(rot_pred, trans_pred, rot, trans, rotation_weight)
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()
        if step % eval_every == 0 or step == steps:
            row = {"learning_rate": learning_rate, "step": step, "train_loss": float(value.detach())}
            row.update(held_out_scores(net, *(data[k][:n_val] for k in ("first", "second", "rot", "trans", "points",
                                                                          "K"))))
            row["seconds"] = time.time() - start
            rows.append(row)
            report(row)
    return net, rows


def pretrain_pose_standin(out_dir: str, file_name: str, settings: PoseStandinSettings, pairs: SourcePairs,
                          report: Callable[[Dict[str, float]], None] = lambda row: None) -> Dict[str, Any]:
    """Train the pose stand-in on ``pairs`` (rendered with ``settings.data_seed``), write ``out_dir/file_name``
    (the ``PoseNet`` state dict: the ``weights_N/pose.pth`` layout) and :data:`POSE_STANDIN_MANIFEST`; returns
    the manifest."""
    if settings.num_threads > 0:
        torch.set_num_threads(settings.num_threads)
    start = time.time()
    n_val = int(settings.pairs * settings.val_fraction)
    data = pairs_as_tensors(pairs, settings.flow_points, settings.data_seed, settings.translation_scale, n_val)
    net, rows = train_pose_on_pairs(data, settings.steps, settings.learning_rate, settings.batch_size, settings.seed,
                                    settings.pose_encoder, settings.pose_output_scale, settings.loss,
                                    settings.rotation_weight, settings.eval_every, report)
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, file_name)
    state = net.state_dict()
    save_state(state, path)
    manifest = {"settings": settings.as_dict(),
                "file": {"file": file_name, "sha256": sha256_of(path), "bytes": os.path.getsize(path),
                         "tensors": len(state), "parameters": int(sum(p.numel() for p in net.parameters()))},
                "log": rows,
                "seconds": {"render": round(float(pairs.seconds), 1), "train": round(time.time() - start, 1)},
                "machine": {"torch": torch.__version__, "python": platform.python_version(),
                            "threads": torch.get_num_threads()}}
    write_json(os.path.join(out_dir, POSE_STANDIN_MANIFEST), manifest, indent=2)
    return manifest


def scores_line(row: Dict[str, float]) -> str:
    """One log line of a :func:`held_out_scores` row."""
    return (f"lr {row['learning_rate']:g} step {row['step']}: loss {row['train_loss']:.3f}, held-out direction cosine "
            f"{row['direction_cosine']:+.3f}, rotation error {row['rotation_error_deg']:.2f}° (none: "
            f"{row['no_rotation_error_deg']:.2f}°), flow error {row['flow_error_px']:.2f} px (no motion: "
            f"{row['no_motion_flow_px']:.2f} px)")

