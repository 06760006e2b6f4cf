"""Distributed helpers: process-group set-up and a BatchNorm that normalises with the global batch.

PyTorch's ``SyncBatchNorm`` runs on GPUs only. ``GlobalBatchNorm2d`` does the same on any backend (gloo on
CPU included) with differentiable all-reduces, so N DDP processes compute what one process with the whole
batch would (tested against a single process).
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training-mode statistics are those of the batch over all processes.

    Same parameters, buffers and state-dict keys as ``nn.BatchNorm2d``; in eval mode it is identical.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        dims = (0, 2, 3)
        count = torch.tensor([float(x.numel() // x.shape[1])], device=x.device)
        dist.all_reduce(count)
        total = all_reduce(torch.cat([x.sum(dims), (x * x).sum(dims)]))
        mean, sq_mean = (total / count).chunk(2)
        var = sq_mean - mean * mean
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                n = float(count)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked + 1)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * n / max(n - 1, 1), alpha=m)
                self.num_batches_tracked.add_(1)
        y = (x - mean[None, :, None, None]) * torch.rsqrt(var[None, :, None, None] + self.eps)
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y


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


__all__ = ["GlobalBatchNorm2d", "convert_to_global_batchnorm"]
