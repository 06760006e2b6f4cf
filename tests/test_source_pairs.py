"""Source-domain view pairs (endoufm/datasets/source_pairs.py) and the supervised pose training
(endoufm.training.pose_standin, benchmarks/pose_supervised.py): the recorded motion is the one that maps the first
view onto the second, checked by warping pixels with the first view's depth and K (the pinhole model written here), flips and swaps included."""

import json

import cv2
import numpy as np
import pytest
import torch

from benchmarks import pose_supervised
from endoufm.datasets.source_domain import SourceDomain
from endoufm.datasets.source_pairs import SourceMotion, render_source_pairs
from endoufm.training import pose_standin

H, W = 64, 80


@pytest.fixture(scope="module")
def pairs():
    return render_source_pairs(SourceDomain(height=H, width=W, views_per_scene=3), SourceMotion(), 6, seed=3)


def warp_error(first, second, depth, K, T):
    """Mean |first(p) − second(π(K·(R·z·K⁻¹p + t)))| over the pixels that land inside the second view."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    valid = np.isfinite(depth)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    X = rays * np.nan_to_num(depth)[..., None]
    X2 = X @ T[:3, :3].T + T[:3, 3]
    p2 = X2 @ K.T
    u2, v2 = p2[..., 0] / p2[..., 2], p2[..., 1] / p2[..., 2]
    inside = valid & (X2[..., 2] > 0) & (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    sampled = cv2.remap(second.astype(np.float32), u2.astype(np.float32), v2.astype(np.float32), cv2.INTER_LINEAR)
    return float(np.abs(sampled - first.astype(np.float32))[inside].mean() / 255.0), float(inside.mean())


def test_the_recorded_motion_maps_the_first_view_onto_the_second(pairs):
    assert len(pairs) == 6 and pairs.first.shape == (6, H, W, 3) and pairs.motion.shape == (6, 4, 4)
    for i in range(len(pairs)):
        T = pairs.motion[i]
        err, share = warp_error(pairs.first[i], pairs.second[i], pairs.depth[i], pairs.K[i], T)
        wrong = [warp_error(pairs.first[i], pairs.second[i], pairs.depth[i], pairs.K[i], X)[0]
                 for X in (np.eye(4), np.linalg.inv(T))]
        assert share > 0.5
        assert err < 0.03 and err < 0.6 * min(wrong), (i, err, wrong)
        t = np.linalg.norm(np.linalg.inv(T)[:3, 3])  # the second camera's offset in the first camera's frame
        assert 1.0 - 1e-6 <= t <= 4.0 + 1e-6


def test_pairs_are_deterministic_per_seed(pairs):
    again = render_source_pairs(SourceDomain(height=H, width=W, views_per_scene=3), SourceMotion(), 2, seed=3)
    other = render_source_pairs(SourceDomain(height=H, width=W, views_per_scene=3), SourceMotion(), 2, seed=4)
    assert np.array_equal(again.first, pairs.first[:2]) and np.array_equal(again.motion, pairs.motion[:2])
    assert not np.array_equal(other.first, pairs.first[:2])


def test_axis_angle_inverts_rodrigues(pairs):
    from endoufm import geometry

    r = pose_standin.axis_angle(pairs.motion[:, :3, :3])
    R = geometry.rot_from_axisangle(torch.from_numpy(r)[:, None].float())[:, :3, :3].numpy()
    assert np.allclose(R, pairs.motion[:, :3, :3], atol=1e-5)
    assert np.all(np.linalg.norm(r, axis=1) <= np.deg2rad(2.5) + 1e-6)


def test_the_augmented_motion_maps_the_augmented_views(pairs):
    """A flip: the mirrored views with the mirrored K (cx → W−1−cx) are mapped by the augmented motion; a swap:
    the motion is the inverse."""
    from endoufm import geometry

    r = torch.from_numpy(pose_standin.axis_angle(pairs.motion[:, :3, :3])).float()
    t = torch.from_numpy(pairs.motion[:, :3, 3]).float()
    img = torch.from_numpy(pairs.first).permute(0, 3, 1, 2).float()
    img2 = torch.from_numpy(pairs.second).permute(0, 3, 1, 2).float()
    n = len(pairs)
    flip, swap = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    a, b, rf, tf = pose_standin.augment(img, img2, r, t, flip, swap)
    T_flip = geometry.transformation_from_parameters(rf[:, None], tf[:, None]).double().numpy()
    for i in range(n):
        K = pairs.K[i].copy()
        K[0, 2] = W - 1 - K[0, 2]
        first = a[i].permute(1, 2, 0).numpy()
        err, _ = warp_error(first, b[i].permute(1, 2, 0).numpy(), pairs.depth[i][:, ::-1], K, T_flip[i])
        unflipped, _ = warp_error(first, b[i].permute(1, 2, 0).numpy(), pairs.depth[i][:, ::-1], K, pairs.motion[i])
        assert err < 0.03 and err < 0.8 * unflipped, (i, err, unflipped)
    a, b, rs, ts = pose_standin.augment(img, img2, r, t, ~flip, ~swap)
    assert torch.equal(a, img2) and torch.equal(b, img)
    T_swap = geometry.transformation_from_parameters(rs[:, None], ts[:, None]).double().numpy()
    assert np.allclose(T_swap, np.linalg.inv(pairs.motion), atol=1e-4)


def test_the_benchmark_trains_each_learning_rate_and_writes_its_rows(tmp_path):
    out = tmp_path / "rows.json"
    code = pose_supervised.main(["--pairs", "10", "--val_fraction", "0.2", "--steps", "2", "--eval_every", "1",
                                 "--batch_size", "2", "--learning_rates", "1e-3", "1e-4", "--num_threads", "1",
                                 "--save_dir", str(tmp_path / "nets"), "--output_json", str(out)])
    assert code == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["learning_rate"], r["step"]) for r in rows] == [(1e-3, 1), (1e-3, 2), (1e-4, 1), (1e-4, 2)]
    assert all(np.isfinite(r["train_loss"]) and -1 <= r["direction_cosine"] <= 1 for r in rows)
    # the same initialisation and batches: the first step's loss is the same for both rates
    assert rows[0]["train_loss"] == pytest.approx(rows[2]["train_loss"], rel=1e-6)
    from endoufm.networks.pose import PoseNet

    net = PoseNet("tiny", output_scale=0.01)
    net.load_state_dict(torch.load(tmp_path / "nets" / "pose_lr0.0001.pth"))


def test_too_few_pairs_is_one_clear_error(capsys):
    with pytest.raises(SystemExit):
        pose_supervised.parse_args(["--pairs", "3", "--val_fraction", "0.1"])
    assert "held-out" in capsys.readouterr().err


def project(K, X):
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def test_flow_targets_follow_the_augmentation(pairs):
    """Where the true motion moves the first view's points, computed here with the pinhole model: a flip mirrors
    the pixel (u → W−1−u), a swap moves the second camera's points back to where the first view saw them."""
    pts = torch.from_numpy(pose_standin.first_view_points(pairs, 16, 0, 1.0)).float()
    K = torch.from_numpy(pairs.K).float()
    r = torch.from_numpy(pose_standin.axis_angle(pairs.motion[:, :3, :3])).float()
    t = torch.from_numpy(pairs.motion[:, :3, 3]).float()
    img = torch.zeros(len(pairs), 3, H, W)
    n = len(pairs)
    for flip_on, swap_on in ((False, False), (True, False), (False, True), (True, True)):
        flip, swap = torch.full((n,), flip_on), torch.full((n,), swap_on)
        _, _, ra, ta = pose_standin.augment(img, img, r, t, flip, swap)
        P, Ka = pose_standin.augment_points(pts, K, r, t, flip, swap, W)
        got = pose_standin.pixel_motion(P, Ka, ra, ta).numpy()
        for i in range(n):
            X = pts[i].double().numpy()
            Xs = X @ pairs.motion[i][:3, :3].T + pairs.motion[i][:3, 3]
            want = project(pairs.K[i], X if swap_on else Xs)  # the swap's target: the first view's own pixels
            if flip_on:
                want[:, 0] = W - 1 - want[:, 0]
            assert np.allclose(got[i], want, atol=2e-3), (flip_on, swap_on, i)
        zero = torch.zeros_like(ra)
        assert torch.all(pose_standin.flow_error(P, Ka, ra, ta, ra, ta) < 1e-6)
        assert torch.all(pose_standin.flow_error(P, Ka, zero, zero, ra, ta) > 0.1)


def test_the_flow_loss_trains_and_the_pairs_cache_is_reused_or_refused(tmp_path, capsys):
    cache = tmp_path / "pairs.npz"
    args = ["--pairs", "10", "--val_fraction", "0.2", "--steps", "2", "--eval_every", "2", "--batch_size", "2",
            "--learning_rates", "1e-4", "--num_threads", "1", "--loss", "flow", "--flow_points", "8",
            "--pairs_cache", str(cache)]
    assert pose_supervised.main(args + ["--output_json", str(tmp_path / "a.json")]) == 0
    assert cache.is_file()
    assert pose_supervised.main(args + ["--output_json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f"{k}.json").read_text())["rows"] for k in "ab")
    assert a == [dict(r, seconds=a[i]["seconds"]) for i, r in enumerate(b)]  # the same pairs, the same run
    assert a[0]["flow_error_px"] > 0 and a[0]["no_motion_flow_px"] > 0
    with pytest.raises(SystemExit, match="--pairs 10 --data_seed 0"):
        pose_supervised.main(args[:1] + ["12"] + args[2:])
