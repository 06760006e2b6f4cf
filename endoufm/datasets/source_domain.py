"""The stand-in foundation models' source domain: rendered views unlike the target scenes, with their GT.

The real foundation models met no endoscopy in pretraining (Depth Anything: natural images; MedSAM: other
medical modalities), and the paper measures the gap (Depth Anything zero-shot 0.086 AbsRel on SCARED, EndoUFM
0.050). The stand-ins (``scripts/pretrain_standin.py``, docs/standin.md) are pretrained on views the project's
ray caster renders with settings unlike those of the target scenes (``synthetic.py``, the demo's data and the
lit scenes):

=================  ==========================================  =========================================
                   source (this module)                        target (``synthetic.py``)
=================  ==========================================  =========================================
light              a distant light from a random direction      a point light at the camera: inverse-square
                   (elevation 25–70°) plus ambient 0.1–0.3;    falloff, wet specular highlights
                   no falloff, no highlights; optionally
                   (``point_light_fraction``) a lamp 5–30 mm
                   beside the camera, falloff, no highlights
textures           the tissue texture with its hue rotated      pink tissue, fat, dark-red vessels
                   60–300° and saturation scaled 0.3–1.0
                   (greens, blues, greys)
surfaces           smoother, broader hills (``SOURCE_OCTAVES``)  folds of 10–150 mm (``TISSUE_OCTAVES``)
cameras            single views, fx 0.6–1.3·W, fy 0.7–1.4·H,    a gliding camera, SCARED's K (0.82, 1.02),
                   principal point ±0.05, 25–90 mm above the    ~45 mm above the surface, tilt ~40°
                   surface, tilt 0–40° (image top farther), no   (image top farther), slight roll
                   roll (``roll_deg``: docs/standin.md)
=================  ==========================================  =========================================

Image formation is exactly multiplicative, so the decomposition targets are exact: with albedo ρ (linear),
shading ``s = ambient + (1 − ambient)·max(0, n·l)`` (a lamp at distance r: ``min(1, ambient + (1 − ambient)·
max(0, n·l)·(r₀/r)²)``, r₀ 0.4–0.8× the camera's height), gamma 1/2.2 and slight sensor noise,
``image = ρ^(1/2.2) · s^(1/2.2)`` = reflectance · shading (both returned, gamma-encoded).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from .synthetic import HEIGHT_PERIOD_MM, LOOK_DOWN, SurfaceScene, first_hit, periodic_lookup, rot_x, rot_z

__all__ = ["SOURCE_OCTAVES", "SourceDomain", "SourceViews", "render_source_views", "source_scene", "view_camera",
           "scene_rays", "render_rays", "rotation_about", "to_uint8"]

SOURCE_OCTAVES = ((220.0, 0.35), (90.0, 0.28), (35.0, 0.12))
"""(wavelength mm, RMS slope) of the source surfaces' heightfield: broad hills, no fine folds."""


@dataclass(frozen=True)
class SourceDomain:
    """The source-domain settings (written beside the stand-in files). Ranges are ``(low, high)``, drawn
    uniformly per view (camera, light) or per scene (texture colours)."""

    height: int = 128
    width: int = 160
    views_per_scene: int = 12
    fx: Tuple[float, float] = (0.6, 1.3)
    fy: Tuple[float, float] = (0.7, 1.4)
    principal_jitter: float = 0.05
    camera_height_mm: Tuple[float, float] = (25.0, 90.0)
    tilt_deg: Tuple[float, float] = (0.0, 40.0)
    roll_deg: Tuple[float, float] = (0.0, 0.0)
    light_elevation_deg: Tuple[float, float] = (25.0, 70.0)
    point_light_fraction: float = 0.0
    point_light_offset_mm: Tuple[float, float] = (5.0, 30.0)
    point_light_reach: Tuple[float, float] = (0.4, 0.8)  # r₀ of the falloff, × the camera's height
    ambient: Tuple[float, float] = (0.1, 0.3)
    hue_rotation_deg: Tuple[float, float] = (60.0, 300.0)
    saturation: Tuple[float, float] = (0.3, 1.0)
    noise_std: float = 0.004
    octaves: Tuple[Tuple[float, float], ...] = field(default=SOURCE_OCTAVES)

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class SourceViews:
    """``images`` N×H×W×3 uint8; ``depth`` N×H×W float32 (mm, NaN where a ray missed); ``reflectance``
    N×H×W×3 and ``shading`` N×H×W uint8 (gamma-encoded; image ≈ reflectance · shading)."""

    images: np.ndarray
    depth: np.ndarray
    reflectance: np.ndarray
    shading: np.ndarray
    seconds: float = 0.0

    def __len__(self) -> int:
        return int(self.images.shape[0])


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: the 3×3 rotation by ``angle`` (rad) about the unit ``axis``."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def to_uint8(x: np.ndarray) -> np.ndarray:
    """[0, 1] values → uint8 (clipped, rounded)."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _hue_rotation(angle: float, saturation: float) -> np.ndarray:
    """3×3 colour matrix: rotation by ``angle`` (rad) about the grey axis, then saturation scaled."""
    rotation = rotation_about(np.ones(3) / np.sqrt(3.0), angle)
    grey = np.full((3, 3), 1.0 / 3.0)
    return (grey + saturation * (np.eye(3) - grey)) @ rotation


def source_scene(rng: np.random.Generator, domain: SourceDomain) -> SurfaceScene:
    """A scene with the source surfaces and the hue-rotated, desaturated texture."""
    scene = SurfaceScene.random(rng, texel_mm=0.25 * 320.0 / domain.width, octaves=domain.octaves)
    colour = _hue_rotation(np.deg2rad(rng.uniform(*domain.hue_rotation_deg)), rng.uniform(*domain.saturation))
    scene.albedo = np.clip(scene.albedo @ colour.T.astype(np.float32), 0.02, 0.98).astype(np.float32)
    return scene


def view_camera(rng: np.random.Generator, scene: SurfaceScene, domain: SourceDomain
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(camera origin in the scene (mm), camera-to-scene rotation R 3×3, intrinsics K 3×3 (pixels), light: a unit
    direction (distant light) or a 4-vector (point light position, reference distance mm)) of one random view.
    A scene point is ``origin + z · R · K⁻¹[u, v, 1]`` at camera depth z."""
    h, w = domain.height, domain.width
    K = np.array([[rng.uniform(*domain.fx) * w, 0, (0.5 + rng.uniform(-1, 1) * domain.principal_jitter) * w],
                  [0, rng.uniform(*domain.fy) * h, (0.5 + rng.uniform(-1, 1) * domain.principal_jitter) * h],
                  [0, 0, 1]])
    xy = rng.uniform(0, HEIGHT_PERIOD_MM, 2)
    ground = float(periodic_lookup(scene.height, xy[:1].astype(np.float32), xy[1:].astype(np.float32),
                                   scene.height_texel_mm)[0])
    # heading about the scene's vertical, then the camera's tilt (image top farther) and its roll about the
    # optical axis (which way the tilt runs in the image; none in the shipped build, docs/standin.md)
    R = (rot_z(rng.uniform(0, 2 * np.pi)) @ LOOK_DOWN @ rot_x(np.deg2rad(rng.uniform(*domain.tilt_deg)))
         @ rot_z(np.deg2rad(rng.uniform(*domain.roll_deg))))
    origin = np.array([xy[0], xy[1], ground + rng.uniform(*domain.camera_height_mm)], np.float32)
    elevation, azimuth = np.deg2rad(rng.uniform(*domain.light_elevation_deg)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    if domain.point_light_fraction > 0 and rng.uniform() < domain.point_light_fraction:  # a lamp beside the camera
        angle = rng.uniform(0, 2 * np.pi)
        offset = R @ np.array([np.cos(angle), np.sin(angle), 0.0]) * rng.uniform(*domain.point_light_offset_mm)
        light = np.append(origin + offset, (origin[2] - ground) * rng.uniform(*domain.point_light_reach))
    return origin, R, K, light.astype(np.float32)


def scene_rays(K: np.ndarray, R: np.ndarray, height: int, width: int) -> np.ndarray:
    """Scene-frame ray directions ``(H·W)×3`` float32 of a camera (``R · K⁻¹[u, v, 1]``: camera-depth parameter)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    return (rays @ R.T).astype(np.float32)


def _view(rng: np.random.Generator, scene: SurfaceScene, domain: SourceDomain
          ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(camera origin, scene-frame rays n×3, light) of one random view (:func:`view_camera`)."""
    origin, R, K, light = view_camera(rng, scene, domain)
    return origin, scene_rays(K, R, domain.height, domain.width), light


def render_rays(scene: SurfaceScene, origin: np.ndarray, d: np.ndarray, light: np.ndarray, ambient: float,
            rng: np.random.Generator, noise_std: float) -> Tuple[np.ndarray, ...]:
    """(image n×3, depth n, reflectance n×3, shading n) in [0, 1] / mm for one view's rays."""
    depth, found = first_hit(scene, origin, d)
    p = origin[None, :] + np.nan_to_num(depth)[:, None] * d
    px, py = p[:, 0].copy(), p[:, 1].copy()
    gx = periodic_lookup(scene.grad_x, px, py, scene.height_texel_mm)
    gy = periodic_lookup(scene.grad_y, px, py, scene.height_texel_mm)
    normal = np.stack([-gx, -gy, np.ones_like(gx)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    if light.shape[0] == 4:  # a point light: Lambertian with inverse-square falloff from its reference distance
        to_light = light[None, :3] - p
        dist = np.maximum(np.linalg.norm(to_light, axis=1), 1.0)
        cos = np.clip(np.sum(normal * to_light, 1) / dist, 0.0, 1.0)
        shading = np.clip(ambient + (1.0 - ambient) * cos * (light[3] / dist) ** 2, 0.0, 1.0)
    else:
        shading = ambient + (1.0 - ambient) * np.clip(normal @ light, 0.0, 1.0)
    albedo = periodic_lookup(scene.albedo, px, py, scene.texel_mm) * periodic_lookup(scene.coarse, px, py, 2.0)
    albedo = np.clip(albedo, 0.0, 1.0)
    shading[~found] = 0.0
    albedo[~found] = 0.0
    reflectance = albedo ** np.float32(1 / 2.2)
    shade = shading ** np.float32(1 / 2.2)
    image = reflectance * shade[:, None] + rng.normal(0.0, noise_std, reflectance.shape).astype(np.float32)
    return np.clip(image, 0.0, 1.0), depth, reflectance, shade


def render_source_views(domain: SourceDomain, num_views: int, seed: int,
                        progress: Optional[Callable[[str], None]] = None) -> SourceViews:
    """Render ``num_views`` source-domain views: scene ``i // views_per_scene`` draws from
    ``default_rng([seed, 7, scene])``, its views from the same generator in order (deterministic)."""
    start = time.time()
    h, w = domain.height, domain.width
    images = np.zeros((num_views, h, w, 3), np.uint8)
    reflectance = np.zeros((num_views, h, w, 3), np.uint8)
    shading = np.zeros((num_views, h, w), np.uint8)
    depth = np.zeros((num_views, h, w), np.float32)

    rng, scene = None, None
    for i in range(num_views):
        if i % domain.views_per_scene == 0:
            rng = np.random.default_rng([int(seed), 7, i // domain.views_per_scene])
            scene = source_scene(rng, domain)
        origin, d, light = _view(rng, scene, domain)
        ambient = rng.uniform(*domain.ambient)
        image, z, refl, shade = render_rays(scene, origin, d, light, ambient, rng, domain.noise_std)
        images[i], reflectance[i] = to_uint8(image).reshape(h, w, 3), to_uint8(refl).reshape(h, w, 3)
        shading[i], depth[i] = to_uint8(shade).reshape(h, w), z.reshape(h, w)
        if progress and (i + 1) % 200 == 0:
            progress(f"rendered {i + 1}/{num_views} source views ({time.time() - start:.0f} s)")
    return SourceViews(images, depth, reflectance, shading, seconds=time.time() - start)
