"""Camera motion per frame: the network's, scale-free (``|t|`` over the mean depth: ``selection_criteria.py``'s
``translation_over_depth``, ``loss_diagnostics.py``'s ``pose/t_over_d``; docs/training.md, "The translation the
pose net starts with"), and the true one of a SCARED-layout dataset with ``frame_data`` JSONs
(``loss_diagnostics.py``, ``train_with_true_poses.py``), also without its rotation or as the translation-only
motion that moves the pixels alike (``train_with_true_poses.py --true_motion_form``)."""

from __future__ import annotations

import os
from typing import Dict, Sequence


def translation_over_depth(T, depth) -> float:
    """``|t|`` of the pose ``T`` (``B×4×4`` tensor, target → source camera) over the mean predicted depth
    (``B×1×H×W`` tensor), averaged over the batch: the motion per frame the network explains the video with."""
    t = T[:, :3, 3].norm(dim=1)
    return float((t / depth.flatten(1).mean(1)).mean())


def frame_data_path(data_path: str, folder: str, frame: int) -> str:
    """The ``frame_data`` JSON of split frame ``frame`` (file index frame − 1), where the SCARED dataset looks
    for it (``endoufm.datasets.scared.FRAME_DATA_TEMPLATES``; left view)."""
    from endoufm.datasets.scared import find_frame_data
    from endoufm.datasets.splits import SplitLine

    path = find_frame_data(data_path, SplitLine(folder, frame, "l", "", 0))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no frame_data JSON for {folder} frame {frame} under {data_path}")
    return path


def frame_pose(data_path: str, folder: str, frame: int):
    """World-to-camera 4×4 (float64, mm) of split frame ``frame`` (file index frame − 1), AF or release layout."""
    from endoufm.datasets.scared import read_frame_pose

    return read_frame_pose(frame_data_path(data_path, folder, frame))


def true_motion(data_path: str, folder: str, frame: int, offsets: Sequence[int], scale: float = 1.0) -> Dict:
    """``{f: 4×4 float64}``: the true transform of frame-0 camera points into the camera of frame ``frame + f``
    (``P(f)·P(0)⁻¹``, the warp's convention), its translation ×``scale``."""
    import numpy as np

    inv0 = np.linalg.inv(frame_pose(data_path, folder, frame))
    out = {}
    for f in offsets:
        T = frame_pose(data_path, folder, frame + f) @ inv0
        T[:3, 3] *= scale
        out[f] = T
    return out


def frame_points(data_path: str, folder: str, frame: int, stride: int = 4):
    """``(points 3×M, K 3×3)``: split frame ``frame``'s true 3-D points in its camera (mm), from every
    ``stride``-th pixel of its ``scene_points`` depth with depth > 0 back-projected through the ``frame_data``
    calibration's ``KL`` (pixels of that depth map)."""
    import numpy as np

    from endoufm.datasets.scared import read_frame_calibration, read_scene_points_depth

    depth_path = os.path.join(data_path, folder, "data", "scene_points", f"scene_points{frame - 1:06d}.tiff")
    if not os.path.isfile(depth_path):
        raise FileNotFoundError(f"no scene_points TIFF for {folder} frame {frame} under {data_path}")
    depth = read_scene_points_depth(depth_path).astype(np.float64)
    K = read_frame_calibration(frame_data_path(data_path, folder, frame))["KL"][:3, :3]
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    z = depth[::stride, ::stride].ravel()
    keep = z > 0
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])[:, keep]
    return (np.linalg.inv(K) @ pixels) * z[keep], K


def project(K, R, t, points):
    """Pixels (2×M) of ``points`` (3×M, camera frame) moved by ``R·X + t`` and projected by ``K``; numpy arrays or
    torch tensors alike."""
    q = K @ (R @ points + t.reshape(3, 1))
    return q[:2] / q[2:]


def pixel_motion_error(T_a, T_b, points, K) -> float:
    """Mean pixel distance between where ``T_a`` and ``T_b`` (4×4) move ``points`` (3×M, camera frame), ``K``."""
    import numpy as np

    moved = [project(K, T[:3, :3], T[:3, 3], points) for T in (T_a, T_b)]
    return float(np.linalg.norm(moved[0] - moved[1], axis=0).mean())


def translation_fit(T, points, K):
    """The motion without rotation that moves ``points`` (3×M, camera frame, mm) to where ``T`` moves them:
    ``R = I`` and the ``t`` of least mean squared pixel distance (L-BFGS from ``T``'s translation, float64).
    docs/training.md, "What the pose must get right". Returns the 4×4 motion."""
    import numpy as np
    import torch

    X, Kt = torch.from_numpy(np.asarray(points, np.float64)), torch.from_numpy(np.asarray(K, np.float64))
    Tt = torch.from_numpy(np.asarray(T, np.float64))
    target = project(Kt, Tt[:3, :3], Tt[:3, 3], X)
    identity = torch.eye(3, dtype=torch.float64)
    t = Tt[:3, 3].clone().requires_grad_(True)
    optimiser = torch.optim.LBFGS([t], max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        loss = ((project(Kt, identity, t, X) - target) ** 2).sum(0).mean()
        loss.backward()
        return loss

    optimiser.step(closure)
    out = np.eye(4)
    out[:3, 3] = t.detach().numpy()
    return out


MOTION_FORMS = ("full", "no_rotation", "translation_fit")
"""``train_with_true_poses.py --true_motion_form``: the true motion; its translation without its rotation; the
translation-only motion fitted to the true motion's pixel motion."""


def motion_in_form(T, form: str, points=None, K=None):
    """``T`` (4×4, mm) in the ``form`` of :data:`MOTION_FORMS`; ``translation_fit`` needs the target frame's true
    ``points`` and ``K`` (:func:`frame_points`)."""
    import numpy as np

    if form == "full":
        return T
    if form == "no_rotation":
        out = np.eye(4)
        out[:3, 3] = T[:3, 3]
        return out
    if form == "translation_fit":
        return translation_fit(T, points, K)
    raise ValueError(f"motion form {form!r} is not one of {MOTION_FORMS}")
