import importlib.util
import os

import cv2
import numpy as np
import pytest
import torch

from endoufm.inference.point_cloud import read_ply
from endoufm.inference.predict import PredictError, Predictor, iterate_frames, resolve_intrinsics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("predict_script", os.path.join(ROOT, "scripts", "predict.py"))
predict_script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(predict_script)


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    from data_fixtures import tiny_options

    from endoufm.checkpoints import build_seeded, save_networks

    opts = tiny_options()
    torch.manual_seed(0)
    nets = build_seeded(opts, ("depth", "decomposition"))
    return save_networks(str(tmp_path_factory.mktemp("w") / "weights_0"), nets, opts)


def _image(h=100, w=125, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3)).astype(np.uint8), (0, 0), 2)


def test_image_to_depth_png_decomposition_and_ply(tmp_path, tiny_weights):
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), _image())
    out = tmp_path / "out"
    written = predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(path), "--output_dir",
                                   str(out), "--decompose", "--ply", "--camera", "scared"])
    names = sorted(os.path.basename(p) for p in written)
    assert names == ["frame.ply", "frame_decomposition.png", "frame_depth.npy", "frame_disp.png",
                     "frame_reflectance.png", "frame_shading.png"]
    depth = np.load(out / "frame_depth.npy")
    assert depth.shape == (100, 125) and depth.dtype == np.float32
    # depth = 1 / (the checkpoint's scaled disparity resized to the input size, cv2 bilinear)
    predictor = Predictor(tiny_weights)
    rgb = cv2.cvtColor(_image(), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    disp = predictor(rgb)["disp"]
    assert disp.shape == (128, 160)
    np.testing.assert_allclose(depth, 1 / cv2.resize(disp, (125, 100), interpolation=cv2.INTER_LINEAR),
                               rtol=1e-5)
    assert 0.1 <= depth.min() and depth.max() <= 150
    # figures (title, colour bar), not raw images: larger than the 100×125 input
    for name in ("frame_disp.png", "frame_decomposition.png"):
        fig = cv2.imread(str(out / name))
        assert fig is not None and fig.shape[0] > 100 and fig.shape[1] > 125
    assert cv2.imread(str(out / "frame_shading.png")).shape == (100, 125, 3)  # the array itself
    pts, cols = read_ply(str(out / "frame.ply"))
    assert pts.shape == (100 * 125, 3)
    np.testing.assert_allclose(np.sort(pts[:, 2]), np.sort(depth.ravel()), rtol=1e-5)
    K = resolve_intrinsics(None, False, "scared", (100, 125), (100, 125))
    np.testing.assert_allclose(K, [[0.82 * 125, 0, 62.5], [0, 1.02 * 100, 50], [0, 0, 1]])


def test_folder_scale_and_model_size(tmp_path, tiny_weights):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"img{i}.jpg"), _image(seed=i))
    (folder / "notes.txt").write_text("not an image")
    rel = predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(folder), "--output_dir",
                               str(tmp_path / "rel"), "--output_size", "model"])
    metric = predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(folder), "--output_dir",
                                  str(tmp_path / "m"), "--output_size", "model", "--scale", "2.5", "--ply",
                                  "--intrinsics", "100", "80", "62.5", "50", "--ply_stride", "4"])
    assert len([p for p in rel if p.endswith(".npy")]) == 3
    a = np.load(tmp_path / "rel" / "img1_depth.npy")
    b = np.load(tmp_path / "m" / "img1_depth.npy")
    assert a.shape == (128, 160)
    np.testing.assert_allclose(b, 2.5 * a, rtol=1e-6)
    pts, _ = read_ply(str(tmp_path / "m" / "img1.ply"))
    assert pts.shape == (32 * 40, 3)
    # pixel intrinsics of the 125×100 input, rescaled to the 160×128 output
    K = resolve_intrinsics([100, 80, 62.5, 50], False, None, (100, 125), (128, 160))
    np.testing.assert_allclose(K, [[128, 0, 80], [0, 102.4, 64], [0, 0, 1]])
    assert any(p.endswith("img2.ply") for p in metric)


def test_video_frames(tmp_path, tiny_weights):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (125, 100))
    assert writer.isOpened()
    for i in range(5):
        writer.write(_image(seed=i))
    writer.release()
    count, frames = iterate_frames(path, video_stride=2)
    assert count == 3 and [s for s, _ in frames] == ["frame_000000", "frame_000002", "frame_000004"]
    written = predict_script.main(["--load_weights_folder", tiny_weights, "--input", path, "--max_frames", "2"])
    out = os.path.join(str(tmp_path), "clip_endoufm")
    assert sorted(os.listdir(out)) == ["frame_000000_depth.npy", "frame_000000_disp.png",
                                       "frame_000001_depth.npy", "frame_000001_disp.png"]
    assert len(written) == 4


def test_errors(tmp_path, tiny_weights):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), _image())
    base = ["--load_weights_folder", tiny_weights, "--input", str(img)]
    with pytest.raises(PredictError, match="--ply needs the camera"):
        predict_script.main(base + ["--ply"])
    with pytest.raises(PredictError, match="only used with --ply"):
        predict_script.main(base + ["--camera", "scared"])
    with pytest.raises(PredictError, match="no such file or folder"):
        predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(tmp_path / "missing.png")])
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(PredictError, match="not an image"):
        predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(tmp_path / "x.txt")])
    dup = tmp_path / "dup"
    dup.mkdir()
    cv2.imwrite(str(dup / "a.png"), _image())
    cv2.imwrite(str(dup / "a.jpg"), _image())
    with pytest.raises(PredictError, match="same outputs 'a_\\*'"):
        predict_script.main(["--load_weights_folder", tiny_weights, "--input", str(dup)])
    with pytest.raises(PredictError, match="--scale must be > 0"):
        predict_script.main(base + ["--scale", "0"])
