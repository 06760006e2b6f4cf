"""evaluation.figures: images, figures with titles and colour bars (units), the trajectory plot."""

import os

import cv2
import numpy as np
import pytest
import torch

from endoufm.evaluation import figures


def test_to_uint8_image_layouts():
    img = torch.rand(3, 4, 5)
    out = figures.to_uint8_image(img)
    assert out.shape == (4, 5, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, (img.permute(1, 2, 0).numpy().astype(np.float64) * 255 + 0.5).astype(np.uint8))
    assert figures.to_uint8_image(np.zeros((4, 5))).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="H×W×3"):
        figures.to_uint8_image(np.zeros((4, 5, 2)))


def test_save_png_roundtrip(tmp_path):
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 255
    path = figures.save_png(str(tmp_path / "sub" / "a.png"), rgb)
    back = cv2.imread(path)
    assert back.shape == (3, 4, 3) and back[0, 0, 2] == 255 and back[0, 0, 0] == 0   # BGR on disk


def test_plot_trajectories_writes_png(tmp_path):
    t = np.linspace(0, 1, 20)
    gt = np.stack([t, np.sin(t), t ** 2], axis=1)
    path = figures.plot_trajectories(gt, gt + 0.01, str(tmp_path / "traj.png"), title="test")
    img = cv2.imread(path)
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 300


def _colorbar_axes(fig):
    """The colour-bar axes of a figure (matplotlib marks them with a ``_colorbar`` attribute)."""
    return [ax for ax in fig.axes if getattr(ax, "_colorbar", None) is not None]


def test_depth_figures_have_titles_and_colour_bars_with_units(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.uniform(20, 120, (24, 30))
    gt[0] = 0.0                                                   # no GT on the first row
    pred = gt * 1.1
    err = np.where(gt > 0, np.abs(pred - gt) / np.where(gt > 0, gt, 1), np.nan)
    image = rng.uniform(0, 1, (12, 15, 3))                        # any size: resized to the GT's
    montage = figures.depth_montage(image, pred, gt, err, "frame 3: Abs Rel 0.1")
    # input | predicted depth | GT | Abs Rel, and one colour bar for each of the three maps
    assert len(montage.axes) == 7 and len(_colorbar_axes(montage)) == 3
    labels = [ax.get_ylabel() for ax in _colorbar_axes(montage)]
    assert labels[0] == labels[1] == "depth (mm)" and "GT" in labels[2]
    assert montage.axes[0].get_title() == "input"
    abs_rel_bar = _colorbar_axes(montage)[2]._colorbar
    assert (abs_rel_bar.vmin, abs_rel_bar.vmax) == (0.0, 0.2)    # the paper's fixed scale
    assert montage._suptitle.get_text() == "frame 3: Abs Rel 0.1"
    # both depth panels share the GT's range
    d_bars = [ax._colorbar for ax in _colorbar_axes(montage)[:2]]
    assert d_bars[0].vmin == d_bars[1].vmin and d_bars[0].vmax == d_bars[1].vmax
    assert len(figures.depth_montage(None, pred, gt, err, "no input").axes) == 6
    single = figures.depth_figure(pred, "predicted depth", 20, 120)
    assert len(single.axes) == 2 and _colorbar_axes(single)[0].get_ylabel() == "depth (mm)"
    assert single.axes[0].get_title() == "predicted depth"
    err_fig = figures.abs_rel_figure(err, "Abs Rel")
    bar = _colorbar_axes(err_fig)[0]._colorbar
    assert len(err_fig.axes) == 2 and (bar.vmin, bar.vmax) == (0.0, 0.2)
    # the written PNG is the figure (larger than the map: title, colour bar)
    path = figures.save_figure(montage, str(tmp_path / "sub" / "m.png"))
    saved = cv2.imread(path)
    assert saved is not None and saved.shape[1] > 4 * gt.shape[1] and saved.shape[0] > gt.shape[0]
    assert os.listdir(tmp_path / "sub") == ["m.png"]              # no temporary file left


def test_decomposition_figure_titles_and_shading_colour_bar():
    rng = np.random.default_rng(1)
    img, refl, shad = rng.uniform(0, 1, (8, 10, 3)), rng.uniform(0, 1, (8, 10, 3)), rng.uniform(0, 1, (8, 10))
    fig = figures.decomposition_figure(img, refl, shad, "frame: decomposition")
    assert len(fig.axes) == 5 and _colorbar_axes(fig)[0].get_ylabel() == "S (0–1)"
    titles = [ax.get_title() for ax in fig.axes if getattr(ax, "_colorbar", None) is None]
    assert titles == ["input", "reflectance R (RGB, 0–1)", "shading S", "reconstruction R·S"]
    with pytest.raises(ValueError, match="sizes differ"):
        figures.decomposition_figure(img, refl, shad[:4])
