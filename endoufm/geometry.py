"""Camera geometry for view synthesis (monodepth2 conventions, paper §III-C; docs/architecture.md).

Everything here works for any batch size, image size, device and dtype; nothing is precomputed for a fixed
batch. Conventions:

- Intrinsics ``K`` / ``inv_K`` are ``B×4×4`` pixel-unit matrices (monodepth2 layout, ``K[:, :3, :3]`` the
  pinhole matrix).
- A pose ``T`` (``B×4×4``) maps homogeneous target-camera points into the source camera:
  ``X_s = T · X_t`` (monodepth2's ``cam_T_cam``).
- Sampling grids are ``B×H×W×2`` (x, y) normalised by ``(W−1)``, ``(H−1)`` to ``[−1, 1]`` and are used with
  ``grid_sample(..., align_corners=True)`` everywhere.
- Depth is in the units of the translation (the paper's scale-free units; 0.1 … 150 by default).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn.functional as F

__all__ = [
    "disp_to_depth",
    "pixel_grid",
    "backproject",
    "project",
    "rot_from_axisangle",
    "get_translation_matrix",
    "transformation_from_parameters",
    "warp",
    "valid_mask",
    "upsample_to",
    "source_grid",
]


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Sigmoid disparity → (scaled disparity, depth) (monodepth2; paper §III-A).

    ``scaled = 1/max_depth + (1/min_depth − 1/max_depth)·disp``, ``depth = 1/scaled``.
    ``disp``: any shape, values in [0, 1]; returns two tensors of the same shape (depth in [min, max]).
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"disp_to_depth: expected 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def pixel_grid(height: int, width: int, device=None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates ``3×(H·W)``: rows (x, y, 1), x fastest (row-major image order).

    Built on the fly (cheap) so that it is never tied to a batch size, device, dtype or autograd mode.
    """
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                            torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)])


def _check_matrix(name: str, m: torch.Tensor, batch: int) -> None:
    if m.dim() != 3 or m.shape[1:] != (4, 4) or m.shape[0] != batch:
        raise ValueError(f"{name}: expected a {batch}×4×4 tensor, got shape {tuple(m.shape)}")


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Depth ``B×1×H×W`` and ``inv_K`` ``B×4×4`` → homogeneous camera points ``B×4×(H·W)``.

    ``X = depth · K⁻¹ · (x, y, 1)ᵀ`` at every pixel (x, y integer pixel coordinates), then a row of ones
    (monodepth2 BackprojectDepth).
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"backproject: expected depth B×1×H×W, got shape {tuple(depth.shape)}")
    b, _, h, w = depth.shape
    _check_matrix("backproject inv_K", inv_K, b)
    pix = pixel_grid(h, w, device=depth.device, dtype=depth.dtype)
    cam = torch.matmul(inv_K[:, :3, :3].to(depth.dtype), pix)            # B×3×N (pix broadcast)
    cam = depth.reshape(b, 1, h * w) * cam
    return torch.cat([cam, torch.ones_like(cam[:, :1])], dim=1)


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, height: int, width: int,
            eps: float = 1e-7) -> torch.Tensor:
    """Camera points ``B×4×N`` (N = H·W) → sampling grid ``B×H×W×2`` in [−1, 1] (monodepth2 Project3D).

    ``p = (K·T)[:3] · X``; pixel = ``p_xy / (p_z + eps)``; then x / (W−1), y / (H−1), ×2 − 1, i.e. the grid for
    ``grid_sample(align_corners=True)``. ``T`` maps target-camera points into the source camera.
    """
    if height < 2 or width < 2:
        raise ValueError(f"project: the image must be at least 2×2 pixels, got {height}×{width}")
    if points.dim() != 3 or points.shape[1] != 4 or points.shape[2] != height * width:
        raise ValueError(f"project: expected points B×4×{height * width}, got shape {tuple(points.shape)}")
    b = points.shape[0]
    _check_matrix("project K", K, b)
    _check_matrix("project T", T, b)
    P = torch.matmul(K.to(points.dtype), T.to(points.dtype))[:, :3, :]
    cam = torch.matmul(P, points)                                          # B×3×N
    pix = cam[:, :2, :] / (cam[:, 2:3, :] + eps)
    pix = pix.reshape(b, 2, height, width).permute(0, 2, 3, 1)
    scale = torch.tensor([width - 1, height - 1], device=pix.device, dtype=pix.dtype)
    return (pix / scale - 0.5) * 2.0


def rot_from_axisangle(vec: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``B×3`` (or ``B×1×3``, monodepth2's layout) → rotation ``B×4×4`` (Rodrigues).

    The angle is ``‖vec‖`` (radians), the axis ``vec / (‖vec‖ + 1e-7)`` (monodepth2).
    """
    vec = vec.reshape(vec.shape[0], 3)
    angle = torch.linalg.vector_norm(vec, dim=1, keepdim=True)             # B×1
    axis = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle), torch.sin(angle)
    c = 1 - ca
    x, y, z = axis[:, 0:1], axis[:, 1:2], axis[:, 2:3]
    xs, ys, zs = x * sa, y * sa, z * sa
    xc, yc, zc = x * c, y * c, z * c
    xyc, yzc, zxc = x * yc, y * zc, z * xc
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows = [
        torch.cat([x * xc + ca, xyc - zs, zxc + ys, zero], dim=1),
        torch.cat([xyc + zs, y * yc + ca, yzc - xs, zero], dim=1),
        torch.cat([zxc - ys, yzc + xs, z * zc + ca, zero], dim=1),
        torch.cat([zero, zero, zero, one], dim=1),
    ]
    return torch.stack(rows, dim=1)


def get_translation_matrix(translation: torch.Tensor) -> torch.Tensor:
    """Translation ``B×3`` (or ``B×1×3``) → ``B×4×4`` homogeneous translation matrix."""
    t = translation.reshape(translation.shape[0], 3)
    T = torch.eye(4, device=t.device, dtype=t.dtype).repeat(t.shape[0], 1, 1)
    T[:, :3, 3] = t
    return T


def transformation_from_parameters(axisangle: torch.Tensor, translation: torch.Tensor,
                                   invert: bool = False) -> torch.Tensor:
    """Pose-net output → ``B×4×4`` transform (monodepth2 semantics, paper §III-C).

    ``invert=False``: ``M = T(t) · R(a)``; ``invert=True``: ``M = R(a)ᵀ · T(−t)``, the exact inverse of the
    former. The caller inverts for sources f < 0 (pair [I_f, I_0]) and not for f > 0 (pair [I_0, I_f]), so
    that ``M`` maps frame-0 camera points into frame f. Shapes: ``B×3`` (or ``B×1×3``) each.
    """
    R = rot_from_axisangle(axisangle)
    t = translation.reshape(translation.shape[0], 3)
    if invert:
        R = R.transpose(1, 2)
        t = -t
    T = get_translation_matrix(t)
    return torch.matmul(R, T) if invert else torch.matmul(T, R)


def warp(image: torch.Tensor, grid: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Bilinear ``grid_sample`` of ``image`` ``B×C×H×W`` at ``grid`` ``B×H'×W'×2`` (align_corners=True)."""
    return F.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode=padding_mode,
                         align_corners=True)


def valid_mask(grid: torch.Tensor) -> torch.Tensor:
    """Valid-projection mask ``B×1×H×W`` float {0, 1}, detached (as the authors' code computes it: docs/paper_vs_code.md).

    ``M = mean_c(grid_sample(ones, grid, padding "zeros", bilinear, align_corners=True)) > 0``: a pixel is
    valid when any of its four bilinear neighbours lies inside the source image, i.e. for a source position
    strictly inside (−1, W) × (−1, H) in pixels (up to one pixel beyond the border still counts, as in ref).
    The mean over identical channels of ones equals one channel, so a single channel is sampled.
    """
    grid = grid.detach()
    b, h, w, _ = grid.shape
    ones = torch.ones(b, 1, h, w, device=grid.device, dtype=grid.dtype)
    sampled = F.grid_sample(ones, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return (sampled > 0).to(grid.dtype)


def upsample_to(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize of ``B×C×h×w`` to ``size`` = (H, W) with align_corners=True (identity if equal)."""
    size = (int(size[0]), int(size[1]))
    if tuple(x.shape[-2:]) == size:
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def source_grid(disp: torch.Tensor, K: torch.Tensor, inv_K: torch.Tensor, T: torch.Tensor,
                min_depth: float, max_depth: float, height: int, width: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Target disparity at any scale → (sampling grid into the source ``B×H×W×2``, depth ``B×1×H×W``).

    As the authors' code (docs/paper_vs_code.md): upsample ``disp`` (``B×1×h×w``) to the full ``height×width`` (bilinear, align_corners=True),
    depth = disp_to_depth, then ``project(backproject(depth, inv_K), K, T)``. ``K``, ``inv_K`` are the
    full-resolution intrinsics (``("K", 0)``), ``T`` the target→source transform.
    """
    disp_full = upsample_to(disp, (height, width))
    _, depth = disp_to_depth(disp_full, min_depth, max_depth)
    points = backproject(depth, inv_K)
    return project(points, K, T, height, width), depth
