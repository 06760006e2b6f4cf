"""The EndoUFM ``Trainer`` (monodepth2's ``Trainer``, with resume, seeds and DDP): its set-up, the epoch loop,
logging (TensorBoard, ``losses.jsonl``), checkpoints and the resume rules, and the learning-rate schedule
(``build_lr_scheduler``).

One step is ``training.step``; the data order ``training.sampling``; model selection on the val split
``training.selection``; the run folder ``<log_dir>/<model_name>/`` and its files ``training.run_folder``; the
signal flag ``training.preemption``; the process group ``endoufm.distributed``. Each step ends with one
all-reduce of the fault and stop flags, so DDP ranks skip, stop or save together. See docs/training.md.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from .. import devices
from ..checkpoints import (
    NETWORK_NAMES,
    initial_networks,
    load_network_state,
    load_torch_file,
    rng_state,
    save_networks,
    set_rng_state,
    starting_networks,
)
from ..datasets import build_dataset
from ..datasets.splits import DatasetError
from ..distributed import ProcessGroup, data_parallel
from ..errors import CheckpointNotFoundError, Interrupted, NonFiniteError
from ..masks import perturb_label_maps
from ..options import RESUME_MAY_CHANGE, resume_differences, save_options
from . import selection
from .preemption import StopRequest, ignore_stop_signals, signal_name
from .run_folder import TRAINING_STATE, WEIGHTS_LAST, RunFolder, RunFolderError
from .sampling import GlobalBatchSampler, SeededSamples, seed_everything
from .step import (
    EndoUFMModel,
    gradients_finite,
    mask_perturbation_rng,
    options_for_epoch,
    process_batch,
    restore_buffers,
    snapshot_buffers,
    validation_depth_consistency,
    validation_photometric_error,
)

__all__ = ["NonFiniteLossError", "build_lr_scheduler", "Trainer"]


class NonFiniteLossError(NonFiniteError):
    """A loss term became NaN or infinite; the message names the step and the terms."""


class _Stop(Exception):
    """Raised between steps when every process agreed to stop on a signal (``Trainer.train`` catches it)."""


def build_lr_scheduler(optimizer: torch.optim.Optimizer, opts: argparse.Namespace
                       ) -> torch.optim.lr_scheduler.MultiStepLR:
    """``MultiStepLR(optimizer, --lr_milestones, --scheduler_gamma)``, stepped once at the end of each epoch:
    the lr of epoch e is ``learning_rate · gamma^(number of milestones <= e)`` (ref: milestones [10])."""
    milestones = [int(m) for m in (opts.lr_milestones or [])]  # checked with the options (options.checks)
    return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, opts.scheduler_gamma)


class Trainer:
    """Trains EndoUFM from options (see ``endoufm.options``); ``Trainer(opts).train()``."""

    def __init__(self, opts: argparse.Namespace, datasets: Optional[Dict[str, Dataset]] = None):
        self.opts = opts
        self.group = ProcessGroup.from_env()
        self.rank, self.world_size = self.group.rank, self.group.world_size
        self.distributed = self.group.distributed
        self.device = self.group.device(opts)
        self.group.init(self.device)
        if opts.num_threads > 0:
            torch.set_num_threads(opts.num_threads)
        torch.set_flush_denormal(True)  # saturated sigmoids make denormals that slow CPU steps 2-3x
        seed_everything(opts.seed)
        self.loaded_networks = initial_networks(opts, report=self.group.is_main)

        self.folder = RunFolder.of(opts.log_dir, opts.model_name)
        self.run_dir, self.models_dir = self.folder.run_dir, self.folder.models_dir
        self.is_main = self.group.is_main
        self._prepare_run_folder()

        devices.check_execution_options(opts, self.device, training=True)
        self._build_model()
        self._build_data(datasets)
        self.epoch, self.step, self.start_batch = 0, 0, 0
        self.skipped = 0  # steps skipped with --skip_nonfinite (counted in self.step, not trained)
        self.stop = StopRequest()  # SIGTERM / SIGINT: finish the step, save weights_last, stop (train())
        self._stop_agreed = 0  # the signal every process agreed on at the last step (0: none)
        self._last_saved: Optional[Tuple[int, int, int]] = None  # (epoch, step, start_batch) of weights_last
        self.best: Optional[Dict[str, Any]] = None
        self.train_loader: Optional[DataLoader] = None
        self.val_loader: Optional[DataLoader] = None
        if opts.resume:
            self._resume(opts.resume)
        self.writer = None
        if self.is_main:
            os.makedirs(self.models_dir, exist_ok=True)
            save_options(opts, self.run_dir)
            if opts.resume:
                self.folder.trim_losses_log(self.step)
            self.writer = SummaryWriter(self.run_dir)
        self.history: List[Dict[str, float]] = []  # per-step losses of this process (tests, resume checks)

    def _build_model(self) -> None:
        """The networks (seeded build order, then ``--load_weights_folder``), the optimiser and scheduler, and
        the step's model (``EndoUFMModel``; its DDP wrapper when distributed)."""
        opts = self.opts
        self.nets = starting_networks(opts, NETWORK_NAMES, self.loaded_networks)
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
            # DV-LoRA switches which tensors train mid-run: DDP must then tolerate unused parameters
            phased = "dvlora" in (opts.depth_adapter, opts.decomp_adapter) or opts.loss_variant == "monodepth2"
            self.model, self.step_model = data_parallel(self.model, self.device, opts.sync_bn, phased)
            self.nets = dict(self.model.nets)

    def _build_data(self, datasets: Optional[Dict[str, Dataset]]) -> None:
        """The train and val datasets (built from the options unless given) and the train sampler."""
        opts = self.opts
        if datasets is None:
            datasets = {"train": build_dataset(opts, "train", is_train=True),
                        "val": build_dataset(opts, "val", is_train=False)}
        self.datasets = datasets
        self.sampler = GlobalBatchSampler(len(datasets["train"]), opts.batch_size, opts.seed, shuffle=True,
                                          rank=self.rank, world_size=self.world_size)
        if self.sampler.num_batches() == 0:
            raise DatasetError(f"the training split has {len(datasets['train'])} samples, fewer than "
                               f"--batch_size {opts.batch_size}")

    # ---------------------------------------------------------------------------------------------

    def _loader(self, dataset: Dataset, sampler, batch_size: int) -> DataLoader:
        workers = self.opts.num_workers
        return DataLoader(SeededSamples(dataset), batch_size=batch_size, sampler=sampler, num_workers=workers,
                          pin_memory=devices.pin_memory(self.device), persistent_workers=workers > 0,
                          drop_last=False, worker_init_fn=ignore_stop_signals if workers > 0 else None)

    def set_train(self, train: bool = True) -> None:
        for net in self.nets.values():
            net.train(train)

    def train(self) -> List[Dict[str, float]]:
        """Train to ``--num_epochs`` / ``--max_steps``; on SIGTERM or SIGINT stop after the step in flight with
        ``weights_last`` saved at that step and raise ``errors.Interrupted`` (docs/training.md, "Preemption")."""
        self.stop.install()
        try:
            return self._train()
        except _Stop:
            self._interrupted()
            raise AssertionError("unreachable")  # _interrupted raises
        finally:
            self.stop.restore()
            if self.writer is not None:
                self.writer.close()

    def _train(self) -> List[Dict[str, float]]:
        opts = self.opts
        start = time.time()
        done = False
        if opts.snapshot_every_steps and self.step == 0 and self.is_main:
            self.save_checkpoint(self.folder.step(0))  # the initialisation: the learning curve's first point
        for epoch in range(self.epoch, opts.num_epochs):
            self.epoch = epoch
            self.model.opts = options_for_epoch(opts, epoch)  # the step's (and this epoch's val) options
            done = self._stop_on_data_error(self.run_epoch)
            if done:
                break
            val = self._stop_on_data_error(self.validate)  # before the epoch counts as done: a stop in it redoes it
            self.epoch = epoch + 1
            self.scheduler.step()
            self.start_batch = 0
            if self.is_main:
                is_best = self._select(epoch, val)
                if (epoch + 1) % opts.save_frequency == 0 or is_best:  # the selected epoch is always kept
                    self.save_checkpoint(self.folder.epoch(epoch))
                if is_best:  # the record after the checkpoint it names
                    self.folder.write_best(self.best)
                self.save_checkpoint(self.folder.last)
                self.folder.prune_epoch_folders(opts.keep_last_n)  # never the folder best.json names
            if self._agree_stop():  # a signal during validation or the saves: weights_last is this state
                raise _Stop()
        if done and self.is_main:
            self.save_checkpoint(self.folder.last)
        if self.is_main:
            skipped = f" ({self.skipped} more skipped: non-finite loss)" if self.skipped else ""
            print(f"training finished: {self.step - self.skipped} optimiser steps{skipped} in "
                  f"{time.time() - start:.1f} s; run folder {self.run_dir}")
        return self.history

    def run_epoch(self) -> bool:
        """One epoch (from ``self.start_batch``); returns True when ``--max_steps`` is reached."""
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
            inputs = devices.move_to(inputs, self.device)
            if opts.mask_perturbation == "online":  # Table XIII: the target's label maps, one draw per batch
                rng = mask_perturbation_rng(opts.seed, self.step)
                inputs[("mask", 0)] = perturb_label_maps(inputs[("mask", 0)], rng)
            trained = self._train_step(inputs)
            if trained is not None:  # None: skipped (--skip_nonfinite)
                outputs, record = trained
                bar.set_postfix(loss=f"{record['total']:.4f}", step=self.step)
                if self.is_main and (self.step % opts.log_frequency == 0 or self.step == 1):
                    self.log("train", record, inputs, outputs)
            if self._stop_agreed:  # every process saw the same flag in this step's all-reduce
                raise _Stop()
            if opts.snapshot_every_steps and self.step % opts.snapshot_every_steps == 0 and self.is_main:
                self.save_checkpoint(self.folder.step(self.step))
            if opts.save_every_steps and self.step % opts.save_every_steps == 0 and self.is_main:
                self.save_checkpoint(self.folder.last)  # a SIGKILL loses at most --save_every_steps steps
        return False

    def _train_step(self, inputs: Dict) -> Optional[Tuple[Dict[Any, Any], Dict[str, float]]]:
        """Forward, losses, backward and the optimiser step of one batch; (outputs, the logged record), or None
        for a step skipped with ``--skip_nonfinite``. A non-finite loss or gradient leaves every parameter and
        buffer as it was, then is skipped or raises :class:`NonFiniteLossError` after saving weights_last."""
        opts = self.opts
        buffers = snapshot_buffers(self.nets)  # the forward pass updates BatchNorm statistics
        with devices.autocast(self.device, opts.amp):
            outputs, total, terms = self.step_model(inputs)
        bad = [k for k, v in terms.items() if not torch.isfinite(v.detach()).all()]
        if not torch.isfinite(total.detach()):
            bad = bad or ["total"]
        self.optimizer.zero_grad(set_to_none=True)
        if not bad or self.distributed:  # DDP: every rank joins the backward's gradient all-reduce, then all agree
            total.backward()
        loss_ranks, grad_ranks = self._agree_faults(bool(bad), not bad and not gradients_finite(self.params))
        if loss_ranks or grad_ranks:  # the step leaves every parameter and buffer as it was before it
            restore_buffers(buffers)
            self.optimizer.zero_grad(set_to_none=True)
            msg = self._fault_message(bad, loss_ranks, grad_ranks)
            if opts.skip_nonfinite:
                if self.is_main:
                    print(msg + ": step skipped (--skip_nonfinite), weights unchanged")
                self.step += 1
                self.start_batch += 1
                self.skipped += 1
                return None
            if self.is_main:
                self.save_checkpoint(self.folder.last)
            self.group.barrier()  # no rank exits (and has torchrun end the others) before rank 0 saved
            raise NonFiniteLossError(msg + f"; the weights before this step are in {self.folder.last} "
                                     "(--skip_nonfinite skips such steps)")
        lr = self.optimizer.param_groups[0]["lr"]  # the rate this step used
        self.optimizer.step()
        self.step += 1
        self.start_batch += 1
        record = self._reduce_terms(dict(terms, total=total.detach()))
        self.history.append(record)
        if self.is_main:
            self.folder.append_losses(dict(record, step=self.step, epoch=self.epoch, lr=lr))
        return outputs, record

    def _agree_faults(self, loss_bad: bool, grads_bad: bool) -> Tuple[List[int], List[int]]:
        """The ranks with a non-finite loss and those with non-finite gradients, and the stop signal
        (``self._stop_agreed``), the same on every process: one all-reduce before the optimiser step."""
        w, r = self.world_size, self.rank
        flags = torch.zeros(3 * w, dtype=torch.float64)
        flags[r], flags[w + r], flags[2 * w + r] = float(loss_bad), float(grads_bad), float(self.stop.signum or 0)
        if self.distributed:
            flags = self.group.sum(flags.to(self.device)).cpu()
        values = [int(v) for v in flags.tolist()]
        signals = [v for v in values[2 * w:] if v]
        if signals:
            self.stop.request(signals[0])
        self._stop_agreed = signals[0] if signals else 0
        return [i for i in range(w) if values[i]], [i for i in range(w) if values[w + i]]

    def _fault_message(self, bad: List[str], loss_ranks: List[int], grad_ranks: List[int]) -> str:
        where = f"step {self.step + 1} (epoch {self.epoch})"  # 1-based, as losses.jsonl
        if loss_ranks:
            terms = f" in {', '.join(bad)}" if bad else ""
            ranks = f" on rank(s) {', '.join(map(str, loss_ranks))} of {self.world_size}" if self.distributed else ""
            return f"non-finite loss at {where}{ranks}{terms}"
        ranks = f" on rank(s) {', '.join(map(str, grad_ranks))} of {self.world_size}" if self.distributed else ""
        return f"non-finite gradients at {where}{ranks}"

    def _agree_stop(self) -> bool:
        """Whether any process received a stop signal (an all-reduce under DDP: every rank decides alike)."""
        self._agree_faults(False, False)
        return bool(self._stop_agreed)

    def _interrupted(self) -> None:
        """After every process agreed to stop: rank 0 saves ``weights_last`` at this step (unless it holds this
        state already), every rank waits for it, then ``errors.Interrupted`` (exit code 128 + the signal)."""
        name = signal_name(self._stop_agreed or self.stop.signum or 15)
        if self.is_main and self._last_saved != (self.epoch, self.step, self.start_batch):
            self.save_checkpoint(self.folder.last)
        self.group.barrier()
        message = f"interrupted by {name} at step {self.step}: {WEIGHTS_LAST} saved; --resume continues"
        if not self.is_main:
            message = f"rank {self.rank}: " + message.replace(f"{WEIGHTS_LAST} saved", f"rank 0 saved {WEIGHTS_LAST}")
        raise Interrupted(message, 128 + int(self._stop_agreed or self.stop.signum or 15))

    def _reduce_terms(self, terms: Dict[str, torch.Tensor]) -> Dict[str, float]:
        """Loss terms as floats, averaged over the DDP processes (the global batch's values)."""
        keys = sorted(terms)
        values = torch.stack([terms[k].detach().float().reshape(()) for k in keys])
        return dict(zip(keys, self.group.mean(values).tolist()))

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
        protocol = selection.val_depth_protocol(dataset, opts.dataset)
        for inputs in self.val_loader:
            if self.stop.requested and not self.distributed:  # DDP: ranks hold different val shares; after it
                raise _Stop()
            inputs = devices.move_to(inputs, self.device)
            with devices.autocast(self.device, opts.amp):
                outputs, total, terms = process_batch(self.nets, inputs, self.model.opts)
            terms = {k: float(v) for k, v in dict(terms, total=total).items()}
            if not selection.outputs_finite(outputs, terms):  # never averaged, and the epoch cannot be selected
                nonfinite += 1
                continue
            terms["photometric"] = float(validation_photometric_error(inputs, outputs, opts))
            terms["depth_consistency"] = float(validation_depth_consistency(self.nets["depth"], inputs, outputs, opts))
            terms["photometric_consistency"] = terms["photometric"] + terms["depth_consistency"]
            if protocol is not None:
                terms.update(selection.val_depth_metrics(dataset, inputs, outputs, protocol, opts.min_depth,
                                                         opts.max_depth))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
        sums["nonfinite_batches"] = float(nonfinite)
        if self.distributed:  # ranks may hold different numbers of val samples (even none)
            gathered = self.group.gather((sums, count))
            sums, count = {}, 0
            for part, n in gathered:
                for k, v in part.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += n
        result = {k: v / max(count, 1) for k, v in sums.items()}
        result["nonfinite_batches"] = sums["nonfinite_batches"]
        if result["nonfinite_batches"] and self.is_main:
            print(f"WARNING: epoch {self.epoch}: {int(result['nonfinite_batches'])} val batch(es) gave "
                  "non-finite outputs: left out of the means, and this epoch cannot be selected as best")
        if self.is_main:
            self.log("val", result)
            print(selection.format_val_line(self.epoch, result))
        self.set_train(True)
        return result

    def _select(self, epoch: int, val: Optional[Dict[str, float]]) -> bool:
        """Model selection on the val split (:func:`selection.select`): whether epoch ``epoch`` is the new best,
        kept in ``self.best`` (``train`` writes it to ``models/best.json`` after the checkpoint it names)."""
        best = selection.select(self.best, epoch, val, self.opts.selection_metric)
        if best is not None:
            self.best = best
        return best is not None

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
        if folder == self.folder.last:
            self._last_saved = (self.epoch, self.step, self.start_batch)

    def _resume(self, which: str) -> None:
        requested = self.folder.last if which == "last" else which
        folder = self.folder.resume_folder(which)
        if folder is None:
            raise CheckpointNotFoundError(f"--resume: {os.path.join(requested, TRAINING_STATE)} not found "
                                          f"(a training checkpoint has models/{WEIGHTS_LAST}/{TRAINING_STATE})")
        if folder != requested and self.is_main:
            print(f"--resume: {requested} is missing (a save was killed between its two renames); resuming from "
                  f"the previous complete checkpoint {folder}")
        self._check_resume_options(folder)
        state_path = os.path.join(folder, TRAINING_STATE)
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

    def _prepare_run_folder(self) -> None:
        """A new run (no ``--resume``) refuses a run folder that holds a run, unless ``--overwrite``, which
        deletes that folder first (only if it looks like a run folder: it has ``opts.json``)."""
        opts = self.opts
        if opts.resume:
            return
        markers = self.folder.run_markers()
        self.group.barrier()  # every rank has looked before anything is deleted or written: they all decide alike
        self.folder.refuse_or_clear(markers, bool(getattr(opts, "overwrite", False)), delete=self.is_main)
        self.group.barrier()  # no rank writes into the folder before it is cleared

    def _check_resume_options(self, folder: str) -> None:
        """Refuse a ``--resume`` whose options differ from the run's (``folder/opts.json``) in anything but
        ``RESUME_MAY_CHANGE`` (and ``--sync_bn`` for one process): the restored optimiser and scheduler would silently
        train with the old values. An option the older file lacks is compared with its value before it existed, or
        named in a notice."""
        changed, unknown = resume_differences(folder, self.opts, () if self.distributed else ("sync_bn",))
        if changed:
            raise RunFolderError(f"--resume: options differ from the run's {os.path.join(folder, 'opts.json')}: "
                                 f"{'; '.join(changed[:8])}. Resume with the run's values, or start a new run "
                                 f"(another --model_name, --load_weights_folder {folder} to start from its "
                                 "weights). A resume may change only: "
                                 f"{', '.join(sorted(RESUME_MAY_CHANGE - {'resume'}))}")
        if unknown and self.is_main:
            print(f"notice: --resume: {os.path.join(folder, 'opts.json')} predates option(s) "
                  f"{', '.join(f'--{k} {getattr(self.opts, k)}' for k in unknown)}: they take the values shown "
                  "(this version's); check that the run was made so")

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
                saved = (f"; {WEIGHTS_LAST} saved after step {self.step}: fix the file, then continue with "
                         "--resume")
            raise DatasetError(text + saved) from None
