"""Shared logic of the benchmarks (``benchmarks/bench_train_step.py``, ``benchmarks/bench_inference.py``).

- ``random_batch``: a training batch keyed as docs/architecture.md (random frames, SCARED intrinsics, a
  blocky label map), reproducible from a seed;
- ``perturb_zero_init_``: random values for every all-zero parameter (SAM's relative-position tables, LoRA B,
  Res-DSC's last LayerNorm, ...): at initialisation these are zero and would hide a wrong fast path;
- timing (``synchronize``, ``Timer``), memory (``reset_peak_memory``, ``peak_memory_mb``: CUDA
  ``max_memory_allocated``, CPU peak RSS ``VmHWM`` of this process), FLOPs (``count_flops``, with
  ``torch.utils.flop_counter.FlopCounterMode``);
- ``run_in_child``: a function in a fresh spawned process (clean peak memory), ``train_steps_child``: one
  path (optimised or not) of the training-step benchmark, ``compare_step_results``: its losses and gradients
  checked against the other path's;
- ``PlainDepthAnything``: Depth Anything as released (ViT + DPT + its own single head), the inference baseline.

Units: seconds, MiB (``*_mb`` = 2^20 bytes), FLOPs counted as 2 per multiply-add (FlopCounterMode's rule).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import platform
import resource
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .devices import cpu_model

__all__ = [
    "SCARED_K",
    "random_batch",
    "perturb_zero_init_",
    "synchronize",
    "Timer",
    "reset_peak_memory",
    "peak_memory_mb",
    "current_rss_mb",
    "peak_rss_mb",
    "count_flops",
    "run_in_child",
    "train_steps_child",
    "interleaved_timing_child",
    "set_execution",
    "compare_step_results",
    "machine_info",
    "load_status",
    "PlainDepthAnything",
    "step_flops",
    "median",
    "ratio",
    "MB",
]

MB = 2 ** 20
# SCARED's normalised intrinsics (REFERENCE §7): row 0 × W, row 1 × H
SCARED_K = ((0.82, 0.0, 0.5, 0.0), (0.0, 1.02, 0.5, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


# --------------------------------------------------------------------------------------------------
# inputs and weights
# --------------------------------------------------------------------------------------------------


def random_batch(opts: argparse.Namespace, batch_size: int, device: torch.device | str = "cpu",
                 seed: int = 0, num_labels: int = 24) -> Dict[Any, torch.Tensor]:
    """A training batch for ``endoufm.trainer.process_batch`` at ``opts.height × opts.width``.

    ``("color_aug", f, 0)`` and ``("color", f, 0)`` ``B×3×H×W`` uniform in [0, 1] for f in ``opts.frame_ids``;
    ``("K", 0)``/``("inv_K", 0)`` ``B×4×4`` (SCARED intrinsics in pixels); ``("mask", 0)`` ``B×H×W`` int64
    when ``opts.lambda_mes > 0``: labels 0..num_labels-1 on an 8×10 grid of blocks (nearest upsampling).
    """
    g = torch.Generator().manual_seed(int(seed))
    H, W = int(opts.height), int(opts.width)
    batch: Dict[Any, torch.Tensor] = {}
    for f in opts.frame_ids:
        img = torch.rand(batch_size, 3, H, W, generator=g)
        batch[("color_aug", f, 0)] = img
        batch[("color", f, 0)] = img
    K = torch.tensor(SCARED_K, dtype=torch.float32)
    K[0] *= W
    K[1] *= H
    batch[("K", 0)] = K.expand(batch_size, 4, 4).clone()
    batch[("inv_K", 0)] = torch.linalg.inv(K).expand(batch_size, 4, 4).clone()
    if opts.lambda_mes > 0:
        coarse = torch.randint(0, num_labels, (batch_size, 1, 8, 10), generator=g).float()
        batch[("mask", 0)] = F.interpolate(coarse, size=(H, W), mode="nearest")[:, 0].long()
    return {k: v.to(device) for k, v in batch.items()}


@torch.no_grad()
def perturb_zero_init_(nets: Dict[str, nn.Module] | nn.Module, seed: int = 0, std: float = 0.05) -> List[str]:
    """Set every floating-point parameter that is exactly zero everywhere to ``N(0, std²)`` (seeded).

    Covers SAM's relative-position tables, LoRA/RVLoRA/DV-LoRA ``lora_B``, VeRA ``vec_b``, Res-DSC's
    zero-initialised last LayerNorm and zero biases. Returns the names changed (``net.param``), in order.
    """
    items = nets.items() if isinstance(nets, dict) else [("", nets)]
    g = torch.Generator().manual_seed(int(seed))
    changed: List[str] = []
    for net_name, net in items:
        for name, p in net.named_parameters():
            if p.is_floating_point() and p.numel() > 0 and not bool(p.detach().ne(0).any()):
                p.copy_((torch.randn(p.shape, generator=g) * std).to(p.dtype))
                changed.append(f"{net_name}.{name}" if net_name else name)
    return changed


# --------------------------------------------------------------------------------------------------
# timing, memory, FLOPs
# --------------------------------------------------------------------------------------------------


def synchronize(device: torch.device | str) -> None:
    """Wait for queued CUDA work (a no-op on the CPU) so that wall-clock times are the work's."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


class Timer:
    """``with Timer(device) as t: ...``; ``t.seconds`` after the block (CUDA synchronised at both ends)."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = device
        self.seconds = float("nan")

    def __enter__(self) -> "Timer":
        synchronize(self.device)
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        synchronize(self.device)
        self.seconds = time.perf_counter() - self._start


def _proc_status_kb(field: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def current_rss_mb() -> float:
    """Resident set size of this process now (MiB); NaN where /proc is missing."""
    kb = _proc_status_kb("VmRSS")
    return kb / 1024.0 if kb is not None else float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB): ``VmHWM``, else ``getrusage`` ``ru_maxrss``."""
    kb = _proc_status_kb("VmHWM")
    if kb is None:
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        kb = rss // 1024 if platform.system() == "Darwin" else rss  # bytes on macOS, KiB on Linux
    return kb / 1024.0


def reset_peak_memory(device: torch.device | str) -> None:
    """CUDA: reset ``max_memory_allocated``. CPU: nothing can reset ``VmHWM``; measure in a fresh process."""
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_mb(device: torch.device | str) -> float:
    """CUDA: ``torch.cuda.max_memory_allocated`` (MiB) since the last reset; CPU: peak RSS of this process."""
    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated(device) / MB
    return peak_rss_mb()


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of the matmul/convolution/attention ops ``fn()`` dispatches (FlopCounterMode's registry: 2 per
    multiply-add; elementwise ops, norms and pooling are not counted). Works on meta tensors."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


# --------------------------------------------------------------------------------------------------
# child processes and the training-step benchmark
# --------------------------------------------------------------------------------------------------


def run_in_child(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a freshly spawned Python process (so its peak memory is its own); returns its result.

    ``fn`` and the arguments must be picklable (a module-level function). A crash of the child (e.g. killed
    for memory) raises RuntimeError naming ``fn``.
    """
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        try:
            return pool.submit(fn, *args).result()
        except concurrent.futures.process.BrokenProcessPool as exc:
            raise RuntimeError(f"the child process running {fn.__name__} died (out of memory?): {exc}") from None


def _param_names(nets: Dict[str, nn.Module]) -> Dict[int, str]:
    return {id(p): f"{net_name}.{n}" for net_name, net in nets.items() for n, p in net.named_parameters()}


def _step_setup(spec: Dict[str, Any]):
    """What both timing children start from: torch threads, the device, ``amp`` (``--amp``), the four
    networks with seeded random weights and their all-zero tensors perturbed (``perturb_std``), in training
    mode at step 0 on the device, Adam over their trainable tensors, and one seeded random batch.
    Returns ``(device, amp, nets, perturbed names, optimizer, inputs)``."""
    from .checkpoints import NETWORK_NAMES, build_seeded
    from .options import resolve_device

    opts: argparse.Namespace = spec["opts"]
    if opts.num_threads > 0:
        torch.set_num_threads(opts.num_threads)
    torch.set_flush_denormal(True)
    device = resolve_device(opts)
    amp = bool(opts.amp)
    nets = build_seeded(opts, NETWORK_NAMES)
    perturbed = perturb_zero_init_(nets, seed=opts.seed + 1, std=float(spec.get("perturb_std", 0.05)))
    for net in nets.values():
        net.to(device).train(True)
        net.set_step(0)
    params = [p for net in nets.values() for p in net.trainable_parameters()]
    optimizer = torch.optim.Adam(params, lr=opts.learning_rate, betas=(0.9, 0.999))
    inputs = random_batch(opts, opts.batch_size, device, seed=opts.seed + 2)
    return device, amp, nets, perturbed, optimizer, inputs


def train_steps_child(spec: Dict[str, Any]) -> Dict[str, Any]:
    """One path of the training-step benchmark, meant to run in its own process (``run_in_child``).

    ``spec``: ``opts`` (Namespace: the networks, ``batch_size``, ``device``, ``amp``, ``optimized``,
    ``num_threads``, ``seed``, ``learning_rate``), ``steps``, ``warmup``, ``grads_path`` (where the first step's
    loss terms and gradients are saved for ``compare_step_results``), ``perturb_std``, optionally
    ``sam_attention`` (the fast path's SAM attention kernel; default: the network's ``"auto"``).

    Builds the four networks with seeded random weights (``checkpoints.build_seeded``), sets every all-zero
    parameter to seeded random values, makes one seeded random batch, and runs ``warmup + steps`` steps as the
    trainer does: forward (bf16 autocast with ``--amp``) + all losses (``process_batch``), ``zero_grad``,
    backward, Adam step, with the networks compiled under ``--compile`` (the first, warm-up steps compile).
    The timed part of a step is forward + backward + optimiser step.
    """
    from .devices import autocast, compile_networks
    from .trainer import process_batch

    opts: argparse.Namespace = spec["opts"]
    steps, warmup = int(spec["steps"]), int(spec["warmup"])
    device, amp, nets, perturbed, optimizer, inputs = _step_setup(spec)
    params = optimizer.param_groups[0]["params"]
    if opts.optimized and spec.get("sam_attention"):
        set_execution(nets, True, bool(opts.checkpoint_sam), spec["sam_attention"])
    names = _param_names(nets)
    compile_networks(nets, opts)

    if device.type == "cuda":
        torch.cuda.empty_cache()
    reset_peak_memory(device)
    base_mb = torch.cuda.memory_allocated(device) / MB if device.type == "cuda" else current_rss_mb()
    times: List[float] = []
    first: Dict[str, Any] = {}
    for i in range(warmup + steps):
        with Timer(device) as t_fb:
            with autocast(device, amp):
                _, total, terms = process_batch(nets, inputs, opts)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
        if i == 0:
            first = {"total": float(total.detach()), "terms": {k: float(v.detach()) for k, v in terms.items()}}
            grads = {names[id(p)]: p.grad.detach().float().cpu() for p in params if p.grad is not None}
            torch.save({"loss": first, "grads": grads, "trainable": [names[id(p)] for p in params]},
                       spec["grads_path"])
            del grads
        with Timer(device) as t_opt:
            optimizer.step()
        del total, terms
        if i >= warmup:
            times.append(t_fb.seconds + t_opt.seconds)
    peak = peak_memory_mb(device)
    result = {
        "optimized": bool(opts.optimized),
        "amp": amp,
        "compile": bool(getattr(opts, "compile", False)),
        "checkpoint_sam": bool(opts.checkpoint_sam),
        "sam_attention": getattr(getattr(nets["decomposition"], "encoder", None), "attention", None),
        "step_times_s": times,
        "step_time_s": median(times),
        "step_time_min_s": min(times) if times else float("nan"),
        "peak_mem_mb": peak,
        "base_mem_mb": base_mb,
        "peak_step_mem_mb": peak - base_mb,
        "loss_first_step": first.get("total"),
        "terms_first_step": first.get("terms"),
        "num_trainable": int(sum(p.numel() for p in params)),
        "perturbed_zero_init": len(perturbed),
        "torch_threads": torch.get_num_threads(),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model(),
    }
    if device.type == "cuda":
        result["peak_reserved_mb"] = torch.cuda.max_memory_reserved(device) / MB
    return result


def set_execution(nets: Dict[str, nn.Module], optimized: bool, checkpoint_sam: bool = False,
                  sam_attention: Optional[str] = None) -> None:
    """Switch built networks between the authors' execution and the fast paths (what ``build_networks``
    sets from ``opts.optimized`` / ``opts.checkpoint_sam``), keeping their weights. ``sam_attention``
    overrides the fast path's SAM attention kernel (``sam_encoder.ATTENTION_IMPLS``; default ``"auto"``)."""
    from .networks.vit import set_attention_impl

    if "depth" in nets:
        set_attention_impl(nets["depth"], "fused" if optimized else "plain")
        nets["depth"].res_dsc_channels_last = bool(optimized)
    if "decomposition" in nets:
        nets["decomposition"].optimized = optimized
        nets["decomposition"].encoder.checkpoint_blocks = bool(checkpoint_sam and optimized)
        if optimized and sam_attention:
            nets["decomposition"].encoder.set_attention(sam_attention)


def interleaved_timing_child(spec: Dict[str, Any]) -> Dict[str, Any]:
    """Step times of both paths measured alternately in one process (unoptimised, optimised, ...), on one set
    of networks switched with ``set_execution``: a shared CPU's changing load then hits both paths alike.

    ``spec``: ``opts``, ``steps`` (timed steps per path), ``warmup`` (untimed steps per path first),
    ``perturb_std``, ``reference`` (``"authors"``: the reference path is ``--optimized false``; ``"optimized"``:
    the same fast path, fp32 unless ``reference_amp``, eager). With ``--compile`` the fast path calls compiled
    wrappers (``torch.compile``) of the same networks, the reference the eager ones.
    Peak memory is not meaningful here (``train_steps_child`` measures it).
    """
    from .devices import autocast
    from .trainer import process_batch

    opts: argparse.Namespace = spec["opts"]
    device, amp, nets, _, optimizer, inputs = _step_setup(spec)
    reference_optimized = spec.get("reference", "authors") == "optimized"
    fast_nets = nets
    if getattr(opts, "compile", False):
        fast_nets = {k: torch.compile(v, backend=opts.compile_backend, dynamic=False) for k, v in nets.items()}
    times: Dict[bool, List[float]] = {False: [], True: []}
    for i in range(int(spec["warmup"]) + int(spec["steps"])):
        for flag in (False, True):
            set_execution(nets, flag or reference_optimized, bool(opts.checkpoint_sam), spec.get("sam_attention"))
            step_amp = amp and (flag or bool(spec.get("reference_amp", False)))
            with Timer(device) as t:
                with autocast(device, step_amp):
                    _, total, _ = process_batch(fast_nets if flag else nets, inputs, opts)
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
            del total
            if i >= int(spec["warmup"]):
                times[flag].append(t.seconds)
    return {"step_times_s": times[True], "step_times_unoptimized_s": times[False],
            "step_time_s": median(times[True]), "step_time_unoptimized_s": median(times[False]),
            "speedup": ratio(median(times[False]), median(times[True])),
            "pair_speedups": [ratio(u, o) for u, o in zip(times[False], times[True])]}


GRAD_NOISE_FLOOR = 1e-6  # compare_step_results: gradients below this share of the step's norm are rounding noise


def compare_step_results(path_a: str, path_b: str, loss_rtol: float, grad_rtol: float) -> Dict[str, Any]:
    """Compare two first-step records written by ``train_steps_child`` (a = optimised, b = reference).

    Loss: ``|a − b| ≤ loss_rtol·|b|`` for the total and every term. Gradients: the same set of trainable
    tensors has a gradient, and for each ``‖g_a − g_b‖ ≤ grad_rtol·max(‖g_b‖, GRAD_NOISE_FLOOR·‖g‖)``, ‖g‖
    the norm of all of the reference's gradients: a tensor whose gradient is a millionth of the step's (e.g. a
    CBAM spatial-attention bias at 1e-10) sits at float32 rounding level, where a relative error says nothing.
    Returns the verdict (``match``) with the largest relative differences.
    """
    a = torch.load(path_a, map_location="cpu", weights_only=False)
    b = torch.load(path_b, map_location="cpu", weights_only=False)
    la, lb = a["loss"], b["loss"]

    def rel(x: float, y: float) -> float:
        return abs(x - y) / max(abs(y), 1e-30)

    loss_rel = {"total": rel(la["total"], lb["total"])}
    for k in lb["terms"]:
        loss_rel[k] = rel(la["terms"].get(k, float("nan")), lb["terms"][k])
    ga, gb = a["grads"], b["grads"]
    same_set = set(ga) == set(gb)
    worst_name, worst = None, 0.0
    num = den = 0.0
    floor = GRAD_NOISE_FLOOR * sum(float(g.norm()) ** 2 for g in gb.values()) ** 0.5
    for name in sorted(set(ga) & set(gb)):
        diff = float((ga[name] - gb[name]).norm())
        ref = float(gb[name].norm())
        scale = max(ref, floor)
        r = diff / scale if scale > 0 else (0.0 if diff == 0 else float("inf"))
        num += diff ** 2
        den += ref ** 2
        if r > worst:
            worst_name, worst = name, r
    loss_ok = all(v <= loss_rtol for v in loss_rel.values())
    grads_ok = same_set and worst <= grad_rtol and len(gb) > 0
    return {
        "match": bool(loss_ok and grads_ok),
        "loss_rel_diff": max(loss_rel.values()),
        "loss_rel_diff_per_term": loss_rel,
        "grad_max_rel_diff": worst,
        "grad_max_rel_diff_tensor": worst_name,
        "grad_global_rel_diff": (num ** 0.5) / max(den ** 0.5, 1e-30),
        "grad_norm": den ** 0.5,
        "num_grad_tensors": len(gb),
        "same_grad_tensors": same_set,
        "missing_in_optimized": sorted(set(gb) - set(ga))[:10],
        "extra_in_optimized": sorted(set(ga) - set(gb))[:10],
        "loss_rtol": loss_rtol,
        "grad_rtol": grad_rtol,
    }


# --------------------------------------------------------------------------------------------------
# machine description
# --------------------------------------------------------------------------------------------------


def load_status() -> Dict[str, Any]:
    """1/5/15-minute load averages and the CPU count (the CPU may be shared)."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    return {"loadavg": load, "cpu_count": os.cpu_count()}


def machine_info(device: torch.device | str = "cpu") -> Dict[str, Any]:
    """CPU model, core count, torch threads, torch/Python versions, GPU name (CUDA), load averages."""
    info = {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
        "platform": platform.platform(),
    }
    if torch.device(device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    info["cuda_version"] = torch.version.cuda  # the CUDA torch was built with (None: a CPU-only build)
    info["cuda_available"] = torch.cuda.is_available()
    info.update(load_status())
    return info


# --------------------------------------------------------------------------------------------------
# inference baseline: Depth Anything as released
# --------------------------------------------------------------------------------------------------


class PlainDepthAnything(nn.Module):
    """Depth Anything V1 as released, at EndoUFM's size: DINOv2 ViT + DPT reassemble/fusion + its own head.

    forward(x B×3×H×W, H and W multiples of 16) → relative depth B×1×(H/16·14)×(W/16·14) ≥ 0. The input is
    resized (bilinear, align_corners=True) to the H/16 × W/16 token grid as ``DepthNet`` does; taps the same
    blocks (last 4 for "v1"). Head (``scratch.output_conv1/2`` of the official model): Conv3×3(F→F/2) →
    bilinear to the patch-grid size ×14 → Conv3×3(F/2→32) → ReLU → Conv1×1(32→1) → ReLU. No adapters,
    no Res-DSC, one head.
    """

    def __init__(self, encoder: str = "vitb", version: str = "v1", attention_impl: str = "fused") -> None:
        super().__init__()
        from .networks.depth_net import depth_taps
        from .networks.dpt import DPT_PRESETS, DPTReassembleFusion
        from .networks.vit import VIT_PRESETS, DinoVisionTransformer

        cfg = VIT_PRESETS[encoder]
        features, out_channels = DPT_PRESETS[encoder]
        self.taps = depth_taps(encoder, version, cfg.depth)
        self.encoder = DinoVisionTransformer(cfg, attention_impl=attention_impl)
        self.depth_head = DPTReassembleFusion(cfg.dim, features, out_channels)
        self.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, stride=1, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, kernel_size=3, stride=1, padding=1), nn.ReLU(True),
            nn.Conv2d(32, 1, kernel_size=1, stride=1, padding=0), nn.ReLU(True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from .networks.depth_net import resize_to_patch_grid, token_maps

        x = resize_to_patch_grid(x, self.encoder.patch_size, "PlainDepthAnything")
        feats, grid = self.encoder.get_intermediate_layers(x, self.taps)
        out = self.output_conv1(self.depth_head(token_maps(feats, grid))[0])
        out = F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=True)
        return self.output_conv2(out)


# --------------------------------------------------------------------------------------------------
# FLOPs of a training step
# --------------------------------------------------------------------------------------------------


def _first_graph_block(encoder: nn.Module) -> int:
    """Index of the first SAM block with a parameter that requires grad (len(blocks) when none)."""
    for i, blk in enumerate(encoder.blocks):
        if any(p.requires_grad for p in blk.parameters()):
            return i
    return len(encoder.blocks)


def step_flops(opts: argparse.Namespace, batch_size: int) -> Dict[str, Any]:
    """FLOPs of one training step of ``batch_size`` samples, counted on the meta device (no compute).

    Per sample a step runs the depth net once, the decomposition net on every frame, the pose net once per
    source frame and Φ_L once per source and scale (at full resolution); each network's forward and
    forward+backward FLOPs are counted at batch 1 with the inputs' ``requires_grad`` as in training
    (only Φ_L's input needs a gradient) and scaled (every network is linear in the batch). The losses'
    own ops (SSIM pooling, grid_sample, ...) are not matmuls/convolutions and are not counted.
    Also returned: the forward FLOPs of SAM's leading blocks that run outside the autograd graph.
    """
    from .networks.build import build_networks

    nets = build_networks(opts)
    for net in nets.values():
        net.to("meta")
    H, W = int(opts.height), int(opts.width)
    image = torch.empty(1, 3, H, W, device="meta")

    def fwd_bwd(run: Callable[[], Any]) -> Tuple[int, int]:
        fwd = count_flops(run)

        def both() -> None:
            out = run()
            tensors = out.values() if isinstance(out, dict) else out
            sum(t.float().sum() for t in tensors).backward()

        return fwd, count_flops(both) - fwd

    per_call = {
        "depth": fwd_bwd(lambda: nets["depth"](image)),
        "decomposition": fwd_bwd(lambda: nets["decomposition"](image)),
        "pose": fwd_bwd(lambda: nets["pose"](image, image)),
        "adjust": fwd_bwd(lambda: (nets["adjust"](torch.empty(1, 3, H, W, device="meta", requires_grad=True)),)),
    }
    n_frames, n_sources, n_scales = len(opts.frame_ids), len(opts.frame_ids) - 1, len(opts.scales)
    calls = {"depth": 1, "decomposition": n_frames, "pose": n_sources, "adjust": n_sources * n_scales}
    decomp = nets["decomposition"]
    first = _first_graph_block(decomp.encoder)
    frozen_prefix = 0
    if first > 0:
        sam_in = decomp.sam_input(image)
        with torch.no_grad():
            frozen_prefix = count_flops(lambda: decomp.encoder(sam_in, block_indices=[first - 1]))
    forward = sum(per_call[k][0] * calls[k] for k in calls) * batch_size
    backward = sum(per_call[k][1] * calls[k] for k in calls) * batch_size
    frozen = frozen_prefix * n_frames * batch_size
    return {
        "batch_size": batch_size,
        "per_call_forward_flops": {k: v[0] for k, v in per_call.items()},
        "per_call_backward_flops": {k: v[1] for k, v in per_call.items()},
        "calls_per_sample": calls,
        "forward_flops": forward,
        "backward_flops": backward,
        "step_flops": forward + backward,
        "sam_frozen_prefix_blocks": first,
        "sam_frozen_prefix_forward_flops": frozen,
        # rule of thumb: backward ≈ 2 × forward for everything on the gradient path, 0 for the frozen prefix
        "step_flops_rule_of_thumb": forward + 2 * (forward - frozen),
    }


def median(values: Sequence[float]) -> float:
    """Median (NaN for an empty list)."""
    vals = sorted(values)
    if not vals:
        return float("nan")
    mid = len(vals) // 2
    return vals[mid] if len(vals) % 2 else 0.5 * (vals[mid - 1] + vals[mid])


def ratio(a: float, b: float) -> float:
    """``a / b`` (NaN when b is 0)."""
    return a / b if b else float("nan")

