"""Fault injection (issue #13): every fault names its cause, and nothing written before it changes.

Tiny synthetic data (one 8-frame sequence at 64×80), the tiny models of configs/tiny.yaml; subprocesses only for
the file-size limit (a full disk) and the CLI's ``error:`` line.
"""

import copy
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from ddp_launch import free_port, port_taken, torchrun_prefix
from test_trainer import small_opts

from endoufm.checkpoints import NETWORK_NAMES, build_seeded, load_networks, load_torch_file, save_networks
from endoufm.cli import run_cli
from endoufm.datasets import DatasetError, build_dataset
from endoufm.errors import CheckpointError, DiskFullError, NonFiniteError
from endoufm.evaluation.depth import DepthEvalError
from endoufm.options import OptionsError, parse_options
from endoufm.training import selection
from endoufm.training.run_folder import RunFolderError
from endoufm.training.trainer import NonFiniteLossError, Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def synthetic_small(tmp_path_factory):
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("faults_synthetic")
    return make_synthetic_dataset(str(out), num_sequences=1, frames_per_sequence=8, height=64, width=80, seed=3)


@pytest.fixture
def synthetic_copy(synthetic_small, tmp_path):
    """A private copy of the synthetic dataset, to corrupt."""
    root = str(tmp_path / "data")
    shutil.copytree(synthetic_small["data_path"], root)
    return {"data_path": root, "split_dir": os.path.join(root, "splits")}


def digest(folder):
    """{relative path: sha1} of every file under ``folder`` (what 'unchanged' means here)."""
    out = {}
    for dirpath, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(dirpath, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = hashlib.sha1(f.read()).hexdigest()
    return out


def poison_second_step(monkeypatch):
    """L_a becomes NaN from the second training step on (8 calls a step: 4 scales x 2 source frames)."""
    from endoufm import losses

    real = losses.reflectance_alignment_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        value = real(*args, **kwargs)
        return value * float("nan") if calls["n"] > 8 else value

    monkeypatch.setattr(losses, "reflectance_alignment_loss", poisoned)
    return calls


def weights_of(opts):
    folder = os.path.join(opts.log_dir, opts.model_name, "models", "weights_last")
    return {name: torch.load(os.path.join(folder, f"{name}.pth"), weights_only=True) for name in NETWORK_NAMES}


# ------------------------------------------------------------------------------------------ 1. non-finite


def test_nonfinite_step_leaves_every_parameter_and_buffer_as_before(tiny_opts, synthetic_small, tmp_path,
                                                                    monkeypatch, capsys):
    base = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=1)
    one = copy.copy(base)
    one.model_name, one.max_steps = "one", 1
    Trainer(one).train()
    after_step_1 = weights_of(one)

    calls = poison_second_step(monkeypatch)
    skip = copy.copy(base)
    skip.model_name, skip.max_steps, skip.skip_nonfinite = "skip", 2, True
    history = Trainer(skip).train()
    out = capsys.readouterr().out
    assert len(history) == 1
    assert "non-finite loss at step 2 " in out and "step skipped" in out  # 1-based, as losses.jsonl
    assert "training finished: 1 optimiser steps (1 more skipped" in out
    calls["n"] = 0
    stop = copy.copy(base)
    stop.model_name, stop.max_steps = "stop", 2
    with pytest.raises(NonFiniteLossError, match=r"step 2 .*L_a"):
        Trainer(stop).train()
    with open(os.path.join(stop.log_dir, "stop", "losses.jsonl")) as f:
        assert [json.loads(line)["step"] for line in f] == [1]

    # the forward pass of step 2 ran the pose net's BatchNorm in train mode: its running statistics, like
    # every parameter, must be those after step 1
    for run in (skip, stop):
        weights = weights_of(run)
        for name in NETWORK_NAMES:
            assert weights[name].keys() == after_step_1[name].keys()
            for key, value in after_step_1[name].items():
                assert torch.equal(weights[name][key], value), f"{run.model_name}: {name}.{key} changed"
    assert any("running_mean" in k for k in after_step_1["pose"])


def test_a_checkpoint_with_a_nonfinite_tensor_is_never_written(tiny_opts, tmp_path):
    folder = str(tmp_path / "weights_last")
    net = torch.nn.BatchNorm2d(3)
    save_networks(folder, {"pose": net}, tiny_opts)
    before = digest(folder)
    net.running_mean[1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"refusing to write .*weights_last.*pose\.running_mean"):
        save_networks(folder, {"pose": net}, tiny_opts)
    assert digest(folder) == before
    assert sorted(os.listdir(tmp_path)) == ["weights_last"]  # no temporary folder left behind


def test_a_frame_with_nonfinite_pixels_is_a_data_error_naming_it(tiny_opts, synthetic_copy, tmp_path):
    opts = small_opts(tiny_opts, synthetic_copy, tmp_path, lambda_mes=0.0)
    ds = build_dataset(opts, "train", is_train=False)
    path = ds.frame_path(ds.lines[0], 0)
    nan_image = np.full((64, 80, 3), np.nan, np.float32)
    tiff = str(tmp_path / "nan.tiff")
    assert cv2.imwrite(tiff, nan_image)
    os.replace(tiff, path)  # a float TIFF under the frame's .png name (cv2.imread reads it)
    with pytest.raises(DatasetError) as exc:
        build_dataset(opts, "train", is_train=False)
    assert path in str(exc.value) and "8- or 16-bit" in str(exc.value)
    unchecked = build_dataset(opts, "train", is_train=False, check=False)
    with pytest.raises(DatasetError, match="non-finite pixel values") as exc:
        unchecked[0]
    assert path in str(exc.value)


def test_a_val_result_from_nonfinite_outputs_is_never_selected():
    assert selection.select(None, 0, {"total": float("nan"), "nonfinite_batches": 0.0}, "val_loss") is None
    # NaN poses: L_ms, L_a = 0
    assert selection.select(None, 0, {"total": 0.01, "nonfinite_batches": 1.0}, "val_loss") is None
    best = selection.select(None, 1, {"total": 0.3, "nonfinite_batches": 0.0}, "val_loss")
    assert best["epoch"] == 1 and best["weights"] == "weights_1" and best["criterion"] == "val total"
    assert selection.select(best, 2, {"total": float("-inf"), "nonfinite_batches": 0.0}, "val_loss") is None
    # no val GT: photometric + depth consistency, which must be finite too
    assert selection.select(best, 3, {"total": 0.1, "photometric_consistency": float("nan"),
                                      "nonfinite_batches": 0.0}, "auto") is None
    outputs = {("disp", 0): torch.ones(1, 1, 2, 2), "poses": {-1: torch.full((1, 4, 4), float("nan"))}}
    assert not selection.outputs_finite(outputs, {"total": 0.0})
    outputs["poses"][-1] = torch.eye(4)[None]
    assert selection.outputs_finite(outputs, {"total": 0.0})


# ------------------------------------------------------------------------------------- 2-3. run folder, best


def test_rerun_into_an_existing_run_folder_is_refused(tiny_opts, synthetic_small, tmp_path):
    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=1, max_steps=1)
    Trainer(opts).train()
    run = os.path.join(opts.log_dir, opts.model_name)
    before = digest(run)
    with pytest.raises(RunFolderError) as exc:
        Trainer(copy.copy(opts))
    for part in (run, "--resume", "--model_name", "--overwrite"):
        assert part in str(exc.value)
    assert digest(run) == before

    stale = os.path.join(run, "models", "weights_7")
    os.makedirs(stale)
    again = copy.copy(opts)
    again.overwrite = True
    Trainer(again).train()
    assert not os.path.exists(stale) and os.path.isfile(os.path.join(run, "models", "weights_last", "depth.pth"))

    # --overwrite never deletes a folder that is not a run folder
    other = os.path.join(opts.log_dir, "mine")
    os.makedirs(os.path.join(other, "models"))
    with open(os.path.join(other, "models", "notes.txt"), "w") as f:
        f.write("keep me")
    mine = copy.copy(again)
    mine.model_name = "mine"
    with pytest.raises(RunFolderError, match="not deleted"):
        Trainer(mine)
    assert os.path.isfile(os.path.join(other, "models", "notes.txt"))


def test_best_record_is_written_after_the_checkpoint_it_names(tiny_opts, synthetic_small, tmp_path, monkeypatch):
    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=1)
    trainer = Trainer(opts)
    monkeypatch.setattr(trainer, "run_epoch", lambda: False)
    val = {"total": 0.5, "photometric": 0.2, "photometric_consistency": 0.25, "nonfinite_batches": 0.0}
    monkeypatch.setattr(trainer, "validate", lambda: val)
    real = trainer.save_checkpoint

    def full_disk(folder):
        if folder.endswith("weights_0"):
            raise DiskFullError(f"could not write {folder}/depth.pth: the disk is full")
        real(folder)

    monkeypatch.setattr(trainer, "save_checkpoint", full_disk)
    with pytest.raises(DiskFullError):
        trainer.train()
    best = os.path.join(trainer.models_dir, "best.json")
    assert not os.path.exists(best)  # no record of a checkpoint that does not exist
    monkeypatch.setattr(trainer, "save_checkpoint", real)
    trainer.epoch, trainer.best = 0, None
    trainer.train()
    with open(best) as f:
        record = json.load(f)
    assert os.path.isfile(os.path.join(trainer.models_dir, record["weights"], "depth.pth"))


# ------------------------------------------------------------------------------------------------ 5. resume


def test_resume_trims_the_log_falls_back_to_the_complete_checkpoint_and_refuses_changed_options(
        tiny_opts, synthetic_small, tmp_path, capsys):
    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=2, max_steps=2)
    Trainer(opts).train()
    run = os.path.join(opts.log_dir, opts.model_name)
    log = os.path.join(run, "losses.jsonl")
    with open(log, "a") as f:  # steps logged after the checkpoint, then a kill -9 mid-line
        f.write(json.dumps({"total": 1.0, "step": 3, "epoch": 1}) + "\n" + '{"total": 0.')
    last = os.path.join(run, "models", "weights_last")
    os.replace(last, last + ".old")  # a save killed between its two renames

    changed = copy.copy(opts)
    changed.resume, changed.max_steps, changed.learning_rate = "last", 3, 2 * opts.learning_rate
    before = digest(run)
    with pytest.raises(RunFolderError, match=r"--learning_rate 0\.001 \(run\) vs 0\.002 \(now\)"):
        Trainer(changed)
    assert digest(run) == before

    resumed = copy.copy(opts)
    resumed.resume, resumed.max_steps = "last", 3
    capsys.readouterr()
    history = Trainer(resumed).train()
    assert "previous complete checkpoint" in capsys.readouterr().out
    assert len(history) == 1
    with open(log) as f:
        assert [json.loads(line)["step"] for line in f] == [1, 2, 3]
    assert os.path.isfile(os.path.join(last, "training_state.pth")) and not os.path.exists(last + ".old")


# ---------------------------------------------------------------------------------------------- 6. full disk


FULL_DISK_CHILD = r"""
import resource, signal, sys
sys.path.insert(0, sys.argv[2])
import torch
from endoufm.checkpoints import save_networks
from endoufm.cli import run_cli
from endoufm.options import options_from_dict

def main(argv):
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG, as on a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, 50_000))
    save_networks(sys.argv[1], {"depth": torch.nn.Linear(200, 200)}, options_from_dict({}))  # 160 kB

run_cli(main, [])
"""


def test_full_disk_names_the_file_and_keeps_the_previous_checkpoint(tmp_path):
    from endoufm.options import options_from_dict

    folder = str(tmp_path / "weights_last")
    save_networks(folder, {"depth": torch.nn.Linear(4, 4)}, options_from_dict({}))
    before = digest(folder)
    proc = subprocess.run([sys.executable, "-c", FULL_DISK_CHILD, folder, ROOT], capture_output=True, text=True,
                          env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=120)
    assert proc.returncode == 1, proc.stderr
    message = proc.stderr.strip().splitlines()
    assert len(message) == 1 and message[0].startswith("error: could not write ")
    assert os.path.join(folder, "depth.pth") in message[0] and "disk is full" in message[0]
    assert digest(folder) == before
    assert sorted(os.listdir(tmp_path)) == ["weights_last"]


# ----------------------------------------------------------------------------------- 7-8. corrupt data files


def test_startup_check_reads_every_header_and_names_corrupt_and_wrong_size_files(tiny_opts, synthetic_copy,
                                                                                 tmp_path):
    from endoufm.datasets import dataset_from_lines, split_lines
    from endoufm.masks import mask_stem, save_label_map

    opts = small_opts(tiny_opts, synthetic_copy, tmp_path, lambda_mes=0.0)
    ds = build_dataset(opts, "train", is_train=False)
    first = ds.frame_path(ds.lines[0], 0)  # gives the folder's size; the check decodes it
    frames = sorted({ds.frame_path(line, f) for line in ds.lines for f in ds.frame_ids} - {first})
    assert len(frames) >= 5
    empty, truncated, text, other_size = frames[1], frames[2], frames[3], frames[4]
    open(empty, "wb").close()
    with open(truncated, "rb") as f:
        head = f.read(300)
    with open(truncated, "wb") as f:
        f.write(head)
    with open(text, "w") as f:
        f.write("not an image")
    cv2.imwrite(other_size, np.zeros((96, 80, 3), np.uint8))
    with pytest.raises(DatasetError) as exc:
        build_dataset(opts, "train", is_train=False)
    msg = str(exc.value)
    assert f"{empty}: empty file (0 bytes)" in msg
    assert f"{truncated}: truncated PNG" in msg
    assert f"{text}: not an image file" in msg
    assert f"{other_size} is 80×96 pixels, expected 80×64" in msg

    # label maps: every one read from its header too
    path, lines = split_lines(opts, "val")
    val = dataset_from_lines(opts, lines, path, False, use_masks=True)
    maps = []
    for f in sorted({val.frame_path(line, f) for line in val.lines for f in val.frame_ids}):
        maps.append(save_label_map(mask_stem(val.mask_dir, val.data_path, f), np.ones((64, 80), np.int32)))
    open(maps[0], "wb").close()
    save_label_map(maps[2][:-4], np.ones((32, 40), np.int32))  # frames -1, 0, +1: the map of 0 is read first
    with pytest.raises(DatasetError) as exc:
        val.check()
    assert f"label map of frame -1 {maps[0]}: empty file" in str(exc.value)
    assert f"label map of frame +1 {maps[2]} is 40×32 pixels, expected 80×64" in str(exc.value)


def test_a_decode_failure_mid_run_names_the_file_and_saves_weights_last(tiny_opts, synthetic_copy, tmp_path):
    opts = small_opts(tiny_opts, synthetic_copy, tmp_path, lambda_mes=0.0, num_epochs=1)
    ds = build_dataset(opts, "train", is_train=False)
    val = build_dataset(opts, "val", is_train=False)
    keep = {ds.frame_path(ds.lines[0], 0), val.frame_path(val.lines[0], 0)}  # the start-up check decodes these
    for path in {ds.frame_path(line, f) for line in ds.lines for f in ds.frame_ids} - keep:
        data = bytearray(open(path, "rb").read())
        start = data.index(b"IDAT") + 8
        data[start:start + 64] = bytes(b ^ 0x5A for b in data[start:start + 64])  # header and IEND intact
        with open(path, "wb") as f:
            f.write(bytes(data))
    trainer = Trainer(opts)  # the header check passes: only a full decode finds these
    with pytest.raises(DatasetError) as exc:
        trainer.train()
    msg = str(exc.value)
    assert "unreadable (corrupt or truncated) image " + synthetic_copy["data_path"] in msg
    assert "weights_last saved after step 0" in msg and "--resume" in msg
    assert os.path.isfile(os.path.join(trainer.models_dir, "weights_last", "training_state.pth"))


def test_generate_masks_redoes_broken_maps(tmp_path):
    from test_masks import FakeGenerator, _frames

    from endoufm.masks import generate_label_maps, load_label_map

    data, frames = _frames(tmp_path)
    mask_dir = str(tmp_path / "masks")
    generate_label_maps(frames, data, mask_dir, FakeGenerator(), progress=False)
    maps = sorted(os.path.join(dp, f) for dp, _, fs in os.walk(mask_dir) for f in fs)
    open(maps[0], "wb").close()
    with open(maps[1], "rb") as f:
        head = f.read(40)
    with open(maps[1], "wb") as f:
        f.write(head)
    gen = FakeGenerator()
    counts = generate_label_maps(frames, data, mask_dir, gen, progress=False)
    assert counts["redone"] == 2 and counts["written"] == 2 and counts["skipped"] == 1 and gen.calls == 2
    for path in maps:
        assert load_label_map(path).shape == (16, 24)


# ------------------------------------------------------------------------------ 9. corrupt checkpoints, opts


def test_corrupt_checkpoints_and_options_name_the_file(tiny_opts, tmp_path):
    good = str(tmp_path / "good")
    save_networks(good, build_seeded(tiny_opts, ("pose",)), tiny_opts)
    with open(os.path.join(good, "pose.pth"), "rb") as f:
        content = f.read()
    cases = {"truncated": content[: len(content) // 2], "empty": b"", "garbage": b"\x80\x04garbage, not ours"}
    expected = {"truncated": "is truncated or damaged", "empty": "is empty (0 bytes)",
                "garbage": "is not a checkpoint written by EndoUFM"}
    for case, data in cases.items():
        folder = str(tmp_path / case)
        shutil.copytree(good, folder)
        path = os.path.join(folder, "pose.pth")
        with open(path, "wb") as f:
            f.write(data)
        with pytest.raises(CheckpointError) as exc:
            load_networks(folder, ("pose",))
        assert path in str(exc.value) and expected[case] in str(exc.value), case
        assert "weights_only" not in str(exc.value)
        with pytest.raises(CheckpointError, match=re.escape(expected[case])):
            load_torch_file(path, weights_only=False)  # training_state.pth is read this way
    with open(os.path.join(good, "opts.json"), "w") as f:
        f.write('{"seed": 3, "dep')
    with pytest.raises(OptionsError, match=r"opts\.json is corrupt or truncated"):
        load_networks(good, ("pose",))


# ----------------------------------------------------------------------------------------------- 10. metrics


def _ext_disp_case(tmp_path, gt):
    split = os.path.join(str(tmp_path), "test_files.txt")
    with open(split, "w") as f:
        f.writelines(f"scene1/keyframe1\t{i + 1}\tl\n" for i in range(len(gt)))
    np.savez(tmp_path / "gt_depths.npz", data=gt)
    return split


def test_metrics_refuse_nonpositive_disparities_and_report_frames_with_few_valid_pixels(tmp_path, capsys):
    import evaluate_depth

    gt = np.full((3, 8, 10), 20.0, np.float32)
    gt[2] = 0.0
    gt[2, 0, 0] = 20.0  # one valid GT pixel
    split = _ext_disp_case(tmp_path, gt)
    good = tmp_path / "good.npy"
    np.save(good, np.full((3, 8, 10), 0.05, np.float32))
    out = str(tmp_path / "scores.json")
    args = ["--eval_split", split, "--output_json", out]
    s = evaluate_depth.main(["--ext_disp_to_eval", str(good), *args])
    assert s["num_images"] == 2  # the default --min_valid_pixels 10 leaves frame 2 out, and says so
    assert "fewer than --min_valid_pixels 10 valid GT pixels" in capsys.readouterr().out
    assert evaluate_depth.main(["--ext_disp_to_eval", str(good), *args, "--min_valid_pixels", "1"])["num_images"] == 3
    saved = str(tmp_path / "pred.npy")
    np.save(saved, np.zeros(3, np.float32))  # an earlier --save_pred_disps file
    for value, message in ((0.0, "is zero everywhere"), (-0.5, "has 80 negative")):
        bad = np.full((3, 8, 10), 0.05, np.float32)
        bad[1] = value
        np.save(tmp_path / "bad.npy", bad)
        before = digest(str(tmp_path))
        with pytest.raises(DepthEvalError, match=r"frame 1 \(scene1/keyframe1 2 l\): the predicted disparity "
                                                 + message):
            evaluate_depth.main(["--ext_disp_to_eval", str(tmp_path / "bad.npy"), *args, "--save_pred_disps", saved])
        assert digest(str(tmp_path)) == before  # scores.json, its CSV and pred.npy as they were, no temporary file


def test_the_json_never_holds_nan_metrics(tmp_path):
    from endoufm.evaluation import depth as D

    nan_metrics = D.DepthMetrics(*([float("nan")] * len(D.METRIC_NAMES)))
    frame = D.FrameEvaluation(0, "f", "ok", 5, nan_metrics)
    evaluation = D.DepthEvaluation([frame], D.eval_protocol("scared"), "median")
    with pytest.raises(D.DepthEvalError, match="non-finite metrics"):
        evaluation.write_json(str(tmp_path / "r.json"))
    assert not os.listdir(tmp_path)


def test_model_path_checks_the_gt_aspect_and_saves_predictions_atomically_outside_the_weights(
        tiny_opts, synthetic_small, tmp_path):
    import evaluate_depth

    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0)
    weights = str(tmp_path / "run" / "models" / "weights_0")
    save_networks(weights, build_seeded(opts, ("depth",)), opts)
    gt = np.load(synthetic_small["gt_depths"])["data"]  # 3 frames of 64×80
    args = ["--load_weights_folder", weights, "--eval_split", synthetic_small["split_dir"], "--save_pred_disps"]
    default = os.path.join(str(tmp_path / "run" / "models"), "predictions", "weights_0_pred_disps_test_files.npy")
    os.makedirs(os.path.dirname(default))
    np.save(default, np.zeros(3, np.float32))  # an earlier prediction file
    before = digest(os.path.dirname(default))
    weights_before = digest(weights)

    transposed = tmp_path / "transposed_gt.npz"
    np.savez(transposed, data=np.stack([g.T for g in gt]))
    with pytest.raises(DepthEvalError, match=r"frame 0 .*: frame 64×80 from .* does not have the aspect ratio of the GT "
                                        r"80×64"):
        evaluate_depth.main([*args, "--gt_depths", str(transposed)])
    assert digest(os.path.dirname(default)) == before

    s = evaluate_depth.main(args)
    assert s["num_images"] == 3
    assert np.load(default).shape == (3, 64, 80)
    assert digest(weights) == weights_before  # nothing is written into the weights folder
    assert sorted(os.listdir(os.path.dirname(default))) == [os.path.basename(default)]


# ------------------------------------------------------------------------------------- 11-12. options, CLI


BAD_OPTIONS = [
    (["--batch_size", "0"], r"^--batch_size: expected a value >= 1, got 0$"),
    (["--batch_size", "-2"], r"^--batch_size: expected a value >= 1, got -2$"),
    (["--save_every_steps", "-1"], r"^--save_every_steps: expected a value >= 0, got -1$"),
    (["--snapshot_every_steps", "-2"], r"^--snapshot_every_steps: expected a value >= 0, got -2$"),
    (["--keep_last_n", "-3"], r"^--keep_last_n: expected a value >= 0, got -3$"),
    (["--frame_ids", "0"], r"^--frame_ids: training needs at least one source frame"),
    (["--frame_ids", "-1", "0"], r"^--frame_ids: expected the target frame 0 first"),
    (["--scales", "0", "4"], r"^--scales: expected distinct values among 0\.\.3 .*got \[0, 4\]"),
    (["--height", "0"], r"^--height: expected a positive multiple of 16"),
    (["--width", "100"], r"^--width: expected a positive multiple of 16 .*got 100"),
    (["--learning_rate", "0"], r"^--learning_rate: expected a value > 0"),
    (["--resume", "--overwrite"], r"^--overwrite: cannot be combined with --resume"),
    (["--device", "gpu"], r"^--device: expected 'auto', 'cpu', 'cuda' or 'cuda:N'"),
]


@pytest.mark.parametrize("argv,message", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_options_are_refused_at_parse_time_naming_the_option(argv, message):
    with pytest.raises(OptionsError, match=message):
        parse_options(argv)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a CUDA GPU")
def test_device_cuda_without_a_gpu_is_refused():
    with pytest.raises(OptionsError, match=r"^--device cuda: no CUDA GPU is available"):
        parse_options(["--device", "cuda"])


def test_a_fractional_yaml_integer_is_refused(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("batch_size: 4.5\n")
    with pytest.raises(OptionsError, match=r"c\.yaml: option 'batch_size': expected an integer, got 4\.5"):
        parse_options(["--config", str(config)])
    config.write_text("batch_size: 4.0\n")
    assert parse_options(["--config", str(config)]).batch_size == 4


def test_user_errors_are_one_error_line_and_debug_shows_the_traceback(monkeypatch, capsys):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("ENDOUFM_DEBUG", None)
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--batch_size", "0"], cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == ["error: --batch_size: expected a value >= 1, got 0"]

    import evaluate_depth

    # "0" through monkeypatch, not delenv: teardown then removes the variable that run_cli(--debug) sets below
    monkeypatch.setenv("ENDOUFM_DEBUG", "0")
    with pytest.raises(SystemExit) as exit_info:
        run_cli(evaluate_depth.main, ["--ext_disp_to_eval", "d.npy", "--visualize_every", "0"])
    assert exit_info.value.code == 1
    assert capsys.readouterr().err == "error: --visualize_every: expected a value >= 1, got 0\n"
    with pytest.raises(OptionsError):  # --debug: the exception itself, with its traceback
        run_cli(evaluate_depth.main, ["--batch_size", "0", "--debug"])
    monkeypatch.setenv("ENDOUFM_DEBUG", "1")
    with pytest.raises(OptionsError):
        run_cli(evaluate_depth.main, ["--batch_size", "0"])


# ------------------------------------------------------------------------- 11. preemption, periodic saves, DDP

ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _train_cmd(data, log_dir, name, *extra, launcher=None):
    """train.py on the tiny config at 64×80, batch 1 (5 steps an epoch on the small synthetic set), 2 epochs."""
    args = ["--config", os.path.join(ROOT, "configs", "tiny.yaml"), "--data_path", data["data_path"],
            "--split", data["split_dir"], "--eval_split", data["split_dir"], "--height", "64", "--width", "80",
            "--sam_input_size", "64", "80", "--batch_size", "1", "--num_epochs", "2", "--lambda_mes", "0",
            "--log_dir", log_dir, "--model_name", name, "--num_threads", "1", "--num_workers", "0",
            "--device", "cpu", "--log_frequency", "1000", *extra]
    return (launcher or [sys.executable]) + [os.path.join(ROOT, "train.py"), *args]


def _logged_steps(run):
    """The step records of ``losses.jsonl`` (a line cut by a kill is skipped)."""
    path = os.path.join(run, "losses.jsonl")
    out = []
    if os.path.isfile(path):
        with open(path) as f:
            for line in f:
                try:
                    record = json.loads(line)
                except ValueError:
                    continue
                if "step" in record:
                    out.append(record)
    return out


def _signal_after_step(cmd, run, step, signals, gap=0.1, timeout=400):
    """Start ``cmd``; once ``losses.jsonl`` has ``step`` steps send ``signals`` (``gap`` s apart) to it from
    outside; returns (exit code, stdout, stderr, seconds from the first signal to the exit, the digest of
    ``run/models`` and the logged steps when the first signal was sent)."""
    import time

    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + timeout
    while len(_logged_steps(run)) < step:
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the run ended before step {step} (code {proc.returncode}): {err[-2000:]}")
        if time.time() > deadline:
            proc.kill()
            raise AssertionError(f"step {step} not reached in {timeout} s")
        time.sleep(0.02)
    before = (digest(os.path.join(run, "models")), _logged_steps(run))
    sent = time.time()
    for i, s in enumerate(signals):
        if i:
            time.sleep(gap)
        proc.send_signal(s)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err, time.time() - sent, before


def _state_step(folder):
    return load_torch_file(os.path.join(folder, "training_state.pth"), weights_only=False)["step"]


INTERRUPTED = re.compile(r"^interrupted by (SIGTERM|SIGINT) at step (\d+): weights_last saved; --resume continues$")


@pytest.mark.slow
def test_sigkill_loses_at_most_n_steps_and_sigterm_saves_the_step_resume_equals_an_uninterrupted_run(
        synthetic_small, tmp_path):
    import signal

    log_dir = str(tmp_path / "runs")
    subprocess.run(_train_cmd(synthetic_small, log_dir, "ref"), cwd=ROOT, env=ENV, check=True, capture_output=True,
                   timeout=400)
    reference = [r["total"] for r in _logged_steps(os.path.join(log_dir, "ref"))]
    assert len(reference) == 10
    run = os.path.join(log_dir, "cut")
    last = os.path.join(run, "models", "weights_last")

    # 1. SIGKILL (no handler can run) with --save_every_steps 2: weights_last is at most 2 steps old
    code, _, _, _, (_, logged) = _signal_after_step(_train_cmd(synthetic_small, log_dir, "cut", "--save_every_steps",
                                                               "2"), run, 3, [signal.SIGKILL])
    assert code == -signal.SIGKILL
    saved = _state_step(last)
    assert saved % 2 == 0 and 0 < saved and len(logged) - saved <= 2

    # 2. resumed, then SIGTERM in epoch 1: the step in flight is finished and saved, one line, code 143
    code, out, err, seconds, (models_before, logged) = _signal_after_step(
        _train_cmd(synthetic_small, log_dir, "cut", "--save_every_steps", "2", "--resume"), run, 7, [signal.SIGTERM])
    lines = err.strip().splitlines()
    match = INTERRUPTED.match(lines[-1])
    assert code == 143 and match and match.group(1) == "SIGTERM", err[-2000:]
    step = int(match.group(2))
    assert [ln for ln in lines if ln.startswith("interrupted")] == [lines[-1]]
    assert step >= 7 and _state_step(last) == step and seconds < 30
    assert [r["step"] for r in _logged_steps(run)] == list(range(1, step + 1))
    assert _logged_steps(run)[:len(logged)] == logged  # nothing already written is lost
    after = digest(os.path.join(run, "models"))
    kept = {k: v for k, v in models_before.items() if not k.startswith("weights_last")}
    assert {k: after[k] for k in kept} == kept  # weights_0 and best.json as they were

    # 3. --resume continues exactly: the losses of the three pieces are the uninterrupted run's
    subprocess.run(_train_cmd(synthetic_small, log_dir, "cut", "--resume"), cwd=ROOT, env=ENV, check=True,
                   capture_output=True, timeout=400)
    resumed = [r["total"] for r in _logged_steps(run)]
    assert resumed == pytest.approx(reference, rel=1e-5, abs=1e-7)


@pytest.mark.slow
def test_a_second_signal_exits_at_once_and_leaves_a_complete_checkpoint(synthetic_small, tmp_path):
    import signal

    log_dir = str(tmp_path / "runs")
    run = os.path.join(log_dir, "twice")
    code, _, err, seconds, (_, logged) = _signal_after_step(
        _train_cmd(synthetic_small, log_dir, "twice", "--save_every_steps", "1"), run, 2,
        [signal.SIGINT, signal.SIGINT])
    assert code == 128 + signal.SIGINT and "second SIGINT: exiting at once" in err, err[-2000:]
    assert not any(INTERRUPTED.match(ln) for ln in err.splitlines()) and seconds < 10
    models = os.path.join(run, "models")
    folder = complete = os.path.join(models, "weights_last")
    if not os.path.isdir(folder):  # killed between the two renames of a save: the previous one is complete
        complete = folder + ".old"
    assert 1 <= _state_step(complete) <= len(_logged_steps(run))  # the last save that completed
    load_networks(complete, NETWORK_NAMES)  # every file complete
    subprocess.run(_train_cmd(synthetic_small, log_dir, "twice", "--resume", "--max_steps", "4"), cwd=ROOT,
                   env=ENV, check=True, capture_output=True, timeout=400)
    assert [r["step"] for r in _logged_steps(run)] == [1, 2, 3, 4]


DDP_CHILD = r"""
import os, sys
sys.path.insert(0, sys.argv[1])
from endoufm import losses
if POISON and os.environ.get("RANK") == "1":  # a NaN on rank 1 only, in step 2 only (8 L_a calls a step: 4 scales x 2 sources)
    real, calls = losses.reflectance_alignment_loss, {"n": 0}
    def poisoned(*args, **kwargs):
        calls["n"] += 1
        value = real(*args, **kwargs)
        return value * float("nan") if 8 < calls["n"] <= 16 else value
    losses.reflectance_alignment_loss = poisoned
sys.argv = [os.path.join(sys.argv[1], "train.py")] + sys.argv[2:]
import train
from endoufm.cli import run_cli
run_cli(train.main)
"""


def _torchrun(tmp_path, poison=False):
    """torchrun with 2 CPU processes of train.py's main; ``poison``: a NaN in step 2 on rank 1 only."""
    child = tmp_path / "ddp_child.py"
    child.write_text(f"POISON = {poison}\n" + DDP_CHILD)
    return [*torchrun_prefix(2, free_port()), str(child), ROOT]


@pytest.mark.slow
def test_ddp_a_nan_on_one_rank_is_known_to_all_they_skip_or_stop_together(synthetic_small, tmp_path):
    log_dir = str(tmp_path / "runs")
    common = ["--batch_size", "2", "--max_steps", "3"]

    def run(name, *extra):
        for _ in range(3):  # another port only when torchrun's was taken
            cmd = _train_cmd(synthetic_small, log_dir, name, *common, *extra, launcher=_torchrun(tmp_path, True))
            cmd.remove(os.path.join(ROOT, "train.py"))  # the child script runs train.py's main
            result = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=400)  # no hang
            if not port_taken(result.stderr):
                return result
        return result

    skip = run("skip", "--skip_nonfinite")
    assert skip.returncode == 0, skip.stderr[-3000:]
    assert "non-finite loss at step 2 (epoch 0) on rank(s) 1 of 2: step skipped" in skip.stdout
    assert "training finished: 2 optimiser steps (1 more skipped" in skip.stdout
    assert [r["step"] for r in _logged_steps(os.path.join(log_dir, "skip"))] == [1, 3]

    stop = run("stop")
    assert stop.returncode != 0
    errors = [ln for ln in stop.stderr.splitlines() if "error: non-finite loss at step 2" in ln]
    assert len(errors) == 2 and all("on rank(s) 1 of 2" in ln for ln in errors), stop.stderr[-3000:]
    last = os.path.join(log_dir, "stop", "models", "weights_last")
    assert _state_step(last) == 1  # the weights before the step, saved by rank 0 before any rank exited
    load_networks(last, NETWORK_NAMES)


@pytest.mark.slow
def test_ddp_sigterm_stops_every_rank_at_the_same_step_and_rank_0_saves(synthetic_small, tmp_path):
    import signal

    log_dir = str(tmp_path / "runs")
    run = os.path.join(log_dir, "ddp")
    cmd = _train_cmd(synthetic_small, log_dir, "ddp", "--batch_size", "2", "--num_epochs", "4",
                     launcher=_torchrun(tmp_path))
    cmd.remove(os.path.join(ROOT, "train.py"))
    code, out, err, seconds, (models_before, logged) = _signal_after_step(cmd, run, 2, [signal.SIGTERM])
    assert code != 0 and seconds < 60
    ranks = re.findall(r"(rank 1: )?interrupted by SIGTERM at step (\d+)", out + err)
    steps = {bool(r): int(s) for r, s in ranks}
    assert set(steps) == {False, True} and steps[False] == steps[True], (out + err)[-3000:]
    assert _state_step(os.path.join(run, "models", "weights_last")) == steps[False]
    assert [r["step"] for r in _logged_steps(run)][:len(logged)] == [r["step"] for r in logged]


# ------------------------------------------------------------------------------- 12. resume of an older run


def test_resume_of_an_older_run_compares_missing_options_with_their_earlier_values(tiny_opts, synthetic_small,
                                                                                   tmp_path, capsys):
    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=2, max_steps=1)
    Trainer(opts).train()
    run = os.path.join(opts.log_dir, opts.model_name)
    stored_path = os.path.join(run, "models", "weights_last", "opts.json")
    with open(stored_path) as f:
        stored = json.load(f)

    def old_run(drop, add=None, num_epochs=2):  # the weights_last opts.json of a run made before these options
        values = {k: v for k, v in stored.items() if k not in drop}
        values.update(add or {})
        with open(stored_path, "w") as f:
            json.dump(values, f)
        resumed = copy.copy(opts)
        resumed.resume, resumed.max_steps, resumed.num_epochs = "last", 2, num_epochs
        return resumed

    before = digest(run)
    # sync_bn was added defaulting to true; the first DDP trainer normalised per process: a silent change under
    # DDP (refused there), none for one process (accepted, no notice)
    from endoufm.options import resume_differences

    changed, unknown = resume_differences(os.path.dirname(stored_path), old_run(["sync_bn"]))
    assert changed == ["--sync_bn False (run: made before the option existed) vs True (now)"] and unknown == []
    assert resume_differences(os.path.dirname(stored_path), old_run(["sync_bn"]), ["sync_bn"]) == ([], [])
    # the retired --scheduler_step_size 5 decayed at 5, 10, 15 (of 20 epochs); --lr_milestones [10] would not
    with pytest.raises(RunFolderError, match=r"--lr_milestones \[5, 10, 15\] \(run: made before the option "
                                             r"existed\) vs \[10\] \(now\)"):
        Trainer(old_run(["lr_milestones"], {"scheduler_step_size": 5}, num_epochs=20))
    assert digest(run) == {**before, "models/weights_last/opts.json": digest(run)["models/weights_last/opts.json"]}
    # an option whose earlier value is unknown: one notice line, then training continues
    capsys.readouterr()
    history = Trainer(old_run(["selection_metric", "lambda_gc"])).train()  # lambda_gc: 0 before, 0 now
    notices = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("notice: --resume")]
    assert len(notices) == 1 and "predates option(s) --selection_metric auto" in notices[0]
    assert "lambda_gc" not in notices[0] and len(history) == 1


# ------------------------------------------------------------------------------------------- 13. disk use


def test_keep_last_n_never_deletes_the_selected_folder(tiny_opts, synthetic_small, tmp_path, monkeypatch):
    from endoufm.training.run_folder import RunFolder, epoch_folders

    def first_epoch_stays_best(best, epoch, val, metric):  # the selection injected: epoch 0 is best for good
        return {"epoch": 0, "weights": "weights_0", "criterion": metric, "value": 0.0} if epoch == 0 else None

    monkeypatch.setattr(selection, "select", first_epoch_stays_best)
    opts = small_opts(tiny_opts, synthetic_small, tmp_path, lambda_mes=0.0, num_epochs=4, keep_last_n=1)
    Trainer(opts).train()
    models = os.path.join(opts.log_dir, opts.model_name, "models")
    assert epoch_folders(models) == ["weights_0", "weights_3"]
    assert sorted(os.listdir(models)) == ["best.json", "weights_0", "weights_3", "weights_last"]
    load_networks(os.path.join(models, "weights_0"), NETWORK_NAMES)
    # a deletion killed mid-way left its renamed folder: the next prune removes it, readers never saw it
    os.makedirs(os.path.join(models, ".weights_2.deleting-123"))
    assert RunFolder(os.path.dirname(models)).prune_epoch_folders(0) == []
    assert sorted(os.listdir(models)) == ["best.json", "weights_0", "weights_3", "weights_last"]


def test_paper_configs_save_trainable_only_checkpoints():
    for name in ("endoufm_scared.yaml", "endoufm_hamlyn.yaml"):
        opts = parse_options(["--config", os.path.join(ROOT, "configs", name)])
        assert opts.save_trainable_only is True and opts.keep_last_n == 0 and opts.save_every_steps == 0
    assert parse_options([]).save_trainable_only is False  # without the pretrained files nothing could be left out


def test_commands_that_draw_nothing_at_random_refuse_seed(capsys):
    import evaluate_pose
    from endoufm.options import add_predict_options

    for main in (evaluate_pose.main, lambda argv: parse_options(argv, groups=("general",), extra=add_predict_options)):
        with pytest.raises(SystemExit) as exit_info:
            main(["--seed", "3", "--input", "x", "--load_weights_folder", "w"])
        assert exit_info.value.code == 2 and "unrecognized arguments: --seed 3" in capsys.readouterr().err
    assert parse_options(["--seed", "3"]).seed == 3  # training still has it
