import json
import os

import cv2
import numpy as np
import pytest
import torch
from data_fixtures import (
    frame_colour,
    make_hamlyn,
    make_scared,
    opts_for,
    write_frame,
    write_scene_points,
    write_split,
)
from torch.utils.data import DataLoader

from endoufm.datasets import DatasetError, build_dataset, dataset_from_lines, split_lines
from endoufm.datasets import base as base_mod
from endoufm.datasets.scared import LAYOUT_PRESETS, SCAREDDataset, read_scene_points_depth, resolve_layout
from endoufm.datasets.splits import read_split_file
from endoufm.masks import mask_stem, save_label_map

FOLDER = "dataset1/keyframe1"


def _split_dir(tmp_path, rows_train, rows_val=None, rows_test=None):
    d = tmp_path / "split"
    write_split(str(d / "train_files.txt"), rows_train)
    write_split(str(d / "val_files.txt"), rows_val or rows_train[:1])
    write_split(str(d / "test_files.txt"), rows_test or rows_train[:1])
    return str(d)


def _colour_of(tensor: torch.Tensor) -> np.ndarray:
    """Mean RGB of the left quarter of a 3×h×w tensor (the frame's identifying colour)."""
    w = tensor.shape[-1]
    return (tensor[:, :, : w // 4].mean(dim=(1, 2)) * 255).numpy()


@pytest.mark.parametrize("layout", list(LAYOUT_PRESETS) + ["custom"])
def test_every_scared_layout_loads_the_right_frames(tmp_path, layout):
    data = str(tmp_path / "data")
    template = "{folder}/frames/{side}/f{frame0:04d}{ext}" if layout == "custom" else None
    folders = (FOLDER, "dataset8/keyframe2")  # dataset8 lives under test/ in the endodac layout
    make_scared(data, layout if layout != "custom" else "af", folders, range(1, 6), template=template)
    split = _split_dir(tmp_path, [(FOLDER, 2, "l"), ("dataset8/keyframe2", 4, "l")])
    opts = opts_for(data_path=data, split=split, layout=template or layout)
    ds = build_dataset(opts, "train", is_train=False)
    assert len(ds) == 2
    sample = ds[1]
    assert sample["index"] == 1
    for f in (0, -1, 1):
        np.testing.assert_allclose(_colour_of(sample[("color", f, 0)]), frame_colour(4 + f), atol=1.5)
    if layout == "endodac":
        assert ds.frame_path(ds.lines[1], 0).endswith("test/dataset8/keyframe2/data/left/frame_data000003.png")


def test_sample_keys_shapes_and_K_per_scale(tmp_path):
    data = str(tmp_path / "data")
    make_scared(data, "af", (FOLDER,), range(1, 5))
    opts = opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 2, "l"), (FOLDER, 3, "l")]),
                    scales=[0], height=64, width=96)
    sample = build_dataset(opts, "train", is_train=True)[0]
    for f in (0, -1, 1):
        for s in range(4):  # 4 scales whatever opts.scales says
            for key in ("color", "color_aug"):
                t = sample[(key, f, s)]
                assert t.dtype == torch.float32 and tuple(t.shape) == (3, 64 // 2 ** s, 96 // 2 ** s)
                assert 0.0 <= float(t.min()) and float(t.max()) <= 1.0
    for s in range(4):
        K, inv_K = sample[("K", s)], sample[("inv_K", s)]
        expected = np.array([[0.82 * 96 / 2 ** s, 0, 0.5 * 96 / 2 ** s, 0], [0, 1.02 * 64 / 2 ** s, 0.5 * 64 / 2 ** s, 0],
                             [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
        assert K.dtype == torch.float32 and K.shape == (4, 4) and inv_K.dtype == torch.float32
        np.testing.assert_allclose(K.numpy(), expected, rtol=1e-6)
        np.testing.assert_allclose((K @ inv_K).numpy(), np.eye(4), atol=1e-5)
    assert ("mask", 0) not in sample


def test_jitter_is_one_draw_shared_by_all_frames(tmp_path, monkeypatch):
    data = str(tmp_path / "data")
    paths = make_scared(data, "af", (FOLDER,), range(1, 6))
    same = cv2.imread(paths[(FOLDER, 3)])
    for f in (2, 4):  # the three frames of line 3 are identical images
        cv2.imwrite(paths[(FOLDER, f)], same)
    opts = opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 3, "l")] * 8))
    ds = build_dataset(opts, "train", is_train=True)
    monkeypatch.setattr(base_mod, "JITTER_PROB", 1.1)
    monkeypatch.setattr(base_mod, "FLIP_PROB", -1.0)
    torch.manual_seed(3)
    augs = []
    for i in range(4):
        sample = ds[i]
        for s in range(4):
            ref = sample[("color_aug", 0, s)]
            assert not torch.allclose(ref, sample[("color", 0, s)], atol=1e-3)  # jitter was applied
            for f in (-1, 1):
                torch.testing.assert_close(sample[("color_aug", f, s)], ref)  # ... identically to every frame
        augs.append(sample[("color_aug", 0, 0)])
    assert not torch.allclose(augs[0], augs[1])  # one draw per sample, not one per dataset
    monkeypatch.setattr(base_mod, "JITTER_PROB", -1.0)
    sample = ds[0]
    torch.testing.assert_close(sample[("color_aug", 0, 0)], sample[("color", 0, 0)])


def test_no_augmentation_when_not_training(tmp_path):
    data = str(tmp_path / "data")
    make_scared(data, "af", (FOLDER,), range(1, 4))
    ds = build_dataset(opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 2, "l")])), "val", False)
    first = ds[0]
    for _ in range(5):
        again = ds[0]
        torch.testing.assert_close(again[("color_aug", 1, 2)], first[("color", 1, 2)])


def _masked_scared(tmp_path, frames=range(1, 5)):
    data = str(tmp_path / "data")
    paths = make_scared(data, "af", (FOLDER,), frames, size=(64, 80))
    mask_dir = os.path.join(data, "sam_masks")
    for (_, f), path in paths.items():
        labels = np.zeros((64, 80), np.int64)
        labels[:, :20] = 300 + f  # > 255 labels
        labels[:32, 60:] = 2
        save_label_map(mask_stem(mask_dir, data, path), labels)
    return data, paths


def test_flip_applies_to_frames_masks_and_principal_point(tmp_path, monkeypatch):
    data, _ = _masked_scared(tmp_path)
    opts = opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 2, "l")]), lambda_mes=0.003)
    ds = build_dataset(opts, "train", is_train=True)
    monkeypatch.setattr(base_mod, "JITTER_PROB", -1.0)
    monkeypatch.setattr(base_mod, "FLIP_PROB", -1.0)
    plain = ds[0]
    monkeypatch.setattr(base_mod, "FLIP_PROB", 1.1)
    flipped = ds[0]
    assert plain["do_flip"] is False and flipped["do_flip"] is True
    for f in (0, -1, 1):
        assert plain[("mask", f)].dtype == torch.int64 and tuple(plain[("mask", f)].shape) == (64, 96)
        assert int(plain[("mask", f)][0, 0]) == 302 + f  # nearest resize keeps labels exactly
        torch.testing.assert_close(flipped[("mask", f)], plain[("mask", f)].flip(-1))
        for s in range(4):
            torch.testing.assert_close(flipped[("color", f, s)], plain[("color", f, s)].flip(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(flipped[("K", 0)], plain[("K", 0)])  # cx = 0.5: K unchanged
    # a dataset whose principal point is off-centre: cx -> 1 - cx
    K = np.array([[0.8, 0, 0.4], [0, 1.0, 0.5], [0, 0, 1]], np.float32)
    ds_off = SCAREDDataset(data, ds.lines, ds.split_file, 64, 96, [0], True, intrinsics_K=K)
    monkeypatch.setattr(base_mod, "FLIP_PROB", 1.1)
    np.testing.assert_allclose(ds_off[0][("K", 0)][0, 2].item(), 0.6 * 96, rtol=1e-6)
    monkeypatch.setattr(base_mod, "FLIP_PROB", -1.0)
    np.testing.assert_allclose(ds_off[0][("K", 0)][0, 2].item(), 0.4 * 96, rtol=1e-6)


def test_masks_loaded_iff_lambda_mes_positive_and_not_for_test(tmp_path):
    data, _ = _masked_scared(tmp_path)
    split = _split_dir(tmp_path, [(FOLDER, 2, "l")])
    assert ("mask", 0) in build_dataset(opts_for(data_path=data, split=split, lambda_mes=0.003), "train", True)[0]
    assert ("mask", 0) not in build_dataset(opts_for(data_path=data, split=split, lambda_mes=0.0), "train", True)[0]
    test = build_dataset(opts_for(data_path=data, split=split, eval_split=split, lambda_mes=0.003), "test", False,
                         frame_ids=[0], check_depth=False)
    assert ("mask", 0) not in test[0]


def test_default_collate_batches_samples(tmp_path):
    data, _ = _masked_scared(tmp_path)
    opts = opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 2, "l"), (FOLDER, 3, "l")]),
                    lambda_mes=0.003)
    batch = next(iter(DataLoader(build_dataset(opts, "train", True), batch_size=2)))
    assert tuple(batch[("color_aug", -1, 0)].shape) == (2, 3, 64, 96)
    assert tuple(batch[("mask", 1)].shape) == (2, 64, 96) and batch[("mask", 1)].dtype == torch.int64
    assert batch["index"].tolist() == [0, 1]


# ------------------------------------------------------------------------------------------ start-up check


def _check_error(opts, split="train", **kw) -> str:
    with pytest.raises(DatasetError) as exc:
        build_dataset(opts, split, is_train=split == "train", **kw)
    return str(exc.value)


def test_check_reports_missing_target_and_neighbour_with_line_numbers(tmp_path):
    data = str(tmp_path / "data")
    paths = make_scared(data, "af", (FOLDER,), range(1, 8))
    os.remove(paths[(FOLDER, 5)])
    split = _split_dir(tmp_path, [(FOLDER, 2, "l"), (FOLDER, 5, "l"), (FOLDER, 6, "l"), (FOLDER, 7, "l")])
    msg = _check_error(opts_for(data_path=data, split=split))
    assert "train_files.txt" in msg and "2 missing or bad file(s), needed by 3 of its 4 lines" in msg
    assert f"line 2 ('{FOLDER} 5 l'): frame missing: {paths[(FOLDER, 5)]}" in msg
    assert f"line 3 ('{FOLDER} 6 l'): neighbour frame -1 missing: {paths[(FOLDER, 5)]}" not in msg  # counted once
    assert f"line 4 ('{FOLDER} 7 l'): neighbour frame +1 missing:" in msg and "0000000008.png" in msg
    assert "layout 'af'" in msg and "{folder}/image_0{side_num}/data/{frame:010d}{ext}" in msg


def test_check_lists_ten_problems_and_the_count(tmp_path):
    data = str(tmp_path / "data")
    make_scared(data, "af", (FOLDER,), range(1, 3))
    rows = [(FOLDER, 1, "l")] + [(FOLDER, f, "l") for f in range(10, 40)]
    msg = _check_error(opts_for(data_path=data, split=_split_dir(tmp_path, rows)))
    assert msg.count("\n  line ") == 10 and "... and " in msg
    assert "33 missing or bad file(s), needed by 31 of its 31 lines" in msg  # frame 0; frames 9..40


def test_check_reports_missing_masks(tmp_path):
    data, paths = _masked_scared(tmp_path)
    os.remove(mask_stem(os.path.join(data, "sam_masks"), data, paths[(FOLDER, 3)]) + ".png")
    msg = _check_error(opts_for(data_path=data, split=_split_dir(tmp_path, [(FOLDER, 2, "l")]), lambda_mes=0.003))
    assert "label map of frame +1 missing" in msg and "sam_masks/dataset1/keyframe1/image_02/data/0000000003.png" in msg
    assert "--lambda_mes 0" in msg


def test_check_reports_missing_depth_on_test_lines(tmp_path):
    data = str(tmp_path / "data")
    make_scared(data, "af", (FOLDER,), range(1, 5))
    write_scene_points(os.path.join(data, FOLDER, "data", "scene_points", "scene_points000001.tiff"),
                       np.full((64, 80), 40.0, np.float32))
    split = _split_dir(tmp_path, [(FOLDER, 2, "l")], rows_test=[(FOLDER, 2, "l"), (FOLDER, 3, "l")])
    msg = _check_error(opts_for(data_path=data, split=split, eval_split=split), "test", frame_ids=[0])
    assert "line 2" in msg and "depth GT missing" in msg and "scene_points000002.tiff" in msg
    ds = build_dataset(opts_for(data_path=data, split=split, eval_split=split), "test", False, frame_ids=[0],
                       check_depth=False)
    assert ds.get_depth(0).shape == (64, 80)
    with pytest.raises(DatasetError, match="depth GT file missing"):
        ds.get_depth(1)


def test_check_reports_wrong_size_and_unreadable_images(tmp_path):
    data = str(tmp_path / "data")
    paths = make_scared(data, "af", (FOLDER,), range(1, 4), size=(128, 80))  # stacked-like 80×128
    split = _split_dir(tmp_path, [(FOLDER, 2, "l")])
    msg = _check_error(opts_for(data_path=data, split=split))
    assert "80×128" in msg and "1280×1024" in msg and "stacked" in msg and "train_files.txt" in msg \
        and "line 1 " in msg
    with open(paths[(FOLDER, 2)], "wb") as f:
        f.write(b"not a png")
    msg = _check_error(opts_for(data_path=data, split=split))
    assert "not an image file" in msg and paths[(FOLDER, 2)] in msg


def test_check_names_the_layouts_tried_when_nothing_matches(tmp_path):
    data = str(tmp_path / "data")
    make_scared(data, "endoufm", (FOLDER,), range(1, 5))
    split = _split_dir(tmp_path, [(FOLDER, 2, "l"), (FOLDER, 3, "l")])
    msg = _check_error(opts_for(data_path=data, split=split, layout="af"))
    assert "no target frame of its 2 lines exists" in msg
    for name in ("--layout iid", "--layout endoufm", "--layout endodac"):
        assert name in msg
    assert "left_img/000001.png (exists)" in msg and "found with: --layout iid or --layout endoufm" in msg
    assert "image_02/data/0000000002.png (missing)" in msg


def test_bad_layout_templates_and_options(tmp_path):
    with pytest.raises(DatasetError, match="unknown placeholder"):
        resolve_layout("{folder}/{frmae}.png")
    with pytest.raises(DatasetError, match="no {frame} or {frame0}"):
        resolve_layout("{folder}/x{ext}")
    with pytest.raises(DatasetError, match="neither a preset"):
        resolve_layout("afx")
    data = str(tmp_path / "data")
    make_scared(data, "af", (FOLDER,), range(1, 4))
    split = _split_dir(tmp_path, [(FOLDER, 2, "l")])
    assert "multiples of 16" in _check_error(opts_for(data_path=data, split=split, height=60))
    assert "is not a folder" in _check_error(opts_for(data_path=str(tmp_path / "nope"), split=split))
    assert "test set only" in _check_error(opts_for(data_path=data, split=split, dataset="servct"))


def test_build_dataset_split_values(tmp_path):
    opts = opts_for(data_path=str(tmp_path), eval_split="sequence1")
    path, lines = split_lines(opts, "test")
    assert path.endswith("endovis/test_files_sequence1.txt") and len(lines) == 410
    ds = dataset_from_lines(opts, lines, path, False, frame_ids=[0, 1])
    assert ds.frame_path(lines[0], 1).endswith("dataset5/keyframe4/image_02/data/0000000002.png")
    path, lines = split_lines(opts_for(data_path=str(tmp_path), split="endovis"), "val")
    assert len(lines) == 1705


# ------------------------------------------------------------------------------------------ GT readers


def test_scared_depth_reads_z_of_the_left_view(tmp_path):
    depth = np.linspace(10, 90, 64 * 80, dtype=np.float32).reshape(64, 80)
    depth[3, 4] = np.nan
    depth[5, 6] = 0.0
    path = str(tmp_path / "sp.tiff")
    write_scene_points(path, depth)
    out = read_scene_points_depth(path)
    assert out.dtype == np.float32 and out.shape == (64, 80)
    assert out[3, 4] == 0 and out[5, 6] == 0
    np.testing.assert_array_equal(out[10:], depth[10:])
    write_scene_points(path, depth, stacked=False)  # a left-only TIFF is taken whole
    assert read_scene_points_depth(path).shape == (64, 80)


def test_hamlyn_layouts_crop_intrinsics_and_depth(tmp_path):
    data = str(tmp_path / "hamlyn")
    K = np.array([[380.0, 0, 350.0], [0, 385.0, 140.0], [0, 0, 1]])
    make_hamlyn(data, 1, range(0, 4), size=(64, 80), nested=True, intrinsics=np.array([[40.0, 0, 41], [0, 60, 33],
                                                                                          [0, 0, 1]]))
    make_hamlyn(data, 14, range(0, 4), size=(288, 720), intrinsics=K, intrinsics_place="sequence")
    rows = [("rectified01", 1, "l"), ("rectified14", 2, "l")]
    split = _split_dir(tmp_path, rows, rows_test=rows)
    opts = opts_for(data_path=data, split=split, eval_split=split, dataset="hamlyn", img_ext=".jpg",
                    height=256, width=288)
    ds = build_dataset(opts, "train", is_train=False)
    s0, s1 = ds[0], ds[1]
    np.testing.assert_allclose(_colour_of(s0[("color", -1, 0)]), frame_colour(0), atol=2.5)  # nested folder
    np.testing.assert_allclose(s0[("K", 0)][0, :3].numpy(), np.array([40.0, 0, 41]) / 80 * 288, rtol=1e-5)
    # sequence 14: columns 180:590 kept, cx shifted by 180 and normalised by the 410-pixel crop
    np.testing.assert_allclose(s1[("K", 0)][0, 0].item(), 380.0 / 410 * 288, rtol=1e-5)
    np.testing.assert_allclose(s1[("K", 0)][0, 2].item(), (350.0 - 180) / 410 * 288, rtol=1e-5)
    np.testing.assert_allclose(s1[("K", 0)][1, 2].item(), 140.0 / 288 * 256, rtol=1e-5)
    test = build_dataset(opts, "test", False, frame_ids=[0])
    d0, d1 = test.get_depth(0), test.get_depth(1)
    assert d0.dtype == np.float32 and d0.shape == (64, 80) and d0[0, 0] == 0 and d0[1, 1] == 51
    assert d1.shape == (288, 410) and d1[5, 5] == 52
    none = dataset_from_lines(opts, ds.lines, ds.split_file, False)
    none.crop_mode = "none"
    assert none.crop_columns(ds.lines[1], 720) is None
    ref = dataset_from_lines(opts, ds.lines, ds.split_file, False)
    ref.intrinsics_source = "ref"
    np.testing.assert_allclose(ref[1][("K", 0)][0, 0].item(), 1.45 * 288, rtol=1e-6)


def test_hamlyn_missing_intrinsics_and_jpg_hint(tmp_path):
    data = str(tmp_path / "hamlyn")
    make_hamlyn(data, 5, range(0, 4), intrinsics=None)
    split = _split_dir(tmp_path, [("rectified05", 1, "l")])
    msg = _check_error(opts_for(data_path=data, split=split, dataset="hamlyn", img_ext=".jpg"))
    assert "no intrinsics.txt for Hamlyn sequence rectified05" in msg and "calibration/rectified05/intrinsics.txt" in msg
    msg = _check_error(opts_for(data_path=data, split=split, dataset="hamlyn"))  # default .png
    assert "found with: rectifiedXX/ --img_ext .jpg" in msg


def _servct(root: str) -> None:
    exp = os.path.join(root, "Experiment_1")
    for f in (1, 2):
        write_frame(os.path.join(exp, "Left_rectified", f"{f:03d}.png"), 64, 80, f)
        os.makedirs(os.path.join(exp, "Rectified_calibration"), exist_ok=True)
        with open(os.path.join(exp, "Rectified_calibration", f"{f:03d}.json"), "w") as fh:
            json.dump({"P1": [[60.0, 0, 39.0, 0], [0, 60.0, 31.0, 0], [0, 0, 1, 0]], "P2": [[1] * 4] * 3}, fh)
        gt = os.path.join(exp, "Reference_CT")
        os.makedirs(os.path.join(gt, "DepthL"), exist_ok=True)
        os.makedirs(os.path.join(gt, "OcclusionL"), exist_ok=True)
        cv2.imwrite(os.path.join(gt, "DepthL", f"{f:03d}.png"), np.full((64, 80), 256 * 70 + 128, np.uint16))
        occ = np.zeros((64, 80, 3), np.uint8)
        occ[:10, :10] = (255, 0, 0)  # blue in BGR
        occ[20:30, :10] = (255, 255, 255)  # white: not an occlusion
        cv2.imwrite(os.path.join(gt, "OcclusionL", f"{f:03d}.png"), occ)


def test_servct_depth_occlusion_intrinsics_and_all_lines(tmp_path):
    data = str(tmp_path / "servct")
    _servct(data)
    opts = opts_for(data_path=data, dataset="servct", eval_split="all", height=64, width=96)
    assert "frame_ids must be [0]" in _check_error(opts, "test")
    ds = build_dataset(opts, "test", False, frame_ids=[0])
    assert [(ln.folder, ln.frame) for ln in ds.lines] == [("Experiment_1", 1), ("Experiment_1", 2)]
    depth = ds.get_depth(1)
    assert depth[0, 0] == 0 and depth[25, 5] == 70.5 and depth[40, 40] == 70.5
    np.testing.assert_allclose(ds[0][("K", 0)][0, 2].item(), 39.0 / 80 * 96, rtol=1e-6)
    os.remove(os.path.join(data, "Experiment_1", "Reference_CT", "OcclusionL", "002.png"))
    assert "companion file missing" in _check_error(opts, "test", frame_ids=[0])


def test_endonerf_depth_scaling_and_intrinsics(tmp_path):
    data = str(tmp_path / "endonerf")
    seq = os.path.join(data, "pulling_soft_tissues")
    for f in range(3):
        write_frame(os.path.join(seq, "images", f"frame-{f:06d}.color.png"), 64, 80, f)
        os.makedirs(os.path.join(seq, "depth"), exist_ok=True)
        os.makedirs(os.path.join(seq, "masks"), exist_ok=True)
        d = np.full((64, 80), 20 + f, np.uint8)
        d[0, :] = 40
        cv2.imwrite(os.path.join(seq, "depth", f"frame-{f:06d}.depth.png"), d)
        m = np.zeros((64, 80), np.uint8)
        m[:, :8] = 255
        cv2.imwrite(os.path.join(seq, "masks", f"frame-{f:06d}.mask.png"), m)
    pb = np.zeros((3, 17))
    pb[:, :15] = np.concatenate([np.eye(3), np.zeros((3, 1)), np.array([[64.0], [80.0], [70.0]])], 1).reshape(-1)
    np.save(os.path.join(seq, "poses_bounds.npy"), pb)
    opts = opts_for(data_path=data, dataset="endonerf", eval_split="all", frame_ids=[0])
    ds = build_dataset(opts, "test", False)
    assert len(ds) == 3
    depth = ds.get_depth(2)
    assert depth.max() == pytest.approx(150.0) and depth[5, 5] == pytest.approx(22 * 150 / 40)
    K = ds[0][("K", 0)]
    np.testing.assert_allclose([K[0, 0].item(), K[1, 1].item(), K[0, 2].item()], [70 / 80 * 96, 70 / 64 * 64, 48])
    masked = dataset_from_lines(opts, ds.lines, None, False, check_depth=True)
    masked.mask_tools = True
    assert masked.get_depth(0)[5, 2] == 0 and masked.get_depth(0)[5, 20] > 0


def test_split_lines_read_by_the_dataset_are_the_file_lines(tmp_path):
    split = _split_dir(tmp_path, [(FOLDER, 2, "l"), (FOLDER, 3, "l")])
    path, lines = split_lines(opts_for(split=split), "train")
    assert lines == read_split_file(path)
