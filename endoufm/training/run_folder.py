"""The run-folder layout, owned here alone: every reader and writer of a run folder goes through this module.

::

    <log_dir>/<model_name>/            the run folder
        opts.json                      the resolved options of the run
        losses.jsonl                   one JSON record per logged step and per validation
        events.out.tfevents.*          TensorBoard
        models/
            weights_N/                 the checkpoint after epoch N (checkpoints.save_networks' format)
            weights_last/              the latest state, with training_state.pth (what --resume continues)
            step_S/                    the checkpoint after optimiser step S (--snapshot_every_steps;
                                       step_0: the initialisation, before the first step)
            weights_last.old/          only after a save killed between its two renames (io.atomic_folder)
            best.json                  the epoch selected on the val split ({"epoch", "weights", "criterion",
                                       "value"}), written after the checkpoint it names
            .weights_N.deleting-*      only while (or after a kill during) --keep_last_n deletes weights_N

A run folder "holds a run" when it has ``opts.json``, ``losses.jsonl`` or ``models/`` (docs/training.md,
"Run folders and reruns").
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from typing import Any, Callable, Dict, List, Optional

from ..errors import EndoUFMError, disk_error
from ..io.atomic import complete_folder, write_json, write_text

__all__ = ["RunFolderError", "RunFolder", "epoch_folders", "step_folders", "weights_folders", "best_weights_folder",
           "WEIGHTS_LAST", "TRAINING_STATE"]

MODELS = "models"
OPTS_JSON = "opts.json"
LOSSES_LOG = "losses.jsonl"
BEST_JSON = "best.json"
WEIGHTS_LAST = "weights_last"
WEIGHTS_INIT = "weights_init"
TRAINING_STATE = "training_state.pth"
_EPOCH_FOLDER = re.compile(r"weights_(\d+)")
_STEP_FOLDER = re.compile(r"step_(\d+)")


class RunFolderError(EndoUFMError):
    """The run folder holds another run (rerun without --resume), or --resume changes what trains, or a run
    folder lacks what is asked of it (no best.json and no weights_last)."""


def epoch_name(epoch: int) -> str:
    """``weights_<epoch>``: the folder name of the checkpoint after ``epoch``."""
    return f"weights_{epoch}"


def epoch_folders(models_dir: str) -> List[str]:
    """``weights_0``, ``weights_1``, … of ``models_dir`` in epoch order (the per-epoch folders only)."""
    return _numbered_folders(models_dir, _EPOCH_FOLDER, epoch_name)


def step_name(step: int) -> str:
    """``step_<step>``: the folder name of the ``--snapshot_every_steps`` checkpoint after optimiser step ``step``."""
    return f"step_{step}"


def step_folders(models_dir: str) -> List[str]:
    """``step_5``, ``step_10``, … of ``models_dir`` in step order (the ``--snapshot_every_steps`` folders)."""
    return _numbered_folders(models_dir, _STEP_FOLDER, step_name)


def _numbered_folders(models_dir: str, pattern: "re.Pattern[str]", name: Callable[[int], str]) -> List[str]:
    """The names in ``models_dir`` that ``pattern`` matches whole, in the order of their number."""
    names = os.listdir(models_dir) if os.path.isdir(models_dir) else []
    numbers = sorted(int(m.group(1)) for m in (pattern.fullmatch(n) for n in names) if m)
    return [name(k) for k in numbers]


def weights_folders(models_dir: str) -> List[str]:
    """``weights_init`` (if present), ``weights_0``, ``weights_1``, … in epoch order, then ``weights_last``."""
    names = os.listdir(models_dir) if os.path.isdir(models_dir) else []
    ordered = ([WEIGHTS_INIT] if WEIGHTS_INIT in names else []) + epoch_folders(models_dir)
    return ordered + ([WEIGHTS_LAST] if WEIGHTS_LAST in names else [])


class RunFolder:
    """The paths of one run folder (``run_dir`` = ``<log_dir>/<model_name>``) and the rules on its files."""

    def __init__(self, run_dir: str) -> None:
        self.run_dir = run_dir
        self.models_dir = os.path.join(run_dir, MODELS)
        self.opts_json = os.path.join(run_dir, OPTS_JSON)
        self.losses_log = os.path.join(run_dir, LOSSES_LOG)
        self.best_json = os.path.join(self.models_dir, BEST_JSON)
        self.last = os.path.join(self.models_dir, WEIGHTS_LAST)

    @classmethod
    def of(cls, log_dir: str, model_name: str) -> "RunFolder":
        return cls(os.path.join(log_dir, model_name))

    def step(self, step: int) -> str:
        """``models/step_<step>``."""
        return os.path.join(self.models_dir, step_name(step))

    def epoch(self, epoch: int) -> str:
        """``models/weights_<epoch>``."""
        return os.path.join(self.models_dir, epoch_name(epoch))

    # ----------------------------------------------------------------------------------- a run already there

    def run_markers(self) -> List[str]:
        """Which of ``opts.json``, ``losses.jsonl``, ``models`` exist: any of them means the folder holds a run."""
        return [n for n in (OPTS_JSON, LOSSES_LOG, MODELS) if os.path.exists(os.path.join(self.run_dir, n))]

    def refuse_or_clear(self, markers: List[str], overwrite: bool, delete: bool) -> None:
        """A new run (no ``--resume``) refuses a folder that holds a run (``markers``), unless ``overwrite``,
        which deletes it first (only a folder with ``opts.json``: it looks like a run folder); ``delete`` is
        false on the DDP ranks that leave the deleting to rank 0."""
        if markers and not overwrite:
            raise RunFolderError(f"run folder {self.run_dir} already holds a run ({', '.join(markers)}): continue "
                                 "it with --resume, start another with a new --model_name, or pass --overwrite to "
                                 "delete it first")
        if markers and OPTS_JSON not in markers:
            raise RunFolderError(f"--overwrite: {self.run_dir} has no opts.json, so it does not look like an "
                                 "EndoUFM run folder: not deleted (give another --model_name)")
        if markers and delete:
            shutil.rmtree(self.run_dir)
            print(f"--overwrite: deleted the previous run in {self.run_dir}")

    # ----------------------------------------------------------------------------------- resume

    def resume_folder(self, which: str) -> Optional[str]:
        """The complete training checkpoint to continue: ``which`` = "last" (``models/weights_last``) or a
        ``weights_N`` path; its ``.old`` sibling after a save killed between its renames; ``None`` if neither
        holds ``training_state.pth``."""
        requested = self.last if which == "last" else which
        return complete_folder(requested, TRAINING_STATE)

    # ----------------------------------------------------------------------------------- the losses log

    def append_losses(self, record: Dict[str, Any]) -> None:
        """One JSON line (a logged step or a validation) appended to ``losses.jsonl``; a failed write is a
        ``disk_error`` naming the file."""
        try:
            with open(self.losses_log, "a") as f:
                f.write(json.dumps(record) + "\n")
        except OSError as exc:
            raise disk_error(self.losses_log, exc) from exc

    def trim_losses_log(self, last_step: int) -> None:
        """Cut ``losses.jsonl`` back to ``last_step`` (the steps redone are logged again; a line cut by a kill
        is dropped)."""
        if not os.path.isfile(self.losses_log):
            return
        kept = []
        with open(self.losses_log) as f:
            for line in f:
                try:
                    record = json.loads(line)
                except ValueError:
                    continue
                if isinstance(record, dict) and record.get("step", 0) <= last_step:
                    kept.append(line if line.endswith("\n") else line + "\n")
        write_text(self.losses_log, "".join(kept))

    # ----------------------------------------------------------------------------------- disk use

    def prune_epoch_folders(self, keep_last_n: int) -> List[str]:
        """``--keep_last_n``: delete the ``weights_N`` folders older than the newest ``keep_last_n`` (0 keeps all),
        never the one ``best.json`` names; returns the names deleted. Each is first renamed out of the layout
        (``.weights_N.deleting-<pid>``, left over only by a kill, removed by the next call), so no reader ever
        sees a half-deleted ``weights_N``."""
        for name in os.listdir(self.models_dir) if os.path.isdir(self.models_dir) else []:
            if name.startswith(".weights_") and ".deleting-" in name:
                shutil.rmtree(os.path.join(self.models_dir, name), ignore_errors=True)
        if keep_last_n <= 0:
            return []
        best = None
        if os.path.isfile(self.best_json):
            with open(self.best_json) as f:
                best = json.load(f).get("weights")
        old = [n for n in epoch_folders(self.models_dir)[:-keep_last_n] if n != best]
        for name in old:
            trash = os.path.join(self.models_dir, f".{name}.deleting-{os.getpid()}")
            os.replace(os.path.join(self.models_dir, name), trash)
            shutil.rmtree(trash, ignore_errors=True)
        return old

    # ----------------------------------------------------------------------------------- selection

    def write_best(self, best: Dict[str, Any]) -> None:
        """``models/best.json`` (atomically); the caller writes it after the checkpoint it names."""
        write_json(self.best_json, best, indent=2)

    def best_weights(self) -> str:
        """The selected ``weights_N`` of the run: ``models/best.json`` (val-split selection by the Trainer),
        else ``models/weights_last`` (with a warning on stderr). An error names what is missing."""
        if os.path.isfile(self.best_json):
            with open(self.best_json) as f:
                info = json.load(f)
            if "weights" not in info:
                raise RunFolderError(f"{self.best_json}: expected a 'weights' entry (e.g. \"weights_23\"), got "
                                     f"{sorted(info)}")
            folder = os.path.join(self.models_dir, info["weights"])
            if not os.path.isdir(folder):
                raise RunFolderError(f"{self.best_json} selects {info['weights']}, but {folder} does not exist")
            return folder
        if os.path.isdir(self.last):
            print(f"warning: {self.best_json} not found (no val selection); using {self.last}", file=sys.stderr)
            return self.last
        raise RunFolderError(f"{self.run_dir}: neither models/best.json nor models/weights_last exists (not a "
                             "finished run?)")


def best_weights_folder(run_dir: str) -> str:
    """``RunFolder(run_dir).best_weights()``: the weights folder a run's evaluation should use."""
    return RunFolder(run_dir).best_weights()
