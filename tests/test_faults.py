"""Fault injection (issue #13): every fault names its cause, and nothing written before it changes.

Tiny synthetic data (one 8-frame sequence at 64×80), the tiny models of configs/tiny.yaml; subprocesses only for
the file-size limit (a full disk) and the CLI's ``error:`` line.
"""

import copy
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
from data_fixtures import digest
from test_trainer import small_opts

from endoufm.checkpoints import NETWORK_NAMES, build_seeded, load_networks, load_torch_file, save_networks
from endoufm.datasets import DatasetError, build_dataset
from endoufm.errors import CheckpointError, DiskFullError, NonFiniteError
from endoufm.evaluation.depth import DepthEvalError
from endoufm.options import OptionsError
from endoufm.training import selection
from endoufm.training.run_folder import RunFolderError
from endoufm.training.trainer import NonFiniteLossError, Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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
