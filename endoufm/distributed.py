"""Distributed training, owned here: the process group (``ProcessGroup``: rank, world size and local rank from
torchrun's environment, each process's device, ``init_process_group``, barriers, the reductions of the Trainer's
logged values), the DDP wrapper of a step's model (``data_parallel``), a BatchNorm that normalises with the
global batch (``GlobalBatchNorm2d``), and the sums over processes that make the batch-pooled losses (L_ms,
L_a, L_mes: ``endoufm.losses``) those of the global batch (``sum_over_processes``, ``max_over_processes``).

PyTorch's ``SyncBatchNorm`` runs on GPUs only. ``GlobalBatchNorm2d`` does the same on any backend (gloo on
CPU included) with differentiable all-reduces, so N DDP processes compute what one process with the whole
batch would (tested against a single process).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import Any, List, Tuple

import torch
import torch.distributed as dist
from torch import nn

from .options import resolve_device


def in_process_group() -> bool:
    """Whether this process is one of several of a torchrun launch (an initialised group of more than one)."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class _AllReduceSum(torch.autograd.Function):
    """Sum over the processes whose backward sums the gradient over the processes too: what
    ``torch.distributed.nn.functional.all_reduce`` does, which this torch deprecates (its suggested
    replacement is a private module)."""

    @staticmethod
    def forward(ctx, tensor: torch.Tensor) -> torch.Tensor:
        out = tensor.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return _AllReduceSum.apply(grad)


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training-mode statistics are those of the batch over all processes.

    Same parameters, buffers and state-dict keys as ``nn.BatchNorm2d``; in eval mode it is identical.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and in_process_group()):
            return super().forward(x)
        dims, c = (0, 2, 3), x.shape[1]
        xf = x.float()  # statistics in float32 under autocast too
        pixels = torch.full((1,), float(x.numel() // c), device=x.device)
        # one collective per layer: the sums, the sums of squares and the pixel count (ranks' batches may differ)
        total = _AllReduceSum.apply(torch.cat([xf.sum(dims), (xf * xf).sum(dims), pixels]))
        count = total[-1].detach()
        mean, sq_mean = total[:c] / count, total[c:2 * c] / count
        var = sq_mean - mean * mean
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                n = float(count)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked + 1)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * n / max(n - 1, 1), alpha=m)
                self.num_batches_tracked.add_(1)
        y = (xf - mean[None, :, None, None]) * torch.rsqrt(var[None, :, None, None] + self.eps)
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y.to(x.dtype)


def convert_to_global_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every ``nn.BatchNorm2d`` in ``module`` by a ``GlobalBatchNorm2d`` sharing its tensors."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats)
            new.load_state_dict(child.state_dict())
            if child.affine:
                new.weight, new.bias = child.weight, child.bias
            new.train(child.training)
            setattr(module, name, new)
        else:
            convert_to_global_batchnorm(child)
    return module


@dataclass(frozen=True)
class ProcessGroup:
    """This process's place in a torchrun launch (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``; one process
    without them) and the collective operations the Trainer uses, which do nothing for one process."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "ProcessGroup":
        return cls(rank=int(os.environ.get("RANK", 0)), world_size=int(os.environ.get("WORLD_SIZE", 1)),
                   local_rank=int(os.environ.get("LOCAL_RANK", 0)))

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def device(self, opts: argparse.Namespace) -> torch.device:
        """This process's device: ``cuda:<local_rank>`` for ``--device auto`` with CUDA, else
        ``options.resolve_device``'s choice."""
        if opts.device == "auto" and torch.cuda.is_available():
            return torch.device("cuda", self.local_rank)
        return resolve_device(opts)

    def init(self, device: torch.device) -> None:
        """``init_process_group`` (nccl on CUDA, gloo otherwise) when distributed and not yet initialised."""
        if self.distributed and not dist.is_initialized():
            backend = "nccl" if device.type == "cuda" else "gloo"
            if device.type == "cuda":
                torch.cuda.set_device(device)
            dist.init_process_group(backend)

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` averaged over the processes (all-reduce); as they are for one process."""
        if not self.distributed:
            return values
        dist.all_reduce(values)
        return values / self.world_size

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over the processes (all-reduce): the Trainer's per-step fault and stop flags."""
        if self.distributed:
            dist.all_reduce(values)
        return values

    def gather(self, obj: Any) -> List[Any]:
        """``obj`` of every process, in rank order (``[obj]`` for one process)."""
        if not self.distributed:
            return [obj]
        gathered: List[Any] = [None] * self.world_size
        dist.all_gather_object(gathered, obj)
        return gathered


def sum_over_processes(values: torch.Tensor) -> torch.Tensor:
    """``values`` summed over the processes, differentiably (the backward all-reduces the gradient, so with
    DDP's averaging each process's parameters get the gradient of the global sum); as they are for one
    process. Every process must call it, in the same order (training steps only: ranks differ in validation)."""
    return _AllReduceSum.apply(values) if in_process_group() else values


def max_over_processes(value: int, device: torch.device) -> int:
    """The largest ``value`` of the processes (``value`` for one process), exchanged on ``device`` (the
    backend's: CUDA for nccl); the same calling rule."""
    if not in_process_group():
        return value
    t = torch.tensor([value], dtype=torch.int64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return int(t)


def data_parallel(model: nn.Module, device: torch.device, sync_bn: bool, find_unused_parameters: bool
                  ) -> Tuple[nn.Module, nn.Module]:
    """(the model, its ``DistributedDataParallel`` wrapper): with ``sync_bn`` its BatchNorms first become
    ``SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm2d` elsewhere."""
    ids = [device.index] if device.type == "cuda" else None
    if sync_bn and device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    elif sync_bn:
        convert_to_global_batchnorm(model)
    wrapped = nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=find_unused_parameters)
    return model, wrapped


__all__ = ["GlobalBatchNorm2d", "convert_to_global_batchnorm", "ProcessGroup", "data_parallel"]
