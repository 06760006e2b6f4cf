"""The command lines of the experiments: ``scripts/collect_results.py`` (the paper's tables from run folders,
the experiments document, a run's selected weights) and ``scripts/scale_robustness.py`` (the Discussion's
encoder-feature drift). Their parsers (the ``--help`` text) and mains.

No torch here: both ``--help`` are parsed before anything heavy loads; ``scale_robustness_main`` imports the
study (torch) only after parsing.
"""

from __future__ import annotations

import argparse
from typing import Dict, Optional, Sequence

from ..io.atomic import write_text
from ..options import new_parser, unify_booleans
from ..training.run_folder import best_weights_folder
from .collect import ResultsError, find_runs, group_runs
from .registry import DEFAULT_VARIANT_SCALES, EXPERIMENTS, PAPER_TABLES, VARIANT_MODES
from .render import render_experiments_doc, render_runs_table, render_table

__all__ = ["build_collect_parser", "collect_main", "build_scale_robustness_parser", "scale_robustness_main"]


# ==================================================================================================
# scripts/collect_results.py
# ==================================================================================================


_COLLECT_DESCRIPTION = """Collect evaluation JSONs from run folders into the paper's tables (Markdown / LaTeX).

    python scripts/collect_results.py --runs_dir runs --table all             # every paper table
    python scripts/collect_results.py --runs_dir runs --table ablation --format latex
    python scripts/collect_results.py --run runs/lora_seed314 --stem depth_servct
    python scripts/collect_results.py --best_weights runs/endoufm_scared_seed314   # the val-selected weights_N
"""


def build_collect_parser() -> argparse.ArgumentParser:
    """The options of scripts/collect_results.py."""
    p = new_parser(_COLLECT_DESCRIPTION)
    p.add_argument("--runs_dir", type=str, action="append", default=[],
                   help="folder of run folders (a --log_dir); reads <runs_dir>/<run>/eval/*.json (repeatable)")
    p.add_argument("--run", type=str, action="append", default=[],
                   help="one run folder (reads <run>/eval/*.json; repeatable)")
    p.add_argument("--json", type=str, action="append", default=[], metavar="RUN=PATH",
                   help="one result file for run RUN; the file name (e.g. depth_scared.json) says what it is")
    p.add_argument("--table", type=str, default="all",
                   help=f"paper table to print: one of {sorted(PAPER_TABLES)}, 'all' or 'none'")
    p.add_argument("--stem", type=str, action="append", default=[],
                   help="also print every run's results of this file stem (e.g. depth_scared, pose_sequence1)")
    p.add_argument("--format", type=str, default="markdown", choices=["markdown", "latex", "both"])
    p.add_argument("--group_by", type=str, default="name", choices=["name", "opts"],
                   help="repeated runs: by the <name>_seed<k> pattern, or by opts.json minus seed/bookkeeping")
    p.add_argument("--no_paper_rows", action="store_true", help="omit the paper's numbers for our rows")
    p.add_argument("--output", type=str, default=None, help="also write the printed text to this file")
    p.add_argument("--best_weights", type=str, default=None, metavar="RUN_DIR",
                   help="print the val-selected weights folder of a run and exit")
    p.add_argument("--write_experiments_doc", type=str, default=None, metavar="FILE",
                   help="render docs/experiments.md from the registry and exit")
    p.add_argument("--list", action="store_true", help="list the paper tables and experiments and exit")
    return unify_booleans(p)


def collect_main(argv: Optional[Sequence[str]] = None) -> str:
    """scripts/collect_results.py: prints (and returns) the requested tables, or one of the exit actions."""
    args = build_collect_parser().parse_args(argv)
    if args.best_weights:
        folder = best_weights_folder(args.best_weights)
        print(folder)
        return folder
    if args.write_experiments_doc:
        text = render_experiments_doc()
        write_text(args.write_experiments_doc, text)
        print(f"wrote {args.write_experiments_doc}")
        return text
    if args.list:
        lines = [f"{t.key:14s} Table {t.number:5s} {t.title}" for t in PAPER_TABLES.values()]
        lines += [""] + [f"{e.name:24s} {e.summary}" for e in EXPERIMENTS.values()]
        text = "\n".join(lines)
        print(text)
        return text
    if args.table not in PAPER_TABLES and args.table not in ("all", "none"):
        raise ResultsError(f"--table {args.table!r}: expected one of {sorted(PAPER_TABLES)}, 'all' or 'none'")
    if not (args.runs_dir or args.run or args.json):
        raise ResultsError("no results given: use --runs_dir DIR, --run RUN_DIR or --json RUN=PATH")
    runs = find_runs(args.runs_dir, args.run, args.json)
    if not runs:
        raise ResultsError(f"no run with eval/*.json found in {args.runs_dir + args.run}")
    groups = group_runs(runs, args.group_by)
    tables = list(PAPER_TABLES.values()) if args.table == "all" else (
        [] if args.table == "none" else [PAPER_TABLES[args.table]])
    formats = ["markdown", "latex"] if args.format == "both" else [args.format]
    parts = []
    for fmt in formats:
        for t in tables:
            parts.append(render_table(t, groups, fmt, paper_rows=not args.no_paper_rows))
        for stem in args.stem:
            parts.append(render_runs_table(groups, stem, fmt))
    text = "\n".join(parts)
    print(text)
    if args.output:
        write_text(args.output, text)
    return text


# ==================================================================================================
# scripts/scale_robustness.py
# ==================================================================================================


def build_scale_robustness_parser() -> argparse.ArgumentParser:
    """The options of scripts/scale_robustness.py. Its ``--scales`` are variant scales (floats in (0, 1];
    dest ``variant_scales``), not training's integer output ``--scales``: this parser holds no training group."""
    p = new_parser("Encoder-feature drift of depth checkpoints under resizing and centre cropping.")
    p.add_argument("--weights", type=str, nargs="+", required=True,
                   help="weights_N folders (opts.json + depth.pth), e.g. a LoRA and an RVLoRA run")
    p.add_argument("--labels", type=str, nargs="+", default=None, help="one label per weights folder")
    p.add_argument("--frames", type=str, required=True, help="folder of frames (png/jpg), e.g. SCARED test frames")
    p.add_argument("--max_frames", type=int, default=64, help="use at most this many frames (0 = all)")
    p.add_argument("--every", type=int, default=1,
                   help="take every N-th image of the folder (consecutive video frames are nearly identical)")
    p.add_argument("--scales", dest="variant_scales", metavar="SCALES", type=float, nargs="+",
                   default=list(DEFAULT_VARIANT_SCALES), help="scales in (0, 1]")
    p.add_argument("--modes", type=str, nargs="+", default=list(VARIANT_MODES), choices=list(VARIANT_MODES),
                   help="variants: resize (shrink and enlarge back) and/or crop (centre crop, enlarged)")
    p.add_argument("--level", type=str, default="last", choices=["last", "all"],
                   help="pool the last tapped block, or the four tapped blocks concatenated")
    p.add_argument("--center", action="store_true", help="subtract the mean original feature before cosines")
    p.add_argument("--height", type=int, default=None, help="input height (default: the checkpoint's --height)")
    p.add_argument("--width", type=int, default=None, help="input width (default: the checkpoint's --width)")
    p.add_argument("--batch_size", type=int, default=8, help="frames per forward pass")
    p.add_argument("--device", type=str, default="auto", help="'auto', 'cpu', 'cuda' or 'cuda:N'")
    p.add_argument("--output_json", type=str, default=None, help="write the drift statistics here")
    p.add_argument("--plot", type=str, default=None, metavar="FILE.png", help="2-D PCA embedding plot")
    return unify_booleans(p)


def scale_robustness_main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    """scripts/scale_robustness.py: the drift report (``scale_robustness.drift_report``)."""
    args = build_scale_robustness_parser().parse_args(argv)
    from .scale_robustness import drift_report  # torch: keeps scripts/scale_robustness.py --help light

    return drift_report(args)
