"""SAM automatic masks → one lossless integer label map per frame; degradation for the robustness study
(online per batch during training: ``perturb_label_maps``, ``--mask_perturbation online``, as the authors;
offline per file: ``degrade_label_map``, ``generate_masks.py --degrade``, a separate variant).

Label-map rule (``flatten_masks``)
----------------------------------
SAM's automatic generator returns overlapping binary masks. They are painted in order of decreasing area
(ties: the generator's order), so where masks overlap the **smaller mask wins** (it is painted last).
Labels are then renumbered ``1..K`` in the same order (1 = the largest mask that still has visible pixels;
masks left with no visible pixel get no label). **Label 0 = pixels no mask covers.** There is no limit
of 255 labels.

Files
-----
One map per frame under ``--mask_dir`` (default ``<data_path>/sam_masks``), at the frame's path relative
to ``--data_path`` with the image extension replaced: ``.png`` (16-bit single channel, lossless) when the
largest label is ≤ 65535, else ``.npy`` (int32). Written atomically (temporary file + rename), so an
interrupted run leaves no half-written map and a re-run skips finished frames.
"""

from __future__ import annotations

import os
import zlib
from typing import (
    Any,
    Callable,
    Dict,
    Iterable,
    List,
    Mapping,
    NamedTuple,
    Optional,
    Sequence,
    Tuple,
)

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .errors import EndoUFMError
from .io.atomic import atomic_write
from .io.image_headers import HeaderProblem, label_map_header
from .io.images import read_rgb_uint8, resize_image
from .networks.pretrained.common import load_checkpoint_file, load_strict

__all__ = [
    "MaskError",
    "flatten_masks",
    "mask_stem",
    "find_label_map",
    "save_label_map",
    "load_label_map",
    "degrade_label_map",
    "MASK_PERTURBATIONS",
    "MaskPerturbation",
    "draw_mask_perturbation",
    "apply_mask_perturbation",
    "perturb_label_maps",
    "dilate_labels",
    "erode_labels",
    "generate_label_maps",
    "build_sam_generator",
    "LABEL_MAP_EXTS",
    "frames_of_lines",
]

LABEL_MAP_EXTS = (".png", ".npy")
_PNG_MAX_LABEL = 65535


class MaskError(EndoUFMError, ValueError):
    """A label map or a SAM mask list is not what EndoUFM expects."""


# --------------------------------------------------------------------------------------------------
# flattening
# --------------------------------------------------------------------------------------------------


def _segmentation(mask: Mapping[str, Any], index: int) -> np.ndarray:
    seg = mask.get("segmentation") if isinstance(mask, Mapping) else None
    if seg is None:
        raise MaskError(f"mask {index}: expected a SAM mask dict with a 'segmentation' entry")
    if isinstance(seg, Mapping):  # SAM output_mode="uncompressed_rle"
        counts = seg.get("counts")
        if isinstance(counts, (str, bytes)):
            raise MaskError(f"mask {index}: compressed COCO RLE is not supported; run the generator with "
                            f"output_mode='binary_mask' or 'uncompressed_rle'")
        from segment_anything.utils.amg import rle_to_mask  # optional package (.[sam])

        return rle_to_mask(dict(seg)).astype(bool)
    seg = np.asarray(seg)
    if seg.ndim != 2:
        raise MaskError(f"mask {index}: segmentation must be a 2-D array, got shape {seg.shape}")
    return seg.astype(bool)


def flatten_masks(masks: Sequence[Mapping[str, Any]], shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Overlapping SAM masks → ``H×W`` int32 label map (larger masks first, smaller ones win; 0 = none).

    ``masks``: SAM automatic-generator output (dicts with ``segmentation`` bool ``H×W`` or uncompressed RLE,
    optional ``area``). ``shape`` is needed only when ``masks`` is empty.
    """
    segs = [_segmentation(m, i) for i, m in enumerate(masks)]
    if not segs:
        if shape is None:
            raise MaskError("flatten_masks: no masks and no shape given")
        return np.zeros(shape, np.int32)
    h, w = segs[0].shape
    for i, s in enumerate(segs):
        if s.shape != (h, w):
            raise MaskError(f"mask {i}: shape {s.shape} differs from mask 0's {(h, w)}")
    if shape is not None and tuple(shape) != (h, w):
        raise MaskError(f"flatten_masks: masks are {(h, w)}, expected {tuple(shape)}")
    areas = np.array([float(m.get("area", s.sum())) if isinstance(m, Mapping) else float(s.sum())
                      for m, s in zip(masks, segs)])
    order = np.argsort(-areas, kind="stable")
    labels = np.zeros((h, w), np.int64)
    for rank, idx in enumerate(order, start=1):
        labels[segs[idx]] = rank
    present = np.unique(labels)
    present = present[present > 0]
    lut = np.zeros(len(segs) + 1, np.int64)
    lut[present] = np.arange(1, len(present) + 1)
    return lut[labels].astype(np.int32)


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------


def mask_stem(mask_dir: str, data_path: str, frame_path: str) -> str:
    """Label-map path without extension for ``frame_path``: its path relative to ``data_path`` under
    ``mask_dir``."""
    rel = os.path.relpath(os.path.abspath(frame_path), os.path.abspath(data_path))
    if rel.startswith(".."):
        raise MaskError(f"frame {frame_path} is not under --data_path {data_path}; cannot place its mask "
                        f"under --mask_dir")
    return os.path.join(mask_dir, os.path.splitext(rel)[0])


def find_label_map(stem: str) -> Optional[str]:
    """The existing label-map file for ``stem`` (``.png`` or ``.npy``), or ``None``."""
    for ext in LABEL_MAP_EXTS:
        if os.path.isfile(stem + ext):
            return stem + ext
    return None


def save_label_map(stem: str, labels: np.ndarray) -> str:
    """Write ``labels`` (``H×W`` non-negative integers) losslessly and atomically; returns the path.

    16-bit PNG if the largest label ≤ 65535, else ``.npy`` int32. A stale file of the other format is removed.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise MaskError(f"label map must be a 2-D integer array, got {labels.dtype} {labels.shape}")
    if labels.size and labels.min() < 0:
        raise MaskError("label map holds negative labels")
    os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
    max_label = int(labels.max()) if labels.size else 0
    path = stem + (".png" if max_label <= _PNG_MAX_LABEL else ".npy")
    with atomic_write(path) as tmp:
        if path.endswith(".npy"):
            np.save(tmp, labels.astype(np.int32))
        elif not cv2.imwrite(tmp, labels.astype(np.uint16)):
            raise MaskError(f"could not write {path}")
    for ext in LABEL_MAP_EXTS:
        other = stem + ext
        if other != path and os.path.exists(other):
            os.remove(other)
    return path


def load_label_map(path: str) -> np.ndarray:
    """Read a label map written by ``save_label_map`` (or an 8-bit PNG map) → ``H×W`` int64."""
    if path.endswith(".npy"):
        try:
            labels = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise MaskError(f"{path}: unreadable label map ({exc})") from None
    else:
        labels = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if labels is None:
            raise MaskError(f"{path}: unreadable label map")
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise MaskError(f"{path}: a label map must be a single-channel integer image, got {labels.dtype} "
                        f"with shape {labels.shape} (an RGB visualisation instead of a label map?)")
    return labels.astype(np.int64)


# --------------------------------------------------------------------------------------------------
# degradation (paper's robustness study)
# --------------------------------------------------------------------------------------------------


def degrade_label_map(labels: np.ndarray, rng: np.random.Generator, morph_prob: float = 1.0,
                      max_radius: int = 5, block_fraction: float = 0.05, block_size: int = 16) -> np.ndarray:
    """Degrade a label map: random dilation/erosion of every region, then block noise. ``H×W`` → int32.

    - each region (label > 0) is, with probability ``morph_prob``, dilated or eroded (50/50) with an
      elliptical kernel of random radius 1..``max_radius`` px; regions are repainted largest first so the
      overlap rule of ``flatten_masks`` still holds; eroded-away pixels become 0;
    - then ``round(block_fraction·H·W / block_size²)`` square blocks of side ``block_size`` at random
      positions are filled with a random label drawn from those present (0 included).
    Deterministic for a given ``rng`` state.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise MaskError(f"label map must be 2-D, got shape {labels.shape}")
    h, w = labels.shape
    out = np.zeros((h, w), np.int32)
    ids, counts = np.unique(labels, return_counts=True)
    keep = ids > 0
    ids, counts = ids[keep], counts[keep]
    for label in ids[np.argsort(-counts, kind="stable")]:
        region = labels == label
        ys, xs = np.nonzero(region)
        morph = rng.random() < morph_prob
        radius = int(rng.integers(1, max(1, max_radius) + 1))
        dilate = rng.random() < 0.5
        if not morph:
            out[region] = label
            continue
        y0, y1 = max(0, ys.min() - radius), min(h, ys.max() + radius + 1)
        x0, x1 = max(0, xs.min() - radius), min(w, xs.max() + radius + 1)
        crop = region[y0:y1, x0:x1].astype(np.uint8)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        if dilate:
            changed = cv2.dilate(crop, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        else:
            changed = cv2.erode(crop, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        view = out[y0:y1, x0:x1]
        view[changed.astype(bool)] = label
    present = np.unique(labels)
    n_blocks = int(round(block_fraction * h * w / float(block_size * block_size)))
    for _ in range(n_blocks):
        by = int(rng.integers(0, max(1, h - block_size + 1)))
        bx = int(rng.integers(0, max(1, w - block_size + 1)))
        out[by:by + block_size, bx:bx + block_size] = int(present[rng.integers(0, len(present))])
    return out


# --------------------------------------------------------------------------------------------------
# online perturbation (Table XIII as the authors run it: per batch, during training)
# --------------------------------------------------------------------------------------------------

MASK_PERTURBATIONS = ("none", "online")


def dilate_labels(ids: torch.Tensor, kernel: int) -> torch.Tensor:
    """Max-pool of the label ids (``k×k``, stride 1, padding ``k//2``): ``B×H×W`` int64 → ``B×H×W`` int64."""

    return F.max_pool2d(ids[:, None].double(), kernel, stride=1, padding=kernel // 2)[:, 0].to(ids.dtype)


def erode_labels(ids: torch.Tensor, kernel: int) -> torch.Tensor:
    """``−max-pool(−ids)`` (a min-pool of the label ids), same window as ``dilate_labels``."""

    return (-F.max_pool2d(-ids[:, None].double(), kernel, stride=1, padding=kernel // 2))[:, 0].to(ids.dtype)


class MaskPerturbation(NamedTuple):
    """One draw of the online perturbation, applied alike to every label map of a batch.

    ``kernel``: odd window 3..15 of the dilation/erosion, or None (no morphology); ``dilate``: True = dilate,
    False = erode; ``blocks``: ``(top, left, height, width, id_offset)`` per noise block, id_offset 1..4.
    """

    kernel: Optional[int]
    dilate: bool
    blocks: Tuple[Tuple[int, int, int, int, int], ...]


def _randint(low: int, high: int, generator: Any) -> int:
    """An integer in ``low .. high-1`` (``random.randint(low, high-1)``; torch RNG)."""

    return int(torch.randint(low, high, (1,), generator=generator))


def _rand(generator: Any) -> float:

    return float(torch.rand((), generator=generator))


def draw_mask_perturbation(height: int, width: int, generator: Any = None) -> MaskPerturbation:
    """Draw one perturbation for ``height×width`` label maps (torch RNG: ``generator`` or the global one).

    With probability 0.8: k ~ 3..14, k + 1 if even (so 3..15), dilation or erosion with probability 0.5 each.
    Then with probability 0.5: 1-3 blocks, each of height and width 10..29 at top-left row 0..H−h−1, column
    0..W−w−1 (no block where the map is smaller than 11 px), filled with a new id ``max + (1..4)``.
    """
    kernel, dilate = None, False
    if _rand(generator) < 0.8:
        kernel = _randint(3, 15, generator)
        kernel += 1 - kernel % 2
        dilate = _rand(generator) < 0.5
    blocks = []
    if _rand(generator) < 0.5:
        for _ in range(_randint(1, 4, generator)):
            h, w = _randint(10, 30, generator), _randint(10, 30, generator)
            if h >= height or w >= width:
                continue
            top, left = _randint(0, height - h, generator), _randint(0, width - w, generator)
            blocks.append((top, left, h, w, _randint(1, 5, generator)))
    return MaskPerturbation(kernel, dilate, tuple(blocks))


def apply_mask_perturbation(labels: torch.Tensor, op: MaskPerturbation) -> torch.Tensor:
    """``labels`` ``B×H×W`` int64 → perturbed copy: dilate/erode every map with ``op.kernel``, then paint each
    block into every map with id ``max(labels of the whole batch so far) + id_offset`` (a new region)."""

    with torch.no_grad():
        out = labels
        if op.kernel is not None:
            out = dilate_labels(out, op.kernel) if op.dilate else erode_labels(out, op.kernel)
        out = out.clone() if out is labels else out
        for top, left, h, w, offset in op.blocks:
            out[:, top:top + h, left:left + w] = int(out.max()) + offset
    return out


def perturb_label_maps(labels: torch.Tensor, generator: Any = None) -> torch.Tensor:
    """One online perturbation of a batch of label maps (``B×H×W`` int64), the same draw for the whole batch;
    the authors' degraded-mask study (Table XIII). Returns a new tensor; ``labels`` is unchanged."""
    if labels.dim() != 3:
        raise MaskError(f"perturb_label_maps: expected B×H×W label maps, got shape {tuple(labels.shape)}")
    return apply_mask_perturbation(labels, draw_mask_perturbation(labels.shape[1], labels.shape[2], generator))


# --------------------------------------------------------------------------------------------------
# generation loop
# --------------------------------------------------------------------------------------------------


def _read_rgb(path: str, size: Optional[Tuple[int, int]]) -> np.ndarray:
    image = read_rgb_uint8(path)
    if image is None:
        raise MaskError(f"unreadable frame: {path}")
    if size is not None:
        image = resize_image(image, size[1], size[0], mode="area")
    return image


class SLICMaskGenerator:
    """A stand-in for SAM's automatic generator when no SAM/MedSAM checkpoint is at hand: scikit-image SLIC
    superpixels, returned as SAM-style mask dicts (``segmentation``, ``area``) so the same flattening and
    storage apply. Used by the demo and the tests on synthetic data; not what the paper used.
    """

    def __init__(self, n_segments: int = 64, compactness: float = 10.0, seed: int = 0):
        self.n_segments, self.compactness, self.seed = int(n_segments), float(compactness), int(seed)

    def generate(self, rgb: np.ndarray) -> List[Dict[str, Any]]:
        from skimage.segmentation import slic  # heavy import (~0.5 s): only the SLIC stand-in needs it

        segments = slic(rgb, n_segments=self.n_segments, compactness=self.compactness, start_label=1,
                        channel_axis=-1)
        out = []
        for label in np.unique(segments):
            seg = segments == label
            out.append({"segmentation": seg, "area": int(seg.sum())})
        return out


def generate_label_maps(frames: Sequence[str], data_path: str, mask_dir: str, generator: Any = None, *,
                        size: Optional[Tuple[int, int]] = None, degrade: Optional[Mapping[str, Any]] = None,
                        seed: int = 0, source_mask_dir: Optional[str] = None, overwrite: bool = False,
                        progress: bool = True,
                        on_frame: Optional[Callable[[str, str], None]] = None) -> Dict[str, int]:
    """Write one label map per frame of ``frames`` under ``mask_dir``; returns counts.

    ``generator``: an object with ``generate(rgb uint8 H×W×3) -> list of SAM mask dicts``
    (``SamAutomaticMaskGenerator``). ``size`` = (H, W) to run it on resized frames (maps are stored at the
    size they were made at; the loader resizes them with nearest neighbour). ``degrade``: keyword arguments
    of ``degrade_label_map`` (``{}`` for its defaults) or ``None``; each frame's random stream is seeded
    from ``seed`` and the frame's relative path (so a resumed run gives the same maps).
    ``source_mask_dir``: read existing maps from there instead of running the generator (degrade a finished
    set). Frames whose map exists and is a readable, complete label map (header check, no full decode) are
    skipped unless ``overwrite``; a broken one (empty, truncated, not a label map) is made again (``redone``).
    """
    if generator is None and source_mask_dir is None:
        raise MaskError("generate_label_maps needs a SAM generator or a source_mask_dir")
    counts = {"written": 0, "skipped": 0, "redone": 0, "max_label": 0}
    unique = list(dict.fromkeys(os.path.abspath(f) for f in frames))
    for frame in tqdm(unique, desc="label maps", unit="frame", disable=not progress):
        stem = mask_stem(mask_dir, data_path, frame)
        existing = None if overwrite else find_label_map(stem)
        if existing is not None:
            try:  # an existing map counts only if it is a readable, complete label map
                label_map_header(existing)
                counts["skipped"] += 1
                continue
            except HeaderProblem as exc:
                counts["redone"] += 1
                if progress:
                    tqdm.write(f"redoing broken label map {existing}: {exc}")
        if source_mask_dir is not None:
            source = find_label_map(mask_stem(source_mask_dir, data_path, frame))
            if source is None:
                raise MaskError(f"no label map for {frame} under --source_mask_dir {source_mask_dir}")
            labels = load_label_map(source)
        else:
            rgb = _read_rgb(frame, size)
            labels = flatten_masks(generator.generate(rgb), shape=rgb.shape[:2])
        if degrade is not None:
            key = os.path.relpath(stem, mask_dir).replace(os.sep, "/")
            rng = np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8"))])
            labels = degrade_label_map(labels, rng, **dict(degrade))
        path = save_label_map(stem, labels)
        counts["written"] += 1
        counts["max_label"] = max(counts["max_label"], int(labels.max()) if labels.size else 0)
        if on_frame is not None:
            on_frame(frame, path)
    return counts


SAM_INSTALL_HINT = 'segment-anything is not installed; SAM mask generation needs it: pip install -e ".[sam]"'


def require_segment_anything() -> None:
    """Raise ``MaskError`` (one line, with the install command) when ``segment_anything`` cannot be imported."""
    try:
        import segment_anything  # noqa: F401  (optional package: is it installed?)
    except ImportError as exc:
        raise MaskError(SAM_INSTALL_HINT) from exc


def build_sam_generator(checkpoint: Optional[str], model_type: str = "vit_b", device: str = "cpu",
                        **generator_kwargs: Any):
    """``SamAutomaticMaskGenerator`` on a SAM / MedSAM checkpoint, loaded strictly (all keys must fit).

    ``checkpoint=None`` builds random weights (only useful for testing the pipeline).
    """
    require_segment_anything()
    from segment_anything import SamAutomaticMaskGenerator, sam_model_registry  # optional package (.[sam])

    if model_type not in sam_model_registry:
        raise MaskError(f"--model_type must be one of {sorted(sam_model_registry)}, got {model_type!r}")
    sam = sam_model_registry[model_type](checkpoint=None)
    if checkpoint is not None:
        load_strict(sam, load_checkpoint_file(checkpoint), source=checkpoint)
    sam.to(torch.device(device)).eval()
    return SamAutomaticMaskGenerator(sam, **generator_kwargs)


def frames_of_lines(frame_path: Callable[[Any, int], str], lines: Iterable[Any],
                    frame_ids: Sequence[int]) -> List[str]:
    """Every frame path the lines touch with ``frame_ids`` (order kept, duplicates removed)."""
    seen: Dict[str, None] = {}
    for line in lines:
        for f in frame_ids:
            seen.setdefault(frame_path(line, f), None)
    return list(seen)
