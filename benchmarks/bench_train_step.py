"""Time and peak memory of full EndoUFM training steps, this project's optimisations off vs on.

    python benchmarks/bench_train_step.py --config configs/endoufm_scared.yaml --batch_size 1 --steps 2 \\
        --warmup 1 --device cpu --output_json bench_train_cpu.json

Both paths run in one invocation, each in its own freshly spawned process (clean peak memory), on the same
seeded random weights (every all-zero parameter — SAM rel-pos tables, LoRA B, ... — set to random values so
that a wrong fast path cannot hide) and the same seeded random batch:

- unoptimised (``--optimized false`` in the child): the authors' execution — plain attention in the DINOv2 ViT
  and SAM (every N×N matrix materialised), SAM's neck computed and discarded, adapters unmerged, no
  activation checkpointing, fp32 (``--reference_amp`` runs it under ``--amp`` too);
- optimised (``--optimized true``): the exact-math fast paths (endoufm.networks; see docs/benchmarks.md).

A step = forward of all networks + every loss (``endoufm.training.step.process_batch``), backward, Adam step, as the
trainer does (bf16 autocast with ``--amp``, on every device; networks compiled with ``--compile true``). The
first step's losses and gradients of both paths are compared (``losses_match``). Every training option can be
overridden on the command line (e.g. ``--sam_input_size 512 640``, ``--checkpoint_sam``, ``--num_threads 2``,
``--sam_attention flex``).

``--reference optimized`` makes the reference the fast path itself in fp32 and eager, so that one lever is
measured alone: ``--amp --reference optimized`` (bf16 against fp32), ``--compile true --reference optimized``
(compiled against eager). The reference's numbers keep the ``*_unoptimized*`` key names.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import TRAIN_GROUPS, parse_options, resolve_device  # noqa: E402


def add_bench_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("benchmark")
    g.add_argument("--steps", type=int, default=3, help="timed steps per path (the median is reported)")
    g.add_argument("--warmup", type=int, default=1, help="untimed steps before the timed ones")
    g.add_argument("--repeats", type=int, default=1,
                   help="pairs of child processes, run alternately (unoptimised, optimised, ...); each path's "
                        "step time and peak memory is its best repeat (its median step), all repeats are kept")
    g.add_argument("--output_json", type=str, required=True, help="where to write the results (JSON)")
    g.add_argument("--loss_rtol", type=float, default=None,
                   help="relative tolerance of the loss terms (default 1e-4 fp32, 2e-2 with --amp)")
    g.add_argument("--grad_rtol", type=float, default=None,
                   help="relative tolerance ‖Δg‖/‖g‖ of all gradients together (default 1e-4 fp32, 5e-2 with --amp)")
    g.add_argument("--grad_tensor_rtol", type=float, default=None,
                   help="coarse relative tolerance per trainable tensor, ‖Δg_t‖/max(‖g_t‖, 1e-6·‖g‖) (default "
                        "5e-2 fp32, 0.5 with --amp): catches one tensor computed wrongly")
    g.add_argument("--interleaved_steps", type=int, default=0,
                   help="also time both paths alternately in ONE extra process (this many steps each, after "
                        "--warmup): the fairest speedup on a shared CPU (reported as speedup_interleaved)")
    g.add_argument("--reference", type=str, default="authors", choices=["authors", "optimized"],
                   help="the path the measured one is compared with: 'authors' (--optimized false, fp32, eager) "
                        "or 'optimized' (the same fast path in fp32 and eager: isolates --amp or --compile)")
    g.add_argument("--reference_amp", action="store_true",
                   help="run the unoptimised path under --amp too (default: fp32 and no --checkpoint_sam, as the "
                        "authors trained)")
    g.add_argument("--perturb_std", type=float, default=0.05,
                   help="std of the random values given to all-zero parameters (rel-pos tables, LoRA B, ...)")


def child_opts(opts: argparse.Namespace, measured: bool) -> argparse.Namespace:
    """The options of one path: the measured one as given, the reference eager, fp32 unless
    ``--reference_amp``, and (the authors' execution) without activation checkpointing."""
    child = copy.copy(opts)
    child.optimized = measured
    if not measured:  # the reference: eager, fp32 unless asked; the authors' has no checkpointing
        child.optimized = opts.reference == "optimized"
        child.compile = False
        child.amp = bool(opts.amp and opts.reference_amp)
        if opts.reference == "authors":
            child.checkpoint_sam = False
    return child


def run_paths(opts: argparse.Namespace, tmp: str, grads: dict) -> dict:
    """``--repeats`` pairs of child processes (reference, measured, ...); {measured: [child results]}."""
    from benchmarks.common.steps import run_in_child, train_steps_child  # torch: kept out of --help

    runs = {True: [], False: []}
    for r in range(opts.repeats):
        for flag in (False, True):
            spec = {"opts": child_opts(opts, flag), "steps": opts.steps, "warmup": opts.warmup,
                    "grads_path": grads[flag] if r == 0 else os.path.join(tmp, f"grads_{flag}_{r}.pt"),
                    "perturb_std": opts.perturb_std, "sam_attention": opts.sam_attention}
            label = "measured" if flag else f"reference ({opts.reference})"
            print(f"[bench_train_step] repeat {r + 1}/{opts.repeats}: {label} path ...", flush=True)
            res = run_in_child(train_steps_child, spec)
            print(f"[bench_train_step]   {label}: step {res['step_time_s']:.3f} s, peak "
                  f"{res['peak_mem_mb']:.0f} MiB, loss {res['loss_first_step']:.6f}", flush=True)
            runs[flag].append(res)
    return runs


def run_interleaved(opts: argparse.Namespace):
    """``--interleaved_steps`` of both paths alternately in one extra child process (None when 0)."""
    from benchmarks.common.steps import interleaved_timing_child, run_in_child  # torch: kept out of --help

    if opts.interleaved_steps <= 0:
        return None
    print(f"[bench_train_step] both paths alternately in one process ({opts.interleaved_steps} steps each) ...",
          flush=True)
    interleaved = run_in_child(interleaved_timing_child,
                               {"opts": copy.copy(opts), "steps": opts.interleaved_steps,
                                "warmup": opts.warmup, "perturb_std": opts.perturb_std,
                                "reference_amp": opts.reference_amp, "reference": opts.reference,
                                "sam_attention": opts.sam_attention})
    print(f"[bench_train_step]   interleaved: {interleaved['step_time_unoptimized_s']:.3f} s vs "
          f"{interleaved['step_time_s']:.3f} s", flush=True)
    return interleaved


def summarize(opts: argparse.Namespace, device, runs: dict, check: dict, interleaved) -> dict:
    """The result JSON up to ``machine`` (the caller adds the load, the wall time, argv and the runs)."""
    from benchmarks.common.timing import machine_info, median, ratio  # torch: kept out of --help
    from endoufm.devices import versions

    def best(flag: bool, key: str) -> float:
        # the least-disturbed repeat: on a shared CPU other jobs only ever add time (and never free memory)
        return min(r[key] for r in runs[flag])

    t_opt, t_ref = best(True, "step_time_s"), best(False, "step_time_s")
    m_opt, m_ref = best(True, "peak_mem_mb"), best(False, "peak_mem_mb")
    s_opt, s_ref = best(True, "peak_step_mem_mb"), best(False, "peak_step_mem_mb")
    pair_speedups = [ratio(u["step_time_s"], o["step_time_s"]) for u, o in zip(runs[False], runs[True])]
    amp = bool(opts.amp)
    return {
        "step_time_s": t_opt,
        "step_time_unoptimized_s": t_ref,
        "speedup": ratio(t_ref, t_opt),
        "peak_mem_mb": m_opt,
        "peak_mem_unoptimized_mb": m_ref,
        "mem_ratio": ratio(m_opt, m_ref),
        "device": device.type,
        "losses_match": check["match"],
        # peak memory above what the process held before the first step (weights, inputs, libraries)
        "peak_step_mem_mb": s_opt,
        "peak_step_mem_unoptimized_mb": s_ref,
        "step_mem_ratio": ratio(s_opt, s_ref),
        "speedup_interleaved": interleaved["speedup"] if interleaved else None,
        "step_time_interleaved_s": interleaved["step_time_s"] if interleaved else None,
        "step_time_unoptimized_interleaved_s": interleaved["step_time_unoptimized_s"] if interleaved else None,
        "interleaved": interleaved,
        "speedup_per_repeat": pair_speedups,
        "speedup_median_of_repeats": median(pair_speedups),
        "device_name": runs[True][0]["device_name"],
        "check": check,
        "config": opts.config or [],
        "batch_size": opts.batch_size,
        "height": opts.height,
        "width": opts.width,
        "sam_input_size": list(opts.sam_input_size),
        "checkpoint_sam": bool(opts.checkpoint_sam),
        "sam_attention": runs[True][0]["sam_attention"],
        "amp": amp,
        "reference_amp": bool(amp and opts.reference_amp),
        "reference": opts.reference,
        "compile": bool(opts.compile),
        "compile_backend": opts.compile_backend if opts.compile else None,
        "steps": opts.steps,
        "warmup": opts.warmup,
        "repeats": opts.repeats,
        **{k: v for k, v in versions(device).items() if k not in ("device", "device_name")},
        "cpu_threads": runs[True][0]["torch_threads"],
        "machine": machine_info(device),
    }


def main(argv=None) -> dict:
    opts = parse_options(argv, TRAIN_GROUPS, description="\n\n".join(__doc__.split("\n\n")[:2]), extra=add_bench_options)
    from benchmarks.common.steps import compare_step_results  # after parsing: --help does not load torch
    from benchmarks.common.timing import load_status
    from endoufm.devices import check_execution_options
    from endoufm.io.atomic import write_json

    if opts.steps < 1 or opts.warmup < 0 or opts.repeats < 1:
        raise SystemExit("bench_train_step: --steps and --repeats must be >= 1, --warmup >= 0")
    device = resolve_device(opts)
    if device.type == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("bench_train_step: --device cuda but CUDA is not available")
    check_execution_options(opts, device, training=True)
    amp = bool(opts.amp)
    loss_rtol = opts.loss_rtol if opts.loss_rtol is not None else (2e-2 if amp else 1e-4)
    grad_rtol = opts.grad_rtol if opts.grad_rtol is not None else (5e-2 if amp else 1e-4)
    tensor_rtol = opts.grad_tensor_rtol if opts.grad_tensor_rtol is not None else (0.5 if amp else 5e-2)
    load_before = load_status()
    started = time.time()
    with tempfile.TemporaryDirectory(prefix="bench_train_step_") as tmp:
        grads = {True: os.path.join(tmp, "grads_optimized.pt"), False: os.path.join(tmp, "grads_unoptimized.pt")}
        runs = run_paths(opts, tmp, grads)
        check = compare_step_results(grads[True], grads[False], loss_rtol, grad_rtol, tensor_rtol)
        interleaved = run_interleaved(opts)
    result = summarize(opts, device, runs, check, interleaved)
    result.update({
        "load_before": load_before,
        "load_after": load_status(),
        "wall_time_s": time.time() - started,
        "argv": list(sys.argv[1:] if argv is None else argv),
        "runs_optimized": runs[True],
        "runs_unoptimized": runs[False],
    })
    os.makedirs(os.path.dirname(os.path.abspath(opts.output_json)), exist_ok=True)
    write_json(opts.output_json, result, indent=2)
    print(f"[bench_train_step] speedup {result['speedup']:.2f}x, memory ratio {result['mem_ratio']:.3f} "
          f"(step-only {result['step_mem_ratio']:.3f}), losses_match {result['losses_match']} "
          f"(loss rel {check['loss_rel_diff']:.2e}, grad rel all {check['grad_global_rel_diff']:.2e}, max per "
          f"tensor {check['grad_max_rel_diff']:.2e}) "
          f"-> {opts.output_json}", flush=True)
    return result


if __name__ == "__main__":
    main()
