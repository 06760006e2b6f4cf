"""Benchmarks: the exact-math fast paths leave losses and gradients unchanged, and the bench scripts run.

Non-zero relative-position tables and LoRA B everywhere (``perturb_zero_init_``): at initialisation they are
zero and would hide a wrong fast path.
"""

import copy
import importlib.util
import json
import os

import pytest
import torch

from benchmarks.common import timing
from benchmarks.common.flops import count_flops
from benchmarks.common.inputs import perturb_zero_init_, random_batch
from benchmarks.common.steps import compare_step_results
from endoufm.checkpoints import NETWORK_NAMES, build_seeded
from endoufm.networks import sam_attention
from endoufm.networks.sam_attention import attention_blocked, attention_plain, decomposed_rel_pos_terms
from endoufm.networks.vit import Attention as ViTAttention
from endoufm.training.step import process_batch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_script(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "benchmarks", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _step(opts, optimized: bool, checkpoint_sam: bool = False, dtype=torch.float64):
    """One process_batch + backward with seeded random weights (zero-init tensors perturbed)."""
    o = copy.copy(opts)
    o.optimized, o.checkpoint_sam = optimized, checkpoint_sam
    o.height, o.width, o.sam_input_size = 64, 80, [64, 80]  # SAM grid 4×5: window padding, rel-pos resizing
    nets = build_seeded(o, NETWORK_NAMES)
    changed = perturb_zero_init_(nets, seed=1)
    necks = []
    nets["decomposition"].encoder.neck.register_forward_hook(lambda m, i, out: necks.append(out))
    for net in nets.values():
        net.to(dtype).train(True)
    batch = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in random_batch(o, 2, seed=2).items()}
    _, total, terms = process_batch(nets, batch, o)
    total.backward()
    grads = {f"{n}.{pn}": p.grad.clone() for n, net in nets.items() for pn, p in net.named_parameters()
             if p.grad is not None}
    trainable = {id(p) for net in nets.values() for p in net.trainable_parameters()}
    assert all(id(p) in trainable for net in nets.values() for p in net.parameters() if p.grad is not None)
    return {"total": total.detach(), "terms": {k: v.detach() for k, v in terms.items()}, "grads": grads,
            "nets": nets, "changed": changed, "necks": len(necks)}


@pytest.mark.parametrize("variant", ["default", "checkpoint_sam", "row_blocks"])
def test_optimized_step_equals_the_authors_execution(tiny_opts, variant, monkeypatch):
    """process_batch with opts.optimized true vs false: same total, terms and gradients of every trainable
    tensor (float64 networks; the losses run in fp32 in both, so agreement is to ~1e-6 relative)."""
    if variant == "row_blocks":  # force the blocked kernel to split a head's queries into row blocks
        monkeypatch.setattr(sam_attention, "BLOCKED_ATTENTION_ELEMENTS", 64)
    ref = _step(tiny_opts, optimized=False)
    fast = _step(tiny_opts, optimized=True, checkpoint_sam=variant == "checkpoint_sam")

    # the authors' execution: plain attention everywhere, SAM's neck computed; the fast one: neither
    enc_ref, enc_fast = ref["nets"]["decomposition"].encoder, fast["nets"]["decomposition"].encoder
    assert enc_ref.attention == "plain" and ref["necks"] == 1
    assert enc_fast.attention == "auto" and fast["necks"] == 0
    assert all(m.impl == "plain" for m in ref["nets"]["depth"].modules() if isinstance(m, ViTAttention))
    assert all(m.impl == "fused" for m in fast["nets"]["depth"].modules() if isinstance(m, ViTAttention))
    assert not ref["nets"]["depth"].res_dsc_channels_last and fast["nets"]["depth"].res_dsc_channels_last
    # the tensors that are zero at init were made non-zero
    for name in ("decomposition.encoder.blocks.3.attn.rel_pos_h", "decomposition.encoder.blocks.2.attn.rel_pos_w",
                 "decomposition.encoder.blocks.3.mlp.lin1.lora_B", "depth.encoder.blocks.0.mlp.fc1.lora_B",
                 "depth.res_dsc.1.norm4.weight"):
        assert name in ref["changed"], name

    torch.testing.assert_close(fast["total"], ref["total"], rtol=1e-6, atol=0)
    assert fast["terms"].keys() == ref["terms"].keys()
    for k in ref["terms"]:
        torch.testing.assert_close(fast["terms"][k], ref["terms"][k], rtol=1e-6, atol=1e-12, msg=k)
    assert fast["grads"].keys() == ref["grads"].keys()
    for name in ("decomposition.encoder.blocks.3.mlp.lin2.lora_B", "decomposition.encoder.blocks.2.mlp.lin1.lora_A",
                 "depth.encoder.blocks.3.mlp.fc2.lora_B", "decomposition.reflectance_head.out_conv.weight"):
        assert ref["grads"][name].abs().sum() > 0, name
    for name, g in ref["grads"].items():
        scale = g.abs().max().item()
        assert (fast["grads"][name] - g).abs().max().item() <= 1e-5 * scale + 1e-12, name


@pytest.mark.parametrize("grid,max_elements", [((5, 4), 1 << 20), ((5, 4), 7), ((6, 8), 100)])
def test_blocked_attention_matches_plain_forward_and_backward(grid, max_elements):
    """The blocked SAM kernel: same output and gradients (q, k, v, both rel-pos tables) as SAM's own."""
    q_h, q_w = grid
    n = q_h * q_w
    q, k, v = (torch.randn(3, n, 8, dtype=torch.float64, requires_grad=True) for _ in range(3))
    table_h = torch.randn(2 * q_h - 1, 8, dtype=torch.float64, requires_grad=True)
    table_w = torch.randn(5, 8, dtype=torch.float64, requires_grad=True)  # interpolated to 2*q_w-1 rows
    results = []
    for kernel in (attention_plain, lambda *a: attention_blocked(*a, max_elements=max_elements)):
        rel_h, rel_w = decomposed_rel_pos_terms(q, table_h, table_w, grid, grid)
        out = kernel(q, k, v, 0.3, rel_h, rel_w)
        weights = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
        grads = torch.autograd.grad((out * weights).sum() + out.square().sum(), [q, k, v, table_h, table_w])
        results.append((out.detach(), grads))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=1e-12, atol=1e-12)
    for a, b in zip(results[1][1], results[0][1]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        rel_h, rel_w = decomposed_rel_pos_terms(q, table_h, table_w, grid, grid)
        torch.testing.assert_close(attention_blocked(q, k, v, 0.3, rel_h, rel_w, max_elements=max_elements),
                                   results[0][0], rtol=1e-12, atol=1e-12)


def test_blocked_attention_fp32_uses_the_flash_kernel_and_agrees():
    q, k, v = (torch.randn(4, 64, 16) for _ in range(3))
    rel_h, rel_w = decomposed_rel_pos_terms(q, torch.randn(15, 16), torch.randn(15, 16), (8, 8), (8, 8))
    with torch.no_grad():
        torch.testing.assert_close(attention_blocked(q, k, v, 0.25, rel_h, rel_w, max_elements=512),
                                   attention_plain(q, k, v, 0.25, rel_h, rel_w), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="rel-pos key grid"):
        attention_blocked(q, k[:, :60], v[:, :60], 0.25, rel_h, rel_w)


def test_depth_net_scales_argument(tiny_opts):
    from endoufm.networks.build import build_depth_net

    net = build_depth_net(tiny_opts).eval()
    x = torch.rand(1, 3, 64, 80)
    with torch.no_grad():
        full, finest = net(x), net(x, scales=(0,))
    assert list(finest) == [("disp", 0)] and len(full) == 4
    torch.testing.assert_close(finest[("disp", 0)], full[("disp", 0)])
    with pytest.raises(ValueError, match="scales"):
        net(x, scales=(4,))


def test_random_batch_and_perturbation(tiny_opts):
    a, b = random_batch(tiny_opts, 2, seed=5), random_batch(tiny_opts, 2, seed=5)
    H, W = tiny_opts.height, tiny_opts.width
    for f in tiny_opts.frame_ids:
        assert a[("color_aug", f, 0)].shape == (2, 3, H, W)
        torch.testing.assert_close(a[("color_aug", f, 0)], b[("color_aug", f, 0)])
    assert a[("mask", 0)].shape == (2, H, W) and a[("mask", 0)].dtype == torch.int64
    torch.testing.assert_close(a[("K", 0)] @ a[("inv_K", 0)], torch.eye(4).expand(2, 4, 4), atol=1e-5, rtol=0)
    assert a[("K", 0)][0, 0, 0].item() == pytest.approx(0.82 * W)
    no_mes = copy.copy(tiny_opts)
    no_mes.lambda_mes = 0.0
    assert ("mask", 0) not in random_batch(no_mes, 1)

    lin = torch.nn.Linear(3, 2)
    with torch.no_grad():
        lin.bias.zero_()
        weight = lin.weight.clone()
    assert perturb_zero_init_(lin, seed=0) == ["bias"]
    assert lin.bias.abs().sum() > 0
    torch.testing.assert_close(lin.weight, weight)


def test_count_flops_of_a_linear_layer():
    lin = torch.nn.Linear(8, 16)
    assert count_flops(lambda: lin(torch.randn(4, 8))) == 2 * 4 * 8 * 16
    meta = torch.nn.Linear(8, 16, device="meta")
    assert count_flops(lambda: meta(torch.empty(4, 8, device="meta"))) == 2 * 4 * 8 * 16


def _record(path, total, grads):
    torch.save({"loss": {"total": total, "terms": {"L_ms": total / 2}}, "grads": grads,
                "trainable": sorted(grads)}, path)


def test_compare_step_results_can_fail(tmp_path):
    g = {"a": torch.ones(3), "b": torch.tensor([1.0, -2.0])}
    _record(tmp_path / "ref.pt", 1.0, g)
    _record(tmp_path / "same.pt", 1.0, {k: v.clone() for k, v in g.items()})
    _record(tmp_path / "grad.pt", 1.0, {"a": torch.ones(3), "b": torch.tensor([1.0, -2.1])})
    _record(tmp_path / "loss.pt", 1.01, g)
    _record(tmp_path / "missing.pt", 1.0, {"a": torch.ones(3)})
    ref = str(tmp_path / "ref.pt")
    assert compare_step_results(str(tmp_path / "same.pt"), ref, 1e-4, 1e-3)["match"]
    bad_grad = compare_step_results(str(tmp_path / "grad.pt"), ref, 1e-4, 1e-3)
    assert not bad_grad["match"] and bad_grad["grad_max_rel_diff_tensor"] == "b"
    assert not compare_step_results(str(tmp_path / "loss.pt"), ref, 1e-4, 1e-3)["match"]
    missing = compare_step_results(str(tmp_path / "missing.pt"), ref, 1e-4, 1e-3)
    assert not missing["match"] and missing["missing_in_optimized"] == ["b"]


def test_compare_step_results_global_bound_does_not_flake_on_a_small_cancelling_tensor(tmp_path):
    # the paper-config report: one small tensor 1.4e-3 relative off, all gradients together 2.2e-7: float32
    # summation order, not another computation; a tensor computed wrongly (O(1) off) still fails
    big = torch.full((10000,), 1.0)
    small = torch.tensor([1e-3, -1e-3])
    _record(tmp_path / "ref.pt", 1.0, {"big": big, "small": small})
    _record(tmp_path / "noise.pt", 1.0, {"big": big * (1 + 2e-7), "small": small * (1 + 1.4e-3)})
    _record(tmp_path / "wrong.pt", 1.0, {"big": big, "small": -small})
    ref = str(tmp_path / "ref.pt")
    noise = compare_step_results(str(tmp_path / "noise.pt"), ref, 1e-4, 1e-4)
    assert noise["match"] and noise["grad_max_rel_diff"] == pytest.approx(1.4e-3, rel=1e-2)
    assert noise["grad_global_rel_diff"] < 1e-6
    wrong = compare_step_results(str(tmp_path / "wrong.pt"), ref, 1e-4, 1e-4)
    assert wrong["grad_global_rel_diff"] < 1e-4 and not wrong["match"]
    assert wrong["grad_max_rel_diff_tensor"] == "small"


SMALL = ["--config", os.path.join(ROOT, "configs", "tiny.yaml"), "--height", "64", "--width", "80",
         "--sam_input_size", "64", "80", "--device", "cpu"]


def test_bench_train_step_end_to_end(tmp_path):
    out = tmp_path / "train.json"
    result = _load_script("bench_train_step").main(SMALL + ["--batch_size", "1", "--steps", "1", "--warmup", "0",
                                                            "--interleaved_steps", "1", "--output_json", str(out)])
    data = json.loads(out.read_text())
    for key in ("step_time_s", "step_time_unoptimized_s", "speedup", "peak_mem_mb", "peak_mem_unoptimized_mb",
                "mem_ratio", "device", "losses_match", "config", "batch_size", "steps", "torch_version",
                "cpu_threads"):
        assert key in data, key
    assert data == json.loads(json.dumps(result))
    assert data["device"] == "cpu" and data["losses_match"] is True
    assert data["step_time_s"] > 0 and data["peak_mem_mb"] > 0 and data["speedup"] > 0
    assert data["batch_size"] == 1 and data["steps"] == 1
    assert data["runs_optimized"][0]["optimized"] and not data["runs_unoptimized"][0]["optimized"]
    assert data["check"]["num_grad_tensors"] > 0
    assert data["speedup_interleaved"] > 0 and len(data["interleaved"]["step_times_s"]) == 1


def test_bench_inference_end_to_end(tmp_path):
    out = tmp_path / "inference.json"
    _load_script("bench_inference").main(SMALL + ["--iters", "1", "--warmup_iters", "0",
                                                  "--output_json", str(out)])
    data = json.loads(out.read_text())
    assert set(data["variants"]) == {"plain_depth_anything", "plain_depth_anything_channels_last",
                                     "endoufm_unmerged", "endoufm_merged", "endoufm_merged_nchw",
                                     "endoufm_merged_all_scales"}
    for v in data["variants"].values():
        assert v["latency_ms"] > 0 and v["throughput_fps"] > 0 and v["flops_per_frame"] > 0
    assert data["merged_vs_plain"] > 0 and data["batch_size"] == 1
    assert data["merged_vs_plain_channels_last"] > 0 and data["merged_nchw_vs_plain"] > 0
    assert data["merged_vs_unmerged_max_abs_diff"] < 1e-4
    # merging removes the low-rank branch: fewer FLOPs; a plain model has no adapters / Res-DSC / extra heads
    flops = {k: v["flops_per_frame"] for k, v in data["variants"].items()}
    assert flops["plain_depth_anything"] < flops["endoufm_merged"] < flops["endoufm_unmerged"]
    assert flops["endoufm_merged_nchw"] == flops["endoufm_merged"]  # a memory format changes no FLOPs
    assert flops["plain_depth_anything_channels_last"] == flops["plain_depth_anything"]
    step = data["train_step_flops"]
    assert step["batch_size"] == 4  # tiny.yaml's training batch
    assert step["step_flops"] == step["forward_flops"] + step["backward_flops"] > 0
    assert data["train_step_lower_bound_ms"]["measured_forward_plus_backward"] > 0
    assert timing.ratio(1.0, 0.0) != timing.ratio(1.0, 0.0)  # NaN, not an exception


@pytest.mark.parametrize("recompute", [False, True])
def test_sam_mlp_recomputes_instead_of_keeping_activations(recompute):
    """With recompute_activation the graph keeps neither the GELU output nor norm2's output (weakrefs die),
    and the gradients are bitwise those of the plain block."""
    import gc
    import weakref

    from endoufm.networks.adapters import attach_adapters
    from endoufm.networks.sam_encoder import Block

    torch.manual_seed(0)
    blk = Block(16, 2, 4.0, window_size=0, input_size=(3, 4)).double()
    attach_adapters(blk, ["mlp.lin1", "mlp.lin2"], "rvlora", 2, 2.0)
    blk.requires_grad_(False)
    perturb_zero_init_(blk, seed=3)
    for a in (blk.mlp.lin1, blk.mlp.lin2):
        a.lora_A.requires_grad_(True)
        a.lora_B.requires_grad_(True)
    x = torch.randn(2, 3, 4, 16, dtype=torch.float64, requires_grad=True)
    grads = []
    for flag in (False, recompute):
        kept = {}
        hooks = [blk.mlp.act.register_forward_hook(lambda m, i, o: kept.update(gelu=weakref.ref(o))),
                 blk.norm2.register_forward_hook(lambda m, i, o: kept.update(norm2=weakref.ref(o)))]
        blk.mlp.recompute_activation = flag
        out = blk(x)
        gc.collect()
        alive = {k: r() is not None for k, r in kept.items()}
        assert alive == {"gelu": not flag, "norm2": not flag}
        grads.append(torch.autograd.grad(out.square().sum(), [x, blk.mlp.lin1.lora_A, blk.mlp.lin2.lora_A]))
        for h in hooks:
            h.remove()
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def test_depth_head_start_reports_the_pre_activation_before_the_in_place_relu(capsys):
    rows = _load_script("depth_head_start").main(["--seeds", "1", "3", "--encoder", "tiny", "--views", "2",
                                                  "--baseline_size", "32", "--num_threads", "1"])
    assert [(r["seed"], r["depth_head_bias"]) for r in rows] == [(1, "pytorch"), (1, "positive"), (3, "pytorch"),
                                                                 (3, "positive")]
    for r in rows:
        assert (r["bias"] >= 0) if r["depth_head_bias"] == "positive" else True
        # the share of live pixels agrees with the pre-activation's range (a copy taken before the ReLU zeroes it)
        assert r["positive_share"] == (1.0 if r["pre_min"] > 0 else 0.0 if r["pre_max"] <= 0 else r["positive_share"])
        assert r["pre_min"] < r["pre_max"]
    dead = [r for r in rows if r["depth_head_bias"] == "pytorch" and r["bias"] < 0]
    assert dead and all(r["pre_min"] < 0 for r in dead)
    assert capsys.readouterr().out.count("\n") == 2 + len(rows)


def test_learning_check_compares_a_run_with_the_zero_shot_of_the_stand_in_it_was_trained_from(tmp_path):
    import shutil

    check = _load_script("learning_check")
    other = str(tmp_path / "other_standin.pth")
    shutil.copy(os.path.join(ROOT, "pretrained", "standin_depth_anything_vit_standin.pth"), other)
    run = tmp_path / "run"
    run.mkdir()
    assert check.run_depth_anything_ckpt(str(run)) is None  # no opts.json
    (run / "opts.json").write_text(json.dumps({"depth_anything_ckpt": other}))
    assert check.run_depth_anything_ckpt(str(run)) == other
    config = check.RECIPES["standin"][1]
    opts = check.zero_shot_options(config, str(tmp_path), str(tmp_path), "lstsq", other)
    assert opts.depth_anything_ckpt == other and opts.baseline == "depth_anything"
    default = check.zero_shot_options(config, str(tmp_path), str(tmp_path), "lstsq")
    assert os.path.samefile(default.depth_anything_ckpt,
                            os.path.join(ROOT, "pretrained", "standin_depth_anything_vit_standin.pth"))


def test_learning_check_rebuilds_the_depth_network_a_run_started_from(tmp_path):
    """``start_depth_net`` of a run folder holds the tensors the Trainer's depth net had before its first step."""
    from data_fixtures import tiny_options
    from test_trainer import small_opts

    from endoufm.datasets.synthetic import make_synthetic_dataset
    from endoufm.training.trainer import Trainer

    check = _load_script("learning_check")
    synthetic = make_synthetic_dataset(str(tmp_path / "data"), num_sequences=1, frames_per_sequence=8, height=64,
                                       width=80, seed=5)
    opts = small_opts(tiny_options(), synthetic, tmp_path, lambda_mes=0.0, num_epochs=1, batch_size=1, max_steps=1)
    trainer = Trainer(opts)
    before = {k: v.clone() for k, v in trainer.nets["depth"].state_dict().items()}
    trainer.train()
    _, rebuilt = check.start_depth_net(trainer.run_dir)
    state = rebuilt.state_dict()
    assert state.keys() == before.keys()
    assert all(torch.equal(state[k], before[k]) for k in before)
    after = trainer.nets["depth"].state_dict()
    assert any(not torch.equal(after[k], before[k]) for k in before)  # the step changed it: the check can fail
