"""Depth-network inference latency/throughput (plain Depth Anything vs EndoUFM unmerged vs merged) and FLOPs.

    python benchmarks/bench_inference.py --config configs/endoufm_scared.yaml --device cpu --batch_size 1 \\
        --iters 40 --output_json bench_inference_cpu.json

Variants, all at the config's resolution (``--height``/``--width``, e.g. 256×320 → a 16×20 token grid),
random weights, eval mode, ``torch.inference_mode``, the same attention implementation (``--optimized``):

- ``plain_depth_anything``: Depth Anything as released at the same size (ViT + DPT + its single head; no
  adapters, no Res-DSC): ``endoufm.networks.depth_anything.DepthAnythingRelative`` on the input
  resized to the H/16 × W/16 token grid as ``DepthNet`` does;
- ``endoufm_unmerged``: EndoUFM's depth net with its adapters as trained (low-rank branches evaluated);
- ``plain_depth_anything_channels_last``: the same in the channels-last memory format;
- ``endoufm_merged``: the same after ``DepthNet.for_inference()`` — what ``evaluate_depth.py`` and
  ``scripts/predict.py`` run: ``merge_adapters`` (ΔW folded into W0; Res-DSC stays) and the DPT and heads
  in the channels-last memory format;
- ``endoufm_merged_nchw``: merged, channels-first DPT and heads;
- ``endoufm_merged_all_scales``: merged, all four disparity heads (what a training forward computes);
  the other EndoUFM variants compute only the finest disparity (``DepthNet(x, scales=(0,))``), which is
  all inference uses.

The variants are timed in interleaved rounds (A, B, C, D, A, B, ...) so that a shared machine's load hits
them alike; the median per variant is reported. ``merged_vs_plain`` = latency(merged) / latency(plain as released); ``merged_vs_plain_channels_last``
compares with plain Depth Anything in the same memory format, ``merged_nchw_vs_plain`` both channels-first.

FLOPs (FlopCounterMode: matmuls, convolutions, attention; 2 per multiply-add) per frame for each variant,
and per training step of ``--step_batch_size`` samples (default: the config's training ``batch_size``,
8 for the paper) for all networks, forward and backward counted on the meta device; with them the lower
bound of a step's time at ``--peak_tflops`` (800, an H100's bf16 dense rate).

``--batch_size`` here is the inference batch (default 1); the config's ``batch_size`` (the training batch)
only sets ``--step_batch_size``.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from typing import TYPE_CHECKING

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

if TYPE_CHECKING:
    import torch

from endoufm.options import TRAIN_GROUPS, build_parser, load_config_file, resolve_device  # noqa: E402


def add_inference_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("inference benchmark")
    g.add_argument("--output_json", type=str, required=True, help="where to write the results (JSON)")
    g.add_argument("--iters", type=int, default=20, help="timed forward passes per variant")
    g.add_argument("--warmup_iters", type=int, default=3, help="untimed forward passes per variant first")
    g.add_argument("--step_batch_size", type=int, default=None,
                   help="samples per training step for the step FLOPs (default: the config's batch_size, else 8)")
    g.add_argument("--peak_tflops", type=float, default=800.0,
                   help="accelerator peak (dense bf16 TFLOP/s) for the lower bound of a step (H100: ~800)")
    g.add_argument("--skip_step_flops", action="store_true", help="do not count the training-step FLOPs")


def parse(argv=None) -> argparse.Namespace:
    """The training options (all networks) plus this script's; ``--batch_size`` defaults to 1 here."""
    parser = build_parser(TRAIN_GROUPS, description="\n\n".join(__doc__.split("\n\n")[:2]), extra=add_inference_options)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=str, action="append", default=None)
    known, _ = pre.parse_known_args(argv)
    train_batch = None
    for path in known.config or []:
        values = load_config_file(path, parser)
        values.pop("__other__")
        train_batch = values.pop("batch_size", train_batch)
        parser.set_defaults(**values)
    parser.set_defaults(batch_size=1)
    opts = parser.parse_args(argv)
    if opts.step_batch_size is None:
        opts.step_batch_size = train_batch or 8
    if opts.iters < 1 or opts.warmup_iters < 0 or opts.batch_size < 1:
        raise SystemExit("bench_inference: --iters and --batch_size must be >= 1, --warmup_iters >= 0")
    return opts


def build_variants(opts: argparse.Namespace, device: torch.device):
    """{name: (module, call)}: the depth-network variants on ``device`` in eval mode; ``call(module, x)``
    runs one (the same call counts its FLOPs on a meta-device copy of the module)."""
    import torch  # the functions below import torch and endoufm here: --help loads neither

    from benchmarks.common.inputs import perturb_zero_init_
    from endoufm.checkpoints import build_seeded
    from endoufm.networks.adapters import merge_adapters
    from endoufm.networks.depth_anything import DepthAnythingRelative
    from endoufm.networks.depth_net import resize_to_patch_grid

    torch.manual_seed(opts.seed)
    plain = DepthAnythingRelative(opts.depth_encoder, opts.depth_anything_version,
                                  attention_impl="fused" if opts.optimized else "plain")
    endoufm = build_seeded(opts, ["depth"])["depth"]
    perturb_zero_init_(endoufm, seed=opts.seed + 1)  # non-zero LoRA B / Res-DSC: merging must change W
    merged_nchw = merge_adapters(copy.deepcopy(endoufm))
    merged = copy.deepcopy(endoufm).for_inference(channels_last=True)  # what evaluate_depth / predict run
    plain_cl = copy.deepcopy(plain).to(memory_format=torch.channels_last)
    for net in (plain, plain_cl, endoufm, merged_nchw, merged):
        net.to(device).eval().requires_grad_(False)

    def plain_call(net, x):  # the H/16 × W/16 token grid, as DepthNet sees it
        return net(resize_to_patch_grid(x, net.pretrained.patch_size, "plain Depth Anything"))

    def plain_channels_last(net, x):
        return plain_call(net, x.contiguous(memory_format=torch.channels_last))

    def finest(net, x):
        return net(x, scales=(0,))[("disp", 0)]

    def all_scales(net, x):
        return net(x)

    return {
        "plain_depth_anything": (plain, plain_call),
        "plain_depth_anything_channels_last": (plain_cl, plain_channels_last),
        "endoufm_merged_nchw": (merged_nchw, finest),
        "endoufm_unmerged": (endoufm, finest),
        "endoufm_merged": (merged, finest),
        "endoufm_merged_all_scales": (merged, all_scales),
    }


def time_variants(opts: argparse.Namespace, variants, x: torch.Tensor, device: torch.device, amp: bool):
    """Interleaved timing rounds of every variant (after ``--warmup_iters`` untimed ones); returns
    ({name: [seconds]}, the largest |merged − unmerged| of the finest disparity)."""
    import torch  # kept out of --help

    from benchmarks.common.timing import Timer
    from endoufm.devices import autocast

    times = {name: [] for name in variants}
    with torch.inference_mode(), autocast(device, amp):
        unmerged, merged = (call(module, x).float() for module, call in
                            (variants["endoufm_unmerged"], variants["endoufm_merged"]))
        merge_diff = float((unmerged - merged).abs().max())
        for _ in range(opts.warmup_iters):
            for module, call in variants.values():
                call(module, x)
        for _ in range(opts.iters):
            for name, (module, call) in variants.items():
                with Timer(device) as t:
                    call(module, x)
                times[name].append(t.seconds)
    return times, merge_diff


def variant_stats(opts: argparse.Namespace, variants, times) -> dict:
    """Per variant: median/min latency, throughput, FLOPs per frame (meta device), parameter count."""
    import torch  # kept out of --help

    from benchmarks.common.flops import count_flops
    from benchmarks.common.timing import median

    per_variant = {}
    for name, (module, call) in variants.items():
        lat = median(times[name])
        x1 = torch.empty(1, 3, opts.height, opts.width, device="meta")
        meta = copy.deepcopy(module).to("meta")
        with torch.no_grad():
            flops = count_flops(lambda: call(meta, x1))
        per_variant[name] = {
            "latency_ms": lat * 1e3,
            "latency_min_ms": min(times[name]) * 1e3,
            "throughput_fps": opts.batch_size / lat,
            "flops_per_frame": flops,
            "params": sum(p.numel() for p in module.parameters()),
        }
    return per_variant


def step_flops_report(opts: argparse.Namespace) -> dict:
    """The training step's FLOPs (the math as written and what the CUDA fast path executes) and the implied
    lower bounds of its time at ``--peak_tflops``."""
    from benchmarks.common.flops import step_flops  # torch: kept out of --help

    step_opts = copy.copy(opts)
    step_opts.optimized = False  # count the math as written (the fused SAM kernel adds FLOPs)
    flops = step_flops(step_opts, opts.step_batch_size)
    step_opts.optimized = True  # on the meta device "auto" attention takes the CUDA choice ("fused")
    executed = step_flops(step_opts, opts.step_batch_size)
    peak = opts.peak_tflops * 1e12
    return {
        "train_step_flops": flops,
        # what the CUDA fast path executes: SAM's augmented-q/k fused attention is wider than the math
        "train_step_flops_cuda_fused_executed": executed["step_flops"],
        "train_step_lower_bound_ms": {
            "peak_tflops": opts.peak_tflops,
            "measured_forward_plus_backward": flops["step_flops"] / peak * 1e3,
            "rule_of_thumb_3x_forward_on_gradient_path": flops["step_flops_rule_of_thumb"] / peak * 1e3,
            "forward_only": flops["forward_flops"] / peak * 1e3,
            "cuda_fused_executed": executed["step_flops"] / peak * 1e3,
        },
    }


def summarize(opts: argparse.Namespace, device: torch.device, amp: bool, per_variant: dict,
              merge_diff: float) -> dict:
    """The result JSON's latency ratios and settings (before the step FLOPs and the load after)."""
    import torch  # kept out of --help

    from benchmarks.common.timing import machine_info, ratio

    lat = {k: v["latency_ms"] for k, v in per_variant.items()}
    return {
        "device": device.type,
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else machine_info()["cpu_model"],
        "variants": per_variant,
        "merged_vs_plain": ratio(lat["endoufm_merged"], lat["plain_depth_anything"]),
        # the same memory format on both sides: what is left is EndoUFM's own architecture
        "merged_vs_plain_channels_last": ratio(lat["endoufm_merged"], lat["plain_depth_anything_channels_last"]),
        "merged_nchw_vs_plain": ratio(lat["endoufm_merged_nchw"], lat["plain_depth_anything"]),
        "unmerged_vs_plain": ratio(lat["endoufm_unmerged"], lat["plain_depth_anything"]),
        "merged_all_scales_vs_plain": ratio(lat["endoufm_merged_all_scales"], lat["plain_depth_anything"]),
        "merged_vs_unmerged_max_abs_diff": merge_diff,
        "depth_flops_per_frame": per_variant["endoufm_unmerged"]["flops_per_frame"],
        "height": opts.height,
        "width": opts.width,
        "batch_size": opts.batch_size,
        "iters": opts.iters,
        "warmup_iters": opts.warmup_iters,
        "amp": amp,
        "optimized": bool(opts.optimized),
        "config": opts.config or [],
        "torch_version": torch.__version__,
        "cuda_version": torch.version.cuda,
        "cpu_threads": torch.get_num_threads(),
        "machine": machine_info(device),
    }


def main(argv=None) -> dict:
    opts = parse(argv)
    # after parsing: --help does not load torch
    import torch

    from benchmarks.common.timing import load_status
    from endoufm.io.atomic import write_json

    if opts.num_threads > 0:
        torch.set_num_threads(opts.num_threads)
    torch.set_flush_denormal(True)
    device = resolve_device(opts)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_inference: --device cuda but CUDA is not available")
    amp = bool(opts.amp)  # bf16 autocast on every device, as the trainer
    load_before = load_status()
    started = time.time()

    variants = build_variants(opts, device)
    g = torch.Generator().manual_seed(opts.seed + 2)
    x = torch.rand(opts.batch_size, 3, opts.height, opts.width, generator=g).to(device)
    times, merge_diff = time_variants(opts, variants, x, device, amp)
    per_variant = variant_stats(opts, variants, times)
    result = summarize(opts, device, amp, per_variant, merge_diff)
    result["load_before"] = load_before
    if not opts.skip_step_flops:
        result.update(step_flops_report(opts))
    result["load_after"] = load_status()
    result["wall_time_s"] = time.time() - started
    os.makedirs(os.path.dirname(os.path.abspath(opts.output_json)), exist_ok=True)
    write_json(opts.output_json, result, indent=2)
    summary = ", ".join(f"{k} {v['latency_ms']:.1f} ms" for k, v in per_variant.items())
    print(f"[bench_inference] {summary}; merged_vs_plain {result['merged_vs_plain']:.3f} -> {opts.output_json}",
          flush=True)
    return result


if __name__ == "__main__":
    main()
