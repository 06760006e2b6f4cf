"""Evaluation results read back from run folders: finding the runs, grouping repeated seeds, aggregating.

A run folder ``<log_dir>/<model_name>/`` holds ``eval/<stem>.json`` files written by the evaluation scripts,
named by what they measured: ``depth_<dataset>.json`` (``evaluate_depth.py --output_json``: abs_rel … a3,
abs_diff, num_images, ratio_median, ratio_std), ``pose_<sequence>.json`` (``evaluate_pose.py --output_json``:
ate_mean, ate_std, re_mean, re_std, …) and ``params.json`` (``scripts/count_params.py --output_json``).
Runs that repeat with other seeds are grouped (``<name>_seed<k>`` by default, or identical ``opts.json``
apart from the seed and the bookkeeping options, ``options.GROUPING_IGNORES``) and reported as mean ± sample
std (ddof 1) over the seeds. ``ResultsError`` is the error of a result file or run folder that is not what
the collection expects. (A run's selected weights are the run-folder layout's: ``training.run_folder``.)
"""

from __future__ import annotations

import glob
import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence

from ..errors import EndoUFMError
from ..options import GROUPING_IGNORES

__all__ = [
    "ResultsError",
    "RunResults",
    "Stat",
    "load_result_json",
    "find_runs",
    "group_runs",
    "aggregate",
]


class ResultsError(EndoUFMError, ValueError):
    """A result file or run folder is not what the collection expects (the message names it)."""


# the metrics a depth_*/pose_* result file must hold (the evaluation JSONs' keys)
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
POSE_KEYS = ("ate_mean", "ate_std", "re_mean", "re_std", "num_snippets")
# a repeated run's folder name, and the options compared by file name when grouping by opts.json
SEED_PATTERN = re.compile(r"^(?P<name>.+?)_seed(?P<seed>\d+)$")
PATH_OPTIONS = frozenset({"depth_anything_ckpt", "medsam_ckpt", "pose_ckpt", "mask_dir"})


@dataclass
class RunResults:
    """One run folder: its name, seed (from ``<name>_seed<k>`` or opts.json), options and result files."""

    name: str
    path: Optional[str]
    results: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    opts: Optional[Dict[str, Any]] = None

    @property
    def seed(self) -> Optional[int]:
        m = SEED_PATTERN.match(self.name)
        if m:
            return int(m.group("seed"))
        if self.opts is not None and "seed" in self.opts:
            return int(self.opts["seed"])
        return None

    @property
    def base_name(self) -> str:
        m = SEED_PATTERN.match(self.name)
        return m.group("name") if m else self.name


def load_result_json(path: str) -> Dict[str, Any]:
    """Read one evaluation JSON; it must be an object, and a depth_*/pose_* file must hold its metrics."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise ResultsError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise ResultsError(f"{path}: expected a JSON object of metrics, got {type(data).__name__}")
    stem = os.path.splitext(os.path.basename(path))[0]
    required = DEPTH_KEYS if stem.startswith("depth_") else POSE_KEYS[:1] if stem.startswith("pose_") else ()
    missing = [k for k in required if k not in data]
    if missing:
        raise ResultsError(f"{path}: a {stem.split('_')[0]} result must hold {list(required)}; missing {missing}")
    return data


def _read_run(folder: str) -> RunResults:
    folder = os.path.abspath(folder)
    run = RunResults(name=os.path.basename(folder), path=folder)
    opts_path = os.path.join(folder, "opts.json")
    if os.path.isfile(opts_path):
        with open(opts_path) as f:
            run.opts = json.load(f)
    for path in sorted(glob.glob(os.path.join(folder, "eval", "*.json"))):
        run.results[os.path.splitext(os.path.basename(path))[0]] = load_result_json(path)
    return run


def find_runs(runs_dirs: Sequence[str] = (), run_dirs: Sequence[str] = (),
              json_files: Sequence[str] = ()) -> List[RunResults]:
    """Collect runs.

    - ``runs_dirs``: folders of run folders (``--log_dir``): every ``<runs_dir>/<run>/eval/*.json``;
    - ``run_dirs``: run folders given one by one (their ``eval/*.json``);
    - ``json_files``: ``RUN=PATH`` pairs, a single result file attributed to run ``RUN`` (its stem, e.g.
      ``depth_scared``, is the file name without ``.json``).
    Runs without any result file are skipped from ``runs_dirs`` and an error when named in ``run_dirs``.
    """
    runs: Dict[str, RunResults] = {}

    def add(run: RunResults) -> None:
        if run.name in runs and runs[run.name].path != run.path and run.path is not None:
            raise ResultsError(f"two run folders are named {run.name!r}: {runs[run.name].path} and {run.path}")
        if run.name in runs:
            runs[run.name].results.update(run.results)
        else:
            runs[run.name] = run

    for root in runs_dirs:
        if not os.path.isdir(root):
            raise ResultsError(f"runs folder not found: {root}")
        for folder in sorted(glob.glob(os.path.join(root, "*", ""))):
            run = _read_run(folder)
            if run.results:
                add(run)
    for folder in run_dirs:
        if not os.path.isdir(folder):
            raise ResultsError(f"run folder not found: {folder}")
        run = _read_run(folder)
        if not run.results:
            raise ResultsError(f"{folder}: no evaluation results (expected {os.path.join(folder, 'eval', '*.json')})")
        add(run)
    for item in json_files:
        if "=" not in item:
            raise ResultsError(f"--json {item!r}: expected RUN=PATH (e.g. endoufm_scared_seed314=out/depth_scared.json)")
        name, path = item.split("=", 1)
        stem = os.path.splitext(os.path.basename(path))[0]
        run = runs.get(name) or RunResults(name=name, path=None)
        run.results[stem] = load_result_json(path)
        runs[name] = run
    return list(runs.values())


def _opts_key(opts: Mapping[str, Any]) -> str:
    key = {}
    for k, v in opts.items():
        if k in GROUPING_IGNORES:
            continue
        if k in PATH_OPTIONS:
            v = os.path.basename(str(v)) if v else None
        key[k] = v
    return json.dumps(key, sort_keys=True, default=str)


def group_runs(runs: Sequence[RunResults], by: str = "name") -> Dict[str, List[RunResults]]:
    """Group repeated runs: ``by="name"``: ``<name>_seed<k>`` → ``<name>`` (other names are their own group);
    ``by="opts"``: runs whose ``opts.json`` agree apart from the seed and the bookkeeping options
    (``options.GROUPING_IGNORES``; checkpoint and mask paths compared by file name). Groups are named after their
    first run's name without the seed suffix."""
    groups: Dict[str, List[RunResults]] = {}
    if by == "name":
        for run in sorted(runs, key=lambda r: r.name):
            groups.setdefault(run.base_name, []).append(run)
        return groups
    if by != "opts":
        raise ValueError(f"group_by must be 'name' or 'opts', got {by!r}")
    keyed: Dict[str, List[RunResults]] = {}
    for run in sorted(runs, key=lambda r: r.name):
        if run.opts is None:
            raise ResultsError(f"run {run.name!r} has no opts.json ({run.path}); group it by name instead")
        keyed.setdefault(_opts_key(run.opts), []).append(run)
    for members in keyed.values():
        name = members[0].base_name
        while name in groups:
            name += "'"
        groups[name] = members
    return groups


def _lookup(data: Mapping[str, Any], key: str) -> Optional[float]:
    value: Any = data
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    if value is None or isinstance(value, bool):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class Stat:
    """One metric over a group's runs."""

    mean: float
    std: Optional[float]  # sample std (ddof 1); None for a single run
    n: int


def aggregate(runs: Sequence[RunResults], stem: str, key: str, scale: float = 1.0) -> Optional[Stat]:
    """Mean ± sample std of ``key`` of file ``stem`` over the runs that have it (None if none has)."""
    values = [v * scale for v in (_lookup(r.results[stem], key) for r in runs if stem in r.results) if v is not None]
    if not values:
        return None
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return Stat(mean, std, n)

