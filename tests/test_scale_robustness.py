"""The encoder-feature drift metric (endoufm.experiments.scale_robustness) and scripts/scale_robustness.py."""

import copy
import json
import os

import cv2
import numpy as np
import pytest
import torch

from endoufm.experiments.cli import scale_robustness_main as main
from endoufm.experiments.scale_robustness import (
    compute_features,
    feature_drift,
    mean_pairwise_distance,
    pca_2d,
    pooled_encoder_features,
    scale_variant,
    summarize_drift,
)


def test_drift_is_zero_for_identical_and_rescaled_features():
    ref = torch.randn(5, 32)
    same = ref.unsqueeze(1).repeat(1, 3, 1)
    assert feature_drift(ref, same).shape == (5, 3)
    assert torch.allclose(feature_drift(ref, same), torch.zeros(5, 3), atol=1e-6)
    # cosine distance ignores the feature norm
    assert torch.allclose(feature_drift(ref, 3.0 * same), torch.zeros(5, 3), atol=1e-6)


def test_drift_grows_with_the_perturbation():
    torch.manual_seed(1)
    ref = torch.randn(8, 64)
    noise = torch.randn(8, 1, 64)
    levels = [0.0, 0.05, 0.2, 0.5, 1.0, 3.0]
    drifts = [float(feature_drift(ref, ref.unsqueeze(1) + eps * noise).mean()) for eps in levels]
    assert drifts[0] == pytest.approx(0.0, abs=1e-6)
    assert all(b > a for a, b in zip(drifts, drifts[1:])), drifts
    # the opposite direction is the largest distance
    assert float(feature_drift(ref, -ref.unsqueeze(1)).mean()) == pytest.approx(2.0, abs=1e-5)


def test_drift_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="reference N×D and variants N×V×D"):
        feature_drift(torch.zeros(4, 8), torch.zeros(3, 2, 8))


def test_mean_pairwise_distance_and_centering():
    assert mean_pairwise_distance(torch.ones(4, 6)) == pytest.approx(0.0, abs=1e-9)
    assert mean_pairwise_distance(torch.eye(5)) == pytest.approx(1.0)
    # a shared offset hides the differences; centering recovers them
    x = torch.eye(4) + 100.0
    assert mean_pairwise_distance(x) < 1e-3
    assert mean_pairwise_distance(x, x.mean(0)) == pytest.approx(1 + 1 / 3)
    with pytest.raises(ValueError, match="N ≥ 2"):
        mean_pairwise_distance(torch.ones(1, 3))


def test_summarize_drift():
    torch.manual_seed(2)
    ref = torch.randn(6, 16)
    scales = [0.5, 0.75]
    small = ref.unsqueeze(1) + torch.randn(6, 2, 16) * torch.tensor([0.5, 0.1]).view(1, 2, 1)
    out = summarize_drift(ref, {"resize": small, "crop": ref.unsqueeze(1).repeat(1, 2, 1)}, scales)
    assert out["num_frames"] == 6 and out["feature_dim"] == 16 and not out["centered"]
    resize = out["modes"]["resize"]
    assert resize["scales"] == scales
    assert resize["drift_mean"][0] > resize["drift_mean"][1] > 0  # more noise at 0.5
    assert out["modes"]["crop"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert out["drift_mean"] == pytest.approx((resize["mean"] + 0.0) / 2)
    assert out["relative_drift"] == pytest.approx(out["drift_mean"] / out["inter_frame_distance"])
    json.dumps(out)  # serialisable
    with pytest.raises(ValueError, match="2 variants for 3 scales"):
        summarize_drift(ref, {"resize": small}, [0.5, 0.6, 0.7])


def test_scale_variants():
    ramp = torch.linspace(0, 1, 40).view(1, 1, 1, 40).expand(2, 3, 32, 40).contiguous()
    assert torch.equal(scale_variant(ramp, 1.0, "crop"), ramp)
    flat = torch.full((1, 3, 32, 40), 0.3)
    for mode in ("resize", "crop"):
        out = scale_variant(flat, 0.5, mode)
        assert out.shape == flat.shape
        assert torch.allclose(out, flat, atol=1e-6)
    crop = scale_variant(ramp, 0.5, "crop")
    # the central half of a 0..1 ramp spans about 0.25..0.75 after enlarging
    assert crop[0, 0, 0, 0] == pytest.approx(10 / 39, abs=0.02) and crop[0, 0, 0, -1] == pytest.approx(29 / 39, abs=0.02)
    blurred = scale_variant(torch.rand(1, 3, 32, 40), 0.25, "resize")
    assert blurred.shape == (1, 3, 32, 40) and float(blurred.min()) >= 0 and float(blurred.max()) <= 1
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        scale_variant(flat, 1.5, "crop")
    with pytest.raises(ValueError, match="mode must be one of"):
        scale_variant(flat, 0.5, "zoom")


def test_pca_2d():
    x = np.random.default_rng(0).normal(size=(10, 5)) * np.array([10.0, 3.0, 0.1, 0.1, 0.1])
    emb = pca_2d(x)
    assert emb.shape == (10, 2)
    assert np.allclose(emb.mean(axis=0), 0.0, atol=1e-9)
    assert emb[:, 0].var() >= emb[:, 1].var()
    assert pca_2d(np.ones((3, 1))).shape == (3, 2)


@pytest.fixture
def tiny_depth_opts(tiny_opts):
    """Tiny options at 64×80, with one torch thread (tiny forwards are faster and steadier on busy cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    opts = copy.copy(tiny_opts)
    opts.height, opts.width = 64, 80
    yield opts
    torch.set_num_threads(threads)


def test_pooled_features_of_a_tiny_depth_net(tiny_depth_opts):
    from endoufm.networks.build import build_depth_net

    net = build_depth_net(tiny_depth_opts).eval()
    images = torch.rand(3, 3, 64, 80)
    last = pooled_encoder_features(net, images, "last", batch_size=2)
    every = pooled_encoder_features(net, images, "all")
    dim = net.encoder.cls_token.shape[-1]
    assert last.shape == (3, dim) and every.shape == (3, 4 * dim)
    assert torch.allclose(every[:, -dim:], last, atol=1e-5)
    ref, variants = compute_features(net, images, [1.0, 0.5], modes=("crop",))
    d = feature_drift(ref, variants["crop"])
    assert float(d[:, 0].abs().max()) < 1e-5  # scale 1 is the frame itself
    assert float(d[:, 1].min()) > 0
    with pytest.raises(ValueError, match="no 'depth_head' submodule"):
        pooled_encoder_features(torch.nn.Linear(3, 3), images)


def test_script_end_to_end(tiny_depth_opts, tmp_path):
    from endoufm.checkpoints import save_networks
    from endoufm.networks.build import build_depth_net

    weights = str(tmp_path / "run" / "models" / "weights_0")
    save_networks(weights, {"depth": build_depth_net(tiny_depth_opts)}, tiny_depth_opts)
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(frames / f"{i:03d}.png"), rng.integers(0, 255, (96, 120, 3), dtype=np.uint8))
    out_json, plot = tmp_path / "drift.json", tmp_path / "drift.png"
    report = main(["--weights", weights, weights, "--labels", "A", "B", "--frames", str(frames),
                   "--scales", "0.5", "0.75", "--output_json", str(out_json), "--plot", str(plot),
                   "--device", "cpu"])
    saved = json.loads(out_json.read_text())
    assert saved["scales"] == [0.5, 0.75] and [c["label"] for c in saved["checkpoints"]] == ["A", "B"]
    a, b = saved["checkpoints"]
    assert a["num_frames"] == 3 and a["height"] == 64 and a["width"] == 80
    assert set(a["modes"]) == {"resize", "crop"} and a["drift_mean"] > 0
    assert a["drift_mean"] == pytest.approx(b["drift_mean"])  # the same checkpoint twice
    assert report["checkpoints"][0]["depth_adapter"] == tiny_depth_opts.depth_adapter
    assert os.path.getsize(plot) > 0
    with pytest.raises(FileNotFoundError, match="no images"):
        main(["--weights", weights, "--frames", str(tmp_path / "run"), "--device", "cpu"])
