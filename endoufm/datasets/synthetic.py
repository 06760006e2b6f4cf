"""A synthetic endoscopy-like dataset in the SCARED ``af`` layout, with its splits and GT, from a seed.

Scene: a tissue-like surface (a periodic heightfield over a plane: noise octaves with folds of 10–150 mm
wavelength) with a periodic procedural texture (mottled pink tissue, fat patches, branching vessels) and a
wetness map, seen by a camera that glides over it on a smooth random path, tilted ~40° from the surface
normal so each view spans a ~3× depth range (about 35–140 mm), moving ~2.5 mm per frame (median ~4 pixels
of motion per frame at 128×160). The light sits at the camera centre: Lambertian + Blinn-Phong highlights
(specular exponent 40, modulated by wetness), intensity falling with the squared distance, gamma 2.2,
a soft highlight shoulder and slight sensor noise. Rendering is exact ray casting (bracketed root finding on every pixel's ray), so the
depth GT, the poses and the images agree to float precision.

Written in SCARED conventions so the real code paths read it unchanged::

    <out>/datasetN/keyframe1/image_02/data/{f:010d}.png                  f = k + 1 (1-based frames)
    <out>/datasetN/keyframe1/data/scene_points/scene_points{k:06d}.tiff   float32 XYZ (mm), stacked:
                                                                          left on top, right half NaN
    <out>/datasetN/keyframe1/data/frame_data/frame_data{k:06d}.json       "camera-pose" (world-to-camera,
                                                                          world = frame 0's camera) and
                                                                          "camera-calibration"
    <out>/splits/{train,val,test}_files.txt, test_files_sequence1.txt, gt_depths.npz, gt_poses_sequence1.npz

Intrinsics: SCARED's normalised K = [[0.82, 0, 0.5], [0, 1.02, 0.5]] at the rendered size (pixel-index
convention of the loader: pixel (u, v) looks along K⁻¹[u, v, 1]).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

from ..io.atomic import atomic_write, write_json
from . import export_gt_depths  # the package's GT export (datasets/__init__.py imports no synthetic)
from .scared import SCARED_K, SCAREDDataset, export_gt_poses
from .splits import read_split_file, write_split_file

__all__ = ["make_synthetic_dataset", "SurfaceScene", "make_texture", "render_view", "camera_path", "first_hit",
           "periodic_lookup", "periodic_noise", "HEIGHT_PERIOD_MM", "TISSUE_OCTAVES",
           "rot_x", "rot_z", "LOOK_DOWN"]

_TEXTURE_PERIOD_MM = 256.0  # the albedo / wetness textures repeat every 256 mm
HEIGHT_PERIOD_MM = 512.0  # the heightfield repeats every 512 mm
_COARSE_TEXEL_MM = 2.0
_NUM_SAMPLES = 20  # ray-march samples between the heightfield's envelope planes
_REFINE_STEPS = 6
_REMAP_COLS = 1024
TISSUE_OCTAVES = ((150.0, 0.10), (60.0, 0.12), (25.0, 0.10), (10.0, 0.06))
"""(wavelength mm, RMS slope) of the heightfield's noise octaves: the tissue-like folds of the target scenes."""
LIGHTING = ("endoscope", "uniform")
"""``endoscope``: the light at the camera centre, inverse-square falloff, wet specular highlights (default);
``uniform``: the same Lambertian shading with neither falloff nor highlights (a control for the lighting)."""


# --------------------------------------------------------------------------------------------------
# texture
# --------------------------------------------------------------------------------------------------


def periodic_noise(rng: np.random.Generator, size: int, feature_texels: float) -> np.ndarray:
    """Periodic smooth noise (Gaussian-filtered white noise in the Fourier domain), zero mean, unit std."""
    white = rng.standard_normal((size, size)).astype(np.float32)
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    sigma = 1.0 / (2.0 * np.pi * max(feature_texels, 0.5))
    spectrum = np.fft.rfft2(white) * np.exp(-0.5 * (fx ** 2 + fy ** 2) / sigma ** 2)
    out = np.fft.irfft2(spectrum, s=(size, size))
    out -= out.mean()
    return (out / (out.std() + 1e-12)).astype(np.float32)


def _vessels(rng: np.random.Generator, size: int, texel_mm: float, count: int) -> np.ndarray:
    """Periodic map in [0, 1] of branching vessel-like curves (drawn on a 3×3 tiling, folded back)."""
    canvas = np.zeros((3 * size, 3 * size), np.float32)
    shift = 8  # sub-pixel bits of cv2.polylines
    step = 0.5 / texel_mm  # 0.5 mm per step
    stack: List[Tuple[np.ndarray, float, float, int]] = []
    for _ in range(count):
        start = rng.uniform(size, 2 * size, 2)
        stack.append((start, rng.uniform(0, 2 * np.pi), rng.uniform(0.4, 1.25), 0))
    while stack:
        point, heading, width_mm, depth = stack.pop()
        length = int(rng.integers(60, 400)) // (depth + 1)
        pts = [point.copy()]
        turn = 0.0
        for _ in range(max(length, 4)):
            turn = 0.9 * turn + rng.normal(0, 0.035)
            heading += turn
            point = point + step * np.array([np.cos(heading), np.sin(heading)])
            pts.append(point.copy())
            if depth < 2 and rng.random() < 0.012:
                stack.append((point.copy(), heading + rng.choice([-1, 1]) * rng.uniform(0.4, 1.1),
                              width_mm * 0.6, depth + 1))
        poly = np.round(np.array(pts) * (1 << shift)).astype(np.int32)[None]
        cv2.polylines(canvas, poly, False, float(rng.uniform(0.5, 1.0)), max(1, int(round(width_mm / texel_mm))),
                      cv2.LINE_AA, shift)
    canvas = cv2.GaussianBlur(canvas, (0, 0), max(0.6, 0.25 / texel_mm))
    return np.clip(canvas.reshape(3, size, 3, size).sum(axis=(0, 2)), 0.0, 1.0)


def make_texture(rng: np.random.Generator, texel_mm: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """Periodic tissue albedo ``T×T×3`` (linear RGB in (0, 1)) and wetness ``T×T`` in [0.2, 1]
    (T = 256 mm / ``texel_mm``): mottled pink tissue, yellowish fat patches, branching dark-red vessels."""
    size = int(round(_TEXTURE_PERIOD_MM / texel_mm))

    def noise(feature_mm: float) -> np.ndarray:
        return periodic_noise(rng, size, feature_mm / texel_mm)

    fine, mid, large, fat = noise(0.5), noise(2.5), noise(15.0), noise(10.0)
    base = np.array([0.62, 0.22, 0.20], np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    shade = 1.0 + 0.18 * large + 0.14 * mid + 0.10 * fine
    albedo = base[None, None, :] * shade[..., None]
    albedo[..., 1:] += (0.04 * mid)[..., None]
    fat_weight = np.clip((fat - 0.9) / 0.6, 0.0, 1.0)[..., None]
    albedo = albedo * (1 - fat_weight) + np.array([0.88, 0.64, 0.36], np.float32) * (1 + 0.1 * fine[..., None]) \
        * fat_weight
    vessels = _vessels(rng, size, texel_mm, count=int(rng.integers(14, 22)))[..., None]
    albedo = albedo * (1 - 0.7 * vessels) + np.array([0.30, 0.03, 0.05], np.float32) * 0.7 * vessels
    wet = np.clip(0.6 + 0.35 * noise(6.0), 0.2, 1.0)
    return np.clip(albedo, 0.02, 0.98).astype(np.float32), wet.astype(np.float32)


# --------------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------------


@dataclass
class SurfaceScene:
    """Periodic heightfield z = h(x, y) over the scene's xy plane (mm) with its textures.

    ``height``, ``grad_x``, ``grad_y``: grids of h, ∂h/∂x, ∂h/∂y (spacing ``height_texel_mm``); h is
    bilinearly interpolated (that is the rendered surface), its gradient too (the shading normals).
    """

    height: np.ndarray
    grad_x: np.ndarray
    grad_y: np.ndarray
    height_texel_mm: float
    albedo: np.ndarray  # T×T×3
    wetness: np.ndarray  # T×T
    texel_mm: float
    coarse: np.ndarray  # t×t×3 multiplicative colour variation

    @property
    def envelope(self) -> Tuple[float, float]:
        return float(self.height.min()), float(self.height.max())

    @classmethod
    def random(cls, rng: np.random.Generator, texel_mm: float = 0.25,
               octaves: Tuple[Tuple[float, float], ...] = TISSUE_OCTAVES) -> "SurfaceScene":
        """Folds from ``octaves`` ((wavelength mm, RMS slope) of periodic noise; default ~10–150 mm, slope ~0.1
        each); texture texel ``texel_mm``."""
        # texel sizes divide the periods exactly, so shifting the camera by 512 mm changes nothing
        texel_mm = _TEXTURE_PERIOD_MM / max(8, int(round(_TEXTURE_PERIOD_MM / texel_mm)))
        h_texel = 2.0 * texel_mm
        size = int(round(HEIGHT_PERIOD_MM / h_texel))
        height = np.zeros((size, size), np.float32)
        for wavelength_mm, slope in octaves:
            feature = wavelength_mm / (2 * np.pi) / h_texel
            amplitude = slope * wavelength_mm / (2 * np.pi) * rng.uniform(0.7, 1.3)
            height += np.float32(amplitude) * periodic_noise(rng, size, feature)
        grad_x = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) / (2 * h_texel)
        grad_y = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) / (2 * h_texel)
        albedo, wet = make_texture(rng, texel_mm)
        coarse = 1.0 + 0.12 * np.stack([periodic_noise(rng, 256, 20.0) for _ in range(3)], -1)
        return cls(height, grad_x.astype(np.float32), grad_y.astype(np.float32), h_texel, albedo, wet,
                   texel_mm, coarse.astype(np.float32))


def periodic_lookup(grid: np.ndarray, x: np.ndarray, y: np.ndarray, texel_mm: float) -> np.ndarray:
    """Bilinear periodic lookup of ``grid`` at scene positions ``x``, ``y`` (mm, 1-D) → ``len(x)`` values."""
    scale = np.float32(1.0 / texel_mm)
    n = x.shape[0]
    rows = -(-n // _REMAP_COLS)
    maps = np.zeros((2, rows * _REMAP_COLS), np.float32)  # cv2.remap wants 2-D maps < 32767 wide
    # no modulo needed: remap's BORDER_WRAP wraps any coordinate; render_view keeps them within a few periods
    np.multiply(x, scale, out=maps[0, :n], casting="unsafe")
    np.multiply(y, scale, out=maps[1, :n], casting="unsafe")
    out = cv2.remap(grid, maps[0].reshape(rows, _REMAP_COLS), maps[1].reshape(rows, _REMAP_COLS),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape((rows * _REMAP_COLS,) + grid.shape[2:])[:n]


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


LOOK_DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # camera x, y, z axes in the scene frame


def camera_path(rng: np.random.Generator, num_frames: int, speed_mm: float = 2.5) -> List[np.ndarray]:
    """Camera-to-scene 4×4 poses: smooth glide ~``speed_mm`` per frame at ~45 mm above the surface, tilted
    ~40° (image top looks farther), slowly turning, rolling and bobbing."""
    p = rng.uniform(0, 2 * np.pi, 8)
    w = rng.uniform(0.6, 1.4, 8) * 2 * np.pi / max(num_frames, 60)
    heading0 = rng.uniform(0, 2 * np.pi)
    yaw0 = rng.uniform(0, 2 * np.pi)
    tilt0 = np.deg2rad(rng.uniform(36.0, 44.0))
    height0 = rng.uniform(42.0, 48.0)
    position = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100)])
    poses = []
    for t in range(num_frames):
        heading = heading0 + 0.7 * np.sin(w[0] * t + p[0])
        speed = speed_mm * (1.0 + 0.3 * np.sin(w[1] * t + p[1]))
        if t > 0:
            position = position + speed * np.array([np.cos(heading), np.sin(heading)])
        height = height0 + 5.0 * np.sin(w[2] * t + p[2])
        yaw = yaw0 + 0.35 * np.sin(w[3] * t + p[3])
        tilt = tilt0 + np.deg2rad(4.0) * np.sin(w[4] * t + p[4])
        roll = np.deg2rad(3.0) * np.sin(w[5] * t + p[5])
        R = rot_z(yaw) @ LOOK_DOWN @ rot_x(tilt) @ rot_z(roll)
        pose = np.eye(4)
        pose[:3, :3] = R
        pose[:3, 3] = (position[0], position[1], height)
        poses.append(pose)
    return poses


def _pixel_rays(height: int, width: int) -> np.ndarray:
    """Camera-frame rays K⁻¹[u, v, 1] (z = 1, so the ray parameter is the depth), ``H×W×3`` float32."""
    K = SCARED_K[:3, :3].astype(np.float64).copy()
    K[0] *= width
    K[1] *= height
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    return (pix @ np.linalg.inv(K).T).astype(np.float32)


def render_view(scene: SurfaceScene, cam_to_scene: np.ndarray, rays: np.ndarray,
                rng: Optional[np.random.Generator] = None,
                lighting: str = "endoscope") -> Tuple[np.ndarray, np.ndarray]:
    """Ray-cast one view: (RGB uint8 ``H×W×3``, camera-frame points float32 ``H×W×3`` in mm, NaN = no hit).

    Radiance at a surface point at distance r from the camera (the light), cos = n·l, albedo ρ, wetness w:
    ``endoscope``: ``(50/r)²·(1.1ρ·cos + 0.9w·cos⁴⁰) + 0.01ρ``; ``uniform``: ``1.1ρ·cos + 0.01ρ``; then
    sensor noise, the shoulder ``1 − exp(−1.1·radiance)`` and gamma 1/2.2.

    Each ray is sampled ``_NUM_SAMPLES`` times between the heightfield's envelope planes; the first sign
    change of (ray height − surface height) brackets the first hit, regula falsi refines it.
    """
    h, w = rays.shape[:2]
    R = cam_to_scene[:3, :3].astype(np.float32)
    o = cam_to_scene[:3, 3].astype(np.float32)
    o[:2] = np.mod(o[:2], HEIGHT_PERIOD_MM)  # every texture and the heightfield repeat every 512 mm
    d = rays.reshape(-1, 3) @ R.T  # scene-frame directions; the ray parameter is the camera depth
    depth, found = first_hit(scene, o, d)
    rgb = _shade(scene, o, d, depth, found, rng, lighting)
    image = np.round(rgb.reshape(h, w, 3) * 255.0).astype(np.uint8)
    points = (rays * depth.reshape(h, w, 1)).astype(np.float32)
    return image, points


def first_hit(scene: SurfaceScene, o: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(camera depth of each ray's first hit, NaN for none; whether it hit): ``_NUM_SAMPLES`` samples between
    the envelope planes bracket the first sign change, ``_REFINE_STEPS`` of regula falsi refine it."""
    n = d.shape[0]
    dx, dy, dz = d[:, 0].copy(), d[:, 1].copy(), d[:, 2].copy()

    def F(t: np.ndarray, idx: Optional[np.ndarray] = None) -> np.ndarray:  # > 0 above the surface
        ddx, ddy, ddz = (dx, dy, dz) if idx is None else (dx[idx], dy[idx], dz[idx])
        surface = periodic_lookup(scene.height, o[0] + t * ddx, o[1] + t * ddy, scene.height_texel_mm)
        return o[2] + t * ddz - surface

    down = np.minimum(dz, -1e-6)
    z_min, z_max = scene.envelope
    t_lo = np.maximum((o[2] - z_max) / -down, 1e-3).astype(np.float32)
    t_hi = np.maximum((o[2] - z_min) / -down, t_lo + 1e-3).astype(np.float32)
    lo, hi = t_lo.copy(), t_hi.copy()
    f_lo = F(t_lo)
    f_hi = np.zeros(n, np.float32)
    found = np.zeros(n, bool)
    active = np.nonzero(f_lo > 0)[0]
    prev_t, prev_f = t_lo[active], f_lo[active]
    for i in range(1, _NUM_SAMPLES + 1):  # march only the rays still looking for their first hit
        if active.size == 0:
            break
        t = t_lo[active] + (t_hi[active] - t_lo[active]) * np.float32(i / _NUM_SAMPLES)
        f = F(t, active)
        hit = f <= 0
        idx = active[hit]
        lo[idx], hi[idx], f_lo[idx], f_hi[idx] = prev_t[hit], t[hit], prev_f[hit], f[hit]
        found[idx] = True
        keep = ~hit
        active, prev_t, prev_f = active[keep], t[keep], f[keep]
    idx = np.nonzero(found)[0]
    a, b, fa, fb = lo[idx], hi[idx], f_lo[idx], f_hi[idx]
    for _ in range(_REFINE_STEPS):  # regula falsi, kept away from the bracket ends
        denom = np.where(fa - fb == 0, np.float32(1.0), fa - fb)
        t = np.clip(a + (b - a) * fa / denom, a + 0.02 * (b - a), b - 0.02 * (b - a))
        f = F(t, idx)
        above = f > 0
        a, fa = np.where(above, t, a), np.where(above, f, fa)
        b, fb = np.where(above, b, t), np.where(above, fb, f)
    depth = np.full(n, np.nan, np.float32)
    depth[idx] = np.where(np.abs(fa) < np.abs(fb), a, b)
    return depth, found


def _shade(scene: SurfaceScene, o: np.ndarray, d: np.ndarray, depth: np.ndarray, found: np.ndarray,
           rng: Optional[np.random.Generator], lighting: str) -> np.ndarray:
    """Gamma-encoded RGB in [0, 1] (``n×3``) of the hit points (``render_view``'s radiance model)."""
    n = d.shape[0]
    p = o[None, :] + np.nan_to_num(depth)[:, None] * d
    px, py = p[:, 0].copy(), p[:, 1].copy()
    gx = periodic_lookup(scene.grad_x, px, py, scene.height_texel_mm)
    gy = periodic_lookup(scene.grad_y, px, py, scene.height_texel_mm)
    normal = np.stack([-gx, -gy, np.ones(n, np.float32)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    to_light = o[None, :] - p
    dist = np.linalg.norm(to_light, axis=1, keepdims=True)
    to_light /= np.maximum(dist, 1e-6)
    cos = np.clip(np.sum(normal * to_light, 1), 0.0, 1.0)

    albedo = periodic_lookup(scene.albedo, px, py, scene.texel_mm)
    albedo = albedo * periodic_lookup(scene.coarse, px, py, _COARSE_TEXEL_MM)
    wet = periodic_lookup(scene.wetness, px, py, scene.texel_mm)

    if lighting not in LIGHTING:
        raise ValueError(f"render_view: lighting must be one of {LIGHTING}, got {lighting!r}")
    endoscope = lighting == "endoscope"
    falloff = (50.0 / np.maximum(dist[:, 0], 1.0)) ** 2 if endoscope else np.ones(n, np.float32)
    specular = 0.9 * wet * cos ** 40 if endoscope else np.zeros(n, np.float32)
    radiance = falloff[:, None] * (1.1 * albedo * cos[:, None] + specular[:, None]) + 0.01 * albedo
    if rng is not None:
        radiance = radiance + rng.normal(0.0, 0.004, radiance.shape).astype(np.float32)
    radiance[~found] = 0.0
    exposed = 1.0 - np.exp(-1.1 * np.maximum(radiance, 0.0))  # soft shoulder: highlights rarely clip
    return np.clip(exposed, 0.0, 1.0) ** np.float32(1 / 2.2)


# --------------------------------------------------------------------------------------------------
# dataset writer
# --------------------------------------------------------------------------------------------------


def _write_tiff_points(path: str, points: np.ndarray) -> None:
    """SCARED ``scene_points``: float32 XYZ, left view on top, right half NaN (not rendered)."""
    h = points.shape[0]
    stacked = np.full((2 * h,) + points.shape[1:], np.nan, np.float32)
    stacked[:h] = points
    # OpenCV stores BGR order: reverse so the file holds X, Y, Z (channel 0 = Z when OpenCV reads it back)
    with atomic_write(path) as tmp:
        ok = cv2.imwrite(tmp, np.ascontiguousarray(stacked[..., ::-1]),
                         [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_ADOBE_DEFLATE])
        if not ok:
            raise OSError(f"could not write {path}")


def make_synthetic_dataset(out_dir: str, num_sequences: int, frames_per_sequence: int, height: int = 256,
                           width: int = 320, seed: int = 0, test_stride: int = 2, export_gt: bool = True,
                           scene_points: str = "test", progress: bool = False,
                           lighting: str = "endoscope") -> Dict[str, Any]:
    """Render the dataset (see the module docstring) and return what was written.

    Sequences ``dataset1..N-1`` (``keyframe1``) train, ``datasetN`` tests (with one sequence, it serves all
    splits). Train lines: frames 2..F−1 (the last ~10% of each training sequence go to val); test lines:
    frames 2..F−1 of the test sequence every ``test_stride``; pose sequence 1: frames 1..F−1 of the test
    sequence. ``scene_points``: write the TIFFs for ``"test"`` frames only (default) or ``"all"``.
    ``export_gt``: write ``splits/gt_depths.npz`` and ``splits/gt_poses_sequence1.npz`` with the same code as
    ``scripts/export_gt_depth.py`` / ``export_gt_pose.py``.
    ``lighting``: ``"endoscope"`` (default: point light at the camera, falloff, highlights) or ``"uniform"``
    (:func:`render_view`).
    Returns ``{"data_path", "split_dir", "sequences", "num_frames", "lines": {split: count},
    "gt_depths", "gt_poses_sequence1", "seconds"}``.
    """
    if num_sequences < 1 or frames_per_sequence < 4:
        raise ValueError("need at least 1 sequence of at least 4 frames")
    if lighting not in LIGHTING:
        raise ValueError(f"lighting must be one of {LIGHTING}, got {lighting!r}")
    if scene_points not in ("test", "all"):
        raise ValueError(f"scene_points must be 'test' or 'all', got {scene_points!r}")
    start = time.time()
    out_dir = os.path.abspath(out_dir)
    split_dir = os.path.join(out_dir, "splits")
    os.makedirs(split_dir, exist_ok=True)
    F = int(frames_per_sequence)
    names = [f"dataset{i + 1}/keyframe1" for i in range(num_sequences)]
    train_lines, val_lines, test_lines, pose_lines = _split_lines(names, F, test_stride)
    rays = _pixel_rays(height, width)
    calibration = _calibration(height, width)
    frames_total = 0
    for s_index, name in enumerate(names):
        want_points = set(range(1, F + 1)) if scene_points == "all" else \
            ({f for _, f, _ in test_lines} if name == names[-1] else set())
        frames_total += _render_sequence(out_dir, name, s_index, seed, F, rays, calibration, want_points,
                                         lighting, width)
        if progress:
            print(f"  {name}: {F} frames ({time.time() - start:.1f} s)", flush=True)

    write_split_file(os.path.join(split_dir, "train_files.txt"), train_lines)
    write_split_file(os.path.join(split_dir, "val_files.txt"), val_lines)
    write_split_file(os.path.join(split_dir, "test_files.txt"), test_lines)
    write_split_file(os.path.join(split_dir, "test_files_sequence1.txt"), pose_lines)
    result: Dict[str, Any] = {
        "data_path": out_dir, "split_dir": split_dir, "sequences": names, "num_frames": frames_total,
        "lines": {"train": len(train_lines), "val": len(val_lines), "test": len(test_lines),
                  "sequence1": len(pose_lines)},
        "gt_depths": None, "gt_poses_sequence1": None,
    }
    if export_gt:
        result["gt_depths"] = export_gt_depths(
            _scared_on(out_dir, os.path.join(split_dir, "test_files.txt")),
            os.path.join(split_dir, "gt_depths.npz"), progress=False)
        result["gt_poses_sequence1"] = export_gt_poses(
            _scared_on(out_dir, os.path.join(split_dir, "test_files_sequence1.txt")),
            os.path.join(split_dir, "gt_poses_sequence1.npz"))
    result["seconds"] = time.time() - start
    return result


Line = Tuple[str, int, str]


def _split_lines(names: List[str], F: int, test_stride: int) -> Tuple[List[Line], List[Line], List[Line], List[Line]]:
    """(train, val, test, pose sequence 1) split lines of ``make_synthetic_dataset``."""
    test_name = names[-1]
    train_names = names[:-1] if len(names) > 1 else names
    test_frames = list(range(2, F, max(1, int(test_stride))))
    train_lines: List[Line] = []
    val_lines: List[Line] = []
    for name in train_names:
        frames = list(range(2, F))
        n_val = max(1, int(round(0.1 * len(frames))))
        train_lines += [(name, f, "l") for f in frames[:-n_val]]
        val_lines += [(name, f, "l") for f in frames[-n_val:]]
    test_lines = [(test_name, f, "l") for f in test_frames]
    pose_lines = [(test_name, f, "l") for f in range(1, F)]
    return train_lines, val_lines, test_lines, pose_lines


def _calibration(height: int, width: int) -> Dict[str, Any]:
    """The ``camera-calibration`` of every ``frame_data`` JSON: SCARED's K in pixels, a 4.2 mm baseline."""
    K_px = SCARED_K[:3, :3].astype(np.float64).copy()
    K_px[0] *= width
    K_px[1] *= height
    return {"KL": K_px.tolist(), "DL": [0.0] * 5, "KR": K_px.tolist(), "DR": [0.0] * 5,
            "R": np.eye(3).tolist(), "T": [-4.2, 0.0, 0.0]}


def _render_sequence(out_dir: str, name: str, s_index: int, seed: int, F: int, rays: np.ndarray,
                     calibration: Dict[str, Any], want_points: set, lighting: str, width: int) -> int:
    """Render and write one sequence (frames, ``scene_points`` of ``want_points``, poses); returns its frame
    count. Its scene and camera path draw from ``default_rng([seed, s_index])``, each frame's sensor noise
    from ``default_rng([seed, s_index, k, 1])``."""
    rng = np.random.default_rng([int(seed), s_index])
    scene = SurfaceScene.random(rng, texel_mm=0.25 * 320.0 / width)
    cam_to_scene = camera_path(rng, F)
    world = cam_to_scene[0]
    image_dir = os.path.join(out_dir, name, "image_02", "data")
    points_dir = os.path.join(out_dir, name, "data", "scene_points")
    pose_dir = os.path.join(out_dir, name, "data", "frame_data")
    for d in (image_dir, points_dir, pose_dir):
        os.makedirs(d, exist_ok=True)
    for k in range(F):
        noise_rng = np.random.default_rng([int(seed), s_index, k, 1])
        image, points = render_view(scene, cam_to_scene[k], rays, noise_rng, lighting)
        frame = k + 1
        with atomic_write(os.path.join(image_dir, f"{frame:010d}.png")) as tmp:
            if not cv2.imwrite(tmp, image[:, :, ::-1]):
                raise OSError(f"could not write frame {frame} in {image_dir}")
        if frame in want_points:
            _write_tiff_points(os.path.join(points_dir, f"scene_points{k:06d}.tiff"), points)
        world_to_cam = np.linalg.inv(cam_to_scene[k]) @ world
        write_json(os.path.join(pose_dir, f"frame_data{k:06d}.json"),
                   {"camera-pose": world_to_cam.tolist(), "camera-calibration": calibration})
    return F


def _scared_on(data_path: str, split_file: str) -> SCAREDDataset:
    # the GT export reads files only: the network input size (32×32 here) plays no part
    return SCAREDDataset(data_path, read_split_file(split_file), split_file, 32, 32, [0], False, layout="af")
