import os

import cv2
import numpy as np
import pytest
import torch
from matplotlib import colormaps

from endoufm import viz
from endoufm.geometry import backproject


def _cmap(name, x):
    return (np.asarray(colormaps[name](x))[..., :3] * 255 + 0.5).astype(np.uint8)


def test_colorize_range_mask_and_invalid():
    values = np.array([[0.0, 0.5], [1.0, np.nan]])
    rgb = viz.colorize(values, "magma", vmin=0.0, vmax=1.0)
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], _cmap("magma", 0.0))
    np.testing.assert_array_equal(rgb[1, 0], _cmap("magma", 1.0))
    np.testing.assert_array_equal(rgb[1, 1], [0, 0, 0])        # NaN = invalid
    masked = viz.colorize(values, "magma", 0.0, 1.0, mask=np.array([[True, False], [True, True]]))
    np.testing.assert_array_equal(masked[0, 1], [0, 0, 0])
    with pytest.raises(ValueError, match="H×W"):
        viz.colorize(np.zeros((2, 2, 2)))


def test_error_map_uses_fixed_scale():
    err = np.array([[0.0, 0.1, 0.2, 0.5]])
    rgb = viz.error_map(err)  # 0–0.2, jet
    np.testing.assert_array_equal(rgb[0, 0], _cmap("jet", 0.0))
    np.testing.assert_array_equal(rgb[0, 1], _cmap("jet", 0.5))
    np.testing.assert_array_equal(rgb[0, 2], _cmap("jet", 1.0))
    np.testing.assert_array_equal(rgb[0, 3], rgb[0, 2])       # clipped, not re-normalised
    # the same error gives the same colour whatever else is in the picture
    np.testing.assert_array_equal(viz.error_map(np.array([[0.1, 0.0]]))[0, 0], rgb[0, 1])


def test_colorize_disparity_percentile_and_depth_inverse():
    disp = np.linspace(0.0, 1.0, 101).reshape(1, 101)
    rgb = viz.colorize_disparity(disp, percentile=95)
    np.testing.assert_array_equal(rgb[0, 95], _cmap("magma", 1.0))
    np.testing.assert_array_equal(rgb[0, 100], _cmap("magma", 1.0))   # above the percentile: saturated
    np.testing.assert_array_equal(rgb[0, 0], _cmap("magma", 0.0))
    depth = np.array([[1.0, 2.0, 0.0]])
    d_rgb = viz.colorize_depth(depth, percentile=100)
    np.testing.assert_array_equal(d_rgb[0, 0], _cmap("magma", 1.0))    # near = bright
    np.testing.assert_array_equal(d_rgb[0, 1], _cmap("magma", 0.0))
    np.testing.assert_array_equal(d_rgb[0, 2], [0, 0, 0])              # 0 = invalid


def test_to_uint8_and_decomposition_panel():
    img = torch.rand(3, 4, 5)
    r = torch.rand(3, 4, 5)
    s = torch.rand(1, 4, 5)
    panel = viz.decomposition_panel(img, r, s)
    assert panel.shape == (4, 20, 3) and panel.dtype == np.uint8
    np.testing.assert_array_equal(panel[:, :5], viz.to_uint8_image(img))
    recon = (r * s).permute(1, 2, 0).numpy()
    assert np.abs(panel[:, 15:].astype(int) - recon * 255).max() <= 2   # R·S tile (S broadcast)
    with pytest.raises(ValueError, match="H×W×3"):
        viz.to_uint8_image(np.zeros((4, 5, 2)))


def test_save_png_roundtrip(tmp_path):
    rgb = np.zeros((3, 4, 3), np.uint8)
    rgb[..., 0] = 255
    path = viz.save_png(str(tmp_path / "sub" / "a.png"), rgb)
    back = cv2.imread(path)
    assert back.shape == (3, 4, 3) and back[0, 0, 2] == 255 and back[0, 0, 0] == 0   # BGR on disk


def test_depth_to_points_matches_geometry_backproject():
    h, w = 6, 8
    depth = np.random.default_rng(0).uniform(1, 5, (h, w))
    K = viz.intrinsics_matrix(0.82, 1.02, 0.5, 0.5, w, h, normalized=True)
    np.testing.assert_allclose(K, [[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]])
    pts, cols = viz.depth_to_points(depth, K)
    K4 = torch.eye(4, dtype=torch.float64)
    K4[:3, :3] = torch.from_numpy(K)
    ref = backproject(torch.from_numpy(depth)[None, None], torch.linalg.inv(K4)[None])[0, :3].T.numpy()
    np.testing.assert_allclose(pts, ref, rtol=1e-5, atol=1e-5)
    assert cols.shape == (h * w, 3)
    # invalid depths and the mask are skipped, stride subsamples
    depth[0, 0] = 0
    mask = np.ones((h, w), bool)
    mask[1, 1] = False
    pts2, _ = viz.depth_to_points(depth, K, mask=mask)
    assert pts2.shape[0] == h * w - 2
    pts3, _ = viz.depth_to_points(depth, K, stride=2)
    assert pts3.shape[0] == (h // 2) * (w // 2) - 1


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(tmp_path, binary):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    path = viz.write_ply(str(tmp_path / "c.ply"), pts, cols, binary=binary)
    with open(path, "rb") as f:
        head = f.read(200)
    assert head.startswith(b"ply\nformat " + (b"binary_little_endian" if binary else b"ascii"))
    assert b"element vertex 50" in head and b"property uchar red" in head
    back_pts, back_cols = viz.read_ply(path)
    np.testing.assert_allclose(back_pts, pts, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(back_cols, cols)
    if binary:
        header_len = open(path, "rb").read().index(b"end_header\n") + len(b"end_header\n")
        assert os.path.getsize(path) == header_len + 50 * 15
    with pytest.raises(ValueError, match="N×3"):
        viz.write_ply(str(tmp_path / "bad.ply"), np.zeros((4, 2)))


def test_plot_trajectories_writes_png(tmp_path):
    t = np.linspace(0, 1, 20)
    gt = np.stack([t, np.sin(t), t ** 2], axis=1)
    path = viz.plot_trajectories(gt, gt + 0.01, str(tmp_path / "traj.png"), title="test")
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
    montage = viz.depth_montage(image, pred, gt, err, "frame 3: Abs Rel 0.1")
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
    assert len(viz.depth_montage(None, pred, gt, err, "no input").axes) == 6
    single = viz.depth_figure(pred, "predicted depth", 20, 120)
    assert len(single.axes) == 2 and _colorbar_axes(single)[0].get_ylabel() == "depth (mm)"
    assert single.axes[0].get_title() == "predicted depth"
    err_fig = viz.abs_rel_figure(err, "Abs Rel")
    bar = _colorbar_axes(err_fig)[0]._colorbar
    assert len(err_fig.axes) == 2 and (bar.vmin, bar.vmax) == (0.0, 0.2)
    # the written PNG is the figure (larger than the map: title, colour bar)
    path = viz.save_figure(montage, str(tmp_path / "sub" / "m.png"))
    saved = cv2.imread(path)
    assert saved is not None and saved.shape[1] > 4 * gt.shape[1] and saved.shape[0] > gt.shape[0]
    assert os.listdir(tmp_path / "sub") == ["m.png"]              # no temporary file left


def test_decomposition_figure_titles_and_shading_colour_bar():
    rng = np.random.default_rng(1)
    img, refl, shad = rng.uniform(0, 1, (8, 10, 3)), rng.uniform(0, 1, (8, 10, 3)), rng.uniform(0, 1, (8, 10))
    fig = viz.decomposition_figure(img, refl, shad, "frame: decomposition")
    assert len(fig.axes) == 5 and _colorbar_axes(fig)[0].get_ylabel() == "S (0–1)"
    titles = [ax.get_title() for ax in fig.axes if getattr(ax, "_colorbar", None) is None]
    assert titles == ["input", "reflectance R (RGB, 0–1)", "shading S", "reconstruction R·S"]
    with pytest.raises(ValueError, match="sizes differ"):
        viz.decomposition_figure(img, refl, shad[:4])
