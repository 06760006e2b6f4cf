"""Every command-line option of EndoUFM, defined once, and the one way they are parsed, checked and stored.

Options come from three places, later ones winning:

1. the defaults (the paper's SCARED settings where the paper has one),
2. ``--config FILE`` (YAML, keys are option names without the leading dashes),
3. options given on the command line.

- ``groups``: the option groups and the groups each command shows;
- ``commands``: the own groups of ``evaluate_depth.py``, ``evaluate_pose.py`` and ``scripts/predict.py``;
- ``parser``: ``build_parser(groups)``, ``parse_options``, configs, the help layout, the boolean style;
- ``checks``: ``check_options`` and ``OptionsError``;
- ``stored``: ``save_options`` / ``load_options`` (``opts.json`` of every run and ``weights_N/``), and which options
  a resume or a comparison of runs ignores;
- ``pose_pretraining``: the options of supervised pose training on source-domain pairs and their check;
- ``runtime``: threads and device.

This package imports no torch at module level (every ``--help`` returns at once); this file is its public
interface.
"""

from .checks import NUM_OUTPUT_SCALES, OptionsError, check_disp_heads_init, check_options, check_values
from .commands import (
    CAMERA_PRESETS,
    EVAL_STORED_DATA_KEYS,
    add_evaluate_depth_options,
    add_evaluate_pose_options,
    add_predict_options,
    drop_option,
)
from .groups import EVAL_DEPTH_GROUPS, EVAL_POSE_GROUPS, GROUPS, MASK_GROUPS, TRAIN_GROUPS, parse_bool
from .parser import (
    BOOL_METAVAR,
    HelpFormatter,
    build_parser,
    known_actions,
    list_options,
    load_config_file,
    new_parser,
    options_from_dict,
    parse_options,
    unify_booleans,
)
from .pose_pretraining import add_pose_pretraining_options, check_pose_pretraining_options
from .runtime import apply_num_threads, resolve_device
from .stored import (
    BOOKKEEPING_OPTIONS,
    EXECUTION_OPTIONS,
    GROUPING_IGNORES,
    RESUME_MAY_CHANGE,
    RETIRED_OPTIONS,
    load_options,
    resume_differences,
    save_options,
)

__all__ = [
    "GROUPS", "TRAIN_GROUPS", "EVAL_DEPTH_GROUPS", "EVAL_POSE_GROUPS", "MASK_GROUPS", "parse_bool",
    "HelpFormatter", "BOOL_METAVAR", "build_parser", "new_parser", "unify_booleans", "parse_options",
    "options_from_dict", "load_config_file", "list_options", "known_actions",
    "OptionsError", "check_options", "check_values", "check_disp_heads_init", "NUM_OUTPUT_SCALES",
    "save_options", "load_options", "RETIRED_OPTIONS", "resume_differences",
    "BOOKKEEPING_OPTIONS", "EXECUTION_OPTIONS", "RESUME_MAY_CHANGE", "GROUPING_IGNORES",
    "apply_num_threads", "resolve_device",
    "add_evaluate_depth_options", "add_evaluate_pose_options", "add_predict_options", "EVAL_STORED_DATA_KEYS",
    "CAMERA_PRESETS", "drop_option", "add_pose_pretraining_options", "check_pose_pretraining_options",
]
