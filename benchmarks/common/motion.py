"""Camera motion per frame: the network's, scale-free (``|t|`` over the mean depth: ``selection_criteria.py``'s
``translation_over_depth``, ``loss_diagnostics.py``'s ``pose/t_over_d``; docs/training.md, "The translation the
pose net starts with"), and the true one of a SCARED-layout dataset with ``frame_data`` JSONs
(``loss_diagnostics.py``, ``train_with_true_poses.py``)."""

from __future__ import annotations

import os
from typing import Dict, Sequence


def translation_over_depth(T, depth) -> float:
    """``|t|`` of the pose ``T`` (``B×4×4`` tensor, target → source camera) over the mean predicted depth
    (``B×1×H×W`` tensor), averaged over the batch: the motion per frame the network explains the video with."""
    t = T[:, :3, 3].norm(dim=1)
    return float((t / depth.flatten(1).mean(1)).mean())


def frame_pose(data_path: str, folder: str, frame: int):
    """World-to-camera 4×4 (float64, mm) of split frame ``frame`` (file index frame − 1), AF or release layout."""
    from endoufm.datasets.scared import read_frame_pose

    for template in ("{folder}/image_02/data/frame_data/frame_data{k:06d}.json",
                     "{folder}/data/frame_data/frame_data{k:06d}.json"):
        path = os.path.join(data_path, template.format(folder=folder, k=frame - 1))
        if os.path.isfile(path):
            return read_frame_pose(path)
    raise FileNotFoundError(f"no frame_data JSON for {folder} frame {frame} under {data_path}")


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
