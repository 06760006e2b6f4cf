"""The EndoUFM Trainer (monodepth2's ``Trainer``, with resume, seeds and DDP).

One step, as data sees it (paper §III, REFERENCE §4-5):

    disp_s           = DepthNet(I_0)                                  s = 0..3
    T_{0->f}         = PoseNet(I_f, I_0)^-1  (f < 0)  |  PoseNet(I_0, I_f)  (f > 0)
    R_f, S_f         = DecompositionNet(I_f)                          f in frame_ids
    grid_{f,s}       = project(backproject(depth(disp_s), K^-1), K, T_{0->f})
    I^_{f->0}        = warp(R_f) * clamp(warp(S_f) + Phi_L(|I_0 - warp(I_f)| * M), 0, 1)
    total            = endoufm.losses.total_loss(...)

Run folder ``<log_dir>/<model_name>/``: ``opts.json``, TensorBoard events, ``models/weights_<epoch>/``,
``models/weights_last/`` and ``models/best.json`` (model selection on the val split).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import time
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from . import devices, geometry, losses
from .checkpoints import (
    NETWORK_NAMES,
    build_seeded,
    load_network_state,
    load_torch_file,
    rng_state,
    save_networks,
    set_rng_state,
)
from .datasets.splits import DatasetError
from .distributed import convert_to_global_batchnorm
from .errors import CheckpointNotFoundError, NonFiniteError, disk_error
from .options import RESUME_MAY_CHANGE, OptionsError, load_options, resolve_device, save_options
from .training.run_folder import RunFolder, RunFolderError, epoch_name


class NonFiniteLossError(NonFiniteError):
    """A loss term became NaN or infinite; the message names the step and the terms."""





# --------------------------------------------------------------------------------------------------
# data order: the same global batches for 1 or N processes, and for a resumed run
# --------------------------------------------------------------------------------------------------


class GlobalBatchSampler(Sampler):
    """Yields ``(index, sample_seed)`` pairs of this rank's share of each global batch.

    The permutation of epoch ``e`` is drawn from ``(seed, e)``; global batch ``k`` is ``perm[kB:(k+1)B]`` and
    rank ``r`` of ``W`` takes its positions ``r, r+W, ...``. So one process with batch ``B`` and ``W``
    processes with ``B/W`` each see the same samples, with the same per-sample augmentation seeds, and a
    resumed run can skip the batches it already did (``start_batch``).
    """

    def __init__(self, num_samples: int, global_batch: int, seed: int, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1, drop_last: bool = True):
        if global_batch % world_size:
            raise OptionsError(f"--batch_size {global_batch} is not divisible by the {world_size} processes")
        self.n, self.batch, self.seed, self.shuffle = num_samples, global_batch, seed, shuffle
        self.rank, self.world, self.drop_last = rank, world_size, drop_last
        self.epoch, self.start_batch = 0, 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    def num_batches(self) -> int:
        return self.n // self.batch if self.drop_last else math.ceil(self.n / self.batch)

    def __len__(self) -> int:
        return (self.num_batches() - self.start_batch) * (self.batch // self.world)

    def __iter__(self) -> Iterator:
        g = torch.Generator().manual_seed(self.seed * 1000003 + self.epoch)
        perm = torch.randperm(self.n, generator=g) if self.shuffle else torch.arange(self.n)
        seeds = torch.randint(0, 2**31 - 1, (self.n,), generator=g)
        for k in range(self.start_batch, self.num_batches()):
            batch = perm[k * self.batch:(k + 1) * self.batch]
            for pos in range(self.rank, len(batch), self.world):
                i = int(batch[pos])
                yield i, int(seeds[i])


class SeededSamples(Dataset):
    """Wraps a dataset: item ``(index, seed)`` seeds Python, NumPy and torch, then returns ``dataset[index]``.

    The augmentation of a sample therefore depends only on its seed, not on the worker or process.
    """

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        index, seed = item if isinstance(item, tuple) else (item, item)
        random.seed(seed)
        np.random.seed(seed % (2**32))
        torch.manual_seed(seed)
        return self.dataset[index]


# --------------------------------------------------------------------------------------------------
# distributed helpers
# --------------------------------------------------------------------------------------------------


def distributed_env() -> Dict[str, int]:
    return {"rank": int(os.environ.get("RANK", 0)), "world_size": int(os.environ.get("WORLD_SIZE", 1)),
            "local_rank": int(os.environ.get("LOCAL_RANK", 0))}


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


# --------------------------------------------------------------------------------------------------
# the model step
# --------------------------------------------------------------------------------------------------


def predict_poses(pose_net: nn.Module, inputs: Dict, frame_ids: List[int]) -> Dict[int, torch.Tensor]:
    """``T_{0->f}`` (B×4×4) for every source frame, monodepth2's convention (REFERENCE §4)."""
    poses = {}
    for f in frame_ids[1:]:
        if f < 0:
            axisangle, translation = pose_net(inputs[("color_aug", f, 0)], inputs[("color_aug", 0, 0)])
        else:
            axisangle, translation = pose_net(inputs[("color_aug", 0, 0)], inputs[("color_aug", f, 0)])
        poses[f] = geometry.transformation_from_parameters(axisangle, translation, invert=f < 0)
    return poses


def source_disparities(depth_net: nn.Module, inputs: Dict, frame_ids: List[int]) -> Dict[Any, torch.Tensor]:
    """``{("disp_source", f): B×1×H×W}``: the depth net's scale-0 disparity of every source frame (one call)."""
    B = inputs[("color_aug", 0, 0)].shape[0]
    sources = depth_net(torch.cat([inputs[("color_aug", f, 0)] for f in frame_ids[1:]], 0))[("disp", 0)]
    return {("disp_source", f): sources[i * B:(i + 1) * B] for i, f in enumerate(frame_ids[1:])}


def forward_networks(nets: Dict[str, nn.Module], inputs: Dict, opts: argparse.Namespace) -> Dict[Any, Any]:
    """Depth of the target, poses to the sources, decomposition of every frame (one batched call)."""
    frame_ids = list(opts.frame_ids)
    target = inputs[("color_aug", 0, 0)]
    B = target.shape[0]
    outputs: Dict[Any, Any] = dict(nets["depth"](target))
    outputs["poses"] = predict_poses(nets["pose"], inputs, frame_ids)
    if getattr(opts, "lambda_gc", 0.0) > 0:  # the sources' depth, for the depth-consistency loss
        outputs.update(source_disparities(nets["depth"], inputs, frame_ids))
    if opts.loss_variant == "monodepth2":  # the photometric control: no decomposition in the step
        return outputs
    frames = torch.cat([inputs[("color_aug", f, 0)] for f in frame_ids], 0)
    reflectance, shading = nets["decomposition"](frames)
    for i, f in enumerate(frame_ids):
        outputs[("reflectance", f)] = reflectance[i * B:(i + 1) * B]
        outputs[("shading", f)] = shading[i * B:(i + 1) * B]
    return outputs


def compute_losses(nets: Dict[str, nn.Module], inputs: Dict, outputs: Dict, opts: argparse.Namespace
                   ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """Every loss term in fp32 (autocast off: projection needs fp32), then ``losses.total_loss``.

    Network outputs in a reduced precision (``--amp``) are cast to fp32; fp32 and float64 stay as they are.
    The targets are the colour-augmented frames, as in the authors' code. ``--loss_variant monodepth2``:
    :func:`monodepth2_losses` instead. ``--lambda_gc`` > 0 adds λ_gc·L_gc (:func:`geometric_consistency_loss`)
    to either.
    """
    if opts.loss_variant == "monodepth2":
        total, terms = monodepth2_losses(inputs, outputs, opts)
    else:
        total, terms = endoufm_losses(nets, inputs, outputs, opts)
    if getattr(opts, "lambda_gc", 0.0) > 0:
        gc = geometric_consistency_loss(inputs, outputs, opts)
        total = total + opts.lambda_gc * gc
        terms = dict(terms, L_gc=gc.detach(), total=total.detach())
    return total, terms


def geometric_consistency_loss(inputs: Dict, outputs: Dict, opts: argparse.Namespace) -> torch.Tensor:
    """``--lambda_gc``'s term: :func:`losses.geometric_consistency` of the scale-0 target depth against each
    source's predicted depth, averaged over the sources; autocast off, reduced precision cast to fp32."""
    frame_ids = list(opts.frame_ids)
    with devices.autocast_disabled(inputs[("color_aug", 0, 0)].device):
        h, w = inputs[("color_aug", 0, 0)].shape[-2:]

        def depth_of(disp):
            return geometry.disp_to_depth(geometry.upsample_to(_at_least_fp32(disp), (h, w)), opts.min_depth,
                                          opts.max_depth)[1]

        depth_t = depth_of(outputs[("disp", 0)])
        return losses.mean_over_sources([
            losses.geometric_consistency(depth_t, depth_of(outputs[("disp_source", f)]), inputs[("K", 0)],
                                         inputs[("inv_K", 0)], _at_least_fp32(outputs["poses"][f]))
            for f in frame_ids[1:]])


def validation_depth_consistency(depth_net: nn.Module, inputs: Dict, outputs: Dict, opts: argparse.Namespace
                                 ) -> torch.Tensor:
    """The selection criterion ``depth_consistency`` (scalar): :func:`geometric_consistency_loss` with the depth
    net's prediction on each source (:func:`source_disparities`, run here unless the step already did)."""
    if ("disp_source", opts.frame_ids[1]) not in outputs:
        outputs = {**outputs, **source_disparities(depth_net, inputs, list(opts.frame_ids))}
    return geometric_consistency_loss(inputs, outputs, opts)


def endoufm_losses(nets: Dict[str, nn.Module], inputs: Dict, outputs: Dict, opts: argparse.Namespace
                   ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """The paper's losses (eq. (7)): L_ds, L_ms and L_a at every scale through Φ_L, L_mes; fp32 (autocast off)."""
    frame_ids = list(opts.frame_ids)
    with devices.autocast_disabled(inputs[("color_aug", 0, 0)].device):
        out = {k: (_at_least_fp32(v) if torch.is_tensor(v) else v) for k, v in outputs.items()}
        poses = {f: _at_least_fp32(T) for f, T in outputs["poses"].items()}
        target = inputs[("color_aug", 0, 0)]
        l_ds = losses.decomposition_loss_frames([inputs[("color_aug", f, 0)] for f in frame_ids],
                                                [out[("reflectance", f)] for f in frame_ids],
                                                [out[("shading", f)] for f in frame_ids], opts.ssim_weight)
        K, inv_K = inputs[("K", 0)], inputs[("inv_K", 0)]
        per_scale = []
        for s in opts.scales:
            ms_terms, a_terms = [], []
            for f in frame_ids[1:]:
                terms = losses.source_terms(out[("disp", s)], K, inv_K, poses[f], target, out[("reflectance", 0)],
                                            inputs[("color_aug", f, 0)], out[("reflectance", f)],
                                            out[("shading", f)], nets["adjust"], opts.min_depth, opts.max_depth,
                                            opts.ssim_weight, opts.detach_adjust_input)
                ms_terms.append(terms["ms"])
                a_terms.append(terms["a"])
                if s == 0:
                    outputs[("synth", f)] = terms["image"]
                    outputs[("valid", f)] = terms["valid"]
            per_scale.append({"ms": losses.mean_over_sources(ms_terms), "a": losses.mean_over_sources(a_terms)})
        l_mes = None
        if opts.lambda_mes > 0:
            l_mes = losses.mask_guided_smoothness(out[("disp", 0)], target, inputs[("mask", 0)],
                                                  variant=opts.mes_variant, min_pixels=opts.mes_min_pixels)
        return losses.total_loss(per_scale, l_ds, l_mes, losses.LossWeights.from_options(opts))


def format_val_line(epoch: int, result: Dict[str, float]) -> str:
    """The printed validation line: the loss totals and the depth metrics once each (per-scale loss terms
    ``L_x/scaleK`` go to TensorBoard only); depth errors in the GT's units (mm)."""
    names = sorted((k for k in result if "/scale" not in k and not k.startswith("depth/")),
                   key=lambda k: (k != "total", k))
    losses_part = ", ".join(f"{k} {result[k]:.4f}" for k in names)
    depth = [(k.split("/", 1)[1], v) for k, v in result.items() if k.startswith("depth/")]
    units = {"sq_rel": " mm", "rmse": " mm", "abs_diff": " mm"}
    depth_part = ", ".join(f"{k} {v:.4f}{units.get(k, '')}" for k, v in depth)
    return f"epoch {epoch} val: {losses_part}" + (f" | depth (median-scaled): {depth_part}" if depth_part else "")


def _at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    return t.float() if t.is_floating_point() and t.dtype in (torch.float16, torch.bfloat16) else t


def monodepth2_losses(inputs: Dict, outputs: Dict, opts: argparse.Namespace
                      ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """The photometric control (``--loss_variant monodepth2``): ``losses.monodepth2_loss`` on the raw frames
    ``("color", f, s)`` as monodepth2 (the networks saw the colour-augmented ones); autocast off and reduced
    precision outputs cast to fp32, as :func:`compute_losses`."""
    frame_ids = list(opts.frame_ids)
    with devices.autocast_disabled(inputs[("color", 0, 0)].device):
        disps = {s: _at_least_fp32(outputs[("disp", s)]) for s in opts.scales}
        targets = {s: inputs[("color", 0, s)] for s in opts.scales}
        maps: Dict[str, Any] = {}
        total, terms = losses.monodepth2_loss(disps, inputs[("K", 0)], inputs[("inv_K", 0)],
                                              [_at_least_fp32(outputs["poses"][f]) for f in frame_ids[1:]], targets,
                                              [inputs[("color", f, 0)] for f in frame_ids[1:]], opts.min_depth,
                                              opts.max_depth, opts.ssim_weight, opts.disparity_smoothness,
                                              automask=opts.automask, maps=maps)
    for f, warped in zip(frame_ids[1:], maps["warped"]):
        outputs[("synth", f)] = warped
    return total, terms


def validation_photometric_error(inputs: Dict, outputs: Dict, opts: argparse.Namespace) -> torch.Tensor:
    """The selection criterion ``photometric`` (scalar): the mean over pixels of the per-pixel minimum over the
    sources of pe(I_0, warp(I_f)) on the raw frames under the predicted scale-0 depth and poses; no
    decomposition, no Phi_L, no auto-masking (so it cannot be lowered by the synthesis explaining the warp
    error away). Autocast off, as :func:`compute_losses`."""
    frame_ids = list(opts.frame_ids)
    with devices.autocast_disabled(inputs[("color", 0, 0)].device):
        errors, _ = losses.reprojection_errors(
            _at_least_fp32(outputs[("disp", 0)]), inputs[("K", 0)], inputs[("inv_K", 0)],
            [_at_least_fp32(outputs["poses"][f]) for f in frame_ids[1:]], inputs[("color", 0, 0)],
            [inputs[("color", f, 0)] for f in frame_ids[1:]], opts.min_depth, opts.max_depth, opts.ssim_weight)
        return losses.min_reprojection(errors)[0].mean()


def process_batch(nets: Dict[str, nn.Module], inputs: Dict, opts: argparse.Namespace
                  ) -> Tuple[Dict[Any, Any], torch.Tensor, Dict[str, torch.Tensor]]:
    """Forward all networks on one batch; returns (outputs, total loss, named loss terms)."""
    outputs = forward_networks(nets, inputs, opts)
    total, terms = compute_losses(nets, inputs, outputs, opts)
    return outputs, total, terms


def mask_perturbation_rng(seed: int, step: int) -> torch.Generator:
    """The CPU generator of step ``step``'s online mask perturbation (``--mask_perturbation online``): a
    function of (seed, step) alone, so a resumed run and every DDP process draw the same perturbation."""
    state = np.random.SeedSequence([int(seed), 0x4D41534B, int(step)]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state))


def options_for_epoch(opts: argparse.Namespace, epoch: int) -> argparse.Namespace:
    """The options the steps of epoch ``epoch`` use: ``--lambda_gc`` applies from ``--gc_start_epoch`` on (a
    copy with ``lambda_gc = 0`` before it, so neither the term nor the sources' depth is computed)."""
    if getattr(opts, "lambda_gc", 0.0) > 0 and epoch < getattr(opts, "gc_start_epoch", 0):
        early = argparse.Namespace(**vars(opts))
        early.lambda_gc = 0.0
        return early
    return opts


class EndoUFMModel(nn.Module):
    """The four networks as one module, so one DDP wrapper covers a whole step."""

    def __init__(self, nets: Dict[str, nn.Module], opts: argparse.Namespace):
        super().__init__()
        self.nets = nn.ModuleDict(nets)
        self.opts = opts

    def forward(self, inputs: Dict):
        return process_batch(self.nets, inputs, self.opts)


move_to = devices.move_to  # non-blocking copies only to a CUDA device


def build_lr_scheduler(optimizer: torch.optim.Optimizer, opts: argparse.Namespace
                       ) -> torch.optim.lr_scheduler.MultiStepLR:
    """``MultiStepLR(optimizer, --lr_milestones, --scheduler_gamma)``, stepped once at the end of each epoch:
    the lr of epoch e is ``learning_rate · gamma^(number of milestones <= e)`` (ref: milestones [10])."""
    milestones = [int(m) for m in (opts.lr_milestones or [])]
    if any(m < 1 for m in milestones) or milestones != sorted(set(milestones)):
        raise ValueError(f"option lr_milestones: expected increasing epoch numbers >= 1, got {milestones}")
    return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, opts.scheduler_gamma)


# --------------------------------------------------------------------------------------------------
# Trainer
# --------------------------------------------------------------------------------------------------


class Trainer:
    """Trains EndoUFM from options (see ``endoufm.options``); ``Trainer(opts).train()``."""

    def __init__(self, opts: argparse.Namespace, datasets: Optional[Dict[str, Dataset]] = None):
        self.opts = opts
        env = distributed_env()
        self.rank, self.world_size = env["rank"], env["world_size"]
        self.distributed = self.world_size > 1
        if opts.device == "auto" and torch.cuda.is_available():
            self.device = torch.device("cuda", env["local_rank"])
        else:
            self.device = resolve_device(opts)
        if self.distributed and not dist.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            dist.init_process_group(backend)
        if opts.num_threads > 0:
            torch.set_num_threads(opts.num_threads)
        torch.set_flush_denormal(True)  # saturated sigmoids make denormals that slow CPU steps 2-3x
        seed_everything(opts.seed)

        self.folder = RunFolder.of(opts.log_dir, opts.model_name)
        self.run_dir, self.models_dir = self.folder.run_dir, self.folder.models_dir
        self.is_main = self.rank == 0
        self._prepare_run_folder()

        devices.check_execution_options(opts, self.device, training=True)
        self.nets = build_seeded(opts, NETWORK_NAMES)
        if opts.load_weights_folder:
            for name, net in self.nets.items():
                load_network_state(net, os.path.join(opts.load_weights_folder, f"{name}.pth"))
        for net in self.nets.values():
            net.to(self.device)
        devices.compile_networks(self.nets, opts)
        self.params = [p for net in self.nets.values() for p in net.trainable_parameters()]
        self.optimizer = torch.optim.Adam(self.params, lr=opts.learning_rate, betas=(0.9, 0.999))
        self.scheduler = build_lr_scheduler(self.optimizer, opts)
        if opts.mask_perturbation == "online" and opts.lambda_mes <= 0:
            raise ValueError("option mask_perturbation online perturbs the SAM label maps of L_mes: it needs "
                             "--lambda_mes > 0 (no masks are loaded otherwise)")
        self.model = EndoUFMModel(self.nets, opts)
        self.step_model: nn.Module = self.model
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            if opts.sync_bn and self.device.type == "cuda":
                self.model = nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
            elif opts.sync_bn:
                convert_to_global_batchnorm(self.model)
            self.nets = dict(self.model.nets)
            # DV-LoRA switches which tensors train mid-run: DDP must then tolerate unused parameters
            phased = "dvlora" in (opts.depth_adapter, opts.decomp_adapter) or opts.loss_variant == "monodepth2"
            self.step_model = nn.parallel.DistributedDataParallel(self.model, device_ids=ids,
                                                                  find_unused_parameters=phased)

        if datasets is None:
            from .datasets import build_dataset

            datasets = {"train": build_dataset(opts, "train", is_train=True),
                        "val": build_dataset(opts, "val", is_train=False)}
        self.datasets = datasets
        self.sampler = GlobalBatchSampler(len(datasets["train"]), opts.batch_size, opts.seed, shuffle=True,
                                          rank=self.rank, world_size=self.world_size)
        if self.sampler.num_batches() == 0:
            raise DatasetError(f"the training split has {len(datasets['train'])} samples, fewer than "
                               f"--batch_size {opts.batch_size}")
        self.epoch, self.step, self.start_batch = 0, 0, 0
        self.skipped = 0  # steps skipped with --skip_nonfinite (counted in self.step, not trained)
        self.best = None
        self.train_loader: Optional[DataLoader] = None
        self.val_loader: Optional[DataLoader] = None
        if opts.resume:
            self._resume(opts.resume)
        self.writer = None
        if self.is_main:
            os.makedirs(self.models_dir, exist_ok=True)
            save_options(opts, self.run_dir)
            if opts.resume:
                self._trim_losses_log()
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(self.run_dir)
        self.history: List[Dict[str, float]] = []  # per-step losses of this process (tests, resume checks)

    # ---------------------------------------------------------------------------------------------

    def _loader(self, dataset: Dataset, sampler, batch_size: int) -> DataLoader:
        workers = self.opts.num_workers
        return DataLoader(SeededSamples(dataset), batch_size=batch_size, sampler=sampler, num_workers=workers,
                          pin_memory=devices.pin_memory(self.device), persistent_workers=workers > 0,
                          drop_last=False)

    def set_train(self, train: bool = True) -> None:
        for net in self.nets.values():
            net.train(train)

    def train(self) -> List[Dict[str, float]]:
        opts = self.opts
        start = time.time()
        done = False
        for epoch in range(self.epoch, opts.num_epochs):
            self.epoch = epoch
            self.model.opts = options_for_epoch(opts, epoch)  # the step's (and this epoch's val) options
            done = self._stop_on_data_error(self.run_epoch)
            if done:
                break
            self.epoch = epoch + 1
            self.scheduler.step()
            self.start_batch = 0
            val = self._stop_on_data_error(self.validate)
            if self.is_main:
                is_best = self._select(epoch, val)
                if (epoch + 1) % opts.save_frequency == 0 or is_best:  # the selected epoch is always kept
                    self.save_checkpoint(self.folder.epoch(epoch))
                if is_best:  # the record after the checkpoint it names
                    self._write_best()
                self.save_checkpoint(self.folder.last)
        if done and self.is_main:
            self.save_checkpoint(self.folder.last)
        if self.is_main:
            skipped = f" ({self.skipped} more skipped: non-finite loss)" if self.skipped else ""
            print(f"training finished: {self.step - self.skipped} optimiser steps{skipped} in "
                  f"{time.time() - start:.1f} s; run folder {self.run_dir}")
        if self.writer is not None:
            self.writer.close()
        return self.history

    def run_epoch(self) -> bool:
        """One epoch (from ``self.start_batch``); returns True when ``--max_steps`` is reached."""
        from tqdm import tqdm

        opts = self.opts
        self.set_train(True)
        self.sampler.set_epoch(self.epoch, self.start_batch)
        if self.train_loader is None:  # built once: persistent workers stay alive across epochs
            self.train_loader = self._loader(self.datasets["train"], self.sampler,
                                             opts.batch_size // self.world_size)
        bar = tqdm(self.train_loader, total=self.sampler.num_batches() - self.start_batch, disable=not self.is_main,
                   desc=f"epoch {self.epoch}", dynamic_ncols=True)
        for inputs in bar:
            if opts.max_steps and self.step >= opts.max_steps:
                return True
            for net in self.nets.values():
                net.set_step(self.step)
            inputs = move_to(inputs, self.device)
            if opts.mask_perturbation == "online":  # Table XIII: the target's label maps, one draw per batch
                from .masks import perturb_label_maps

                rng = mask_perturbation_rng(opts.seed, self.step)
                inputs[("mask", 0)] = perturb_label_maps(inputs[("mask", 0)], rng)
            buffers = self._snapshot_buffers()  # the forward pass updates BatchNorm statistics
            with devices.autocast(self.device, opts.amp):
                outputs, total, terms = self.step_model(inputs)
            bad = [k for k, v in terms.items() if not torch.isfinite(v.detach()).all()]
            if not torch.isfinite(total.detach()):
                bad = bad or ["total"]
            self.optimizer.zero_grad(set_to_none=True)
            if not bad:
                total.backward()
                if not self._gradients_finite():
                    bad = ["gradients"]
            if bad:  # the step leaves every parameter and buffer as it was before it
                self._restore_buffers(buffers)
                self.optimizer.zero_grad(set_to_none=True)
                where = f"step {self.step + 1} (epoch {self.epoch})"  # 1-based, as losses.jsonl
                msg = (f"non-finite gradients at {where}" if bad == ["gradients"]
                       else f"non-finite loss at {where} in {', '.join(bad)}")
                if opts.skip_nonfinite:
                    if self.is_main:
                        print(msg + ": step skipped (--skip_nonfinite), weights unchanged")
                    self.step += 1
                    self.start_batch += 1
                    self.skipped += 1
                    continue
                if self.is_main:
                    self.save_checkpoint(self.folder.last)
                raise NonFiniteLossError(msg + f"; the weights before this step are in {self.models_dir}/weights_last "
                                         "(--skip_nonfinite skips such steps)")
            lr = self.optimizer.param_groups[0]["lr"]  # the rate this step used
            self.optimizer.step()
            self.step += 1
            self.start_batch += 1
            record = self._reduce_terms(dict(terms, total=total.detach()))
            self.history.append(record)
            if self.is_main:
                log_path = self.folder.losses_log
                try:
                    with open(log_path, "a") as f:
                        f.write(json.dumps(dict(record, step=self.step, epoch=self.epoch, lr=lr)) + "\n")
                except OSError as exc:
                    raise disk_error(log_path, exc) from exc
            bar.set_postfix(loss=f"{record['total']:.4f}", step=self.step)
            if self.is_main and (self.step % opts.log_frequency == 0 or self.step == 1):
                self.log("train", record, inputs, outputs)
        return False

    def _reduce_terms(self, terms: Dict[str, torch.Tensor]) -> Dict[str, float]:
        """Loss terms as floats, averaged over the DDP processes (the global batch's values)."""
        keys = sorted(terms)
        values = torch.stack([terms[k].detach().float().reshape(()) for k in keys])
        if self.distributed:
            dist.all_reduce(values)
            values = values / self.world_size
        return dict(zip(keys, values.tolist()))

    @torch.no_grad()
    def validate(self) -> Optional[Dict[str, float]]:
        """Mean losses (no augmentation) over the val split; depth metrics where the split has GT."""
        opts = self.opts
        dataset = self.datasets.get("val")
        if dataset is None or len(dataset) == 0:
            return None
        self.set_train(False)
        if self.val_loader is None:
            sampler = GlobalBatchSampler(len(dataset), self.world_size, opts.seed, shuffle=False, rank=self.rank,
                                         world_size=self.world_size, drop_last=False)
            self.val_loader = self._loader(dataset, sampler, 1)
        sums: Dict[str, float] = {}
        count = nonfinite = 0
        protocol = self._val_depth_protocol(dataset)
        for inputs in self.val_loader:
            inputs = move_to(inputs, self.device)
            with devices.autocast(self.device, opts.amp):
                outputs, total, terms = process_batch(self.nets, inputs, self.model.opts)
            terms = {k: float(v) for k, v in dict(terms, total=total).items()}
            if not self._outputs_finite(outputs, terms):  # never averaged, and the epoch cannot be selected
                nonfinite += 1
                continue
            terms["photometric"] = float(validation_photometric_error(inputs, outputs, opts))
            terms["depth_consistency"] = float(validation_depth_consistency(self.nets["depth"], inputs, outputs, opts))
            terms["photometric_consistency"] = terms["photometric"] + terms["depth_consistency"]
            if protocol is not None:
                terms.update(self._val_depth_metrics(dataset, inputs, outputs, protocol))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
        sums["nonfinite_batches"] = float(nonfinite)
        if self.distributed:  # ranks may hold different numbers of val samples (even none)
            gathered: List[Any] = [None] * self.world_size
            dist.all_gather_object(gathered, (sums, count))
            sums, count = {}, 0
            for part, n in gathered:
                for k, v in part.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += n
        result = {k: v / max(count, 1) for k, v in sums.items()}
        result["nonfinite_batches"] = sums["nonfinite_batches"]
        if result["nonfinite_batches"] and self.is_main:
            print(f"WARNING: epoch {self.epoch - 1}: {int(result['nonfinite_batches'])} val batch(es) gave "
                  "non-finite outputs: left out of the means, and this epoch cannot be selected as best")
        if self.is_main:
            self.log("val", result)
            print(format_val_line(self.epoch - 1, result))
        self.set_train(True)
        return result

    def _val_depth_protocol(self, dataset: Dataset):
        """The depth-evaluation protocol when the val split has depth GT (else None: losses only)."""
        from .evaluation.depth import eval_protocol

        get_depth = getattr(dataset, "get_depth", None)
        if get_depth is None:
            return None
        try:
            get_depth(0)
        except Exception:  # noqa: BLE001 - no GT for this split: validate on the losses alone
            return None
        return eval_protocol(self.opts.dataset)

    def _val_depth_metrics(self, dataset: Dataset, inputs: Dict, outputs: Dict, protocol) -> Dict[str, float]:
        """Median-scaled depth metrics (``endoufm.evaluation.depth``) of the batch's frames, ``depth/<name>``."""
        from .evaluation.depth import evaluate_frame

        scaled, _ = geometry.disp_to_depth(outputs[("disp", 0)], self.opts.min_depth, self.opts.max_depth)
        result: Dict[str, float] = {}
        for j, index in enumerate(inputs["index"].tolist()):
            frame = evaluate_frame(scaled[j, 0].float().cpu().numpy(), dataset.get_depth(index), protocol)
            if frame.metrics is not None:
                for k, v in frame.metrics.__dict__.items():
                    result[f"depth/{k}"] = result.get(f"depth/{k}", 0.0) + v / len(inputs["index"])
        return result

    def _select(self, epoch: int, val: Optional[Dict[str, float]]) -> bool:
        """Model selection on the val split, never on test: the lowest val value of the
        ``--selection_metric`` (:meth:`_selection_key`), kept in ``self.best``; ``_write_best`` writes it to
        ``models/best.json`` once the checkpoint it names exists. Returns whether this epoch is the new best."""
        if val is None:
            return False
        key = self._selection_key(val)
        if key not in val or not math.isfinite(val[key]) or val.get("nonfinite_batches", 0):
            return False  # a value from non-finite outputs is never selected
        if self.best is None or val[key] < self.best["value"]:
            self.best = {"epoch": epoch, "weights": epoch_name(epoch), "criterion": f"val {key}",
                         "value": val[key]}
            return True
        return False

    def _write_best(self) -> None:
        """``models/best.json`` (atomically), written after the checkpoint it names."""
        self.folder.write_best(self.best)

    def _selection_key(self, val: Dict[str, float]) -> str:
        """The val entry ``--selection_metric`` names: ``depth/abs_rel``, ``photometric``, ``depth_consistency``,
        ``photometric_consistency`` (their sum) or ``total``; ``auto`` = ``depth/abs_rel`` when the val split has
        depth GT, else ``photometric_consistency`` (docs/training.md: the criteria measured on a lit scene)."""
        metric = self.opts.selection_metric
        if metric == "auto":
            return "depth/abs_rel" if "depth/abs_rel" in val else "photometric_consistency"
        key = {"abs_rel": "depth/abs_rel", "val_loss": "total"}.get(metric, metric)
        if key not in val:
            raise ValueError(f"--selection_metric {metric}: the val split has no depth GT to compute "
                             "depth/abs_rel (use auto, photometric_consistency, photometric, depth_consistency or "
                             "val_loss)")
        return key

    # ---------------------------------------------------------------------------------------------

    def log(self, mode: str, terms: Dict[str, float], inputs: Optional[Dict] = None,
            outputs: Optional[Dict] = None) -> None:
        if self.writer is None:
            return
        for k, v in terms.items():
            self.writer.add_scalar(f"{mode}/{k}", v, self.step)
        self.writer.add_scalar(f"{mode}/lr", self.optimizer.param_groups[0]["lr"], self.step)
        if inputs is None or outputs is None:
            return
        j = 0
        self.writer.add_image(f"{mode}/input", inputs[("color_aug", 0, 0)][j].clamp(0, 1), self.step)
        disp = outputs[("disp", 0)][j]
        self.writer.add_image(f"{mode}/disp", disp / disp.max().clamp_min(1e-8), self.step)
        if ("reflectance", 0) in outputs:  # not run by --loss_variant monodepth2
            self.writer.add_image(f"{mode}/reflectance", outputs[("reflectance", 0)][j].clamp(0, 1), self.step)
            self.writer.add_image(f"{mode}/shading", outputs[("shading", 0)][j].clamp(0, 1), self.step)
        for f in self.opts.frame_ids[1:]:
            self.writer.add_image(f"{mode}/synth_{f}", outputs[("synth", f)][j].clamp(0, 1), self.step)
        if ("mask", 0) in inputs:
            labels = inputs[("mask", 0)][j].float()
            self.writer.add_image(f"{mode}/mask", (labels % 17 / 16.0)[None], self.step)

    def training_state(self) -> Dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "epoch": self.epoch, "step": self.step, "start_batch": self.start_batch, "best": self.best,
                "skipped": self.skipped, "rng": rng_state()}

    def save_checkpoint(self, folder: str) -> None:
        save_networks(folder, self.nets, self.opts, trainable_only=self.opts.save_trainable_only,
                      training_state=self.training_state())

    def _resume(self, which: str) -> None:
        requested = self.folder.last if which == "last" else which
        folder = self.folder.resume_folder(which)
        if folder is None:
            raise CheckpointNotFoundError(f"--resume: {os.path.join(requested, 'training_state.pth')} not found "
                                          "(a training checkpoint has models/weights_last/training_state.pth)")
        if folder != requested and self.is_main:
            print(f"--resume: {requested} is missing (a save was killed between its two renames); resuming from "
                  f"the previous complete checkpoint {folder}")
        self._check_resume_options(folder)
        state_path = os.path.join(folder, "training_state.pth")
        for name, net in self.nets.items():
            load_network_state(net, os.path.join(folder, f"{name}.pth"))
        state = load_torch_file(state_path, weights_only=False)  # our own file: RNG states are not tensors
        milestones = self.scheduler.milestones
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scheduler.milestones = milestones  # those of this run's options (--num_epochs may grow)
        self.epoch, self.step, self.start_batch = state["epoch"], state["step"], state["start_batch"]
        self.best = state.get("best")
        self.skipped = state.get("skipped", 0)
        set_rng_state(state["rng"])
        if self.is_main:
            print(f"resumed from {folder}: epoch {self.epoch}, step {self.step}")

    # --------------------------------------------------------------------------------------- reliability

    def _prepare_run_folder(self) -> None:
        """A new run (no ``--resume``) refuses a run folder that holds a run, unless ``--overwrite``, which
        deletes that folder first (only if it looks like a run folder: it has ``opts.json``)."""
        opts = self.opts
        if opts.resume:
            return
        markers = self.folder.run_markers()
        if self.distributed:
            dist.barrier()  # every rank has looked before anything is deleted or written: they all decide alike
        self.folder.refuse_or_clear(markers, bool(getattr(opts, "overwrite", False)), delete=self.is_main)
        if self.distributed:
            dist.barrier()  # no rank writes into the folder before it is cleared

    def _check_resume_options(self, folder: str) -> None:
        """Refuse a ``--resume`` whose options differ from the run's (``folder/opts.json``) in anything but
        ``RESUME_MAY_CHANGE``: the restored optimiser and scheduler would silently train with the old values."""
        stored = vars(load_options(folder))
        now = vars(self.opts)

        def norm(v: Any) -> Any:
            return [norm(x) for x in v] if isinstance(v, (list, tuple)) else v

        changed = sorted(k for k in stored if k in now and k not in RESUME_MAY_CHANGE
                         and norm(stored[k]) != norm(now[k]))
        if changed:
            diffs = "; ".join(f"--{k} {stored[k]} (run) vs {now[k]} (now)" for k in changed[:8])
            raise RunFolderError(f"--resume: options differ from the run's {os.path.join(folder, 'opts.json')}: "
                                 f"{diffs}. Resume with the run's values, or start a new run (another "
                                 f"--model_name, --load_weights_folder {folder} to start from its weights). A resume "
                                 f"may change only: {', '.join(sorted(RESUME_MAY_CHANGE - {'resume'}))}")

    def _trim_losses_log(self) -> None:
        """Cut ``losses.jsonl`` back to the resumed step (the steps redone are logged again; a line cut by a
        kill is dropped)."""
        self.folder.trim_losses_log(self.step)

    def _snapshot_buffers(self) -> List[Tuple[torch.Tensor, torch.Tensor]]:
        """(buffer, copy) of every buffer of every network (BatchNorm statistics: ~10k numbers at paper size)."""
        return [(b, b.detach().clone()) for net in self.nets.values() for b in net.buffers()]

    @staticmethod
    def _restore_buffers(snapshot: List[Tuple[torch.Tensor, torch.Tensor]]) -> None:
        with torch.no_grad():
            for buffer, saved in snapshot:
                buffer.copy_(saved)

    def _gradients_finite(self) -> bool:
        grads = [p.grad for p in self.params if p.grad is not None]
        if not grads:
            return True
        return bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())

    @staticmethod
    def _outputs_finite(outputs: Dict[Any, Any], terms: Dict[str, float]) -> bool:
        """Losses, disparities and poses of a val batch all finite."""
        if not all(math.isfinite(v) for v in terms.values()):
            return False
        tensors = [v for k, v in outputs.items() if isinstance(k, tuple) and k[0] == "disp"]
        tensors += list(outputs.get("poses", {}).values())
        return all(bool(torch.isfinite(t).all()) for t in tensors)

    def _stop_on_data_error(self, fn):
        """Run ``fn``; a file that fails to decode mid-run stops training with its name, after ``weights_last``
        is saved (the state after the last completed step: ``--resume`` continues from it)."""
        try:
            return fn()
        except DatasetError as exc:
            text = str(exc)
            if "DatasetError: " in text:  # re-raised from a DataLoader worker, with the worker's traceback
                text = text.rsplit("DatasetError: ", 1)[1].strip()
            saved = ""
            if self.is_main:
                self.save_checkpoint(self.folder.last)
                saved = f"; weights_last saved after step {self.step}: fix the file, then continue with --resume"
            raise DatasetError(text + saved) from None
