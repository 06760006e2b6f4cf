"""The GPU code paths proven on the CPU (issue 14): ``--amp`` (bf16 autocast on every device, losses in fp32),
device and dtype hygiene (a float64 step, a meta-device step), CUDA-only pinning, ``--compile``,
``--sam_attention flex`` refused only for CPU training, and ``benchmarks/gpu_check.sh`` in its tiny CPU mode.
"""

import copy
import json
import math
import os
import shlex
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from benchmarks.common.inputs import perturb_zero_init_, random_batch
from endoufm import devices, losses
from endoufm.checkpoints import NETWORK_NAMES, build_seeded
from endoufm.masks import mask_stem, save_label_map
from endoufm.networks.build import build_decomposition_net
from endoufm.options import OptionsError
from endoufm.training.step import process_batch
from endoufm.training.trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOSS_FUNCTIONS = ("source_terms", "decomposition_loss_frames", "mask_guided_smoothness", "total_loss")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("synthetic_gpu_paths")
    made = make_synthetic_dataset(str(out), num_sequences=2, frames_per_sequence=6, height=64, width=80, seed=5)
    labels = np.zeros((64, 80), np.int64)  # blocky SAM label maps, so that L_mes runs too
    labels[:, 20:50], labels[30:, 50:] = 1, 2
    for folder, _, files in os.walk(made["data_path"]):
        for f in files:
            if f.endswith(".png") and "image_0" in folder:
                path = os.path.join(folder, f)
                save_label_map(mask_stem(os.path.join(made["data_path"], "sam_masks"), made["data_path"], path),
                               labels)
    return made


def _run_opts(tiny_opts, synthetic, tmp_path, name, **overrides):
    o = copy.copy(tiny_opts)
    o.data_path, o.split, o.eval_split = synthetic["data_path"], synthetic["split_dir"], synthetic["split_dir"]
    o.height, o.width, o.sam_input_size = 64, 80, [64, 80]
    o.batch_size, o.num_epochs, o.max_steps = 2, 1, 1
    o.log_dir, o.model_name, o.log_frequency, o.num_threads, o.device = str(tmp_path), name, 1000, 1, "cpu"
    for k, v in overrides.items():
        setattr(o, k, v)
    return o


def _tensors(obj):
    return [t for t in tree_flatten(obj)[0] if torch.is_tensor(t) and t.is_floating_point()]


def _spy_losses(monkeypatch, calls):
    """Wrap the loss functions the trainer calls: record, per call, whether autocast was on and the dtypes
    of every floating tensor going in and coming out."""
    for name in LOSS_FUNCTIONS:
        real = getattr(losses, name)

        def spy(*args, _real=real, _name=name, **kwargs):
            result = _real(*args, **kwargs)
            calls.append({"fn": _name, "autocast": torch.is_autocast_enabled("cpu"),
                          "dtypes": {str(t.dtype) for t in _tensors((args, kwargs, result))}})
            return result

        monkeypatch.setattr(losses, name, spy)


def _record_layer_dtypes(nets, seen):
    for net in nets.values():
        for m in net.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                m.register_forward_hook(lambda mod, i, out: seen.add(str(out.dtype)))


def test_amp_takes_effect_on_the_cpu_with_fp32_losses(tiny_opts, synthetic, tmp_path, monkeypatch):
    """--amp on the CPU: the networks' layers run in bf16 (training and validation), every loss function is
    called outside autocast with fp32 tensors only, the step is finite and its loss and every loss term within
    3 % of the fp32 step's (same seed, same first batch), with activation checkpointing of SAM under autocast; no pinned
    memory and no non-blocking copies on the CPU."""
    ref = Trainer(_run_opts(tiny_opts, synthetic, tmp_path, "fp32"))
    fp32_layers = set()
    _record_layer_dtypes(ref.nets, fp32_layers)
    history_fp32 = ref.train()
    loss_fp32 = history_fp32[0]["total"]
    assert fp32_layers == {"torch.float32"}

    calls = []
    _spy_losses(monkeypatch, calls)
    copies = []
    real_to = torch.Tensor.to

    def to_spy(self, *args, **kwargs):
        copies.append(kwargs.get("non_blocking", False))
        return real_to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", to_spy)
    trainer = Trainer(_run_opts(tiny_opts, synthetic, tmp_path, "amp", amp=True, checkpoint_sam=True))
    amp_layers = set()
    _record_layer_dtypes(trainer.nets, amp_layers)
    validate = trainer.validate
    trainer.validate = lambda: None  # the training step alone first
    history = trainer.train()
    trainer.validate = validate
    loss_amp = history[0]["total"]
    assert math.isfinite(loss_amp) and all(math.isfinite(v) for v in history[0].values())
    assert abs(loss_amp - loss_fp32) <= 0.03 * abs(loss_fp32), (loss_amp, loss_fp32)
    for k, v in history_fp32[0].items():  # every term, L_mes included (a disparity in bf16 is 30 % off there)
        assert abs(history[0][k] - v) <= 0.03 * abs(v), (k, history[0][k], v)
    assert "torch.bfloat16" in amp_layers  # autocast took effect on the CPU
    assert {c["fn"] for c in calls} == set(LOSS_FUNCTIONS)
    for c in calls:
        assert not c["autocast"] and c["dtypes"] == {"torch.float32"}, c
    assert trainer.train_loader.pin_memory is False and True not in copies

    calls.clear()
    amp_layers.clear()
    val = trainer.validate()
    assert math.isfinite(val["total"]) and "torch.bfloat16" in amp_layers
    assert calls and all(not c["autocast"] and c["dtypes"] == {"torch.float32"} for c in calls)


class _MixedPrecisionOps(TorchDispatchMode):
    """Records every op that meets a float64 tensor and either mixes it with another floating dtype (a tensor
    made in the wrong dtype, silently promoted) or returns a lower-precision floating tensor (a downcast)."""

    def __init__(self):
        super().__init__()
        self.bad = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        ins = {t.dtype for t in _tensors((args, kwargs))}
        outs = {t.dtype for t in _tensors(out)}
        if torch.float64 in ins and (len(ins) > 1 or outs - {torch.float64}):
            self.bad.append((str(func), sorted(map(str, ins)), sorted(map(str, outs))))
        return out


def test_float64_step_keeps_float64_everywhere(tiny_opts):
    """Networks and batch in float64: no op of the step (networks, geometry, losses, backward) mixes float64
    with another floating dtype or downcasts, and every loss term and gradient is float64."""
    o = copy.copy(tiny_opts)
    o.height, o.width, o.sam_input_size = 64, 80, [64, 80]
    nets = build_seeded(o, NETWORK_NAMES)
    perturb_zero_init_(nets, seed=1)
    for net in nets.values():
        net.double().train()
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in random_batch(o, 2, seed=2).items()}
    mode = _MixedPrecisionOps()
    with mode:
        _, total, terms = process_batch(nets, batch, o)
        total.backward()
    assert mode.bad == []
    assert "L_mes" in terms and all(v.dtype == torch.float64 for v in terms.values())
    grads = [p.grad for net in nets.values() for p in net.parameters() if p.grad is not None]
    assert grads and all(g.dtype == torch.float64 and torch.isfinite(g).all() for g in grads)


def test_meta_device_step_makes_no_tensor_elsewhere(tiny_opts):
    """Networks and batch on the meta device: a tensor made on another device (a factory call without
    ``device=``) inside the networks, the geometry or the losses would raise. L_mes is left out: its region
    statistics read label values (data-dependent), which the meta device does not have."""
    o = copy.copy(tiny_opts)
    o.height, o.width, o.sam_input_size, o.lambda_mes = 64, 80, [64, 80], 0.0
    nets = build_seeded(o, NETWORK_NAMES)
    for net in nets.values():
        net.to("meta").train()
    batch = {k: v.to("meta") for k, v in random_batch(o, 2, seed=2).items()}
    outputs, total, terms = process_batch(nets, batch, o)
    total.backward()
    assert total.device.type == "meta" and all(v.device.type == "meta" for v in terms.values())
    assert outputs[("disp", 0)].device.type == "meta"
    assert any(p.grad is not None for p in nets["depth"].parameters())


def test_pinning_and_non_blocking_copies_only_for_cuda(monkeypatch):
    seen = []
    monkeypatch.setattr(torch.Tensor, "to", lambda self, device, **kw: seen.append((str(device), kw)) or self)
    batch = {"a": torch.zeros(2), "b": torch.ones(1), "name": "x"}
    assert devices.move_to(batch, "cpu")["name"] == "x"
    devices.move_to(batch, torch.device("cuda", 0))
    assert seen == [("cpu", {"non_blocking": False})] * 2 + [("cuda:0", {"non_blocking": True})] * 2
    assert devices.pin_memory("cuda:1") is True
    assert devices.pin_memory("cpu") is False and devices.pin_memory(torch.device("meta")) is False


def test_flex_attention_refused_only_where_a_cpu_backward_is_needed(tiny_opts):
    o = copy.copy(tiny_opts)
    o.sam_attention, o.device = "flex", "cpu"
    with pytest.raises(OptionsError, match=r"^option --sam_attention flex: .*no backward on the CPU"):
        Trainer(o, datasets={"train": [0] * 4})
    devices.check_execution_options(o, "cpu", training=False)  # evaluation / inference forward: fine
    devices.check_execution_options(o, "cuda", training=True)  # CUDA has the backward
    assert build_decomposition_net(o).encoder.attention == "flex"  # the option reaches the network
    o.optimized = False  # the authors' execution always runs SAM's plain attention
    devices.check_execution_options(o, "cpu", training=True)
    assert build_decomposition_net(o).encoder.attention == "plain"


def test_compile_option_compiles_every_network_in_place(tiny_opts, monkeypatch, tmp_path):
    compiled = []
    monkeypatch.setattr(nn.Module, "compile", lambda self, **kw: compiled.append((type(self).__name__, kw)))
    o = copy.copy(tiny_opts)
    o.compile, o.compile_backend, o.device, o.log_dir = True, "aot_eager", "cpu", str(tmp_path)
    trainer = Trainer(o, datasets={"train": [0] * 4})
    assert sorted(name for name, _ in compiled) == sorted(type(n).__name__ for n in trainer.nets.values())
    assert all(kw["backend"] == "aot_eager" for _, kw in compiled)
    compiled.clear()
    o.compile, o.model_name = False, "eager"
    Trainer(o, datasets={"train": [0] * 4})
    assert compiled == []


@pytest.mark.slow
def test_compiled_step_equals_eager_in_losses_and_gradients(tiny_opts):
    """--compile (aot_eager: forward and backward traced by AOTAutograd, run by eager kernels) gives the
    eager step's loss terms and gradients (float64, SAM's blocked attention and its hand-written backward
    kept outside the graphs); the smallest sizes keep the tracing short."""
    torch._dynamo.reset()
    o = copy.copy(tiny_opts)
    o.height, o.width, o.sam_input_size = 32, 48, [32, 48]
    o.compile, o.compile_backend = True, "aot_eager"
    results = []
    for compile_it in (False, True):
        nets = build_seeded(o, NETWORK_NAMES)
        perturb_zero_init_(nets, seed=1)
        for net in nets.values():
            net.double().train()
        if compile_it:
            devices.compile_networks(nets, o)
        batch = {k: (v.double() if v.is_floating_point() else v) for k, v in random_batch(o, 1, seed=2).items()}
        graphs_before = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        _, total, terms = process_batch(nets, batch, o)
        total.backward()
        graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs_before
        grads = {f"{n}.{k}": p.grad for n, net in nets.items() for k, p in net.named_parameters()
                 if p.grad is not None}
        results.append((terms, grads, graphs))
    (eager_terms, eager_grads, eager_graphs), (comp_terms, comp_grads, comp_graphs) = results
    assert eager_graphs == 0 and comp_graphs >= 4  # the compiled step really ran compiled graphs
    for k in eager_terms:
        torch.testing.assert_close(comp_terms[k], eager_terms[k], rtol=1e-9, atol=1e-12, msg=k)
    assert comp_grads.keys() == eager_grads.keys()
    assert any(k.startswith("decomposition.encoder.blocks.3.") for k in eager_grads)  # through the SAM blocks
    for k, g in eager_grads.items():
        assert (comp_grads[k] - g).abs().max() <= 1e-8 * g.abs().max() + 1e-14, k
    torch._dynamo.reset()


def _gpu_check(*args, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHON=sys.executable,
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_check.sh"), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _steps(dry_run_stdout):
    """``{step name: argv}`` from the ``== name: args`` lines of a dry run."""
    return {line[3:].split(":", 1)[0]: shlex.split(line.split(":", 1)[1])
            for line in dry_run_stdout.splitlines() if line.startswith("== ")}


def test_gpu_check_tiny_mode_runs_the_gpu_modes_steps_with_the_same_flags():
    gpu, tiny = (_steps(_gpu_check(*a, "--dry_run").stdout) for a in ((), ("--device", "cpu", "--tiny")))
    assert list(gpu) == list(tiny) == ["train_b8_amp", "train_b4_amp_both", "inference_b1", "inference_b8_amp"]
    tiny_only = {"--height", "--width", "--sam_input_size", "--num_threads", "--warmup_iters"}
    for name in gpu:
        flags = {a for a in gpu[name] if a.startswith("--")}
        assert gpu[name][0] == tiny[name][0]  # the same script
        assert {a for a in tiny[name] if a.startswith("--")} == flags | (tiny_only & set(tiny[name]))
        assert gpu[name][gpu[name].index("--device") + 1] == "cuda"
        assert gpu[name][gpu[name].index("--config") + 1] == "configs/endoufm_scared.yaml"
        assert tiny[name][tiny[name].index("--config") + 1] == "configs/tiny.yaml"
    assert gpu["train_b8_amp"][gpu["train_b8_amp"].index("--batch_size") + 1] == "8"


@pytest.mark.slow
def test_gpu_check_runs_end_to_end_on_the_cpu(tmp_path):
    out = tmp_path / "gpu_check"
    run = _gpu_check("--device", "cpu", "--tiny", str(out))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] and list(summary["steps"]) == ["train_b8_amp", "train_b4_amp_both", "inference_b1",
                                                        "inference_b8_amp"]
    for name, entry in summary["steps"].items():
        data = json.loads((out / f"{name}.json").read_text())
        assert entry["rc"] == 0 and entry["missing_keys"] == [], name
        assert data["device"] == "cpu" and data["torch_version"] == torch.__version__, name
        assert "cuda_version" in data and data["cuda_version"] == torch.version.cuda, name
        assert data["amp"] is name.endswith(("amp", "amp_both")), name
        assert "configs/tiny.yaml" in data["config"][0], name
    train = json.loads((out / "train_b8_amp.json").read_text())
    assert train["batch_size"] == 2 and train["speedup_interleaved"] > 0
    # bf16 against the authors' fp32: every loss term within 2 %, the gradients as a whole within 5 % (single
    # tensors whose gradient nearly cancels, e.g. a BatchNorm bias of the pose net, can differ more)
    assert train["check"]["loss_rel_diff"] < 2e-2 and train["check"]["grad_global_rel_diff"] < 5e-2
    both = json.loads((out / "train_b4_amp_both.json").read_text())
    assert both["reference_amp"] is True and both["losses_match"] is True
    assert "torch" in (out / "gpu.txt").read_text()


def _bench_train_step():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_train_step",
                                                  os.path.join(ROOT, "benchmarks", "bench_train_step.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BENCH_SMALL = ["--config", os.path.join(ROOT, "configs", "tiny.yaml"), "--height", "64", "--width", "80",
               "--sam_input_size", "64", "80", "--device", "cpu", "--num_threads", "1", "--batch_size", "1",
               "--steps", "1", "--warmup", "0"]


@pytest.mark.slow
def test_bench_train_step_amp_against_the_optimised_fp32_path(tmp_path):
    """--amp --reference optimized: the reference child runs the fast path in fp32 (not the authors'), the
    measured one in bf16 on the CPU; the versions are recorded."""
    out = tmp_path / "amp.json"
    data = _bench_train_step().main(BENCH_SMALL + ["--amp", "--reference", "optimized", "--output_json", str(out)])
    assert data["reference"] == "optimized" and data["amp"] is True and data["compile"] is False
    ref, measured = data["runs_unoptimized"][0], data["runs_optimized"][0]
    assert ref["optimized"] and not ref["amp"] and measured["optimized"] and measured["amp"]
    assert data["check"]["loss_rel_diff"] < 2e-2
    assert data["torch_version"] == torch.__version__ and data["cuda_version"] == torch.version.cuda


def test_bench_train_step_refuses_flex_training_on_the_cpu(tmp_path):
    with pytest.raises(OptionsError, match="^option --sam_attention flex"):
        _bench_train_step().main(BENCH_SMALL + ["--sam_attention", "flex", "--output_json", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()
