#!/usr/bin/env python
"""Collect evaluation JSONs from run folders into the paper's tables (Markdown / LaTeX).

    python scripts/collect_results.py --runs_dir runs --table all             # every paper table
    python scripts/collect_results.py --runs_dir runs --table ablation --format latex
    python scripts/collect_results.py --run runs/lora_seed314 --stem depth_servct
    python scripts/collect_results.py --best_weights runs/endoufm_scared_seed314   # the val-selected weights_N

A run folder ``<log_dir>/<model_name>/`` is read from ``eval/<stem>.json``: ``depth_<dataset>.json``
(evaluate_depth.py --output_json), ``pose_<sequence>.json`` (evaluate_pose.py --output_json) and
``params.json`` (scripts/count_params.py --output_json). Runs named ``<name>_seed<k>`` are averaged
(mean ± std; ``--group_by opts`` groups by opts.json instead). The logic: ``endoufm/experiments/``;
the experiments and their commands: ``docs/experiments.md``.
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.experiments.cli import collect_main  # noqa: E402

if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(collect_main)
