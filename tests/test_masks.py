import os

import cv2
import numpy as np
import pytest
import torch

from endoufm.masks import (
    MaskError,
    MaskPerturbation,
    apply_mask_perturbation,
    degrade_label_map,
    dilate_labels,
    draw_mask_perturbation,
    erode_labels,
    find_label_map,
    flatten_masks,
    generate_label_maps,
    load_label_map,
    mask_stem,
    perturb_label_maps,
    save_label_map,
)


def _mask(shape, box, area=None):
    seg = np.zeros(shape, bool)
    y0, y1, x0, x1 = box
    seg[y0:y1, x0:x1] = True
    return {"segmentation": seg, "area": int(seg.sum()) if area is None else area}


def test_flatten_smaller_masks_win_and_zero_is_uncovered():
    shape = (20, 30)
    big = _mask(shape, (0, 20, 0, 20))  # 400 px
    small = _mask(shape, (5, 10, 5, 10))  # 25 px, inside big
    mid = _mask(shape, (0, 10, 15, 30))  # 150 px, overlaps big on columns 15..19
    labels = flatten_masks([small, big, mid])
    assert labels.dtype == np.int32 and labels.shape == shape
    assert labels[7, 7] == 3  # smallest wins; labels ordered by area: big 1, mid 2, small 3
    assert labels[2, 17] == 2 and labels[15, 17] == 1 and labels[0, 0] == 1
    assert labels[15, 25] == 0  # no mask covers it
    assert set(np.unique(labels)) == {0, 1, 2, 3}


def test_flatten_drops_fully_hidden_masks_and_keeps_labels_consecutive():
    shape = (10, 10)
    hidden = _mask(shape, (0, 5, 0, 5))  # 25 px, covered by the two smaller ones
    a = _mask(shape, (0, 5, 0, 3))  # 15 px
    b = _mask(shape, (0, 5, 3, 5))  # 10 px
    labels = flatten_masks([hidden, a, b])
    assert set(np.unique(labels)) == {0, 1, 2} and labels[0, 0] == 1 and labels[0, 4] == 2


def test_flatten_empty_and_bad_input():
    assert flatten_masks([], shape=(4, 5)).shape == (4, 5)
    with pytest.raises(MaskError, match="no masks and no shape"):
        flatten_masks([])
    with pytest.raises(MaskError, match="shape"):
        flatten_masks([_mask((4, 4), (0, 2, 0, 2)), _mask((5, 4), (0, 2, 0, 2))])
    with pytest.raises(MaskError, match="segmentation"):
        flatten_masks([{"area": 3}])


def test_flatten_accepts_sam_uncompressed_rle():
    from segment_anything.utils.amg import mask_to_rle_pytorch

    m = _mask((12, 9), (2, 8, 1, 5))
    rle = mask_to_rle_pytorch(torch.from_numpy(m["segmentation"])[None])[0]
    np.testing.assert_array_equal(flatten_masks([{"segmentation": rle, "area": m["area"]}]),
                                  flatten_masks([m]))


def test_more_than_255_labels_round_trip_losslessly(tmp_path):
    shape = (40, 40)
    masks = [_mask(shape, (i // 20 * 2, i // 20 * 2 + 2, i % 20 * 2, i % 20 * 2 + 2), area=1000 - i)
             for i in range(400)]
    labels = flatten_masks(masks)
    assert labels.max() == 400
    path = save_label_map(str(tmp_path / "a" / "frame"), labels)
    assert path.endswith(".png") and cv2.imread(path, cv2.IMREAD_UNCHANGED).dtype == np.uint16
    np.testing.assert_array_equal(load_label_map(path), labels)
    big = np.arange(300 * 300, dtype=np.int64).reshape(300, 300)  # > 65535 labels -> .npy
    path = save_label_map(str(tmp_path / "a" / "frame"), big)
    assert path.endswith(".npy") and not os.path.exists(str(tmp_path / "a" / "frame.png"))
    np.testing.assert_array_equal(load_label_map(path), big)
    assert find_label_map(str(tmp_path / "a" / "frame")) == path
    assert not [n for n in os.listdir(tmp_path / "a") if "tmp" in n]


def test_load_rejects_rgb_visualisations(tmp_path):
    path = str(tmp_path / "vis.png")
    cv2.imwrite(path, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(MaskError, match="single-channel integer"):
        load_label_map(path)


def test_mask_stem_mirrors_the_frame_path(tmp_path):
    stem = mask_stem("/m", "/data", "/data/dataset1/keyframe1/image_02/data/0000000002.png")
    assert stem == "/m/dataset1/keyframe1/image_02/data/0000000002"
    with pytest.raises(MaskError, match="not under --data_path"):
        mask_stem("/m", "/data", "/elsewhere/x.png")


def test_degrade_is_seeded_and_changes_regions():
    labels = np.zeros((64, 64), np.int32)
    labels[8:40, 8:40] = 1
    labels[20:30, 20:30] = 2
    labels[45:60, 5:60] = 3
    a = degrade_label_map(labels, np.random.default_rng(1))
    b = degrade_label_map(labels, np.random.default_rng(1))
    c = degrade_label_map(labels, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, labels)
    assert set(np.unique(a)) <= {0, 1, 2, 3}
    assert 0.5 < (a == labels).mean() < 1.0  # degraded, not destroyed
    plain = degrade_label_map(labels, np.random.default_rng(1), morph_prob=0.0, block_fraction=0.0)
    np.testing.assert_array_equal(plain, labels)


class FakeGenerator:
    """Stands in for SamAutomaticMaskGenerator: two masks per image; counts its calls."""

    def __init__(self):
        self.calls = 0

    def generate(self, image):
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        self.calls += 1
        h, w = image.shape[:2]
        return [_mask((h, w), (0, h // 2, 0, w)), _mask((h, w), (0, h, 0, w // 3))]


def _frames(tmp_path, n=3):
    data = tmp_path / "data"
    paths = []
    for i in range(n):
        p = data / "seq" / f"{i:03d}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.full((16, 24, 3), 40 * i, np.uint8))
        paths.append(str(p))
    return str(data), paths


def test_generation_loop_writes_resumes_and_degrades(tmp_path):
    data, frames = _frames(tmp_path)
    mask_dir = str(tmp_path / "masks")
    gen = FakeGenerator()
    counts = generate_label_maps(frames + frames[:1], data, mask_dir, gen, progress=False)
    assert counts == {"written": 3, "skipped": 0, "redone": 0, "max_label": 2} and gen.calls == 3
    labels = load_label_map(os.path.join(mask_dir, "seq", "001.png"))
    assert labels.shape == (16, 24) and labels[0, 0] == 2 and labels[0, 20] == 1 and labels[12, 20] == 0
    os.remove(os.path.join(mask_dir, "seq", "002.png"))
    counts = generate_label_maps(frames, data, mask_dir, gen, progress=False)  # resumes
    assert counts["written"] == 1 and counts["skipped"] == 2 and gen.calls == 4
    resized = generate_label_maps(frames[:1], data, str(tmp_path / "small"), gen, size=(8, 12), progress=False)
    assert resized["written"] == 1 and load_label_map(str(tmp_path / "small" / "seq" / "000.png")).shape == (8, 12)
    # degrade from the finished maps, twice with one seed: identical; no SAM call
    runs = []
    for name in ("d1", "d2"):
        generate_label_maps(frames, data, str(tmp_path / name), None, degrade={"block_size": 4}, seed=7,
                            source_mask_dir=mask_dir, progress=False)
        runs.append(load_label_map(str(tmp_path / name / "seq" / "001.png")))
    assert gen.calls == 5
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], labels)
    with pytest.raises(MaskError, match="needs a SAM generator"):
        generate_label_maps(frames, data, mask_dir, None, progress=False)


def test_build_sam_generator_loads_strictly(tmp_path):
    from segment_anything import SamAutomaticMaskGenerator

    from endoufm.masks import build_sam_generator
    from endoufm.networks.pretrained.common import CheckpointKeyError

    bad = str(tmp_path / "bad.pth")
    torch.save({"image_encoder.nope": torch.zeros(1)}, bad)
    with pytest.raises(CheckpointKeyError, match="missing keys"):
        build_sam_generator(bad)
    assert isinstance(build_sam_generator(None, points_per_side=4), SamAutomaticMaskGenerator)


def test_slic_stand_in_generator_gives_sam_style_masks_that_flatten():
    import numpy as np

    from endoufm.masks import SLICMaskGenerator, flatten_masks

    rng = np.random.default_rng(0)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, 32:] = 200
    rgb = np.clip(rgb.astype(int) + rng.integers(0, 10, rgb.shape), 0, 255).astype(np.uint8)
    masks = SLICMaskGenerator(n_segments=8).generate(rgb)
    assert len(masks) >= 2 and all(m["segmentation"].shape == (48, 64) for m in masks)
    labels = flatten_masks(masks)
    assert labels.min() >= 1  # superpixels cover every pixel: no label 0
    # no region crosses the strong vertical edge
    assert not set(np.unique(labels[:, :30])) & set(np.unique(labels[:, 34:]))


# ------------------------------------------------------------------ online perturbation (Table XIII, issue #12)


def _window_loop(ids: np.ndarray, k: int, reduce) -> np.ndarray:
    """Per pixel, ``reduce`` over the k×k window centred on it, clipped at the border (stride 1, pad k//2)."""
    b, h, w = ids.shape
    r = k // 2
    out = np.empty_like(ids)
    for n in range(b):
        for y in range(h):
            for x in range(w):
                out[n, y, x] = reduce(ids[n, max(0, y - r):y + r + 1, max(0, x - r):x + r + 1])
    return out


@pytest.mark.parametrize("k", [3, 5, 15])
def test_dilate_is_the_window_max_and_erode_the_window_min_of_the_ids(k):
    ids = torch.randint(0, 50, (2, 9, 11))
    d, e = dilate_labels(ids, k), erode_labels(ids, k)
    assert d.dtype == torch.int64 and d.shape == ids.shape
    np.testing.assert_array_equal(d.numpy(), _window_loop(ids.numpy(), k, np.max))
    np.testing.assert_array_equal(e.numpy(), _window_loop(ids.numpy(), k, np.min))


def test_perturbation_draws_follow_the_authors_distribution():
    H, W = 64, 80
    g = torch.Generator().manual_seed(0)
    draws = [draw_mask_perturbation(H, W, g) for _ in range(2000)]
    kernels = [d.kernel for d in draws if d.kernel is not None]
    # p 0.8: k ~ 3..14, +1 if even -> every odd size 3..15 and nothing else
    assert set(kernels) == {3, 5, 7, 9, 11, 13, 15}
    assert len(kernels) / len(draws) == pytest.approx(0.8, abs=0.03)
    assert np.mean([d.dilate for d in draws if d.kernel is not None]) == pytest.approx(0.5, abs=0.04)
    with_blocks = [d for d in draws if d.blocks]
    assert len(with_blocks) / len(draws) == pytest.approx(0.5, abs=0.04)
    assert {len(d.blocks) for d in with_blocks} == {1, 2, 3}
    blocks = [b for d in with_blocks for b in d.blocks]
    assert {h for _, _, h, _, _ in blocks} == set(range(10, 30))
    assert {w for _, _, _, w, _ in blocks} == set(range(10, 30))
    assert {o for *_, o in blocks} == {1, 2, 3, 4}
    for top, left, h, w, _ in blocks:  # top-left in 0..H-h-1, 0..W-w-1
        assert 0 <= top <= H - h - 1 and 0 <= left <= W - w - 1
    assert min(t for t, *_ in blocks) == 0 and max(t + h for t, _, h, _, _ in blocks) == H - 1


def test_perturbation_applies_one_op_to_the_whole_batch_with_new_ids():
    labels = torch.randint(0, 7, (3, 40, 50))
    labels[1] += 20  # image 1 holds the batch's largest id, 26
    before = labels.clone()
    op = MaskPerturbation(kernel=5, dilate=False, blocks=((2, 3, 10, 12, 2), (20, 30, 11, 15, 4)))
    out = apply_mask_perturbation(labels, op)
    assert torch.equal(labels, before)  # the input is not modified
    eroded = erode_labels(labels, 5)
    top = int(eroded.max())
    assert torch.equal(out[:, 2:12, 3:15], torch.full((3, 10, 12), top + 2))  # new id: batch max + offset
    assert torch.equal(out[:, 20:31, 30:45], torch.full((3, 11, 15), top + 2 + 4))  # > every id before it
    keep = torch.ones(40, 50, dtype=torch.bool)
    keep[2:12, 3:15] = False
    keep[20:31, 30:45] = False
    assert torch.equal(out[:, keep], eroded[:, keep])
    # nothing drawn: unchanged; and a seeded generator repeats its draw
    assert torch.equal(apply_mask_perturbation(labels, MaskPerturbation(None, False, ())), labels)
    a = perturb_label_maps(labels, torch.Generator().manual_seed(5))
    b = perturb_label_maps(labels, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    with pytest.raises(MaskError, match="B×H×W"):
        perturb_label_maps(labels[0])
