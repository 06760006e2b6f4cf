import importlib.util
import io
import json
import os
import tarfile
import warnings

import cv2
import numpy as np
import pytest
from data_fixtures import make_hamlyn, make_scared, write_split

from endoufm.datasets.scared import read_scene_points_depth, relative_gt_pose
from endoufm.io.npz_stream import NpzStreamError, NpzStreamReader, NpzStreamWriter
from endoufm.masks import load_label_map

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "scripts", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _exit_code(main, argv, **kwargs):
    """A script's exit code as its command line gives it (``endoufm.cli.run_cli``: an expected error is one
    ``error:`` line on stderr and code 1)."""
    from endoufm.cli import run_cli

    with pytest.raises(SystemExit) as exit_info:
        run_cli(lambda args: main(args, **kwargs), argv)
    return exit_info.value.code


# ------------------------------------------------------------------------------------------ npz streaming


@pytest.mark.parametrize("announce", [True, False])
def test_npz_stream_round_trip(tmp_path, announce):
    frames = np.random.default_rng(0).random((7, 5, 6)).astype(np.float32)
    path = str(tmp_path / "gt.npz")
    with NpzStreamWriter(path, "data", (5, 6), np.float32, num_frames=7 if announce else None) as writer:
        for f in frames:
            writer.write(f)
    assert not [n for n in os.listdir(tmp_path) if "tmp" in n]
    np.testing.assert_array_equal(np.load(path)["data"], frames)  # a normal .npz
    with NpzStreamReader(path) as reader:
        assert len(reader) == 7 and reader.shape == (7, 5, 6) and reader.dtype == np.float32
        assert not reader.sequential
        for i in (6, 0, 3, -1):
            np.testing.assert_array_equal(reader[i], frames[i])
        with pytest.raises(IndexError):
            reader[7]


def test_npz_stream_compressed_fallback_and_errors(tmp_path):
    frames = np.arange(4 * 3 * 2, dtype=np.float64).reshape(4, 3, 2)
    path = str(tmp_path / "c.npz")
    np.savez_compressed(path, data=frames, other=np.zeros(2))
    with pytest.warns(UserWarning, match="compressed .npz: frames are read sequentially"):
        reader = NpzStreamReader(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i in (2, 3, 0, 1):
            np.testing.assert_array_equal(reader[i], frames[i])
    with pytest.raises(NpzStreamError, match="no array 'depth'"):
        NpzStreamReader(path, key="depth")
    writer = NpzStreamWriter(str(tmp_path / "w.npz"), "data", (2,), np.float32, num_frames=2)
    with pytest.raises(NpzStreamError, match="expected \\(2,\\)"):
        writer.write(np.zeros(3))
    writer.write(np.zeros(2))
    with pytest.raises(NpzStreamError, match="1 frames written, 2 announced"):
        writer.close()
    assert not os.path.exists(str(tmp_path / "w.npz"))
    with pytest.raises(RuntimeError):
        with NpzStreamWriter(str(tmp_path / "x.npz"), "data", (2,)) as w:
            w.write(np.zeros(2))
            raise RuntimeError("interrupted")
    assert not [n for n in os.listdir(tmp_path) if n.startswith("x.npz")]


# ------------------------------------------------------------------------------------------ prepare_scared


def _tar(path, members):
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def _tiff_bytes(tmp_path, depth):
    p = str(tmp_path / "tmp_sp.tiff")
    xyz = np.stack([np.ones_like(depth), np.ones_like(depth), depth], -1)
    xyz = np.concatenate([xyz, np.full_like(xyz, np.nan)], 0).astype(np.float32)
    cv2.imwrite(p, np.ascontiguousarray(xyz[..., ::-1]))
    data = open(p, "rb").read()
    os.remove(p)
    return data


def _fake_release(tmp_path, n_frames=5, h=32, w=40):
    """dataset_1/keyframe_1 (video, scene_points, frame_data) and dataset_8/keyframe_0 (→ keyframe1)."""
    release = tmp_path / "release"
    for ds, kf, where in ((1, 1, "train"), (8, 0, "test")):
        kdir = release / where / f"dataset_{ds}" / f"keyframe_{kf}"
        data = kdir / "data"
        data.mkdir(parents=True)
        (kdir / "endoscope_calibration.yaml").write_text("%YAML:1.0\n")
        writer = cv2.VideoWriter(str(data / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, (w, 2 * h))
        assert writer.isOpened()
        for i in range(n_frames):
            frame = np.zeros((2 * h, w, 3), np.uint8)
            frame[:h] = (0, 40 * i, 200)  # left view: red-ish, green grows with i (BGR)
            frame[h:] = (255, 255, 0)  # right view
            writer.write(frame)
        writer.release()
        _tar(str(data / "scene_points.tar.gz"),
             {f"scene_points/scene_points{i:06d}.tiff": _tiff_bytes(tmp_path, np.full((h, w), 30.0 + i, np.float32))
              for i in range(n_frames)})
        poses = {}
        for i in range(n_frames):
            P = np.eye(4)
            P[:3, 3] = (i, 2 * i, 0)
            poses[f"frame_data{i:06d}.json"] = json.dumps({"camera-pose": P.tolist()}).encode()
        poses["../evil.json"] = b"{}"  # never extracted outside the target folder
        _tar(str(data / "frame_data.tar.gz"), poses)
    return str(release)


def _scared_split(tmp_path, folders=("dataset1/keyframe1", "dataset8/keyframe1")):
    split = tmp_path / "split"
    write_split(str(split / "train_files.txt"), [(f, 2, "l") for f in folders] + [(folders[0], 4, "l")])
    write_split(str(split / "val_files.txt"), [(folders[0], 3, "l")], sep=" ")
    write_split(str(split / "test_files.txt"), [(folders[0], 2, "l"), (folders[0], 5, "l")])
    write_split(str(split / "test_files_sequence1.txt"), [(folders[0], f, "l") for f in (1, 2, 3, 4)], eol="\r\n")
    return str(split)


def test_prepare_scared_on_a_tiny_release(tmp_path, capsys):
    release = _fake_release(tmp_path)
    out = str(tmp_path / "scared")
    split = _scared_split(tmp_path)
    prepare = _script("prepare_scared")
    assert prepare.main(["--release", release, "--out", out, "--split", split, "--quiet"]) == 0
    assert "every split line resolves" in capsys.readouterr().out
    frames = os.path.join(out, "dataset1", "keyframe1", "image_02", "data")
    assert sorted(os.listdir(frames)) == [f"{i:010d}.png" for i in range(1, 6)]
    img = cv2.imread(os.path.join(frames, "0000000004.png"))
    assert img.shape == (32, 40, 3)  # rows 0:h only (the left view)
    assert abs(float(img[..., 2].mean()) - 200) < 12 and abs(float(img[..., 1].mean()) - 120) < 12
    assert os.path.isdir(os.path.join(out, "dataset8", "keyframe1", "image_02"))  # keyframe 0 -> 1
    assert not os.path.exists(os.path.join(out, "dataset8", "keyframe0"))
    depth = read_scene_points_depth(os.path.join(out, "dataset1", "keyframe1", "data", "scene_points",
                                                 "scene_points000003.tiff"))
    assert depth.shape == (32, 40) and np.all(depth == 33.0)
    assert os.path.isfile(os.path.join(out, "dataset1", "keyframe1", "endoscope_calibration.yaml"))
    assert not os.path.exists(os.path.join(out, "dataset1", "keyframe1", "data", "evil.json"))
    # resumable: a second run keeps the files
    mtime = os.path.getmtime(os.path.join(frames, "0000000002.png"))
    assert prepare.main(["--release", release, "--out", out, "--split", "none", "--quiet"]) == 0
    assert os.path.getmtime(os.path.join(frames, "0000000002.png")) == mtime
    # the final check fails loudly on a line that does not resolve
    write_split(os.path.join(split, "test_files.txt"), [("dataset1/keyframe1", 9, "l")])
    assert prepare.main(["--check_only", "--release", release, "--out", out, "--split", split]) == 1
    err = capsys.readouterr().err
    assert "test_files.txt" in err and "0000000009.png" in err


def test_export_gt_depth_and_pose_scripts(tmp_path, capsys):
    out = str(tmp_path / "scared")
    _script("prepare_scared").main(["--release", _fake_release(tmp_path), "--out", out, "--split", "none",
                                    "--quiet"])
    split = _scared_split(tmp_path)
    export_depth = _script("export_gt_depth")
    assert export_depth.main(["--data_path", out, "--eval_split", split, "--quiet"]) == 0
    with NpzStreamReader(os.path.join(split, "gt_depths.npz")) as gt:
        assert gt.shape == (2, 32, 40)
        assert np.all(gt[0] == 31.0) and np.all(gt[1] == 34.0)  # split frames 2, 5 -> scene_points 1, 4
    assert _exit_code(export_depth.main, ["--data_path", out, "--eval_split", split]) == 1  # exists: not overwritten
    assert "--overwrite" in capsys.readouterr().err
    export_pose = _script("export_gt_pose")
    seq = os.path.join(split, "test_files_sequence1.txt")
    assert export_pose.main(["--data_path", out, "--eval_split", seq]) == 0
    poses = np.load(os.path.join(split, "gt_poses_sequence1.npz"))["data"]
    assert poses.shape == (4, 4, 4)
    P = [np.eye(4) for _ in range(5)]
    for i in range(5):
        P[i][:3, 3] = (i, 2 * i, 0)
    np.testing.assert_allclose(poses[2], relative_gt_pose(P[2], P[3]))  # line f=3 -> P(3)·pinv(P(2))
    np.testing.assert_allclose(poses[2][:3, 3], [1, 2, 0])
    assert _exit_code(export_pose.main, ["--data_path", out, "--eval_split", seq]) == 1
    assert _exit_code(export_pose.main, ["--data_path", out, "--eval_split", "sequence1", "--output_dir",
                                         str(tmp_path / "p")]) == 1  # the real sequence's frame_data are not here
    assert "frame_data file not found" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ other scripts


def test_make_hamlyn_split_leaves_sequences_out(tmp_path, capsys):
    data = str(tmp_path / "hamlyn")
    for seq in (1, 2, 3, 4):
        make_hamlyn(data, seq, range(0, 6), size=(16, 20), nested=seq == 2)
    os.remove(os.path.join(data, "rectified03", "depth01", f"{4:010d}.png"))
    out = str(tmp_path / "split")
    script = _script("make_hamlyn_split")
    assert script.main(["--data_path", data, "--out", out, "--test_sequences", "3", "--val_sequences", "4"]) == 0
    printed = capsys.readouterr().out
    assert "train: 8 frames from 2 sequences" in printed and "test: 5 frames from 1 sequences" in printed
    from endoufm.datasets.splits import read_split_file

    train = read_split_file(os.path.join(out, "train_files.txt"))
    test = read_split_file(os.path.join(out, "test_files.txt"))
    assert {ln.folder for ln in train} == {"rectified01", "rectified02"} and {ln.frame for ln in train} == {1, 2, 3, 4}
    assert {ln.folder for ln in test} == {"rectified03"} and 4 not in {ln.frame for ln in test}
    assert _exit_code(script.main, ["--data_path", data, "--out", out]) == 1  # exists
    with pytest.raises(SystemExit):
        script.main(["--data_path", data, "--out", out, "--test_sequences", "4", "--val_sequences", "4"])


def test_generate_masks_script_with_an_injected_generator(tmp_path, capsys):
    from test_masks import FakeGenerator

    data = str(tmp_path / "data")
    make_scared(data, "af", ("dataset1/keyframe1",), range(1, 6), size=(16, 20))
    split = tmp_path / "split"
    write_split(str(split / "train_files.txt"), [("dataset1/keyframe1", 2, "l")])
    write_split(str(split / "val_files.txt"), [("dataset1/keyframe1", 4, "l")])
    script = _script("generate_masks")
    gen = FakeGenerator()
    assert script.main(["--data_path", data, "--split", str(split), "--quiet"], generator=gen) == 0
    masks = os.path.join(data, "sam_masks", "dataset1", "keyframe1", "image_02", "data")
    assert sorted(os.listdir(masks)) == [f"{f:010d}.png" for f in range(1, 6)] and gen.calls == 5
    assert script.main(["--data_path", data, "--split", str(split), "--quiet"], generator=gen) == 0
    assert gen.calls == 5 and "0 maps written, 5 already there" in capsys.readouterr().out
    degraded = str(tmp_path / "deg")
    assert script.main(["--data_path", data, "--split", str(split), "--quiet", "--degrade", "--degrade_block_size",
                        "4", "--source_mask_dir", os.path.join(data, "sam_masks"), "--mask_dir", degraded]) == 0
    a = load_label_map(os.path.join(degraded, "dataset1", "keyframe1", "image_02", "data", "0000000003.png"))
    assert a.shape == (16, 20)
    assert _exit_code(script.main, ["--data_path", data, "--split", str(split), "--quiet"]) == 1  # no checkpoint
    assert "--checkpoint" in capsys.readouterr().err
    write_split(str(split / "train_files.txt"), [("dataset1/keyframe1", 9, "l")])
    assert _exit_code(script.main, ["--data_path", data, "--split", str(split), "--quiet"], generator=gen) == 1
    assert "0000000009.png" in capsys.readouterr().err


def test_make_synthetic_script(tmp_path, capsys):
    out = str(tmp_path / "syn")
    assert _script("make_synthetic").main(["--out", out, "--num_sequences", "2", "--frames", "5", "--height", "32",
                                           "--width", "40"]) == 0
    printed = capsys.readouterr().out
    assert "10 frames" in printed and "gt_depths.npz" in printed
    assert NpzStreamReader(os.path.join(out, "splits", "gt_depths.npz")).shape == (2, 32, 40)


def test_export_gt_pose_finds_frame_data_beside_the_frames(tmp_path):
    """An AF-layout copy that keeps frame_data/ inside image_02/data/ (as the rendered lit scene ships)."""
    out = str(tmp_path / "scared")
    _script("prepare_scared").main(["--release", _fake_release(tmp_path), "--out", out, "--split", "none",
                                    "--quiet"])
    keyframe = os.path.join(out, "dataset1", "keyframe1")
    os.rename(os.path.join(keyframe, "data", "frame_data"), os.path.join(keyframe, "image_02", "data", "frame_data"))
    seq = tmp_path / "my_clip.txt"
    seq.write_text("".join(f"dataset1/keyframe1\t{f}\tl\n" for f in (1, 2, 3, 4)))
    assert _script("export_gt_pose").main(["--data_path", out, "--eval_split", str(seq), "--output_dir",
                                           str(tmp_path / "p")]) == 0
    poses = np.load(str(tmp_path / "p" / "gt_poses_my_clip.npz"))["data"]
    np.testing.assert_allclose(poses[:, :3, 3], [[1, 2, 0]] * 4)  # P(k) translates by (k, 2k, 0)
