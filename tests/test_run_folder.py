"""endoufm.training.run_folder: the one owner of the run-folder layout (weights_N, weights_last(.old),
best.json, losses.jsonl)."""

import json

import pytest

from endoufm.training.run_folder import (
    RunFolder,
    RunFolderError,
    best_weights_folder,
    epoch_folders,
    weights_folders,
)


def test_best_weights_folder(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "models" / "weights_last").mkdir(parents=True)
    assert best_weights_folder(str(run)) == str(run / "models" / "weights_last")
    assert "best.json not found" in capsys.readouterr().err
    (run / "models" / "weights_7").mkdir()
    (run / "models" / "best.json").write_text(json.dumps({"epoch": 7, "weights": "weights_7", "val_total": 0.1}))
    assert best_weights_folder(str(run)) == str(run / "models" / "weights_7")
    (run / "models" / "best.json").write_text(json.dumps({"epoch": 9, "weights": "weights_9"}))
    with pytest.raises(RunFolderError, match="selects weights_9"):
        best_weights_folder(str(run))
    (run / "models" / "best.json").write_text(json.dumps({"epoch": 9}))
    with pytest.raises(RunFolderError, match="expected a 'weights' entry"):
        best_weights_folder(str(run))
    with pytest.raises(RunFolderError, match="neither models/best.json"):
        best_weights_folder(str(tmp_path / "missing"))


def test_epoch_order_and_weights_folders(tmp_path):
    models = tmp_path / "models"
    for name in ("weights_10", "weights_2", "weights_0", "weights_last", "weights_init", "weights_x", "other"):
        (models / name).mkdir(parents=True)
    assert epoch_folders(str(models)) == ["weights_0", "weights_2", "weights_10"]  # numeric, not text order
    assert weights_folders(str(models)) == ["weights_init", "weights_0", "weights_2", "weights_10", "weights_last"]
    assert epoch_folders(str(tmp_path / "none")) == []


def test_resume_folder_falls_back_to_old(tmp_path):
    folder = RunFolder(str(tmp_path / "run"))
    assert folder.resume_folder("last") is None
    old = tmp_path / "run" / "models" / "weights_last.old"
    old.mkdir(parents=True)
    (old / "training_state.pth").write_bytes(b"x")
    assert folder.resume_folder("last") == folder.last + ".old"  # a save killed between its two renames
    (tmp_path / "run" / "models" / "weights_last").mkdir()
    assert folder.resume_folder("last") == folder.last + ".old"  # weights_last without training_state: incomplete
    (tmp_path / "run" / "models" / "weights_last" / "training_state.pth").write_bytes(b"x")
    assert folder.resume_folder("last") == folder.last


def test_trim_losses_log_keeps_steps_up_to_the_resumed_one(tmp_path):
    folder = RunFolder(str(tmp_path))
    records = [{"step": s, "total": 0.1 * s} for s in range(1, 6)]
    text = "".join(json.dumps(r) + "\n" for r in records) + '{"step": 6, "tot'  # a line cut by a kill
    (tmp_path / "losses.jsonl").write_text(text)
    folder.trim_losses_log(3)
    kept = [json.loads(line) for line in (tmp_path / "losses.jsonl").read_text().splitlines()]
    assert kept == records[:3]


def test_append_losses_adds_one_json_line_per_record(tmp_path):
    folder = RunFolder(str(tmp_path))
    folder.append_losses({"step": 1, "total": 0.5})
    folder.append_losses({"step": 2, "total": 0.25})
    lines = (tmp_path / "losses.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [{"step": 1, "total": 0.5}, {"step": 2, "total": 0.25}]


def test_refuse_or_clear(tmp_path, capsys):
    run = tmp_path / "run"
    folder = RunFolder(str(run))
    assert folder.run_markers() == []
    folder.refuse_or_clear([], overwrite=False, delete=True)  # an empty folder: nothing to refuse
    (run / "models").mkdir(parents=True)
    with pytest.raises(RunFolderError, match="already holds a run"):
        folder.refuse_or_clear(folder.run_markers(), overwrite=False, delete=True)
    with pytest.raises(RunFolderError, match="no opts.json"):  # not ours: never deleted
        folder.refuse_or_clear(folder.run_markers(), overwrite=True, delete=True)
    assert run.exists()
    (run / "opts.json").write_text("{}")
    folder.refuse_or_clear(folder.run_markers(), overwrite=True, delete=False)  # a DDP rank that does not delete
    assert run.exists()
    folder.refuse_or_clear(folder.run_markers(), overwrite=True, delete=True)
    assert not run.exists() and "deleted the previous run" in capsys.readouterr().out
