"""Fault injection (issue #13), interruptions: SIGKILL / SIGTERM / a second signal, periodic saves, resume, and
the same under DDP (torchrun, gloo); every kept checkpoint is complete and a resumed run continues exactly."""

import copy
import json
import os
import re
import subprocess
import sys

import pytest
from data_fixtures import digest
from ddp_launch import free_port, port_taken, torchrun_prefix
from test_trainer import small_opts

from endoufm.checkpoints import NETWORK_NAMES, load_networks, load_torch_file
from endoufm.training.run_folder import RunFolderError
from endoufm.training.trainer import Trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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
