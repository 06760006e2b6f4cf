"""The paper configs against the authors' training (issue 22, items 6-11): pretrained files required, the Hamlyn
loader's K, the ablation overlays driving both ViTs' adapters, DV-LoRA as the authors' trainer runs it, the
paper's evaluation ranges and SERV-CT view."""

from __future__ import annotations

import os

import numpy as np
import pytest

from endoufm.options import GROUPS, OptionsError, build_parser, load_config_file, options_from_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _config(*names, **extra):
    parser = build_parser(GROUPS.keys())
    values = {}
    for name in names:
        loaded = load_config_file(os.path.join(ROOT, "configs", name), parser)
        loaded.pop("__other__")
        values.update(loaded)
    values.update(extra)
    return options_from_dict(values)


@pytest.mark.parametrize("config", ["endoufm_scared.yaml", "endoufm_hamlyn.yaml"])
def test_paper_configs_refuse_to_train_without_the_pretrained_files(tmp_path, config):
    from endoufm.checkpoints import missing_pretrained
    from endoufm.training.trainer import Trainer

    opts = _config(config, log_dir=str(tmp_path), model_name="run", device="cpu")
    assert missing_pretrained(opts) == ["--depth_anything_ckpt", "--medsam_ckpt", "--pose_ckpt"]
    with pytest.raises(OptionsError, match="--depth_anything_ckpt, --medsam_ckpt, --pose_ckpt not given") as info:
        Trainer(opts)
    assert "\n" not in str(info.value) and not os.path.exists(tmp_path / "run")  # refused before any work
    opts.random_init = ["decomposition"]
    assert missing_pretrained(opts) == ["--depth_anything_ckpt", "--pose_ckpt"]
    opts.random_init = ["all"]
    assert missing_pretrained(opts) == []
    opts.random_init, opts.loss_variant = [], "monodepth2"
    assert missing_pretrained(opts) == ["--depth_anything_ckpt", "--pose_ckpt"]
    opts.loss_variant = "endoufm"
    opts.random_init, opts.depth_net = [], "resnet18"
    assert missing_pretrained(opts)[0] == "--depth_resnet_ckpt"
    assert missing_pretrained(_config("tiny.yaml")) == []  # test configs keep random weights without asking


def test_every_paper_train_command_passes_the_pretrained_check():
    from endoufm.checkpoints import missing_pretrained
    from endoufm.experiments.commands import train_command
    from endoufm.experiments.registry import EXPERIMENTS
    from endoufm.options import parse_options

    for exp in EXPERIMENTS.values():
        if exp.trains:
            argv = [a if not a.startswith("configs/") else os.path.join(ROOT, a) for a in train_command(exp, seed="314")[2:]]
            opts = parse_options(argv)
            assert missing_pretrained(opts) == [], exp.name
            assert opts.require_pretrained, exp.name


@pytest.mark.parametrize("overlay", ["rank2", "rank8", "lora", "dvlora", "vera"])
def test_adapter_overlays_set_the_sam_adapters_too(overlay):
    opts = _config("endoufm_scared.yaml", f"ablations/{overlay}.yaml")
    base = _config("endoufm_scared.yaml")
    assert opts.decomp_adapter == opts.depth_adapter
    assert (opts.decomp_adapter_rank, opts.decomp_adapter_alpha) == (opts.adapter_rank, opts.adapter_alpha)
    assert (opts.depth_adapter, opts.adapter_rank) != (base.depth_adapter, base.adapter_rank)


def test_dvlora_row_never_trains_the_vectors_and_the_endodac_switch_is_an_option():
    from endoufm.networks.build import build_decomposition_net, build_depth_net

    opts = _config("tiny.yaml", **{k: v for k, v in vars(_config("ablations/dvlora.yaml")).items()
                                   if k.startswith(("depth_adapter", "decomp_adapter", "dvlora"))})
    opts.dvlora_warmup_steps = 3
    assert not opts.dvlora_train_vectors and opts.decomp_adapter == "dvlora"
    for net in (build_depth_net(opts), build_decomposition_net(opts)):
        adapters = list(net.adapters().values())
        net.set_step(10 ** 6)
        assert all(not a.vec_u.requires_grad and not a.vec_v.requires_grad and a.lora_A.requires_grad
                   for a in adapters)
        vectors = {id(p) for a in adapters for p in (a.vec_u, a.vec_v)}
        assert not vectors & {id(p) for p in net.trainable_parameters()}
    opts.dvlora_train_vectors = True
    net = build_depth_net(opts)
    net.set_step(3)
    assert all(a.vec_u.requires_grad and not a.lora_A.requires_grad for a in net.adapters().values())


def test_hamlyn_config_is_the_authors_loader_and_k_is_not_mirrored(tmp_path, monkeypatch):
    from data_fixtures import make_hamlyn

    from endoufm.datasets import base, dataset_from_lines
    from endoufm.datasets.splits import SplitLine

    opts = _config("endoufm_hamlyn.yaml")
    assert (opts.hamlyn_intrinsics, opts.hamlyn_crop, opts.flip_cx) == ("ref", "none", False)
    name = make_hamlyn(str(tmp_path), 20, range(0, 4), size=(64, 96), intrinsics=np.eye(3) * 50)
    monkeypatch.setattr(base, "FLIP_PROB", 1.0)
    lines = [SplitLine(name, 1, "l", "<test>", 1)]
    for flip_cx, cx in ((False, 0.55), (True, 0.45)):
        opts = _config("endoufm_hamlyn.yaml", data_path=str(tmp_path), height=64, width=96, lambda_mes=0.0,
                       flip_cx=flip_cx)
        sample = dataset_from_lines(opts, lines, None, is_train=True)[0]
        assert sample[("K", 0)][0, 2].item() == pytest.approx(cx * 96)
        assert sample[("K", 0)][0, 0].item() == pytest.approx(1.45 * 96)


def test_paper_evaluation_commands_use_the_authors_ranges_and_servct_right_view(tmp_path):
    from endoufm.datasets import split_lines
    from endoufm.experiments.registry import EVALUATIONS

    for stem in ("depth_hamlyn", "depth_servct", "depth_endonerf"):
        args = " ".join(EVALUATIONS[stem].args)
        assert "--eval_min_depth 0.001 --eval_max_depth 150" in args, stem
    assert "--servct_view right" in " ".join(EVALUATIONS["depth_servct"].args)
    for i in (1, 2):
        folder = tmp_path / "Experiment_1" / "Left_rectified"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"00{i}.png").write_bytes(b"")
    for view, side in (("left", "l"), ("right", "r")):
        opts = options_from_dict({"dataset": "servct", "data_path": str(tmp_path), "eval_split": "all",
                                  "servct_view": view})
        _, lines = split_lines(opts, "test")
        assert [ln.side for ln in lines] == [side, side]


def test_bootstrap_intervals_are_seeded_and_cover_the_mean():
    from endoufm.evaluation.depth import bootstrap_ci

    rng = np.random.default_rng(1)
    values = rng.normal(0.05, 0.02, (551, 2))
    low, high = bootstrap_ci(values, 2000, seed=3)
    again = bootstrap_ci(values, 2000, seed=3)
    assert np.array_equal(low, again[0]) and np.array_equal(high, again[1])
    mean = values.mean(axis=0)
    assert np.all(low < mean) and np.all(mean < high)
    # the half width of a mean's 95 % interval is about 1.96 standard errors
    half = (high - low) / 2
    assert np.allclose(half, 1.96 * values.std(axis=0) / np.sqrt(len(values)), rtol=0.1)
    other = bootstrap_ci(values, 2000, seed=4)
    assert not np.array_equal(low, other[0])


def test_evaluate_depth_reports_the_intervals_in_json_and_table(tmp_path, tiny_opts, capsys):
    import json

    from test_eval_depth import _tiny_scared, _tiny_weights

    import evaluate_depth

    weights = _tiny_weights(tmp_path / "weights_0", tiny_opts)
    data = _tiny_scared(str(tmp_path / "data"), range(1, 5))
    split = tmp_path / "split"
    split.mkdir()
    (split / "test_files.txt").write_text("".join(f"dataset1/keyframe1\t{f}\tl\n" for f in range(1, 5)))
    np.savez(split / "gt_depths.npz", data=np.random.default_rng(0).uniform(10, 100, (4, 64, 80)).astype(np.float32))
    out = tmp_path / "depth.json"
    runs = []
    for seed in ("1", "1", "2"):
        evaluate_depth.main(["--load_weights_folder", str(weights), "--data_path", data, "--eval_split",
                             str(split / "test_files.txt"), "--output_json", str(out), "--seed", seed,
                             "--bootstrap_samples", "200", "--num_threads", "1"])
        runs.append(json.load(open(out)))
    assert "95 % interval, low" in capsys.readouterr().out
    ci = runs[0]["ci95"]
    assert all(ci[m][0] <= runs[0][m] <= ci[m][1] for m in ci)
    assert runs[0]["ci95"] == runs[1]["ci95"] and runs[0]["ci95"] != runs[2]["ci95"]
    assert runs[0]["bootstrap"]["samples"] == 200 and runs[0]["bootstrap"]["seed"] == 1
