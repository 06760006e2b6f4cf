"""Geometry: pinhole back-projection / projection, pose convention, warping, valid mask."""

import math

import numpy as np
import pytest
import torch

from endoufm import geometry as G


def _intrinsics(batch: int, height: int, width: int, fx_n: float = 0.82, fy_n: float = 1.02,
                dtype=torch.float32):
    """SCARED-style normalised intrinsics scaled to pixels → (K, inv_K), each B×4×4."""
    K = torch.eye(4, dtype=dtype)
    K[0, 0], K[0, 2] = fx_n * width, 0.5 * width
    K[1, 1], K[1, 2] = fy_n * height, 0.5 * height
    K = K.repeat(batch, 1, 1)
    return K, torch.linalg.inv(K)


def _eye(batch: int, dtype=torch.float32):
    return torch.eye(4, dtype=dtype).repeat(batch, 1, 1)


def test_disp_to_depth_values():
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = G.disp_to_depth(disp, 0.1, 150.0)
    expected_scaled = np.array([1 / 150, 1 / 150 + 0.5 * (10 - 1 / 150), 10.0])
    np.testing.assert_allclose(scaled.numpy(), expected_scaled, rtol=1e-6)
    np.testing.assert_allclose(depth.numpy(), 1 / expected_scaled, rtol=1e-6)
    with pytest.raises(ValueError, match="min_depth"):
        G.disp_to_depth(disp, 1.0, 0.5)


def test_backproject_project_pinhole_values():
    h, w = 4, 5
    K, inv_K = _intrinsics(1, h, w)
    depth = torch.full((1, 1, h, w), 2.0)
    pts = G.backproject(depth, inv_K)
    assert pts.shape == (1, 4, h * w)
    fx, fy, cx, cy = K[0, 0, 0].item(), K[0, 1, 1].item(), K[0, 0, 2].item(), K[0, 1, 2].item()
    for y in range(h):
        for x in range(w):
            n = y * w + x
            X, Y, Z, one = pts[0, :, n].tolist()
            assert Z == pytest.approx(2.0) and one == 1.0
            assert X == pytest.approx((x - cx) / fx * 2.0, abs=1e-6)
            assert Y == pytest.approx((y - cy) / fy * 2.0, abs=1e-6)
    grid = G.project(pts, K, _eye(1), h, w)
    assert grid.shape == (1, h, w, 2)
    xs = torch.arange(w, dtype=torch.float32) / (w - 1) * 2 - 1
    ys = torch.arange(h, dtype=torch.float32) / (h - 1) * 2 - 1
    torch.testing.assert_close(grid[0, :, :, 0], xs.expand(h, w), atol=1e-5, rtol=0)
    torch.testing.assert_close(grid[0, :, :, 1], ys[:, None].expand(h, w), atol=1e-5, rtol=0)


def test_identity_pose_warp_returns_image_for_any_depth():
    b, h, w = 2, 12, 16
    K, inv_K = _intrinsics(b, h, w)
    disp = torch.rand(b, 1, h // 2, w // 2)                   # a coarse scale: upsampled inside
    image = torch.rand(b, 3, h, w)
    grid, depth = G.source_grid(disp, K, inv_K, _eye(b), 0.1, 150.0, h, w)
    assert depth.shape == (b, 1, h, w)
    warped = G.warp(image, grid)
    torch.testing.assert_close(warped[..., 1:-1, 1:-1], image[..., 1:-1, 1:-1], atol=1e-4, rtol=0)
    assert G.valid_mask(grid).min() == 1


def test_translation_shifts_fronto_parallel_plane_by_fx_tx_over_z():
    h, w, Z, tx, ty = 16, 20, 4.0, 0.3, -0.2
    K, inv_K = _intrinsics(1, h, w)
    fx, fy = K[0, 0, 0].item(), K[0, 1, 1].item()
    depth = torch.full((1, 1, h, w), Z)
    T = G.transformation_from_parameters(torch.zeros(1, 3), torch.tensor([[tx, ty, 0.0]]))
    grid = G.project(G.backproject(depth, inv_K), K, T, h, w)
    u = (grid[..., 0] + 1) / 2 * (w - 1)
    v = (grid[..., 1] + 1) / 2 * (h - 1)
    xs = torch.arange(w, dtype=torch.float32).expand(h, w)
    ys = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    torch.testing.assert_close(u[0] - xs, torch.full((h, w), fx * tx / Z), atol=1e-4, rtol=0)
    torch.testing.assert_close(v[0] - ys, torch.full((h, w), fy * ty / Z), atol=1e-4, rtol=0)
    # A horizontal intensity ramp I_s(u) = 0.01·u is seen at the target as 0.01·(u + fx·tx/Z).
    ramp = (0.01 * torch.arange(w, dtype=torch.float32)).expand(1, 1, h, w).contiguous()
    warped = G.warp(ramp, grid)
    shift = fx * tx / Z
    inside = (xs + shift <= w - 1) & (ys + fy * ty / Z >= 0)
    torch.testing.assert_close(warped[0, 0][inside], (0.01 * (xs + shift))[inside], atol=1e-5, rtol=0)


def test_forward_translation_scales_about_principal_point():
    # Moving the camera forward by tz (the plane at Z comes to Z − tz) magnifies about (cx, cy) by Z/(Z − tz).
    h, w, Z, tz = 9, 11, 5.0, 1.0
    K, inv_K = _intrinsics(1, h, w)
    cx, cy = K[0, 0, 2].item(), K[0, 1, 2].item()
    T = G.get_translation_matrix(torch.tensor([[0.0, 0.0, -tz]]))
    grid = G.project(G.backproject(torch.full((1, 1, h, w), Z), inv_K), K, T, h, w)
    u = (grid[0, ..., 0] + 1) / 2 * (w - 1)
    xs = torch.arange(w, dtype=torch.float32).expand(h, w)
    torch.testing.assert_close(u - cx, (xs - cx) * Z / (Z - tz), atol=1e-4, rtol=0)
    v = (grid[0, ..., 1] + 1) / 2 * (h - 1)
    ys = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    torch.testing.assert_close(v - cy, (ys - cy) * Z / (Z - tz), atol=1e-4, rtol=0)


def test_rotation_matches_matrix_exponential():
    vec = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, 1.2], [1e-9, 0.0, 0.0]], dtype=torch.float64)
    R = G.rot_from_axisangle(vec)
    assert R.shape == (3, 4, 4)
    for i in range(3):
        x, y, z = vec[i].tolist()
        skew = torch.tensor([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=torch.float64)
        # atol 1e-6: monodepth2's axis = vec / (‖vec‖ + 1e-7) is off by ~1e-7/‖vec‖ (kept as ref has it)
        torch.testing.assert_close(R[i, :3, :3], torch.linalg.matrix_exp(skew), atol=1e-6, rtol=0)
        torch.testing.assert_close(R[i, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    # monodepth2's B×1×3 layout gives the same
    torch.testing.assert_close(G.rot_from_axisangle(vec[:, None, :]), R)


def test_transformation_from_parameters_convention_and_inverse():
    a = torch.tensor([[0.05, -0.1, 0.2], [0.3, 0.0, -0.1]], dtype=torch.float64)
    t = torch.tensor([[0.1, 0.2, -0.3], [-1.0, 0.5, 0.0]], dtype=torch.float64)
    M = G.transformation_from_parameters(a, t, invert=False)
    Minv = G.transformation_from_parameters(a, t, invert=True)
    R = G.rot_from_axisangle(a)
    # M = T·R: rotation block R, translation column t
    torch.testing.assert_close(M[:, :3, :3], R[:, :3, :3])
    torch.testing.assert_close(M[:, :3, 3], t)
    # inverted = Rᵀ·T(−t), the exact inverse
    torch.testing.assert_close(Minv[:, :3, :3], R[:, :3, :3].transpose(1, 2))
    torch.testing.assert_close(Minv[:, :3, 3], -(R[:, :3, :3].transpose(1, 2) @ t[..., None])[..., 0])
    # the inverse up to R's ~1e-7 non-orthogonality (monodepth2's axis eps)
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    torch.testing.assert_close(M @ Minv, eye, atol=1e-6, rtol=0)
    torch.testing.assert_close(Minv @ M, eye, atol=1e-6, rtol=0)
    torch.testing.assert_close(Minv, torch.linalg.inv(M), atol=1e-6, rtol=0)


def test_valid_mask_zero_where_projection_falls_outside():
    # shift of exactly 2.5 px to the right: source u = x + 2.5 is valid (a bilinear neighbour inside) iff
    # u < W, so the last two columns are invalid, every other pixel valid.
    h, w, Z = 6, 10, 2.0
    K, inv_K = _intrinsics(1, h, w)
    fx = K[0, 0, 0].item()
    T = G.get_translation_matrix(torch.tensor([[2.5 * Z / fx, 0.0, 0.0]]))
    grid = G.project(G.backproject(torch.full((1, 1, h, w), Z), inv_K), K, T, h, w)
    mask = G.valid_mask(grid)
    assert mask.shape == (1, 1, h, w) and mask.dtype == torch.float32
    expected = torch.ones(h, w)
    expected[:, -2:] = 0
    torch.testing.assert_close(mask[0, 0], expected)
    # everything far outside → all zero; the mask carries no gradient
    T_far = G.get_translation_matrix(torch.tensor([[100.0, 0.0, 0.0]]))
    grid_far = G.project(G.backproject(torch.full((1, 1, h, w), Z), inv_K), K, T_far, h, w)
    grid_far.requires_grad_(True)
    mask_far = G.valid_mask(grid_far)
    assert mask_far.sum() == 0 and not mask_far.requires_grad


@pytest.mark.parametrize("size", [(8, 10), (13, 18)])
def test_batch_size_independence(size):
    h, w = size
    K3, inv_K3 = _intrinsics(3, h, w)
    disp = torch.rand(3, 1, h, w)
    images = torch.rand(3, 3, h, w)
    a = 0.05 * torch.randn(3, 3)
    t = 0.05 * torch.randn(3, 3)
    T3 = G.transformation_from_parameters(a, t, invert=True)
    grid3, depth3 = G.source_grid(disp, K3, inv_K3, T3, 0.1, 150.0, h, w)
    warped3, mask3 = G.warp(images, grid3), G.valid_mask(grid3)
    K1, inv_K1 = _intrinsics(1, h, w)
    for i in range(3):
        T1 = G.transformation_from_parameters(a[i:i + 1], t[i:i + 1], invert=True)
        grid1, depth1 = G.source_grid(disp[i:i + 1], K1, inv_K1, T1, 0.1, 150.0, h, w)
        torch.testing.assert_close(grid1[0], grid3[i])
        torch.testing.assert_close(depth1[0], depth3[i])
        torch.testing.assert_close(G.warp(images[i:i + 1], grid1)[0], warped3[i])
        torch.testing.assert_close(G.valid_mask(grid1)[0], mask3[i])


def test_float64_and_shape_errors():
    h, w = 5, 7
    K, inv_K = _intrinsics(2, h, w, dtype=torch.float64)
    grid, depth = G.source_grid(torch.rand(2, 1, h, w, dtype=torch.float64), K, inv_K, _eye(2, torch.float64),
                                0.1, 150.0, h, w)
    assert grid.dtype == torch.float64 and depth.dtype == torch.float64
    with pytest.raises(ValueError, match="inv_K"):
        G.backproject(torch.ones(2, 1, h, w), inv_K[:1])
    with pytest.raises(ValueError, match="points"):
        G.project(torch.ones(2, 4, 3), K, _eye(2), h, w)


def test_gradients_flow_to_disp_and_pose_through_warp():
    b, h, w = 2, 10, 12
    K, inv_K = _intrinsics(b, h, w)
    disp = torch.rand(b, 1, h // 2, w // 2, requires_grad=True)
    a = torch.full((b, 3), 0.01, requires_grad=True)
    t = torch.full((b, 3), 0.02, requires_grad=True)
    T = G.transformation_from_parameters(a, t)
    grid, _ = G.source_grid(disp, K, inv_K, T, 0.1, 10.0, h, w)
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    source = torch.sin(0.7 * xx + 0.3 * yy).float().expand(b, 3, h, w)
    loss = (G.warp(source, grid) - 0.5).abs().mean()
    loss.backward()
    for name, p in (("disp", disp), ("axisangle", a), ("translation", t)):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_upsample_to_align_corners():
    x = torch.tensor([[[[0.0, 1.0], [2.0, 3.0]]]])
    up = G.upsample_to(x, (3, 3))
    torch.testing.assert_close(up[0, 0], torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.5, 2.0], [2.0, 2.5, 3.0]]))
    assert G.upsample_to(x, (2, 2)) is x
    assert math.isclose(float(up.mean()), 1.5)
