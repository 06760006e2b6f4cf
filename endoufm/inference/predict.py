"""Depth (and optionally decomposition and point clouds) for one's own images: an image, a folder or a video.

For each frame ``<stem>`` (a file's name without extension; ``frame_NNNNNN`` for video frames) it writes into
``--output_dir``:
- ``<stem>_depth.npy``: ``H×W`` float32 depth. Without ``--scale`` in the network's units, which are not mm:
  ``depth = 1 / scaled_disp`` with ``scaled_disp = disp_to_depth(sigmoid, min_depth, max_depth)``
  (0.1 … 150 by default), known only up to a scale; with ``--scale S`` multiplied by ``S`` (e.g. the
  ``ratio_median`` of ``evaluate_depth.py`` on the same camera, giving mm). ``H×W`` is the input's size
  (the disparity is resized as the evaluation does, cv2 bilinear) or, with ``--output_size model``, the
  network's input size.
- ``<stem>_disp.png``: a figure of the depth with its colour bar (near = bright, ``magma_r``, 5th–95th
  percentile; in mm with ``--scale``, else "network units") and a title.
- with ``--decompose``: ``<stem>_reflectance.png``, ``<stem>_shading.png`` (the arrays as 8-bit images, at the
  output size) and ``<stem>_decomposition.png``, a figure input | R | S (with its 0–1 colour bar) | R·S.
- with ``--ply``: ``<stem>.ply``, the back-projected depth coloured by the input (binary little-endian PLY,
  ``x y z red green blue``, depth units), for NeRF / Gaussian-splatting initialisation. Intrinsics:
  ``--intrinsics fx fy cx cy`` in pixels of the input image, or fractions of its width/height with
  ``--intrinsics_normalized``; or ``--camera scared|hamlyn`` (the datasets' normalised K).

Frames are read as RGB in [0, 1] and resized to the checkpoint's ``height×width`` like the datasets do
(``cv2.INTER_AREA`` when shrinking, bilinear when enlarging).

This module owns the inputs (``iterate_frames``), the intrinsics (``resolve_intrinsics``), the model
(``Predictor``) and the loop (``run_predict``); the pictures come from ``evaluation.figures``, the point clouds
from ``inference.point_cloud``, the command's options are ``options.add_predict_options``. ``scripts/predict.py``
imports this module (and so torch) only after its command line is parsed, so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import os
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..checkpoints import load_networks
from ..datasets.hamlyn import HAMLYN_REF_K
from ..datasets.scared import SCARED_K
from ..errors import EndoUFMError
from ..evaluation.figures import decomposition_figure, disparity_figure, save_figure, save_png, to_uint8_image
from ..geometry import disp_to_depth
from ..io.atomic import atomic_write
from ..io.images import IMAGE_EXTENSIONS, read_rgb, resize_image
from ..options import CAMERA_PRESETS, apply_num_threads, resolve_device
from .point_cloud import depth_to_points, intrinsics_matrix, write_ply

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "PredictError",
           "iterate_frames", "resolve_intrinsics", "Predictor", "run_predict"]

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")


def _camera_presets() -> Dict[str, np.ndarray]:
    return {"scared": np.asarray(SCARED_K, np.float64)[:3, :3], "hamlyn": np.asarray(HAMLYN_REF_K, np.float64)[:3, :3]}


class PredictError(EndoUFMError, ValueError):
    """Bad input for prediction (the message names the file or option)."""


# --------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------


def _read_image(path: str) -> np.ndarray:
    image = read_rgb(path)
    if image is None:
        raise PredictError(f"cannot read image {path}")
    return image


def _list_images(folder: str) -> List[str]:
    files = sorted(f for f in os.listdir(folder) if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS)
    if not files:
        raise PredictError(f"folder {folder} holds no image ({', '.join(IMAGE_EXTENSIONS)})")
    stems: Dict[str, str] = {}
    for f in files:
        stem = os.path.splitext(f)[0]
        if stem in stems:
            raise PredictError(f"{folder}: {stems[stem]} and {f} would write the same outputs '{stem}_*'")
        stems[stem] = f
    return [os.path.join(folder, f) for f in files]


def iterate_frames(path: str, video_stride: int = 1, max_frames: int = 0
                   ) -> Tuple[int, Iterator[Tuple[str, np.ndarray]]]:
    """``(count, iterator of (stem, RGB float32 H×W×3 in [0, 1]))`` for an image, a folder or a video.

    ``count`` is the number of frames that will be yielded (an estimate for videos whose container does
    not say), for the progress bar.
    """
    if video_stride < 1:
        raise PredictError(f"--video_stride must be >= 1, got {video_stride}")
    if os.path.isdir(path):
        files = _list_images(path)
        if max_frames > 0:
            files = files[:max_frames]

        def images():
            for f in files:
                yield os.path.splitext(os.path.basename(f))[0], _read_image(f)

        return len(files), images()
    if not os.path.isfile(path):
        raise PredictError(f"--input {path}: no such file or folder")
    ext = os.path.splitext(path)[1].lower()
    if ext in IMAGE_EXTENSIONS:
        image = _read_image(path)
        return 1, iter([(os.path.splitext(os.path.basename(path))[0], image)])
    if ext not in VIDEO_EXTENSIONS:
        raise PredictError(f"--input {path}: not an image ({', '.join(IMAGE_EXTENSIONS)}) nor a video "
                           f"({', '.join(VIDEO_EXTENSIONS)})")
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        raise PredictError(f"--input {path}: OpenCV cannot open this video")
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    count = (total + video_stride - 1) // video_stride if total > 0 else 0
    if max_frames > 0:
        count = min(count, max_frames) if count else max_frames

    def frames():
        index = produced = 0
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                if index % video_stride == 0:
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(255.0)
                    yield f"frame_{index:06d}", rgb
                    produced += 1
                    if max_frames > 0 and produced >= max_frames:
                        break
                index += 1
        finally:
            capture.release()
        if produced == 0:
            raise PredictError(f"--input {path}: no frame could be decoded")

    return count, frames()


def resolve_intrinsics(intrinsics: Optional[Sequence[float]], normalized: bool, camera: Optional[str],
                       input_size: Tuple[int, int], output_size: Tuple[int, int]) -> np.ndarray:
    """3×3 pixel K of the output image (``output_size`` = (H, W)) from ``--intrinsics`` / ``--camera``.

    Pixel intrinsics refer to the input image (``input_size`` = (H, W)) and are rescaled to the output size;
    normalised ones (and the presets) are multiplied by the output width (fx, cx) and height (fy, cy).
    """
    if (intrinsics is None) == (camera is None):
        raise PredictError("--ply needs the camera: give exactly one of --intrinsics FX FY CX CY or --camera "
                           f"{'|'.join(CAMERA_PRESETS)}")
    h_out, w_out = output_size
    if camera is not None:
        K = _camera_presets()[camera]
        return intrinsics_matrix(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w_out, h_out, normalized=True)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    if normalized:
        return intrinsics_matrix(fx, fy, cx, cy, w_out, h_out, normalized=True)
    h_in, w_in = input_size
    sx, sy = w_out / w_in, h_out / h_in
    return intrinsics_matrix(fx * sx, fy * sy, cx * sx, cy * sy, w_out, h_out)


# --------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------


class Predictor:
    """A checkpoint's depth (and decomposition) network on RGB frames of any size."""
    def __init__(self, weights_folder: str, decompose: bool = False, device=None) -> None:
        names = ("depth", "decomposition") if decompose else ("depth",)
        device = torch.device("cpu") if device is None else torch.device(device)
        self.opts, self.nets = load_networks(weights_folder, names, device=device)
        self.nets["depth"].for_inference()  # adapters merged into the ViT: no adapter latency
        self.device = device
        self.height, self.width = int(self.opts.height), int(self.opts.width)

    def __call__(self, image: np.ndarray) -> Dict[str, np.ndarray]:
        """``H×W×3`` RGB float [0, 1] → {"disp": scaled disparity h×w, "image": the resized input h×w×3,
        and with decomposition "reflectance" h×w×3, "shading" h×w} at the network's size."""
        small = resize_image(np.asarray(image, np.float32), self.width, self.height)
        x = torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1))).unsqueeze(0).to(self.device)
        out: Dict[str, np.ndarray] = {"image": small}
        with torch.no_grad():
            disp = self.nets["depth"](x, scales=(0,))[("disp", 0)]
            scaled, _ = disp_to_depth(disp, self.opts.min_depth, self.opts.max_depth)
            out["disp"] = scaled[0, 0].float().cpu().numpy()
            if "decomposition" in self.nets:
                R, S = self.nets["decomposition"](x)
                out["reflectance"] = R[0].permute(1, 2, 0).float().cpu().numpy()
                out["shading"] = S[0, 0].float().cpu().numpy()
        return out


def run_predict(opts: argparse.Namespace) -> List[str]:
    """``scripts/predict.py``: every frame of ``--input`` → the files of the module docstring; returns their paths."""
    if opts.ply:
        resolve_intrinsics(opts.intrinsics, opts.intrinsics_normalized, opts.camera, (1, 1), (1, 1))  # fail early
    elif opts.intrinsics is not None or opts.camera is not None:
        raise PredictError("--intrinsics / --camera are only used with --ply")
    if opts.scale is not None and not opts.scale > 0:
        raise PredictError(f"--scale must be > 0, got {opts.scale}")
    if opts.ply_stride < 1:
        raise PredictError(f"--ply_stride must be >= 1, got {opts.ply_stride}")
    count, frames = iterate_frames(opts.input, opts.video_stride, opts.max_frames)
    out_dir = opts.output_dir or (os.path.splitext(os.path.abspath(opts.input.rstrip("/\\")))[0] + "_endoufm")
    os.makedirs(out_dir, exist_ok=True)
    apply_num_threads(opts)
    predictor = Predictor(opts.load_weights_folder, decompose=opts.decompose, device=resolve_device(opts))
    written: List[str] = []
    bar = tqdm(frames, total=count or None, desc="predict", unit="frame", disable=count == 1)
    for stem, image in bar:
        pred = predictor(image)
        in_h, in_w = image.shape[:2]
        size = (in_h, in_w) if opts.output_size == "input" else (predictor.height, predictor.width)
        disp = pred["disp"]
        if disp.shape != size:
            disp = resize_image(disp, size[1], size[0], mode="linear")  # as the evaluation resizes
        depth = (1.0 / disp).astype(np.float32)
        if opts.scale is not None:
            depth *= np.float32(opts.scale)
        shown = image if opts.output_size == "input" else pred["image"]
        base = os.path.join(out_dir, stem)
        with atomic_write(base + "_depth.npy") as tmp:
            np.save(tmp, depth)
        written.append(base + "_depth.npy")
        units = "mm" if opts.scale is not None else "network units, relative"
        written.append(save_figure(disparity_figure(depth, f"{stem}: predicted depth", units, cmap=opts.cmap),
                                   base + "_disp.png"))
        if opts.decompose:
            R, S = pred["reflectance"], pred["shading"]
            if R.shape[:2] != size:
                R = resize_image(R, size[1], size[0], mode="linear")
                S = resize_image(S, size[1], size[0], mode="linear")
            written.append(save_png(base + "_reflectance.png", to_uint8_image(R)))
            written.append(save_png(base + "_shading.png", to_uint8_image(S)))
            written.append(save_figure(decomposition_figure(shown, R, S, f"{stem}: decomposition"),
                                       base + "_decomposition.png"))
        if opts.ply:
            K = resolve_intrinsics(opts.intrinsics, opts.intrinsics_normalized, opts.camera, (in_h, in_w), size)
            points, colors = depth_to_points(depth, K, shown, stride=opts.ply_stride)
            written.append(write_ply(base + ".ply", points, colors, binary=not opts.ply_ascii))
    print(f"-> wrote {len(written)} files to {out_dir}")
    return written
