import filecmp
import os

import cv2
import numpy as np
import pytest

from endoufm.datasets import build_dataset
from endoufm.datasets.scared import SCARED_K, read_frame_pose, read_scene_points_depth, relative_gt_pose
from endoufm.datasets.splits import read_split_file
from endoufm.datasets.synthetic import make_synthetic_dataset
from endoufm.io.npz_stream import NpzStreamReader
from endoufm.options import options_from_dict


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("syn") / "a")
    return make_synthetic_dataset(out, num_sequences=2, frames_per_sequence=6, height=64, width=80, seed=3)


def _files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_deterministic_from_the_seed(synthetic, tmp_path):
    again = make_synthetic_dataset(str(tmp_path / "b"), 2, 6, height=64, width=80, seed=3)
    files = _files(synthetic["data_path"])
    assert files == _files(again["data_path"]) and not [f for f in files if "tmp" in f]
    match, mismatch, errors = filecmp.cmpfiles(synthetic["data_path"], again["data_path"], files, shallow=False)
    assert not mismatch and not errors
    other = make_synthetic_dataset(str(tmp_path / "c"), 1, 4, height=64, width=80, seed=4, export_gt=False)
    frame = os.path.join("dataset1", "keyframe1", "image_02", "data", "0000000002.png")
    assert not filecmp.cmp(os.path.join(synthetic["data_path"], frame), os.path.join(other["data_path"], frame),
                           shallow=False)


def test_layout_splits_and_gt_exports_are_readable(synthetic):
    data, split = synthetic["data_path"], synthetic["split_dir"]
    assert synthetic["num_frames"] == 12
    assert synthetic["lines"] == {"train": 3, "val": 1, "test": 2, "sequence1": 5}
    for name in ("train_files.txt", "val_files.txt", "test_files.txt", "test_files_sequence1.txt"):
        assert os.path.isfile(os.path.join(split, name))
    opts = options_from_dict(dict(data_path=data, split=split, eval_split=split, height=64, width=96,
                                  lambda_mes=0.0))
    train = build_dataset(opts, "train", is_train=True)
    assert len(train) == 3 and tuple(train[0][("color", -1, 0)].shape) == (3, 64, 96)
    test = build_dataset(opts, "test", is_train=False, frame_ids=[0])
    with NpzStreamReader(synthetic["gt_depths"]) as gt:
        assert gt.shape == (2, 64, 80) and gt.dtype == np.float32
        for i in range(len(test)):
            np.testing.assert_array_equal(gt[i], test.get_depth(i))
            assert 20.0 < gt[i].min() and gt[i].max() < 160.0
    poses = np.load(synthetic["gt_poses_sequence1"])["data"]
    lines = read_split_file(os.path.join(split, "test_files_sequence1.txt"))
    assert poses.shape == (5, 4, 4) and poses.dtype == np.float32 and [ln.frame for ln in lines] == [1, 2, 3, 4, 5]
    pose_dir = os.path.join(data, "dataset2", "keyframe1", "data", "frame_data")
    P = [read_frame_pose(os.path.join(pose_dir, f"frame_data{k:06d}.json")) for k in range(6)]
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-9)  # world = the first frame's camera
    for i, line in enumerate(lines):  # split frame f -> T = P(f) pinv(P(f-1)), P 0-based
        np.testing.assert_allclose(poses[i], relative_gt_pose(P[line.frame - 1], P[line.frame]), atol=1e-5)
    seq = options_from_dict(dict(data_path=data, eval_split=os.path.join(split, "test_files_sequence1.txt"),
                                 height=64, width=96, lambda_mes=0.0))
    assert len(build_dataset(seq, "test", False, frame_ids=[0, 1], check_depth=False)) == 5


def test_views_have_parallax_depth_range_and_consistent_gt(tmp_path):
    h, w = 128, 160
    out = make_synthetic_dataset(str(tmp_path / "g"), 1, 4, height=h, width=w, seed=0, scene_points="all",
                                 export_gt=False)
    seq = os.path.join(out["data_path"], "dataset1", "keyframe1")
    K = SCARED_K[:3, :3].astype(np.float64) * np.array([[w], [h], [1]])
    v, u = np.mgrid[0:h, 0:w]
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(np.float64)
    for k in range(3):
        depth = read_scene_points_depth(os.path.join(seq, "data", "scene_points", f"scene_points{k:06d}.tiff"))
        depth_next = read_scene_points_depth(os.path.join(seq, "data", "scene_points",
                                                          f"scene_points{k + 1:06d}.tiff"))
        assert depth.min() > 0 and np.percentile(depth, 98) / np.percentile(depth, 2) > 2.0  # wide range
        T = relative_gt_pose(read_frame_pose(os.path.join(seq, "data", "frame_data", f"frame_data{k:06d}.json")),
                             read_frame_pose(os.path.join(seq, "data", "frame_data",
                                                          f"frame_data{k + 1:06d}.json")))
        X = (pix @ np.linalg.inv(K).T) * depth.reshape(-1, 1)
        Y = X @ T[:3, :3].T + T[:3, 3]
        uv = Y @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        flow = np.linalg.norm(uv - pix[:, :2], axis=1)
        assert np.median(flow) > 2.0  # several pixels of motion per frame at 128×160
        maps = uv.astype(np.float32).reshape(h, w, 2)
        z_next = cv2.remap(depth_next, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderValue=-1)
        inside = z_next > 0
        assert inside.mean() > 0.8
        assert np.median(np.abs(z_next[inside] - Y[:, 2].reshape(h, w)[inside])) < 0.05  # mm
        img = [cv2.imread(os.path.join(seq, "image_02", "data", f"{k + 1 + j:010d}.png")).astype(np.float32)
               for j in (0, 1)]
        warped = cv2.remap(img[1], maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)
        assert np.abs(warped - img[0])[inside].mean() < 0.6 * np.abs(img[1] - img[0]).mean()


def _flat_scene(wetness: float):
    """A flat plane z = 0 (one +1 mm bump far away so the ray march brackets), constant albedo and wetness."""
    from endoufm.datasets.synthetic import SurfaceScene

    height = np.zeros((64, 64), np.float32)
    height[32, 32] = 1.0
    zeros = np.zeros_like(height)
    albedo = np.full((16, 16, 3), 0.3, np.float32)
    return SurfaceScene(height, zeros, zeros, 1.0, albedo, np.full((16, 16), wetness, np.float32), 1.0,
                        np.ones((8, 8, 3), np.float32))


def _centre_radiance(scene, distance_mm: float, lighting: str) -> float:
    """Render a 16×20 view straight down from ``distance_mm``; undo gamma and the shoulder at the centre pixel."""
    from endoufm.datasets.synthetic import LOOK_DOWN, _pixel_rays, render_view

    pose = np.eye(4)
    pose[:3, :3] = LOOK_DOWN
    pose[:3, 3] = (2.0, 2.0, distance_mm)
    image, points = render_view(scene, pose, _pixel_rays(16, 20), None, lighting)
    assert abs(points[8, 10, 2] - distance_mm) < 1e-3  # the centre ray hits the plane at the camera's height
    value = (image[8, 10, 0].astype(np.float64) / 255.0) ** 2.2
    return -np.log(1.0 - value) / 1.1


def test_endoscope_lighting_falls_off_with_the_squared_distance_and_has_highlights():
    dry, wet = _flat_scene(0.0), _flat_scene(1.0)
    # the centre pixel faces the light (cos = 1): radiance = (50/r)²·(1.1·0.3 + 0.9·wetness) + 0.01·0.3
    for r in (40.0, 80.0):
        assert _centre_radiance(dry, r, "endoscope") == pytest.approx((50 / r) ** 2 * 0.33 + 0.003, rel=0.03)
        assert _centre_radiance(wet, r, "endoscope") == pytest.approx((50 / r) ** 2 * 1.23 + 0.003, rel=0.03)
    # the uniform control: no falloff, no highlight
    assert _centre_radiance(dry, 40.0, "uniform") == pytest.approx(_centre_radiance(wet, 80.0, "uniform"), rel=0.03)
    with pytest.raises(ValueError, match="lighting must be one of"):
        _centre_radiance(dry, 40.0, "sun")
