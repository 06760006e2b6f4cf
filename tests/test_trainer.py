"""The Trainer: a few steps learn, resume is exact, a non-finite loss stops cleanly, DDP equals one process."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from ddp_launch import run_torchrun

from endoufm.checkpoints import build_seeded, load_networks
from endoufm.training.sampling import GlobalBatchSampler
from endoufm.training.step import process_batch
from endoufm.training.trainer import NonFiniteLossError, Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("synthetic")
    return make_synthetic_dataset(str(out), num_sequences=2, frames_per_sequence=10, height=64, width=80, seed=3)


def small_opts(tiny_opts, synthetic, tmp_path, **overrides):
    opts = tiny_opts
    opts.data_path = synthetic["data_path"]
    opts.split = synthetic["split_dir"]
    opts.eval_split = synthetic["split_dir"]
    opts.height, opts.width = 64, 80
    opts.sam_input_size = [64, 80]
    opts.batch_size = 2
    opts.num_epochs = 2
    opts.log_dir = str(tmp_path / "runs")
    opts.model_name = "t"
    opts.log_frequency = 1000
    opts.num_threads = 1
    for k, v in overrides.items():
        setattr(opts, k, v)
    return opts


def test_global_batches_are_shared_across_ranks():
    one = list(GlobalBatchSampler(10, 4, seed=1))
    two = [list(GlobalBatchSampler(10, 4, seed=1, rank=r, world_size=2)) for r in range(2)]
    # global batch k of one process = union of rank shares of batch k, with the same sample seeds
    for k in range(2):
        batch = one[4 * k:4 * k + 4]
        shares = two[0][2 * k:2 * k + 2] + two[1][2 * k:2 * k + 2]
        assert sorted(batch) == sorted(shares)
    resumed = GlobalBatchSampler(10, 4, seed=1)
    resumed.set_epoch(0, start_batch=1)
    assert list(resumed) == one[4:]


def test_steps_lower_the_loss_on_a_fixed_batch(tiny_opts, synthetic, tmp_path):
    from endoufm.datasets import build_dataset

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0)
    ds = build_dataset(opts, "train", is_train=False)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    nets = build_seeded(opts, ("depth", "decomposition", "pose", "adjust"))
    params = [p for n in nets.values() for p in n.trainable_parameters()]
    optim = torch.optim.Adam(params, lr=1e-3)
    first = None
    for _ in range(12):
        _, total, terms = process_batch(nets, batch, opts)
        optim.zero_grad()
        total.backward()
        optim.step()
        first = first if first is not None else float(total.detach())
    _, total, _ = process_batch(nets, batch, opts)
    assert float(total.detach()) < 0.9 * first
    assert set(terms) >= {"L_ms", "L_a", "L_ds", "total"} and "L_mes" not in terms


def test_run_folder_checkpoints_and_exact_resume(tiny_opts, synthetic, tmp_path):
    import copy

    base = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0)
    full = copy.copy(base)
    full.model_name = "full"
    history_full = Trainer(full).train()
    n = len(history_full)
    assert n >= 4
    run = os.path.join(full.log_dir, "full")
    assert os.path.isfile(os.path.join(run, "opts.json"))
    assert os.path.isdir(os.path.join(run, "models", "weights_0"))
    assert os.path.isfile(os.path.join(run, "models", "weights_last", "training_state.pth"))
    best = json.load(open(os.path.join(run, "models", "best.json")))
    assert best["weights"].startswith("weights_")
    # the synthetic val split has no depth GT: --selection_metric auto = photometric + depth consistency
    assert best["criterion"] == "val photometric_consistency"
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run))

    killed = copy.copy(base)
    killed.model_name = "killed"
    killed.max_steps = n // 2 + 1  # stop inside an epoch
    Trainer(killed).train()
    resumed = copy.copy(base)
    resumed.model_name = "killed"
    resumed.resume = "last"
    history_resumed = Trainer(resumed).train()
    assert len(history_resumed) == n - killed.max_steps
    for a, b in zip(history_full[killed.max_steps:], history_resumed):
        assert a["total"] == pytest.approx(b["total"], rel=1e-5, abs=1e-7)

    # the final weights agree too, and a weights folder rebuilds the model alone
    _, nets_full = load_networks(os.path.join(run, "models", "weights_last"), ("depth",))
    _, nets_res = load_networks(os.path.join(base.log_dir, "killed", "models", "weights_last"), ("depth",))
    for (k, a), b in zip(nets_full["depth"].state_dict().items(), nets_res["depth"].state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6, msg=k)


def test_resume_from_a_step_snapshot_continues_exactly(tiny_opts, synthetic, tmp_path):
    """``--resume models/step_S`` (a ``--snapshot_every_steps`` folder inside an epoch) continues the run from step
    S as it went on the first time: the same losses step by step and the same last weights."""
    import copy
    import shutil

    base = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, snapshot_every_steps=1)
    full = copy.copy(base)
    full.model_name = "full"
    history_full = Trainer(full).train()
    n = len(history_full)
    s = n // 2 + 1  # inside the second epoch
    run = os.path.join(base.log_dir, "full")
    copied = os.path.join(base.log_dir, "again")
    shutil.copytree(run, copied)
    resumed = copy.copy(base)
    resumed.model_name = "again"
    resumed.resume = os.path.join(copied, "models", f"step_{s}")
    history_resumed = Trainer(resumed).train()
    assert len(history_resumed) == n - s
    for a, b in zip(history_full[s:], history_resumed):
        assert a["total"] == pytest.approx(b["total"], rel=1e-5, abs=1e-7)
    _, nets_full = load_networks(os.path.join(run, "models", "weights_last"), ("depth",))
    _, nets_res = load_networks(os.path.join(copied, "models", "weights_last"), ("depth",))
    for (k, a), b in zip(nets_full["depth"].state_dict().items(), nets_res["depth"].state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6, msg=k)


def test_trainable_only_checkpoint_of_a_run_loads(tiny_opts, synthetic, tmp_path):
    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, max_steps=1, save_trainable_only=True)
    Trainer(opts).train()
    folder = os.path.join(opts.log_dir, opts.model_name, "models", "weights_last")
    obj = torch.load(os.path.join(folder, "depth.pth"), weights_only=True)
    # no pretrained file named: nothing can be rebuilt from one, every tensor is saved (tests/test_adapter_checkpoints)
    assert set(obj) == {"own", "base_weights", "base_source"} and obj["base_weights"] == []
    _, nets = load_networks(folder, ("depth", "decomposition"))
    assert set(nets) == {"depth", "decomposition"}


def test_nonfinite_loss_stops_with_step_and_term(tiny_opts, synthetic, tmp_path, monkeypatch):
    from endoufm import losses

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, max_steps=3)
    real = losses.reflectance_alignment_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        value = real(*args, **kwargs)
        return value * float("nan") if calls["n"] > 8 else value  # 8 calls = one step (4 scales x 2 sources)

    monkeypatch.setattr(losses, "reflectance_alignment_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"step 2 .*L_a"):  # 1-based, as losses.jsonl
        Trainer(opts).train()
    assert os.path.isfile(os.path.join(opts.log_dir, opts.model_name, "models", "weights_last", "depth.pth"))

    calls["n"] = 0
    opts.skip_nonfinite = True
    opts.model_name = "skip"
    history = Trainer(opts).train()
    assert len(history) == 1  # steps 1 and 2 were skipped


@pytest.mark.slow
def _one_and_two_processes(config: str, opts, extra) -> dict:
    """Train ``config`` on the test data as ``<log_dir>/one`` (one process) and ``<log_dir>/two`` (torchrun, 2
    processes), 2 steps at the global batch 4 on 1 thread each; the logged step losses of each run."""
    args = ["--config", os.path.join(ROOT, "configs", config), "--data_path", opts.data_path,
            "--split", opts.split, "--eval_split", opts.eval_split, "--height", "64", "--width", "80",
            "--sam_input_size", "64", "80", "--batch_size", "4", "--max_steps", "2", "--num_epochs", "2",
            "--log_dir", opts.log_dir, "--num_threads", "1", "--num_workers", "0", "--device", "cpu", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    train = os.path.join(ROOT, "train.py")
    one = subprocess.run([sys.executable, train, *args, "--model_name", "one"], env=env, cwd=ROOT,
                         capture_output=True, text=True)
    assert one.returncode == 0, one.stderr[-3000:]
    two = run_torchrun(2, [train, *args, "--model_name", "two"], env=env, cwd=ROOT)
    assert two.returncode == 0, two.stderr[-3000:]
    losses = {}
    for name in ("one", "two"):
        with open(os.path.join(opts.log_dir, name, "losses.jsonl")) as f:
            losses[name] = [json.loads(line)["total"] for line in f]
    return losses


def _update_and_gap(init, one, two):
    """(‖one − init‖, ‖one − two‖) over the parameters ``one`` trains (networks' state dicts), and their names."""
    sd0, sd1, sd2 = init.state_dict(), one.state_dict(), two.state_dict()
    ids = {id(p) for p in one.trainable_parameters()}
    trained = [k for k, p in one.named_parameters() if id(p) in ids]
    update = sum(float((sd1[k] - sd0[k]).norm()) ** 2 for k in trained) ** 0.5
    gap = sum(float((sd1[k] - sd2[k]).norm()) ** 2 for k in trained) ** 0.5
    return update, gap, trained


def test_ddp_two_processes_equal_one(tiny_opts, synthetic, tmp_path):
    opts = small_opts(tiny_opts, synthetic, tmp_path)
    losses = _one_and_two_processes("tiny.yaml", opts, ["--lambda_mes", "0", "--save_frequency", "1"])
    assert losses["one"] == pytest.approx(losses["two"], rel=1e-3)
    names = ("depth", "decomposition", "adjust", "pose")
    _, init = load_networks(os.path.join(opts.log_dir, "one", "models", "weights_0"), names)  # after step 1
    _, one = load_networks(os.path.join(opts.log_dir, "one", "models", "weights_last"), names)
    _, two = load_networks(os.path.join(opts.log_dir, "two", "models", "weights_last"), names)
    for name in names:
        update, differ, _ = _update_and_gap(init[name], one[name], two[name])
        assert update > 0, f"{name} did not train"
        # Adam normalises every gradient element, which amplifies float noise in tiny gradients: compare the
        # step-2 updates as a whole (pose included: its BatchNorm uses the global batch, GlobalBatchNorm2d).
        # The pose net's BatchNorm amplifies the rounding of the all-reduced statistics: measured 0.56 % on one
        # CPU (< 0.1 % on another); per-rank statistics (--sync_bn false, the bug this guards) give 229 %.
        tolerance = 3e-2 if name == "pose" else 1e-3
        assert differ < tolerance * update, f"{name}: DDP update differs by {differ / update:.2%}"
        sd1, sd2 = one[name].state_dict(), two[name].state_dict()
        for k in sd1:
            if "running" in k:
                torch.testing.assert_close(sd1[k], sd2[k], rtol=1e-3, atol=1e-5, msg=f"{name}.{k}")


def test_ddp_two_processes_equal_one_in_the_papers_regime(tiny_opts, synthetic, tmp_path):
    """configs/tiny_standin.yaml under torchrun (the paper's regime: frozen stand-in encoders with their
    adapters, the frozen pose stand-in, L_mes on) trains as one process does: the same losses and updates.
    L_ms, L_a and L_mes pool the whole batch (docs/training.md, "Several GPUs"): pooled per process, the depth
    update was 4.4 % away from one process's (measured); pooled over the global batch, 0.02 %."""
    opts = small_opts(tiny_opts, synthetic, tmp_path)
    masks = str(tmp_path / "masks")  # SLIC label maps, as the demo makes them
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "generate_masks.py"), "--data_path", opts.data_path,
                    "--split", opts.split, "--method", "slic", "--mask_dir", masks, "--quiet"], check=True, cwd=ROOT)
    losses = _one_and_two_processes("tiny_standin.yaml", opts, ["--mask_dir", masks, "--log_frequency", "1",
                                                                "--snapshot_every_steps", "2"])
    assert len(losses["one"]) == 2 and losses["one"] == pytest.approx(losses["two"], rel=1e-3)
    names = ("depth", "decomposition", "adjust", "pose")
    models = {run: os.path.join(opts.log_dir, run, "models") for run in ("one", "two")}
    _, init = load_networks(os.path.join(models["one"], "step_0"), names)  # the initialisation
    _, one = load_networks(os.path.join(models["one"], "step_2"), names)
    _, two = load_networks(os.path.join(models["two"], "step_2"), names)
    for name in names:
        update, differ, trained = _update_and_gap(init[name], one[name], two[name])
        if name == "pose":  # the pose stand-in is frozen: nothing trains, nothing moves
            assert not trained
            for k, v in init[name].state_dict().items():
                torch.testing.assert_close(one[name].state_dict()[k], v, msg=k)
                torch.testing.assert_close(two[name].state_dict()[k], v, msg=k)
            continue
        assert update > 0, f"{name} did not train"
        assert differ < 1e-3 * update, f"{name}: DDP update differs by {differ / update:.2%}"


def test_validation_reports_depth_metrics_when_val_has_gt_and_selects_on_them(tiny_opts, synthetic, tmp_path):
    from endoufm.datasets import build_dataset

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, num_epochs=1)
    datasets = {"train": build_dataset(opts, "train", is_train=True),
                "val": build_dataset(opts, "test", is_train=False)}  # the synthetic test split has depth GT
    trainer = Trainer(opts, datasets=datasets)
    trainer.train()
    val = trainer.validate()
    assert 0 < val["depth/abs_rel"] < 1 and 0 <= val["depth/a1"] <= 1
    best = json.load(open(os.path.join(opts.log_dir, opts.model_name, "models", "best.json")))
    assert best["criterion"] == "val depth/abs_rel"
    assert os.path.isdir(os.path.join(opts.log_dir, opts.model_name, "models", best["weights"]))


def test_lr_is_decayed_once_after_epoch_10_and_logged_per_step(tiny_opts, synthetic, tmp_path):
    """Paper §IV-A / the authors' MultiStepLR([10], 0.1) stepped per epoch: 30 epochs run at
    [1e-4] * 10 + [1e-5] * 20 (not a decay every 10 epochs). One step per epoch, read from losses.jsonl."""
    from endoufm.datasets import build_dataset
    from endoufm.options import options_from_dict

    assert options_from_dict({}).lr_milestones == [10]  # the default is the single decay
    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, num_epochs=30, learning_rate=1e-4,
                      lr_milestones=[10], scheduler_gamma=0.1, save_frequency=1000, height=32, width=48,
                      sam_input_size=[32, 48], batch_size=1, frame_ids=[0, 1], scales=[0])
    train = build_dataset(opts, "train", is_train=False)
    datasets = {"train": torch.utils.data.Subset(train, [0]), "val": torch.utils.data.Subset(train, [])}
    Trainer(opts, datasets=datasets).train()
    with open(os.path.join(opts.log_dir, opts.model_name, "losses.jsonl")) as f:
        records = [json.loads(line) for line in f]
    assert [r["epoch"] for r in records] == list(range(30))
    assert [r["lr"] for r in records] == pytest.approx([1e-4] * 10 + [1e-5] * 20, rel=1e-12)


def test_lr_milestones_must_increase():
    """Checked once, with the options at parse time (``options.checks``), before a Trainer is built."""
    from endoufm.options import OptionsError, parse_options

    with pytest.raises(OptionsError, match="lr_milestones"):
        parse_options(["--lr_milestones", "20", "10"])


class _WithStripes(torch.utils.data.Dataset):
    """A dataset's samples plus a fixed label map ("mask", 0) of vertical stripes (ids 0..4)."""

    def __init__(self, dataset, height, width):
        self.dataset = dataset
        self.labels = (torch.arange(width) * 5 // width).expand(height, width).clone()

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = dict(self.dataset[index])
        sample[("mask", 0)] = self.labels.clone()
        return sample


def test_online_mask_perturbation_reaches_l_mes_seeded_by_seed_and_step(tiny_opts, synthetic, tmp_path,
                                                                        monkeypatch):
    from endoufm import losses
    from endoufm.datasets import build_dataset
    from endoufm.masks import perturb_label_maps
    from endoufm.training.step import mask_perturbation_rng

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.003, max_steps=3, batch_size=1,
                      height=32, width=48, sam_input_size=[32, 48], frame_ids=[0, 1], scales=[0],
                      mask_perturbation="online")
    import copy

    no_files = copy.copy(opts)
    no_files.lambda_mes = 0.0  # the synthetic data has no mask files: the wrapper supplies the label maps
    base = _WithStripes(build_dataset(no_files, "train", is_train=False), 32, 48)
    seen = []
    real = losses.mask_guided_smoothness

    def record(disp, image, labels, **kwargs):
        seen.append(labels.clone())
        return real(disp, image, labels, **kwargs)

    monkeypatch.setattr(losses, "mask_guided_smoothness", record)
    Trainer(opts, datasets={"train": torch.utils.data.Subset(base, [0, 1, 2]),
                            "val": torch.utils.data.Subset(base, [])}).train()
    assert len(seen) == 3
    stripes = base.labels[None]
    for step, labels in enumerate(seen):  # the op of step k, drawn from (seed, k) alone, on the loaded map
        assert torch.equal(labels, perturb_label_maps(stripes, mask_perturbation_rng(opts.seed, step)))
    assert any(not torch.equal(labels, stripes) for labels in seen)

    opts.lambda_mes, opts.model_name = 0.0, "t_no_mes"
    with pytest.raises(ValueError, match="mask_perturbation"):
        Trainer(opts)


def test_monodepth2_control_step_runs_no_decomposition(tiny_opts, synthetic, tmp_path):
    from endoufm.datasets import build_dataset

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, loss_variant="monodepth2")
    ds = build_dataset(opts, "train", is_train=True)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    nets = build_seeded(opts, ("depth", "decomposition", "pose", "adjust"))

    def refuse(*args, **kwargs):
        raise AssertionError("the decomposition / adjustment net ran in a monodepth2 step")

    nets["decomposition"].forward = refuse
    nets["adjust"].forward = refuse
    outputs, total, terms = process_batch(nets, batch, opts)
    assert set(terms) >= {"L_reproj", "L_smooth", "automask", "total"} and "L_ms" not in terms
    assert 0 < float(total.detach()) < 1 and ("synth", 1) in outputs
    total.backward()
    depth_grads = [p.grad for p in nets["depth"].trainable_parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in depth_grads)
    assert any(p.grad is not None for p in nets["pose"].trainable_parameters())
    opts.automask = False  # plain minimum reprojection: no automask fraction is reported
    _, _, terms = process_batch(nets, batch, opts)
    assert "automask" not in terms and "L_reproj" in terms


def test_selection_metric_picks_the_val_key():
    from endoufm.training.selection import selection_key as key  # of the val keys alone: not of --lambda_gc

    with_gt = {"total": 0.1, "photometric": 0.2, "depth/abs_rel": 0.3}
    without_gt = {"total": 0.1, "photometric": 0.2, "photometric_consistency": 0.25}
    assert key(with_gt, "auto") == "depth/abs_rel" and key(without_gt, "auto") == "photometric_consistency"
    assert key(with_gt, "val_loss") == "total" and key(with_gt, "photometric") == "photometric"
    assert key(with_gt, "abs_rel") == "depth/abs_rel"
    assert key(dict(without_gt, depth_consistency=0.01), "depth_consistency") == "depth_consistency"
    with pytest.raises(ValueError, match="--selection_metric abs_rel: the val split has no depth GT"):
        key(without_gt, "abs_rel")


@pytest.mark.parametrize("variant", ["endoufm", "monodepth2"])
def test_lambda_gc_adds_the_depth_consistency_term(tiny_opts, synthetic, tmp_path, variant):
    from endoufm import geometry, losses
    from endoufm.datasets import build_dataset

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, loss_variant=variant, lambda_gc=0.0)
    ds = build_dataset(opts, "train", is_train=False)
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    nets = build_seeded(opts, ("depth", "decomposition", "pose", "adjust"))
    with torch.no_grad():
        _, base, base_terms = process_batch(nets, batch, opts)
    assert "L_gc" not in base_terms and ("disp_source", 1) not in process_batch(nets, batch, opts)[0]
    opts.lambda_gc = 0.5
    outputs, total, terms = process_batch(nets, batch, opts)
    # the sources' depth is the depth net's own prediction on each source frame
    with torch.no_grad():
        for f in opts.frame_ids[1:]:
            assert torch.allclose(outputs[("disp_source", f)], nets["depth"](batch[("color_aug", f, 0)])[("disp", 0)],
                                  atol=1e-5)
        h, w = batch[("color_aug", 0, 0)].shape[-2:]

        def depth(d):
            return geometry.disp_to_depth(geometry.upsample_to(d, (h, w)), opts.min_depth, opts.max_depth)[1]
        gc = np.mean([float(losses.geometric_consistency(depth(outputs[("disp", 0)]),
                                                         depth(outputs[("disp_source", f)]), batch[("K", 0)],
                                                         batch[("inv_K", 0)], outputs["poses"][f]))
                      for f in opts.frame_ids[1:]])
    assert gc > 0 and abs(float(terms["L_gc"]) - gc) < 1e-6
    assert abs(float(total.detach()) - (float(base) + 0.5 * gc)) < 1e-5
    assert abs(float(terms["total"]) - float(total.detach())) < 1e-7
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in nets["depth"].trainable_parameters())


def test_validation_reports_depth_consistency_and_can_select_on_it(tiny_opts, synthetic, tmp_path):
    from endoufm.training import step as T

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, selection_metric="depth_consistency",
                      num_workers=0)
    trainer = Trainer(opts)
    val = trainer.validate()
    # the mean over the val samples (batch 1) of the --lambda_gc term on the depth net's own source depths
    values = []
    trainer.set_train(False)
    with torch.no_grad():
        for i in range(len(trainer.datasets["val"])):
            inputs = torch.utils.data.default_collate([trainer.datasets["val"][i]])
            outputs = T.forward_networks(trainer.nets, inputs, opts)
            outputs.update(T.source_disparities(trainer.nets["depth"], inputs, list(opts.frame_ids)))
            values.append(float(T.geometric_consistency_loss(inputs, outputs, opts)))
    assert values and abs(val["depth_consistency"] - np.mean(values)) < 1e-6
    assert abs(val["photometric_consistency"] - (val["photometric"] + val["depth_consistency"])) < 1e-9
    assert trainer._select(0, val) and trainer.best["criterion"] == "val depth_consistency"


def test_gc_start_epoch_turns_the_depth_consistency_term_on_at_that_epoch(tiny_opts, synthetic, tmp_path):
    from endoufm.training.step import options_for_epoch

    opts = small_opts(tiny_opts, synthetic, tmp_path, lambda_mes=0.0, lambda_gc=0.5, gc_start_epoch=1,
                      num_epochs=2, max_steps=4)
    assert options_for_epoch(opts, 0).lambda_gc == 0.0 and options_for_epoch(opts, 1) is opts
    assert opts.lambda_gc == 0.5  # the run's options are not changed
    Trainer(opts).train()
    records = [json.loads(line) for line in open(os.path.join(opts.log_dir, opts.model_name, "losses.jsonl"))]
    by_epoch = {e: [r for r in records if r.get("epoch") == e and "L_ms" in r] for e in (0, 1)}
    assert by_epoch[0] and by_epoch[1]
    assert all("L_gc" not in r for r in by_epoch[0]) and all("L_gc" in r for r in by_epoch[1])
    stored = json.load(open(os.path.join(opts.log_dir, opts.model_name, "opts.json")))
    assert stored["lambda_gc"] == 0.5 and stored["gc_start_epoch"] == 1
