"""Pretraining the stand-in foundation models on the source domain (docs/standin.md).

Two networks of the real models' architecture families, trained the way the real ones were, on
``datasets.source_domain`` views (a domain unlike the target scenes):

- a **Depth-Anything-shaped** net (``DepthAnythingRelative``: DINOv2 ViT + DPT + Depth Anything's relative head)
  trained on GT disparity with Depth Anything's scale-and-shift-invariant loss (:func:`median_mad_loss`, the
  shipped files; :func:`affine_invariant_loss`, the least-squares form, was the previous release's), with Depth
  Anything's own preprocessing (``preprocess_for_depth_anything``)
  and written in the **official Depth Anything layout** (``pretrained.*``, ``depth_head.*``);
- a **MedSAM-shaped** image encoder (``SAMImageEncoder``) trained under a decomposition decoder (the
  ``DecompositionNet`` of the paper, every part trained) to predict the views' reflectance and shading (L1), of
  which the encoder is written with the **official SAM key names** (``image_encoder.*``; a real MedSAM file
  also holds ``prompt_encoder.*`` / ``mask_decoder.*``, which the loader ignores by name).

Both load through the same strict loaders as the real files (``--depth_anything_ckpt``, ``--medsam_ckpt``,
``evaluate_depth.py --baseline depth_anything``). :func:`pretrain_standins` writes the two files, their
SHA-256 sums, the settings, the source domain, the log and the time it took to ``<out>/standin.json``.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Dict, List, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..datasets.source_domain import SourceDomain, SourceViews, render_source_views
from ..errors import EndoUFMError
from ..io.atomic import atomic_write, write_json
from ..io.checksum import sha256_of
from ..networks.decomposition import DecompositionNet
from ..networks.depth_anything import DepthAnythingRelative, preprocess_for_depth_anything
from ..networks.sam_encoder import SAMImageEncoder

__all__ = ["StandinSettings", "DEPTH_LOSSES", "affine_invariant_loss", "median_mad_loss", "shift_free_loss",
           "pretrain_depth_anything", "pretrain_medsam", "sam_checkpoint_state", "pretrain_standins",
           "save_state", "STANDIN_MANIFEST", "DEPTH_HEAD_BIASES", "draw_depth_stand_in", "final_depth_conv", "depth_output_is_constant",
           "check_depth_output_varies", "source_images"]

STANDIN_MANIFEST = "standin.json"
"""The manifest beside the stand-in files: settings, source domain, log, time, SHA-256 of each file."""


@dataclass
class StandinSettings:
    """What ``scripts/pretrain_standin.py`` trains: its options, whose defaults (the shipped build) are the only
    ones; no field has a default here."""

    depth_encoder: str
    sam_encoder: str
    views: int
    val_views: int
    depth_steps: int
    sam_steps: int
    batch_size: int
    learning_rate: float
    baseline_size: int
    shift_free_weight: float
    depth_loss: str
    seed: int
    num_threads: int
    domain: SourceDomain
    depth_head_bias: str

    def as_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["domain"] = self.domain.as_dict()
        return d


def _per_image_disparity_loss(pred: torch.Tensor, depth: torch.Tensor,
                              residual: Callable[..., torch.Tensor]) -> torch.Tensor:
    """Mean over the images (those with ≥ 16 valid pixels) of ``residual(x, g, median, mad)``: the prediction
    ``x`` and the GT disparity ``g`` = 1/depth on the valid pixels, ``median`` = the median of ``g`` and ``mad``
    = the mean absolute deviation of ``g`` from it."""
    losses = []
    for p, z in zip(pred, depth):
        valid = torch.isfinite(z) & (z > 0)
        if valid.sum() < 16:
            continue
        g = 1.0 / z[valid]
        median = g.median()
        losses.append(residual(p[valid], g, median, (g - median).abs().mean().clamp_min(1e-8)))
    if not losses:
        return pred.sum() * 0.0
    return torch.stack(losses).mean()


def _affine_residual(x: torch.Tensor, g: torch.Tensor, median: torch.Tensor, mad: torch.Tensor) -> torch.Tensor:
    g = (g - median) / mad
    x_mean, g_mean = x.mean(), g.mean()
    var = ((x - x_mean) ** 2).mean()
    scale = ((x - x_mean) * (g - g_mean)).mean() / var.clamp_min(1e-8)
    shift = g_mean - scale * x_mean
    return (scale * x + shift - g).abs().mean()


def _median_mad_residual(x: torch.Tensor, g: torch.Tensor, median: torch.Tensor, mad: torch.Tensor
                         ) -> torch.Tensor:
    x_median = x.median()
    x = (x - x_median) / (x - x_median).abs().mean().clamp_min(1e-8)
    return (x - (g - median) / mad).abs().mean()


def _scale_only_residual(x: torch.Tensor, g: torch.Tensor, median: torch.Tensor, mad: torch.Tensor
                         ) -> torch.Tensor:
    g = g / mad
    scale = (x * g).mean() / (x * x).mean().clamp_min(1e-8)
    return (scale * x - g).abs().mean()


def affine_invariant_loss(pred: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Scale-and-shift-invariant disparity loss (MiDaS, Depth Anything): per image, the GT disparity 1/depth
    is normalised by its median and mean absolute deviation, the prediction's least-squares scale and shift
    to it are solved in closed form, and the loss is the mean absolute residual over the valid pixels.

    ``pred``: B×H×W relative disparity; ``depth``: B×H×W GT depth (NaN / ≤ 0 = invalid)."""
    return _per_image_disparity_loss(pred, depth, _affine_residual)


def median_mad_loss(pred: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Depth Anything's affine-invariant disparity loss (Yang et al. 2024, eq. 1; MiDaS's normalisation without
    its trimming): per image, the prediction and the GT disparity 1/depth are each shifted by their own median
    and divided by their own mean absolute deviation from it, and the loss is the mean absolute difference over
    the valid pixels. Unlike :func:`affine_invariant_loss`'s least-squares fit, the prediction's scale stays
    positive: a map that is right up to a sign flip is not free (docs/standin.md, "What the stand-ins output").

    ``pred``: B×H×W relative disparity; ``depth``: B×H×W GT depth (NaN / ≤ 0 = invalid)."""
    return _per_image_disparity_loss(pred, depth, _median_mad_residual)


DEPTH_LOSSES = {"least_squares": affine_invariant_loss, "median_mad": median_mad_loss}
"""``--depth_loss`` of scripts/pretrain_standin.py → the stand-in's disparity loss."""


def shift_free_loss(pred: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """The stand-in's zero-point term (docs/standin.md): per image, the prediction's least-squares *scale alone*
    to the GT disparity 1/depth divided by its mean absolute deviation from the median (the units of
    :func:`affine_invariant_loss`), mean absolute residual over the valid pixels. Zero only when the prediction
    is proportional to the disparity, so 0 means infinitely far — as Depth Anything's sky at disparity 0 makes
    it; the source views have no sky.

    ``pred``: B×H×W relative disparity; ``depth``: B×H×W GT depth (NaN / ≤ 0 = invalid)."""
    return _per_image_disparity_loss(pred, depth, _scale_only_residual)


def _batch(views: SourceViews, idx: np.ndarray, rng: np.random.Generator, augment: bool):
    """(images B×3×H×W in [0, 1], depth B×H×W, reflectance B×3×H×W, shading B×1×H×W) of views ``idx``,
    with a random horizontal flip and a random gain (0.75–1.25) on the image when ``augment``."""
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a))

    images = t(views.images[idx]).permute(0, 3, 1, 2).float() / 255.0
    refl = t(views.reflectance[idx]).permute(0, 3, 1, 2).float() / 255.0
    shade = t(views.shading[idx]).unsqueeze(1).float() / 255.0
    depth = t(views.depth[idx])
    if augment:
        flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
        images[flip], refl[flip] = images[flip].flip(-1), refl[flip].flip(-1)
        shade[flip], depth[flip] = shade[flip].flip(-1), depth[flip].flip(-1)
        gain = torch.from_numpy(rng.uniform(0.75, 1.25, (len(idx), 1, 1, 1)).astype(np.float32))
        images = (images * gain).clamp(0.0, 1.0)
    return images, depth, refl, shade


def source_images(views: SourceViews, idx: np.ndarray) -> torch.Tensor:
    """The images of views ``idx`` as the stand-ins read them, unaugmented: B×3×H×W in [0, 1]."""
    return _batch(views, idx, np.random.default_rng(0), augment=False)[0]


BATCH_STREAMS = {"depth_anything": 14, "medsam": 6}
"""Which random stream (``default_rng([seed, 11, stream])``) draws each stand-in's batches and flips (the
numbers the shipped files were drawn with)."""


def _schedule(optimizer: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    """Linear warm-up over the first 5 % of the steps (from base/warm-up steps to base), then cosine decay to 0."""
    sched = torch.optim.lr_scheduler
    warm = max(1, steps // 20)
    warmup = sched.LinearLR(optimizer, start_factor=1.0 / warm, end_factor=1.0, total_iters=max(1, warm - 1))
    cosine = sched.CosineAnnealingLR(optimizer, T_max=max(1, steps - warm), eta_min=0.0)
    return sched.SequentialLR(optimizer, [warmup, cosine], milestones=[warm])


def _train(net: nn.Module, loss_fn: Callable, views: SourceViews, val: SourceViews, steps: int,
           settings: StandinSettings, name: str, log: Callable[[Dict[str, Any]], None],
           after_record: Optional[Callable[[nn.Module, int], None]] = None) -> None:
    """Adam on every parameter of ``net`` for ``steps`` batches of ``views`` (``_schedule``); logs the val loss
    every 10 %, then calls ``after_record(net, step)`` (which may raise to stop the run)."""
    net.requires_grad_(True).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=settings.learning_rate)
    schedule = _schedule(optimizer, steps)
    rng = np.random.default_rng([settings.seed, 11, BATCH_STREAMS[name]])
    start = time.time()
    for step in range(steps):
        idx = rng.choice(len(views), settings.batch_size, replace=False)
        loss = loss_fn(net, _batch(views, idx, rng, augment=True))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if (step + 1) % max(1, steps // 10) == 0 or step + 1 == steps:
            net.eval()
            with torch.no_grad():
                val_loss = float(np.mean([float(loss_fn(net, _batch(val, np.arange(i, min(i + 16, len(val))),
                                                                     rng, augment=False)))
                                          for i in range(0, len(val), 16)]))
            net.train()
            log({"network": name, "step": step + 1, "train_loss": float(loss.detach()), "val_loss": val_loss,
                 "lr": optimizer.param_groups[0]["lr"], "seconds": round(time.time() - start, 1)})
            if after_record is not None:
                after_record(net, step + 1)


def _depth_loss(size: int, shift_free_weight: float, depth_loss: str) -> Callable:
    """``DEPTH_LOSSES[depth_loss]`` + ``shift_free_weight`` × :func:`shift_free_loss` of the net's disparity
    (its input preprocessed as Depth Anything's, shorter side ``size``)."""
    affine = DEPTH_LOSSES[depth_loss]

    def loss(net: nn.Module, batch) -> torch.Tensor:
        images, depth = batch[0], batch[1]
        pred = net(preprocess_for_depth_anything(images, size))
        pred = F.interpolate(pred, size=depth.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
        total = affine(pred, depth)
        if shift_free_weight > 0:
            total = total + shift_free_weight * shift_free_loss(pred, depth)
        return total
    return loss


def _decomposition_loss(net: nn.Module, batch) -> torch.Tensor:
    images, _, refl, shade = batch
    r, s = net(images)
    return (r - refl).abs().mean() + (s - shade).abs().mean()


DEPTH_HEAD_BIASES = ("pytorch", "positive")
"""How the last 1×1 conv of Depth Anything's head (before its final ReLU) starts: ``pytorch``, PyTorch's draw
(the shipped files); ``positive``, the same draw with its bias made non-negative. The head's features start small,
so the pre-activation is about that bias: with a negative one the output is 0 on (nearly) every pixel and the
ReLU passes no gradient (docs/standin.md, "A head that starts dead")."""


def final_depth_conv(net: DepthAnythingRelative) -> nn.Conv2d:
    """The 1×1 conv 32→1 before the head's final ReLU (``depth_head.scratch.output_conv2.2``)."""
    return net.depth_head.scratch.output_conv2[2]


def draw_depth_stand_in(encoder: str, seed: int, head_bias: str) -> DepthAnythingRelative:
    """The untrained Depth-Anything-shaped stand-in of ``seed``, its head started as ``head_bias`` says
    (``DEPTH_HEAD_BIASES``): what :func:`pretrain_depth_anything` trains."""
    if head_bias not in DEPTH_HEAD_BIASES:
        raise EndoUFMError(f"depth_head_bias: expected one of {', '.join(DEPTH_HEAD_BIASES)}, got {head_bias!r}")
    torch.manual_seed(seed)
    net = DepthAnythingRelative(encoder, "v1", attention_impl="fused")
    if head_bias == "positive":
        with torch.no_grad():
            final_depth_conv(net).bias.abs_()
    return net


def pretrain_depth_anything(views: SourceViews, val: SourceViews, settings: StandinSettings,
                            log: Callable[[Dict[str, Any]], None]) -> DepthAnythingRelative:
    """The Depth-Anything-shaped stand-in, trained with ``settings.depth_loss`` (:func:`affine_invariant_loss`
    or :func:`median_mad_loss`) and the zero-point term :func:`shift_free_loss` (seeded). Stops with
    ``EndoUFMError`` once the disparity has been constant on every held-out view at two successive val records
    (a dead final ReLU: no gradient reaches the network, so it cannot come back)."""
    net = draw_depth_stand_in(settings.depth_encoder, settings.seed, settings.depth_head_bias)
    loss = _depth_loss(settings.baseline_size, settings.shift_free_weight, settings.depth_loss)
    dead_at: List[int] = []

    def stop_if_dead(model: nn.Module, step: int) -> None:
        if not depth_output_is_constant(model, val, settings.baseline_size):
            dead_at.clear()
            return
        dead_at.append(step)
        if len(dead_at) >= 2:
            raise EndoUFMError(f"the Depth Anything stand-in's disparity has been constant on every held-out view "
                               f"since step {dead_at[0]} of {settings.depth_steps} (its final ReLU is dead and "
                               f"gets no gradient): stopped, nothing is written; give --depth_head_bias positive "
                               f"or another --seed (docs/standin.md)")

    _train(net, loss, views, val, settings.depth_steps, settings, "depth_anything", log, stop_if_dead)
    return net.eval()


def depth_output_is_constant(net: nn.Module, val: SourceViews, size: int) -> bool:
    """Whether the depth stand-in's disparity is constant (std/|mean| ≤ 1e-5) on each of up to 16 held-out views."""
    was_training = net.training
    with torch.no_grad():
        images = source_images(val, np.arange(min(16, len(val))))
        pred = net.eval()(preprocess_for_depth_anything(images, size)).flatten(1).double()
    net.train(was_training)
    spread = pred.std(dim=1) / pred.mean(dim=1).abs().clamp_min(1e-12)
    return bool((spread <= 1e-5).all())


def check_depth_output_varies(net: nn.Module, val: SourceViews, size: int) -> None:
    """Raise ``EndoUFMError`` if the depth stand-in's disparity is constant on every held-out view.

    Depth Anything's head ends in a ReLU; a run whose pre-activation goes negative everywhere outputs 0 on every
    pixel and gets no gradient again (measured: ``--depth_loss median_mad`` with a lamp in every view, seed 0;
    seeds 1 and 2 of the shipped recipe from the start; docs/standin.md). Such a file holds no relief, so it is
    refused before anything is written."""
    if depth_output_is_constant(net, val, size):
        raise EndoUFMError("the Depth Anything stand-in's disparity is constant on every held-out view (its final "
                           "ReLU died in training): nothing is written; give --depth_head_bias positive, another "
                           "--seed or a lower --learning_rate")


def pretrain_medsam(views: SourceViews, val: SourceViews, settings: StandinSettings,
                    log: Callable[[Dict[str, Any]], None]) -> SAMImageEncoder:
    """The MedSAM-shaped encoder, trained under a fully trained decomposition decoder on reflectance and
    shading (seeded); returns the encoder alone."""
    torch.manual_seed(settings.seed + 1)
    encoder = SAMImageEncoder(settings.sam_encoder)
    size = (settings.domain.height, settings.domain.width)
    net = DecompositionNet(encoder, sam_input_size=size, adapter="none", adapter_blocks=0, decoder_train="all")
    _train(net, _decomposition_loss, views, val, settings.sam_steps, settings, "medsam", log)
    return encoder.eval()


def sam_checkpoint_state(encoder: SAMImageEncoder) -> Dict[str, torch.Tensor]:
    """The encoder's state dict under SAM's official names (``image_encoder.*``)."""
    return {f"image_encoder.{k}": v.detach().clone().contiguous() for k, v in encoder.state_dict().items()}


def save_state(state: Dict[str, torch.Tensor], path: str) -> None:
    """Write ``state`` atomically. Through a file object, so the zip archive's folder is torch's fixed
    ``archive/`` and not the temporary file's name: the same tensors give the same bytes and SHA-256."""
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        torch.save({k: v.detach().contiguous() for k, v in state.items()}, f)


def _print(line: str) -> None:
    print(line, flush=True)


def pretrain_standins(out_dir: str, settings: StandinSettings, names: Dict[str, str],
                      progress: Callable[[str], None] = _print) -> Dict[str, Any]:
    """Render the source views, pretrain both stand-ins, write ``names["depth_anything"]`` and
    ``names["medsam"]`` (file names under ``out_dir``) and the manifest; returns the manifest."""
    if settings.num_threads > 0:
        torch.set_num_threads(settings.num_threads)
    torch.set_flush_denormal(True)  # LayerScale's 1e-5 gains make denormals that slow CPU steps
    start = time.time()
    log_lines: List[Dict[str, Any]] = []

    def log(record: Dict[str, Any]) -> None:
        log_lines.append(record)
        progress(" ".join(f"{k} {v}" for k, v in record.items()))

    domain = settings.domain
    views = render_source_views(domain, settings.views, settings.seed, progress)
    val = render_source_views(domain, settings.val_views, settings.seed + 1000)
    render_seconds = time.time() - start
    depth_net = pretrain_depth_anything(views, val, settings, log)
    check_depth_output_varies(depth_net, val, settings.baseline_size)
    encoder = pretrain_medsam(views, val, settings, log)
    os.makedirs(out_dir, exist_ok=True)
    files = {}
    for key, state in (("depth_anything", depth_net.state_dict()), ("medsam", sam_checkpoint_state(encoder))):
        path = os.path.join(out_dir, names[key])
        save_state(state, path)
        files[key] = {"file": names[key], "sha256": sha256_of(path), "bytes": os.path.getsize(path),
                      "tensors": len(state), "parameters": int(sum(v.numel() for v in state.values()))}
    manifest = {"settings": settings.as_dict(), "files": files, "log": log_lines,
                "seconds": {"render": round(render_seconds, 1), "total": round(time.time() - start, 1)},
                "machine": {"torch": torch.__version__, "python": platform.python_version(),
                            "threads": torch.get_num_threads()}}
    write_json(os.path.join(out_dir, STANDIN_MANIFEST), manifest, indent=2)
    return manifest
