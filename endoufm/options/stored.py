"""Options stored with a run: ``opts.json`` in every run folder and ``weights_N/`` folder (written by
``save_options``, read back by ``load_options``), the options older versions stored, and which options may differ
between runs or a run and its resume without changing what it computes.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Dict, Iterable

from ..io.atomic import write_json
from .checks import OptionsError
from .groups import GROUPS
from .parser import build_parser, known_actions, options_from_dict

__all__ = ["save_options", "load_options", "RETIRED_OPTIONS", "BOOKKEEPING_OPTIONS", "EXECUTION_OPTIONS",
           "RESUME_MAY_CHANGE", "GROUPING_IGNORES"]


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
