"""Source-domain view pairs with their true relative motion: the pose net's supervised pretraining data.

The paper's pose net starts from ImageNet's ResNet-18; there is none here, and a pose net trained from scratch
reads no motion within the demo's steps (docs/training.md, "The pose net at the demo's learning rate").
``benchmarks/pose_supervised.py`` trains the pose net on these pairs: two views of one source-domain scene
(``source_domain.py``: its surfaces, textures, light and cameras), the second camera moved from the first by a
small random motion (``SourceMotion``), both rendered with the same light.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Dict, Tuple

import numpy as np

from .source_domain import (
    SourceDomain,
    render_rays,
    rotation_about,
    scene_rays,
    source_scene,
    to_uint8,
    view_camera,
)

__all__ = ["SourceMotion", "SourcePairs", "render_source_pairs"]


@dataclass(frozen=True)
class SourceMotion:
    """The second camera's motion relative to the first, in the first camera's frame, drawn per pair: a
    translation of ``translation_mm`` (uniform) along a random direction whose optical-axis (z) component is
    scaled by ``forward_share`` before normalising, and a rotation of ``rotation_deg`` (uniform) about a random
    axis. The demo's camera glides ~2.5 mm per frame with ~1° of rotation (``synthetic.camera_path``)."""

    translation_mm: Tuple[float, float] = (1.0, 4.0)
    forward_share: float = 0.5
    rotation_deg: Tuple[float, float] = (0.0, 2.5)

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class SourcePairs:
    """``first``, ``second``: N×H×W×3 uint8 views; ``motion``: N×4×4 float64, first-camera points → second
    camera (``T = C₂⁻¹·C₁`` for camera-to-scene poses C; the pose net's ``T_{0→f}`` with the first as frame 0);
    ``K``: N×3×3 intrinsics (pixels); ``depth``: N×H×W float32, the first view's camera depth (mm, NaN where
    the ray missed)."""

    first: np.ndarray
    second: np.ndarray
    motion: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    seconds: float = 0.0

    def __len__(self) -> int:
        return int(self.first.shape[0])


def _pose(R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    C = np.eye(4)
    C[:3, :3], C[:3, 3] = R, origin
    return C


def render_source_pairs(domain: SourceDomain, motion: SourceMotion, num_pairs: int, seed: int) -> SourcePairs:
    """Render ``num_pairs`` pairs: scene ``i // views_per_scene`` draws from ``default_rng([seed, 11, scene])``,
    its pairs from the same generator in order (deterministic; other streams than ``render_source_views``)."""
    start = time.time()
    h, w = domain.height, domain.width
    first = np.zeros((num_pairs, h, w, 3), np.uint8)
    second = np.zeros_like(first)
    motions = np.zeros((num_pairs, 4, 4))
    Ks = np.zeros((num_pairs, 3, 3))
    depth = np.zeros((num_pairs, h, w), np.float32)
    rng, scene = None, None
    for i in range(num_pairs):
        if i % domain.views_per_scene == 0:
            rng = np.random.default_rng([int(seed), 11, i // domain.views_per_scene])
            scene = source_scene(rng, domain)
        origin, R, K, light = view_camera(rng, scene, domain)
        direction = rng.normal(size=3) * np.array([1.0, 1.0, motion.forward_share])
        t = direction / np.linalg.norm(direction) * rng.uniform(*motion.translation_mm)
        axis = rng.normal(size=3)
        dR = rotation_about(axis / np.linalg.norm(axis), np.deg2rad(rng.uniform(*motion.rotation_deg)))
        C1, C2 = _pose(R, origin), _pose(R @ dR, origin + R @ t)
        ambient = rng.uniform(*domain.ambient)
        views = []
        for C in (C1, C2):
            rays = scene_rays(K, C[:3, :3], h, w)
            views.append(render_rays(scene, C[:3, 3].astype(np.float32), rays, light, ambient, rng, domain.noise_std))
        first[i] = to_uint8(views[0][0]).reshape(h, w, 3)
        second[i] = to_uint8(views[1][0]).reshape(h, w, 3)
        motions[i], Ks[i], depth[i] = np.linalg.inv(C2) @ C1, K, views[0][1].reshape(h, w)
    return SourcePairs(first, second, motions, Ks, depth, seconds=time.time() - start)
