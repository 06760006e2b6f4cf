"""The training-step benchmark's work: its child processes and the comparison of their first steps.

- ``run_in_child``: a function in a fresh spawned process (clean peak memory);
- ``train_steps_child``: one path (optimised or not) of the training-step benchmark;
- ``interleaved_timing_child``: both paths timed alternately in one process;
- ``compare_step_results``: the first step's losses and gradients of one path checked against the other's.

The networks' execution (the authors' or the fast paths) is switched with ``endoufm.networks.build``'s
``set_execution``, the one place that decides what ``--optimized`` means.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
from typing import Any, Callable, Dict, List

import torch
from torch import nn

from endoufm.checkpoints import NETWORK_NAMES, build_seeded
from endoufm.devices import autocast, compile_networks, cpu_model
from endoufm.networks.build import set_execution
from endoufm.options import resolve_device
from endoufm.training.step import process_batch

from .inputs import perturb_zero_init_, random_batch
from .timing import MB, Timer, current_rss_mb, median, peak_memory_mb, ratio, reset_peak_memory

__all__ = ["run_in_child", "train_steps_child", "interleaved_timing_child", "compare_step_results",
           "GRAD_NOISE_FLOOR", "GRAD_TENSOR_RTOL"]

GRAD_NOISE_FLOOR = 1e-6  # compare_step_results: gradients below this share of the step's norm are rounding noise
GRAD_TENSOR_RTOL = 5e-2  # compare_step_results: the coarse per-tensor bound (a wrong computation is O(1) off)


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


def _save_first_step(path: str, total: torch.Tensor, terms: Dict[str, torch.Tensor], params: List[nn.Parameter],
                     names: Dict[int, str]) -> Dict[str, Any]:
    """Write the first step's loss terms and gradients to ``path`` (for ``compare_step_results``)."""
    first = {"total": float(total.detach()), "terms": {k: float(v.detach()) for k, v in terms.items()}}
    grads = {names[id(p)]: p.grad.detach().float().cpu() for p in params if p.grad is not None}
    torch.save({"loss": first, "grads": grads, "trainable": [names[id(p)] for p in params]}, path)
    return first


def _timed_steps(spec: Dict[str, Any], nets, optimizer, inputs, device, amp, names):
    """``warmup + steps`` training steps; returns (timed step seconds, the first step's losses)."""
    opts: argparse.Namespace = spec["opts"]
    steps, warmup = int(spec["steps"]), int(spec["warmup"])
    params = optimizer.param_groups[0]["params"]
    times: List[float] = []
    first: Dict[str, Any] = {}
    for i in range(warmup + steps):
        with Timer(device) as t_fb:
            with autocast(device, amp):
                _, total, terms = process_batch(nets, inputs, opts)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
        if i == 0:
            first = _save_first_step(spec["grads_path"], total, terms, params, names)
        with Timer(device) as t_opt:
            optimizer.step()
        del total, terms
        if i >= warmup:
            times.append(t_fb.seconds + t_opt.seconds)
    return times, first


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
    opts: argparse.Namespace = spec["opts"]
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
    times, first = _timed_steps(spec, nets, optimizer, inputs, device, amp, names)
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


def interleaved_timing_child(spec: Dict[str, Any]) -> Dict[str, Any]:
    """Step times of both paths measured alternately in one process (unoptimised, optimised, ...), on one set
    of networks switched with ``set_execution``: a shared CPU's changing load then hits both paths alike.

    ``spec``: ``opts``, ``steps`` (timed steps per path), ``warmup`` (untimed steps per path first),
    ``perturb_std``, ``reference`` (``"authors"``: the reference path is ``--optimized false``; ``"optimized"``:
    the same fast path, fp32 unless ``reference_amp``, eager). With ``--compile`` the fast path calls compiled
    wrappers (``torch.compile``) of the same networks, the reference the eager ones.
    Peak memory is not meaningful here (``train_steps_child`` measures it).
    """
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


def _rel(x: float, y: float) -> float:
    return abs(x - y) / max(abs(y), 1e-30)


def compare_step_results(path_a: str, path_b: str, loss_rtol: float, grad_rtol: float,
                         grad_tensor_rtol: float = GRAD_TENSOR_RTOL) -> Dict[str, Any]:
    """Compare two first-step records written by ``train_steps_child`` (a = optimised, b = reference).

    Loss: ``|a − b| ≤ loss_rtol·|b|`` for the total and every term. Gradients: the same set of trainable
    tensors has a gradient, and two bounds on ``Δg = g_a − g_b``:

    - global, the verdict's tight one: ``‖Δg‖ ≤ grad_rtol·‖g‖`` over all gradients together (float32 summation
      order moves the whole step by ~1e-7 relative; a different computation moves it by far more);
    - per tensor, a coarse one: ``‖Δg_t‖ ≤ grad_tensor_rtol·max(‖g_t‖, GRAD_NOISE_FLOOR·‖g‖)``, which catches
      one tensor computed wrongly (an O(1) relative error) without flaking on a small tensor whose gradient
      nearly cancels (1.4e-3 relative on a disparity head's conv in float32, with the whole step at 2.2e-7).

    Returns the verdict (``match``) with the largest relative differences.
    """
    a = torch.load(path_a, map_location="cpu", weights_only=False)
    b = torch.load(path_b, map_location="cpu", weights_only=False)
    la, lb = a["loss"], b["loss"]
    loss_rel = {"total": _rel(la["total"], lb["total"])}
    for k in lb["terms"]:
        loss_rel[k] = _rel(la["terms"].get(k, float("nan")), lb["terms"][k])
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
    global_rel = (num ** 0.5) / max(den ** 0.5, 1e-30)
    grads_ok = same_set and len(gb) > 0 and global_rel <= grad_rtol and worst <= grad_tensor_rtol
    return {
        "match": bool(loss_ok and grads_ok),
        "loss_rel_diff": max(loss_rel.values()),
        "loss_rel_diff_per_term": loss_rel,
        "grad_max_rel_diff": worst,
        "grad_max_rel_diff_tensor": worst_name,
        "grad_global_rel_diff": global_rel,
        "grad_norm": den ** 0.5,
        "num_grad_tensors": len(gb),
        "same_grad_tensors": same_set,
        "missing_in_optimized": sorted(set(gb) - set(ga))[:10],
        "extra_in_optimized": sorted(set(ga) - set(gb))[:10],
        "loss_rtol": loss_rtol,
        "grad_rtol": grad_rtol,
        "grad_tensor_rtol": grad_tensor_rtol,
    }
