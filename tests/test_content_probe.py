"""benchmarks/content_probe.py: a network that outputs a fixed plane whatever the image gives the same plane on
the content-free inputs (corr_frames ~1) and loses its correlation with the true depth when the frame is
mirrored; one that reads the depth from the image mirrors it with the frame and has no relief on a uniform
input. The plane fit and the correlation are checked against formulas written here."""

import argparse
import importlib.util
import os

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("content_probe", os.path.join(ROOT, "benchmarks", "content_probe.py"))
cp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cp)

H, W = 16, 24
_Y, _X = np.meshgrid(np.linspace(-1.0, 1.0, H), np.linspace(-1.0, 1.0, W), indexing="ij")
GT = 50.0 + 8.0 * _X + 3.0 * np.sin(3.0 * _Y) * np.cos(2.0 * _X)  # farther to the right, with relief
GT[0, 0] = 0.0  # no GT at one pixel


def test_the_plane_fit_recovers_a_plane_and_the_correlation_is_pearsons():
    plane = 2.0 + 0.5 * _X - 0.25 * _Y
    fit = cp.plane_fit(plane)
    assert fit["x_slope"] == pytest.approx(0.5 / plane.std(), rel=1e-9)
    assert fit["y_slope"] == pytest.approx(-0.25 / plane.std(), rel=1e-9)
    assert fit["plane_r2"] == pytest.approx(1.0, abs=1e-12)
    bumpy = plane + np.random.default_rng(0).normal(0.0, 0.3, plane.shape)
    share = 1.0 - np.var(bumpy - (np.c_[np.ones(H * W), _X.ravel(), _Y.ravel()] @ np.linalg.lstsq(
        np.c_[np.ones(H * W), _X.ravel(), _Y.ravel()], bumpy.ravel(), rcond=None)[0]).reshape(H, W)) / np.var(bumpy)
    assert cp.plane_fit(bumpy)["plane_r2"] == pytest.approx(share, rel=1e-9)
    assert cp.plane_fit(np.full((H, W), 3.0)) == {"x_slope": 0.0, "y_slope": 0.0, "plane_r2": 0.0}
    a, b = GT.ravel(), bumpy.ravel()
    r = ((a - a.mean()) * (b - b.mean())).sum() / np.sqrt(((a - a.mean()) ** 2).sum() * ((b - b.mean()) ** 2).sum())
    assert cp.correlation(GT, bumpy) == pytest.approx(r, rel=1e-9)


def test_shuffled_blocks_keep_every_block_and_move_them():
    image = torch.arange(3 * H * W, dtype=torch.float32).reshape(1, 3, H, W)
    out = cp.shuffle_blocks(image, torch.Generator().manual_seed(0))

    def blocks(x):
        return {tuple(x[0, :, r:r + cp.BLOCK, c:c + cp.BLOCK].flatten().tolist())
                for r in range(0, H, cp.BLOCK) for c in range(0, W, cp.BLOCK)}

    assert blocks(out) == blocks(image) and not torch.equal(out, image)


class _Frames:
    """Test frames whose first channel is the normalised true disparity (so a network can read it)."""

    def __len__(self):
        return 3

    def __getitem__(self, i):
        disp = 1.0 / np.where(GT > 0, GT, 50.0)
        x = torch.from_numpy((disp - disp.min()) / (disp.max() - disp.min())).float()
        return {("color", 0, 0): torch.stack([x, x * 0.5, x * 0.25])}


class _Plane(torch.nn.Module):
    """Disparity falling left to right whatever the image: a fixed plane."""

    def forward(self, x):
        return torch.linspace(1.0, 0.5, x.shape[-1]).expand(x.shape[0], 1, x.shape[-2], x.shape[-1]).clone()


class _Reader(torch.nn.Module):
    """Disparity read from the image (its first channel)."""

    def forward(self, x):
        return x[:, :1] + 3.0


@pytest.mark.parametrize("net, reads", [(_Plane(), False), (_Reader(), True)])
def test_a_fixed_plane_ignores_the_content_and_a_reader_follows_it(monkeypatch, net, reads):
    import endoufm.datasets
    import endoufm.networks.depth_anything
    import endoufm.options

    monkeypatch.setattr(endoufm.options, "parse_options", lambda argv: argparse.Namespace(height=H, width=W))
    monkeypatch.setattr(endoufm.datasets, "build_dataset", lambda *a, **k: _Frames())
    monkeypatch.setattr(endoufm.networks.depth_anything, "load_depth_anything_relative", lambda *a: net)
    args = cp.parse_args(["--depth_anything_ckpt", "x", "--data", "d", "--baseline_size", str(H), "--num_threads", "1"])
    rows = cp.probe(args, "d", "d/splits", np.stack([GT] * 3))
    assert rows["frames"]["corr_gt"] > 0.9 and rows["frames"]["corr_frames"] == pytest.approx(1.0)
    if reads:
        for view in ("mirrored", "upside_down"):
            assert rows[view]["corr_gt"] > 0.9 and rows[view]["corr_frames"] > 0.99, (view, rows[view])
        assert rows["grey"]["plane_r2"] == 0.0 and rows["mean_colour"]["corr_frames"] == 0.0
        assert rows["shuffled_blocks"]["corr_frames"] < 0.5
    else:
        assert rows["mirrored"]["corr_gt"] < -0.9 and rows["upside_down"]["corr_gt"] > 0.9
        for name in ("mean_colour", "grey", "shuffled_blocks"):
            assert rows[name]["corr_frames"] > 0.99 and rows[name]["plane_r2"] > 0.99, (name, rows[name])
            assert rows[name]["x_slope"] < -1.0


def test_a_missing_checkpoint_is_one_error_line(tmp_path, capsys):
    (tmp_path / "splits").mkdir()
    np.savez(tmp_path / "splits" / "gt_depths.npz", data=np.stack([GT]))
    assert cp.main(["--depth_anything_ckpt", str(tmp_path / "none.pth"), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.pth: not found" in err[0]
