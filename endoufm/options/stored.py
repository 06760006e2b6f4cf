"""Options stored with a run: ``opts.json`` in every run folder and ``weights_N/`` folder (written by
``save_options``, read back by ``load_options``), the options older versions stored, and which options may differ
between runs or a run and its resume without changing what it computes.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any, Dict, Iterable, List, Tuple

from ..io.atomic import write_json
from .checks import OptionsError
from .groups import GROUPS
from .parser import build_parser, known_actions, options_from_dict

__all__ = ["save_options", "load_options", "RETIRED_OPTIONS", "BOOKKEEPING_OPTIONS", "EXECUTION_OPTIONS",
           "RESUME_MAY_CHANGE", "GROUPING_IGNORES", "BEFORE_THE_OPTION", "resume_differences"]


def save_options(opts: argparse.Namespace, folder: str, name: str = "opts.json") -> str:
    """Write the resolved options as JSON (atomically) and return the file path."""
    return write_json(os.path.join(folder, name), vars(opts), indent=2, sort_keys=True)


# options older versions stored in opts.json that no longer exist and do not change a network: ignored on load
# (option -> what replaced it)
RETIRED_OPTIONS: Dict[str, str] = {
    "scheduler_step_size": "lr_milestones (its decay every N epochs was not the authors' single decay)",
}


def load_options(folder_or_file: str, groups: Iterable[str] = GROUPS.keys()) -> argparse.Namespace:
    """Options saved by ``save_options`` (a run folder, a weights_N folder or the JSON file itself).

    Options unknown to this version are an error naming them (a checkpoint of another architecture).
    """
    path = folder_or_file
    if os.path.isdir(path):
        path = os.path.join(path, "opts.json")
    if not os.path.isfile(path):
        raise OptionsError(f"no stored options: {path} not found")
    try:
        with open(path) as f:
            values = json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise OptionsError(f"{path} is corrupt or truncated (not valid JSON: {exc}); it holds the options that "
                           "rebuild the model") from None
    if not isinstance(values, dict):
        raise OptionsError(f"{path}: expected a JSON object of option values, got {type(values).__name__}")
    known = known_actions(build_parser(groups))
    values = {k: v for k, v in values.items() if k not in RETIRED_OPTIONS}
    unknown = sorted(k for k in values if k not in known)
    if unknown:
        raise OptionsError(f"{path}: options unknown to this version of EndoUFM: {unknown}")
    return options_from_dict(values, groups)


BOOKKEEPING_OPTIONS = frozenset({
    "resume", "overwrite", "debug", "config", "log_frequency", "save_frequency", "num_workers", "num_threads",
    "device", "data_path", "log_dir", "model_name", "load_weights_folder", "skip_nonfinite",
    "save_every_steps", "snapshot_every_steps", "keep_last_n", "save_trainable_only",
    "require_pretrained", "random_init",
})
"""Options that say where a run's data and outputs are and how it is run and logged, never what it computes."""

EXECUTION_OPTIONS = frozenset({"checkpoint_sam", "optimized", "compile", "compile_backend", "sam_attention"})
"""Exact-math execution switches: the same numbers by another route (docs/benchmarks.md)."""

RESUME_MAY_CHANGE = BOOKKEEPING_OPTIONS | EXECUTION_OPTIONS | {"num_epochs", "max_steps", "mask_dir"}
"""Options a ``--resume`` may change (where the data is, how long to train, how often to log or save, exact-math
execution switches); any other option that differs from the run's ``opts.json`` is refused."""

GROUPING_IGNORES = BOOKKEEPING_OPTIONS | {"seed"}
"""Options that grouping runs by their ``opts.json`` ignores (seeds of one recipe form one group)."""


BEFORE_THE_OPTION: Dict[str, Any] = {
    "sync_bn": False,                   # the first DDP trainer normalised each process's share alone
    "train_depth_encoder": False, "loss_variant": "endoufm", "automask": True, "disparity_smoothness": 1e-3,
    "detach_adjust_input": False, "mask_perturbation": "none", "disp_head_padding": "zeros",
    "disp_heads_init": "random", "lambda_gc": 0.0, "gc_start_epoch": 0, "decomp_input_resize": "reference",
    "hamlyn_crop": "auto", "hamlyn_intrinsics": "file",
    "endonerf_depth_scaling": "max150", "endonerf_mask_tools": False, "pose_output_scale": 0.001,
    "train_pose": True, "pose_rotation": "predicted",
}
"""How a run made before an option existed behaved, as that option's value (from the repository's history: the
code path each option made switchable). ``lr_milestones`` is derived from the retired ``scheduler_step_size``
(a decay every N epochs) when the stored options have it. Options added since the first version and missing
here (``selection_metric``: the criterion before it is not recorded) are listed in a notice instead."""


def _before_the_option(name: str, raw: Dict[str, Any], now: Dict[str, Any]) -> Tuple[bool, Any]:
    """(known, value) of option ``name`` for a run whose stored options ``raw`` predate it."""
    if name == "lr_milestones" and raw.get("scheduler_step_size"):
        step = int(raw["scheduler_step_size"])
        return True, list(range(step, int(now.get("num_epochs") or raw.get("num_epochs") or 30), step))
    if name in BEFORE_THE_OPTION:
        return True, BEFORE_THE_OPTION[name]
    return False, None


def _norm(v: Any) -> Any:
    return [_norm(x) for x in v] if isinstance(v, (list, tuple)) else v


def resume_differences(folder: str, now: argparse.Namespace, ignore: Iterable[str] = ()
                       ) -> Tuple[List[str], List[str]]:
    """What a ``--resume`` from ``folder`` (its ``opts.json``) would change: (``--name run vs now`` for each
    option that differs from the run's, outside ``RESUME_MAY_CHANGE`` and ``ignore`` (options that change nothing
    in this resume, e.g. ``sync_bn`` for one process), an option the stored file lacks compared with its value
    before the option existed; the options the file lacks whose earlier value is unknown)."""
    ignored = RESUME_MAY_CHANGE | set(ignore)
    stored = vars(load_options(folder))
    with open(os.path.join(folder, "opts.json") if os.path.isdir(folder) else folder) as f:
        raw = json.load(f)
    current = vars(now)
    changed = [f"--{k} {stored[k]} (run) vs {current[k]} (now)" for k in sorted(raw)
               if k in stored and k in current and k not in ignored and _norm(stored[k]) != _norm(current[k])]
    unknown = []
    for k in sorted(set(current) - set(raw) - ignored):
        known, before = _before_the_option(k, raw, current)
        value = current[k]
        if k == "lr_milestones" and known:  # milestones at or past the last epoch change nothing
            value = [m for m in value or [] if m < int(current.get("num_epochs") or 0)]
        if not known:
            unknown.append(k)
        elif _norm(before) != _norm(value):
            changed.append(f"--{k} {before} (run: made before the option existed) vs {current[k]} (now)")
    return changed, unknown
