"""Datasets: SCARED (any layout), Hamlyn, SERV-CT, EndoNeRF; split parsing; ``build_dataset``.

``build_dataset(opts, split, is_train)`` is the one entry point of the trainer and the evaluation scripts;
it runs the start-up check (``dataset.check()``) unless ``check=False``.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Dict, Optional, Sequence, Type

import numpy as np
from tqdm import tqdm

from ..io.npz_stream import NpzStreamWriter
from .base import MonoDataset
from .endonerf import EndoNeRFDataset
from .hamlyn import HamlynDataset
from .scared import SCAREDDataset
from .servct import SERVCTDataset
from .splits import (
    DatasetError,
    SplitLine,
    read_split_file,
    split_file_path,
)

__all__ = [
    "DATASETS",
    "TEST_ONLY",
    "DatasetError",
    "MonoDataset",
    "SCAREDDataset",
    "HamlynDataset",
    "SERVCTDataset",
    "EndoNeRFDataset",
    "SplitLine",
    "build_dataset",
    "dataset_from_lines",
    "split_lines",
    "export_gt_depths",
]

DATASETS: Dict[str, Type[MonoDataset]] = {
    "scared": SCAREDDataset,
    "hamlyn": HamlynDataset,
    "servct": SERVCTDataset,
    "endonerf": EndoNeRFDataset,
}
TEST_ONLY = ("servct", "endonerf")


def split_lines(opts: argparse.Namespace, split: str):
    """``(split_file or None, lines)`` of ``split`` ∈ {train, val, test} from ``opts.split`` /
    ``opts.eval_split``."""
    if split not in ("train", "val", "test"):
        raise DatasetError(f"split must be 'train', 'val' or 'test', got {split!r}")
    dataset = getattr(opts, "dataset", "scared")
    if dataset not in DATASETS:
        raise DatasetError(f"--dataset must be one of {sorted(DATASETS)}, got {dataset!r}")
    if dataset in TEST_ONLY and split != "test":
        raise DatasetError(f"--dataset {dataset} is a test set only; it has no {split} split")
    value = opts.eval_split if split == "test" else opts.split
    path = split_file_path(value, split)
    if path is None:
        lines = DATASETS[dataset].list_all_lines(opts.data_path)
        if dataset == "servct" and getattr(opts, "servct_view", "left") == "right":  # the authors' view
            lines = [dataclasses.replace(line, side="r") for line in lines]
        return None, lines
    return path, read_split_file(path)


def dataset_from_lines(opts: argparse.Namespace, lines: Sequence[SplitLine], split_file: Optional[str],
                       is_train: bool, frame_ids: Optional[Sequence[int]] = None, use_masks: bool = False,
                       check_depth: bool = False) -> MonoDataset:
    """The dataset class of ``opts.dataset`` on given lines (options: data_path, layout, img_ext, height,
    width, frame_ids, mask_dir; Hamlyn/EndoNeRF extras read with ``getattr`` defaults)."""
    dataset = getattr(opts, "dataset", "scared")
    cls = DATASETS[dataset]
    kwargs: Dict[str, Any] = {}
    if dataset == "scared":
        kwargs["layout"] = getattr(opts, "layout", "af")
    elif dataset == "hamlyn":
        kwargs["crop"] = opts.hamlyn_crop
        kwargs["intrinsics"] = opts.hamlyn_intrinsics
    elif dataset == "endonerf":
        kwargs["depth_scaling"] = opts.endonerf_depth_scaling
        kwargs["mask_tools"] = opts.endonerf_mask_tools
    ds = cls(opts.data_path, lines, split_file, opts.height, opts.width,
             list(frame_ids) if frame_ids is not None else list(opts.frame_ids), is_train,
             img_ext=getattr(opts, "img_ext", ".png"), use_masks=use_masks,
             mask_dir=getattr(opts, "mask_dir", None), check_depth=check_depth, **kwargs)
    ds.flip_cx = bool(getattr(opts, "flip_cx", True))
    return ds


def build_dataset(opts: argparse.Namespace, split: str, is_train: bool, check: bool = True,
                  frame_ids: Optional[Sequence[int]] = None,
                  check_depth: Optional[bool] = None) -> MonoDataset:
    """The dataset of ``split`` ∈ {train, val, test}, checked at start-up.

    train/val lines come from ``opts.split``, test lines from ``opts.eval_split`` (see
    ``endoufm.datasets.splits``). Label maps are loaded iff ``opts.lambda_mes > 0`` and ``split`` is train or
    val. ``frame_ids`` overrides ``opts.frame_ids`` (evaluation: ``[0]`` for depth, ``[0, 1]`` for pose).
    ``check_depth`` (default: the test split) makes the check require depth GT; pose evaluation passes False.
    """
    path, lines = split_lines(opts, split)
    use_masks = split in ("train", "val") and float(getattr(opts, "lambda_mes", 0.0) or 0.0) > 0
    if check_depth is None:
        check_depth = split == "test"
    ds = dataset_from_lines(opts, lines, path, is_train, frame_ids=frame_ids, use_masks=use_masks,
                            check_depth=check_depth)
    if check:
        ds.check()
    return ds


def export_gt_depths(dataset: MonoDataset, out_path: str, progress: bool = True) -> str:
    """Stream every line's depth GT (``dataset.get_depth``) into ``out_path`` (key ``data``,
    ``N×h×w`` float32 mm, uncompressed, one frame in memory at a time); returns the path.

    All maps must share one size (``DatasetError`` naming the first line that differs otherwise).
    """
    first = dataset.get_depth(0)
    with NpzStreamWriter(out_path, "data", first.shape, np.float32, num_frames=len(dataset)) as writer:
        writer.write(first)
        for i in tqdm(range(1, len(dataset)), desc="depth GT", unit="frame", disable=not progress):
            depth = dataset.get_depth(i)
            if depth.shape != first.shape:
                line = dataset.lines[i]
                raise DatasetError(f"{line.where()} ('{line.text()}'): depth GT is {depth.shape}, the first "
                                   f"line's is {first.shape}; one .npz needs one size (evaluate from the "
                                   f"dataset's get_depth instead)")
            writer.write(depth)
    return out_path
