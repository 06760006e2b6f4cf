"""One training step, as the Trainer and the benchmarks run it (paper §III-A; the losses §III-C):

    disp_s           = DepthNet(I_0)                                  s = 0..3
    T_{0->f}         = PoseNet(I_f, I_0)^-1  (f < 0)  |  PoseNet(I_0, I_f)  (f > 0)
    R_f, S_f         = DecompositionNet(I_f)                          f in frame_ids
    grid_{f,s}       = project(backproject(depth(disp_s), K^-1), K, T_{0->f})
    I^_{f->0}        = warp(R_f) * clamp(warp(S_f) + Phi_L(|I_0 - warp(I_f)| * M), 0, 1)
    total            = endoufm.losses.total_loss(...)

It owns the forward pass (``forward_networks``, ``predict_poses``, ``source_disparities``), the losses of a step
(``compute_losses``: ``endoufm_losses``, ``monodepth2_losses``, the depth-consistency term
``geometric_consistency_loss``), ``process_batch`` (both), the val criteria computed from a step's outputs
(``validation_photometric_error``, ``validation_depth_consistency``), the per-step and per-epoch inputs of a step
(``mask_perturbation_rng``, ``options_for_epoch``) and ``EndoUFMModel`` (the networks as one module for DDP).
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Tuple

import numpy as np
import torch
from torch import nn

from .. import devices, geometry, losses

__all__ = ["predict_poses", "source_disparities", "forward_networks", "compute_losses", "geometric_consistency_loss",
           "validation_depth_consistency", "endoufm_losses", "at_least_fp32", "monodepth2_losses",
           "validation_photometric_error", "process_batch", "mask_perturbation_rng", "options_for_epoch",
           "EndoUFMModel", "snapshot_buffers", "restore_buffers", "gradients_finite"]


def predict_poses(pose_net: nn.Module, inputs: Dict, frame_ids: List[int]) -> Dict[int, torch.Tensor]:
    """``T_{0->f}`` (B×4×4) for every source frame, monodepth2's convention (paper §III-A)."""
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
            return geometry.disp_to_depth(geometry.upsample_to(at_least_fp32(disp), (h, w)), opts.min_depth,
                                          opts.max_depth)[1]

        depth_t = depth_of(outputs[("disp", 0)])
        return losses.mean_over_sources([
            losses.geometric_consistency(depth_t, depth_of(outputs[("disp_source", f)]), inputs[("K", 0)],
                                         inputs[("inv_K", 0)], at_least_fp32(outputs["poses"][f]))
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
        out = {k: (at_least_fp32(v) if torch.is_tensor(v) else v) for k, v in outputs.items()}
        poses = {f: at_least_fp32(T) for f, T in outputs["poses"].items()}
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


def at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """``t`` in fp32 if it is in a reduced precision (fp16, bf16); fp32, float64 and integers as they are."""
    return t.float() if t.is_floating_point() and t.dtype in (torch.float16, torch.bfloat16) else t


def monodepth2_losses(inputs: Dict, outputs: Dict, opts: argparse.Namespace
                      ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """The photometric control (``--loss_variant monodepth2``): ``losses.monodepth2_loss`` on the raw frames
    ``("color", f, s)`` as monodepth2 (the networks saw the colour-augmented ones); autocast off and reduced
    precision outputs cast to fp32, as :func:`compute_losses`."""
    frame_ids = list(opts.frame_ids)
    with devices.autocast_disabled(inputs[("color", 0, 0)].device):
        disps = {s: at_least_fp32(outputs[("disp", s)]) for s in opts.scales}
        targets = {s: inputs[("color", 0, s)] for s in opts.scales}
        maps: Dict[str, Any] = {}
        total, terms = losses.monodepth2_loss(disps, inputs[("K", 0)], inputs[("inv_K", 0)],
                                              [at_least_fp32(outputs["poses"][f]) for f in frame_ids[1:]], targets,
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
            at_least_fp32(outputs[("disp", 0)]), inputs[("K", 0)], inputs[("inv_K", 0)],
            [at_least_fp32(outputs["poses"][f]) for f in frame_ids[1:]], inputs[("color", 0, 0)],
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


def snapshot_buffers(nets: Dict[str, nn.Module]) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """(buffer, copy) of every buffer of every network (BatchNorm statistics: ~10k numbers at paper size): what
    a skipped step restores, since its forward pass updated them."""
    return [(b, b.detach().clone()) for net in nets.values() for b in net.buffers()]


def restore_buffers(snapshot: List[Tuple[torch.Tensor, torch.Tensor]]) -> None:
    with torch.no_grad():
        for buffer, saved in snapshot:
            buffer.copy_(saved)


def gradients_finite(params: List[nn.Parameter]) -> bool:
    """Whether every gradient of ``params`` is finite (one fused norm per tensor)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return True
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all())
