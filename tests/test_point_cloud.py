"""inference.point_cloud: intrinsics, back-projection of depth, PLY files."""

import os

import numpy as np
import pytest
import torch

from endoufm.geometry import backproject
from endoufm.inference import point_cloud


def test_depth_to_points_matches_geometry_backproject():
    h, w = 6, 8
    depth = np.random.default_rng(0).uniform(1, 5, (h, w))
    K = point_cloud.intrinsics_matrix(0.82, 1.02, 0.5, 0.5, w, h, normalized=True)
    np.testing.assert_allclose(K, [[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]])
    pts, cols = point_cloud.depth_to_points(depth, K)
    K4 = torch.eye(4, dtype=torch.float64)
    K4[:3, :3] = torch.from_numpy(K)
    ref = backproject(torch.from_numpy(depth)[None, None], torch.linalg.inv(K4)[None])[0, :3].T.numpy()
    np.testing.assert_allclose(pts, ref, rtol=1e-5, atol=1e-5)
    assert cols.shape == (h * w, 3)
    # invalid depths and the mask are skipped, stride subsamples
    depth[0, 0] = 0
    mask = np.ones((h, w), bool)
    mask[1, 1] = False
    pts2, _ = point_cloud.depth_to_points(depth, K, mask=mask)
    assert pts2.shape[0] == h * w - 2
    pts3, _ = point_cloud.depth_to_points(depth, K, stride=2)
    assert pts3.shape[0] == (h // 2) * (w // 2) - 1


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(tmp_path, binary):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    path = point_cloud.write_ply(str(tmp_path / "c.ply"), pts, cols, binary=binary)
    with open(path, "rb") as f:
        head = f.read(200)
    assert head.startswith(b"ply\nformat " + (b"binary_little_endian" if binary else b"ascii"))
    assert b"element vertex 50" in head and b"property uchar red" in head
    back_pts, back_cols = point_cloud.read_ply(path)
    np.testing.assert_allclose(back_pts, pts, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(back_cols, cols)
    if binary:
        header_len = open(path, "rb").read().index(b"end_header\n") + len(b"end_header\n")
        assert os.path.getsize(path) == header_len + 50 * 15
    with pytest.raises(ValueError, match="N×3"):
        point_cloud.write_ply(str(tmp_path / "bad.ply"), np.zeros((4, 2)))
