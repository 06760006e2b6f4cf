"""benchmarks/position_prior.py: a depth network that outputs a fixed ramp in image position (ignoring the image)
keeps its correlation with the true depth where a view leaves the ramp's direction alone and loses its sign where
the view reverses it; one that reads the depth from the image keeps it in every view. The correlation is checked
against Pearson's, written here."""

import argparse
import importlib.util
import os

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("position_prior", os.path.join(ROOT, "benchmarks", "position_prior.py"))
pp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pp)

H, W = 16, 20
GT = np.tile(np.linspace(40.0, 60.0, W), (H, 1))  # farther to the right
GT[0, 0] = 0.0  # no GT at one pixel


def test_the_correlation_is_pearsons_over_the_valid_pixels():
    rng = np.random.default_rng(0)
    pred = GT * 0.01 + rng.uniform(0.0, 0.05, GT.shape)
    v = GT > 0
    p, g = pred[v], GT[v]
    r = ((p - p.mean()) * (g - g.mean())).sum() / np.sqrt(((p - p.mean()) ** 2).sum() * ((g - g.mean()) ** 2).sum())
    assert pp.depth_correlation(pred, GT) == pytest.approx(r, abs=1e-9)


class _Frames:
    """Test frames whose first channel is the normalised true depth (so a network can read it)."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        x = torch.from_numpy((GT - 40.0) / 20.0).float().clamp(0, 1)
        return {("color", 0, 0): x[None].repeat(3, 1, 1)}


def _disp_of(depth, min_depth=0.1, max_depth=100.0):
    """The sigmoid disparity whose depth (``geometry.disp_to_depth``) is ``depth``."""
    return (1.0 / depth - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


class _Ramp(torch.nn.Module):
    """Depth growing left to right whatever the image: a ramp in position."""

    def forward(self, x):
        depth = torch.linspace(0.4, 0.6, x.shape[-1]).expand(x.shape[0], 1, x.shape[-2], x.shape[-1])
        return {("disp", 0): _disp_of(depth)}


class _Reader(torch.nn.Module):
    """Depth read from the image."""

    def forward(self, x):
        return {("disp", 0): _disp_of(0.4 + 0.2 * x[:, :1])}


@pytest.mark.parametrize("net, expected", [(_Ramp(), {"as_is": 1, "mirrored": -1, "upside_down": 1}),
                                           (_Reader(), {"as_is": 1, "mirrored": 1, "upside_down": 1})])
def test_a_position_ramp_loses_its_sign_where_the_view_reverses_it(monkeypatch, net, expected):
    import endoufm.checkpoints
    import endoufm.datasets

    opts = argparse.Namespace(min_depth=0.1, max_depth=100.0, dataset="scared")
    monkeypatch.setattr(endoufm.checkpoints, "load_networks", lambda folder, names: (opts, {"depth": net}))
    monkeypatch.setattr(endoufm.datasets, "build_dataset", lambda *a, **k: _Frames(3))
    row = pp.folder_statistics("unused", "data", "splits", np.stack([GT] * 3), num_threads=1)
    for view, sign in expected.items():
        assert row[f"{view}/corr"] * sign > 0.95, (view, row)
        assert (row[f"{view}/abs_rel"] < 0.02) == (sign > 0), (view, row)  # the reversed ramp is a poor depth


def test_a_run_without_weights_folders_is_one_error_line(tmp_path, capsys):
    (tmp_path / "run" / "models").mkdir(parents=True)
    assert pp.main(["--run", str(tmp_path / "run"), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no weights folders" in err[0]
