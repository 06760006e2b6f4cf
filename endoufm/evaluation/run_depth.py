"""``evaluate_depth.py``: predictions (a checkpoint, the zero-shot Depth Anything baseline, or a file of
disparities) against GT, frame by frame, with the protocol of ``evaluation.depth`` (docs/evaluation.md).

It owns the predictions generator, the GT source (an
``.npz`` or the dataset's own files), the checks that predictions and GT are the same frames, and the outputs
(printed table, JSON + per-image CSV, saved disparities, pictures through ``evaluation.figures``). The
checkpoint's options overlaid with the command line's come from ``evaluation.stored_options``.

The command's options are ``options.add_evaluate_depth_options``; ``evaluate_depth.py`` imports this module
(and so torch) only after its command line is parsed, so that ``--help`` stays fast.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..checkpoints import load_networks
from ..datasets import build_dataset
from ..datasets.splits import read_split_file, split_file_path
from ..geometry import disp_to_depth
from ..io.npy_stream import NpyFrames, NpyStreamWriter
from ..io.npz_stream import NpzStreamReader
from ..networks.depth_anything import (
    load_depth_anything_relative,
    preprocess_for_depth_anything,
)
from ..options import apply_num_threads, load_options, resolve_device
from .depth import (
    DepthEvalError,
    DepthEvaluation,
    DepthEvaluator,
    EvalProtocol,
    FrameEvaluation,
    eval_protocol,
    format_depth_table,
)
from .figures import visualize_frame, write_visualization_summary
from .stored_options import default_predictions_path, overlay_options

__all__ = ["run_depth_evaluation", "constant_depth_abs_rel"]


def _disparity_frames(path: str) -> NpyFrames:
    """The frames of ``--ext_disp_to_eval``."""
    return NpyFrames(path, label="--ext_disp_to_eval", what="disparities", error=DepthEvalError)


def _options(cli):
    """The checkpoint's options (model path) or the defaults of every group, then the data options given."""
    stored = load_options(cli.load_weights_folder) if cli.load_weights_folder else None
    opts = overlay_options(cli, stored, frame_ids=[0])
    if cli.baseline:
        for key in ("depth_encoder", "depth_anything_version", "depth_anything_ckpt"):
            setattr(opts, key, getattr(cli, key))
    return opts


def _forward(cli, opts, device) -> Callable:
    """The network's scaled disparity ``B×1×h×w`` of a batch of images: the checkpoint's depth network (finest
    scale, adapters merged) or the baseline's relative inverse depth."""
    if cli.baseline:
        if not opts.depth_anything_ckpt:
            raise DepthEvalError("--baseline depth_anything needs --depth_anything_ckpt (an official "
                                 "Depth Anything V1/V2 .pth)")
        net = load_depth_anything_relative(opts.depth_anything_ckpt, opts.depth_encoder,
                                           opts.depth_anything_version).to(device).eval()

        def forward(x):
            return net(preprocess_for_depth_anything(x, cli.baseline_size))
        return forward

    _, nets = load_networks(cli.load_weights_folder, ("depth",), device=device)
    depth_net = nets["depth"].for_inference()  # adapters merged: a plain ViT's latency

    def forward(x):  # the finest disparity only: the three coarser heads are not run
        return disp_to_depth(depth_net(x, scales=(0,))[("disp", 0)], opts.min_depth, opts.max_depth)[0]
    return forward


def _predictions(cli, opts, dataset, device) -> Iterator[Tuple[np.ndarray, Optional[Any]]]:
    """Yield ``(disparity h×w float32, input image 3×H×W or None)`` per split line, in order."""
    if cli.ext_disp_to_eval:
        frames = _disparity_frames(cli.ext_disp_to_eval)
        for i in range(len(frames)):
            yield frames[i], None
        return

    forward = _forward(cli, opts, device)
    loader = DataLoader(dataset, batch_size=cli.batch_size, shuffle=False, num_workers=opts.num_workers)
    with torch.no_grad():
        for inputs in tqdm(loader, desc="depth", unit="batch"):
            images = inputs[("color", 0, 0)].to(device)
            disp = forward(images)[:, 0].float().cpu().numpy()
            for k in range(disp.shape[0]):
                yield disp[k], inputs[("color", 0, 0)][k]


@dataclass
class _Frames:
    """What is evaluated: the split, the dataset (model and baseline paths, or GT from its files), the frame
    names and the GT frames one at a time."""
    split_file: Optional[str]
    dataset: Optional[Any]
    names: List[str]
    num_gt: int
    gt_name: str
    gt_frame: Callable[[int], np.ndarray]


def _gt_file(cli, split_file: Optional[str]) -> Optional[str]:
    """``--gt_depths``, else ``gt_depths.npz`` beside the split file if it exists, else None (the dataset's files)."""
    gt_file = cli.gt_depths
    if gt_file is None and split_file is not None:
        candidate = os.path.join(os.path.dirname(split_file), "gt_depths.npz")
        gt_file = candidate if os.path.isfile(candidate) else None
    if gt_file is not None and not os.path.isfile(gt_file):
        raise DepthEvalError(f"--gt_depths: file not found: {gt_file}")
    return gt_file


def _open_frames(cli, opts) -> _Frames:
    """The split, the dataset and the GT (read one frame at a time: an .npz, given or beside the split file, or
    the dataset's own GT files), checked to be the same frames as the split and the predictions file."""
    split_file = split_file_path(opts.eval_split, "test")
    lines = read_split_file(split_file) if split_file else None
    gt_file = _gt_file(cli, split_file)
    dataset = None
    if not cli.ext_disp_to_eval or opts.data_path:
        if not opts.data_path:
            raise DepthEvalError("the model and baseline paths need the frames: give --data_path")

        dataset = build_dataset(opts, "test", is_train=False, frame_ids=[0], check_depth=gt_file is None)
        lines = list(dataset.lines)
    names = [ln.text() for ln in lines] if lines is not None else None

    if gt_file is not None:
        gt_reader = NpzStreamReader(gt_file, key="data")
        num_gt, gt_name = len(gt_reader), gt_file

        def gt_frame(i):
            return np.asarray(gt_reader[i], dtype=np.float32)
    elif dataset is not None:
        num_gt, gt_name = len(dataset), f"the {opts.dataset} GT files under {opts.data_path}"
        gt_frame = dataset.get_depth
    else:
        raise DepthEvalError("no GT depths: give --gt_depths FILE.npz (scripts/export_gt_depth.py), or --data_path "
                             f"to read the dataset's GT files (split {split_file})")

    num_lines = len(names) if names is not None else None
    if num_lines is not None and num_gt != num_lines:
        raise DepthEvalError(f"{gt_name} holds {num_gt} GT frames but the split {split_file} has {num_lines} lines")
    if cli.ext_disp_to_eval:
        num_pred = len(_disparity_frames(cli.ext_disp_to_eval))
        if num_pred != num_gt:
            raise DepthEvalError(f"--ext_disp_to_eval {cli.ext_disp_to_eval} holds {num_pred} disparities but "
                                 f"{gt_name} holds {num_gt} GT frames (split {split_file}): they must be the same "
                                 "frames in split order")
    if names is None:
        names = [f"frame {i}" for i in range(num_gt)]
    return _Frames(split_file, dataset, names, num_gt, gt_name, gt_frame)


def _save_path(cli, split_file: Optional[str]) -> Optional[str]:
    """Where ``--save_pred_disps`` writes (None: not asked); without a value, beside the weights folder."""
    if cli.save_pred_disps is None:
        return None
    if cli.save_pred_disps:
        return cli.save_pred_disps
    if cli.load_weights_folder:
        tag = os.path.splitext(os.path.basename(split_file))[0] if split_file else "all"
        return default_predictions_path(cli.load_weights_folder, f"pred_disps_{tag}.npy", beside_weights=True)
    raise DepthEvalError("--save_pred_disps needs a file name here (no --load_weights_folder)")


def _check_aspect(pred_shape, gt_shape, index: int, name: str, pred_file: str, gt_file: str,
                  what: str = "disparity") -> None:
    ar_pred = pred_shape[1] / pred_shape[0]
    ar_gt = gt_shape[1] / gt_shape[0]
    if abs(ar_pred / ar_gt - 1.0) > 0.01:
        raise DepthEvalError(
            f"frame {index} ({name}): {what} {pred_shape[0]}×{pred_shape[1]} from {pred_file} does not have "
            f"the aspect ratio of the GT {gt_shape[0]}×{gt_shape[1]} from {gt_file} (transposed, or another "
            f"split?); pass --allow_aspect_change if the stretch is intended")


def _check_frame(cli, frames: _Frames, i: int, disp: np.ndarray, gt: np.ndarray) -> None:
    """GT ``h×w``, and (unless ``--allow_aspect_change``) of the aspect ratio of the prediction or frame."""
    if gt.ndim != 2:
        raise DepthEvalError(f"{frames.gt_name}, frame {i} ({frames.names[i]}): expected an h×w depth map, "
                             f"got {gt.shape}")
    dataset = frames.dataset
    if cli.ext_disp_to_eval and not cli.allow_aspect_change:
        _check_aspect(disp.shape, gt.shape, i, frames.names[i], cli.ext_disp_to_eval, frames.gt_name)
    elif dataset is not None and not cli.allow_aspect_change:  # the frame the network saw, before resizing
        _check_aspect(dataset.source_size(i), gt.shape, i, frames.names[i], dataset.frame_path(dataset.lines[i], 0),
                      frames.gt_name, what="frame")


def _evaluate_frames(cli, opts, frames: _Frames, evaluator: DepthEvaluator, device, protocol: EvalProtocol,
                     alignment: str) -> Dict[int, str]:
    """Every prediction against its GT frame, saving the disparities (``--save_pred_disps``: renamed into
    place when complete, an earlier file kept on any error) and the pictures; returns the montages' paths."""
    save_path = _save_path(cli, frames.split_file)
    saved = None
    montages: Dict[int, str] = {}
    count, num_gt = 0, frames.num_gt
    try:
        for i, (disp, image) in enumerate(_predictions(cli, opts, frames.dataset, device)):
            if i >= num_gt:
                raise DepthEvalError(f"more predictions than the {num_gt} GT frames of {frames.gt_name}")
            gt = frames.gt_frame(i)
            _check_frame(cli, frames, i, disp, gt)
            if save_path is not None:
                if saved is None:
                    saved = NpyStreamWriter(save_path, (num_gt,) + disp.shape)
                saved.write(disp)
            show = cli.visualize_dir is not None and i % cli.visualize_every == 0
            if image is None and show and frames.dataset is not None:
                image = frames.dataset[i][("color", 0, 0)]
            result = evaluator.add(disp, gt, i, frames.names[i], keep_maps=show)
            if show:
                montage = visualize_frame(cli.visualize_dir, i, result, image, protocol, alignment)
                if montage is not None:
                    montages[i] = montage
            count += 1
        if count != num_gt:
            raise DepthEvalError(f"{count} predictions for the {num_gt} GT frames of {frames.gt_name}")
    except BaseException:
        if saved is not None:  # an earlier file at save_path stays as it was
            saved.discard()
        raise
    if saved is not None:
        saved.close()
        print(f"-> saved disparities ({num_gt} frames) to {save_path}")
    return montages


def _listing(frames: List[FrameEvaluation], pixels: bool = False) -> str:
    return "; ".join(f"{f.index} ({f.name}{f', {f.num_valid} px' if pixels else ''})" for f in frames[:20]) \
        + (" ..." if len(frames) > 20 else "")


def _report_missing(cli, evaluation: DepthEvaluation, evaluator: DepthEvaluator, frames: _Frames,
                    protocol: EvalProtocol) -> None:
    """Frames without (enough) valid GT: an error with ``--on_missing_gt error``, else a printed warning."""
    missing = evaluation.frames_without_gt
    if not missing:
        return
    none = [f for f in missing if f.status == "no_valid_gt"]
    few = [f for f in missing if f.status == "few_valid_gt"]
    parts = []
    if none:
        parts.append(f"{len(none)} of {frames.num_gt} frames have no valid GT in ({protocol.min_depth}, "
                     f"{protocol.max_depth}) in {frames.gt_name}: {_listing(none)}")
    if few:
        parts.append(f"{len(few)} of {frames.num_gt} frames have fewer than --min_valid_pixels "
                     f"{evaluator.min_valid_pixels} valid GT pixels in ({protocol.min_depth}, "
                     f"{protocol.max_depth}) in {frames.gt_name}: {_listing(few, True)}")
    message = "; ".join(parts)
    if cli.on_missing_gt == "error":
        raise DepthEvalError(message)
    print(f"WARNING: {message} (left out of the means, listed in the CSV)")


def _csv_path(json_path: str) -> str:
    stem, _ = os.path.splitext(json_path)
    return stem + "_per_image.csv"


def _write_outputs(cli, evaluation: DepthEvaluation, summary: Dict[str, Optional[float]], montages: Dict[int, str],
                   context: str) -> None:
    """``--output_json`` (+ its per-image CSV) and ``--visualize_dir``'s summary.md."""
    if cli.output_json:
        evaluation.write_json(cli.output_json)
        evaluation.write_csv(_csv_path(cli.output_json))
        print(f"-> wrote {cli.output_json} and {_csv_path(cli.output_json)}")
    if cli.visualize_dir is not None:
        source = cli.load_weights_folder or cli.ext_disp_to_eval or f"baseline {cli.baseline}"
        md = write_visualization_summary(cli.visualize_dir, summary, montages, evaluation.frames,
                                         f"{source}: {context}.")
        print(f"-> pictures in {cli.visualize_dir}: open {md} first (metrics and the best / median / worst "
              f"frames); then NNNNN_montage.png per frame (input | depth | GT | Abs Rel), raw arrays in NNNNN_*.npy")


def run_depth_evaluation(cli) -> Dict[str, Optional[float]]:
    """``evaluate_depth.py``: predictions (model, baseline or file) vs GT, frame by frame (paper §IV-A)."""
    modes = [m for m, on in (("--load_weights_folder", cli.load_weights_folder),
                             ("--ext_disp_to_eval", cli.ext_disp_to_eval), ("--baseline", cli.baseline)) if on]
    if len(modes) != 1:
        raise DepthEvalError("give exactly one of --load_weights_folder, --ext_disp_to_eval, --baseline"
                             + (f" (got {', '.join(modes)})" if modes else ""))
    if cli.visualize_every < 1:
        raise DepthEvalError(f"--visualize_every must be >= 1, got {cli.visualize_every}")
    if cli.bootstrap_samples < 0:
        raise DepthEvalError(f"--bootstrap_samples must be >= 0, got {cli.bootstrap_samples}")
    opts = _options(cli)
    device = resolve_device(opts)
    apply_num_threads(cli)
    alignment = "none" if cli.disable_median_scaling else (cli.baseline_alignment if cli.baseline else "median")
    protocol = eval_protocol(opts.dataset, cli.eval_min_depth, cli.eval_max_depth, cli.gt_rescale_max)
    if protocol.gt_rescale_max and alignment == "none":
        print(f"WARNING: {opts.dataset} GT is rescaled per frame (max {protocol.gt_rescale_max}): metrics without "
              "median scaling are not meaningful")
    frames = _open_frames(cli, opts)
    # baselines (Depth Anything's head ends in a ReLU) and other methods' files may hold exact zeros: infinite
    # depth, max_depth after the clamp; a checkpoint's scaled disparities are >= 1/max_depth by construction
    evaluator = DepthEvaluator(protocol, alignment, getattr(cli, "min_valid_pixels", 0),
                               allow_zero_disp=bool(cli.baseline or cli.ext_disp_to_eval))
    montages = _evaluate_frames(cli, opts, frames, evaluator, device, protocol, alignment)
    evaluation = evaluator.finish(cli.bootstrap_samples, cli.seed)
    _report_missing(cli, evaluation, evaluator, frames, protocol)
    summary = evaluation.summary()
    context = (f"{opts.dataset}, split {frames.split_file}, range ({protocol.min_depth}, {protocol.max_depth}), "
               f"alignment {alignment}")
    print(f"-> {context}")
    print(format_depth_table(summary))
    _write_outputs(cli, evaluation, summary, montages, context)
    return summary


def constant_depth_abs_rel(gt_file: str, dataset: str = "scared") -> float:
    """Median-scaled AbsRel of a constant depth map on every frame of ``gt_file`` (key ``data``): the level of
    a prediction with no relief at all, the floor every learning check is read against."""
    evaluator = DepthEvaluator(eval_protocol(dataset), "median")
    with NpzStreamReader(gt_file, key="data") as gt:
        for i in range(len(gt)):
            depth = np.asarray(gt[i], np.float32)
            evaluator.add(np.ones_like(depth), depth, i)
    return float(evaluator.finish().summary()["abs_rel"])
