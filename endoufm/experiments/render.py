"""Rendering: the paper's tables with our results (Markdown or LaTeX) and the whole ``docs/experiments.md``.

- ``render_table``: a paper table's layout, per row our mean ± std (and the number of runs) followed by the
  paper's row; the best of our rows and the best of the paper's rows in bold per column (compared at the
  displayed precision, ties all bold). ``render_runs_table``: every run group with one result file.
- ``render_experiments_doc``: ``docs/experiments.md`` from the registry, the overlay files in
  ``configs/ablations/`` and the fixed text blocks in ``templates/*.md`` (package data, read with
  ``importlib.resources``).
"""

from __future__ import annotations

import json
import os
import shlex
from importlib import resources
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import yaml

from .collect import ResultsError, RunResults, aggregate
from .commands import evaluation_commands, run_name, train_command
from .registry import (
    ALL_CKPTS,
    DEPTH_COLUMNS,
    EXPERIMENTS,
    PAPER_TABLES,
    PARAM_COLUMNS,
    SEEDS,
    Column,
    Experiment,
    PaperTable,
)

__all__ = ["render_table", "render_runs_table", "render_experiments_doc", "template"]


# ==================================================================================================
# result tables
# ==================================================================================================

_LATEX = {"✓": r"\checkmark", "✗": r"$\times$", "δ": r"$\delta$", "↓": r"$\downarrow$", "↑": r"$\uparrow$",
          "λ": r"$\lambda$", "→": r"$\rightarrow$", "·": r"$\cdot$", "±": r"$\pm$", "&": r"\&", "_": r"\_",
          "%": r"\%", "#": r"\#", "*": r"$^*$",
          "↳": r"$\hookrightarrow$", "–": "--"}


def _latex(text: str) -> str:
    return "".join(_LATEX.get(ch, ch) for ch in text)


def _best(values: Sequence[Optional[float]], column: Column) -> Optional[float]:
    if not column.bold:
        return None
    rounded = [round(v, column.decimals) for v in values if v is not None]
    if not rounded:
        return None
    return min(rounded) if column.lower_is_better else max(rounded)


def _cell(value: Optional[float], std: Optional[float], column: Column, bold: bool, fmt: str) -> str:
    if value is None:
        return "–" if fmt == "markdown" else "--"
    text = f"{value:.{column.decimals}f}"
    if fmt == "markdown":
        text = f"**{text}**" if bold else text
        return text + (f" ± {std:.{column.decimals}f}" if std is not None else "")
    text = rf"\textbf{{{text}}}" if bold else text
    return text + (rf" {{\scriptsize$\pm${std:.{column.decimals}f}}}" if std is not None else "")


# a rendered line: (label, run, n, [(value, std) per column], is one of our rows)
Line = Tuple[str, str, str, List[Tuple[Optional[float], Optional[float]]], bool]


def _render(title: str, headers: Sequence[str], lines: Sequence[Line], columns: Sequence[Column], fmt: str,
            notes: str = "") -> str:
    """``lines``: (label, run, n, [(value, std) per column], ours?). Bold = best per column within ours / paper."""
    best_ours = [_best([ln[3][j][0] for ln in lines if ln[4]], c) for j, c in enumerate(columns)]
    best_paper = [_best([ln[3][j][0] for ln in lines if not ln[4]], c) for j, c in enumerate(columns)]
    out: List[str] = []
    if fmt == "markdown":
        out.append(f"### {title}")
        out.append("")
        out.append("| " + " | ".join(headers) + " |")
        out.append("|" + "|".join("---" for _ in headers) + "|")
        for label, run, n, cells, ours in lines:
            best = best_ours if ours else best_paper
            body = [_cell(v, s, c, v is not None and round(v, c.decimals) == best[j], fmt)
                    for j, ((v, s), c) in enumerate(zip(cells, columns))]
            out.append("| " + " | ".join([label, run, n] + body) + " |")
        if notes:
            out.append("")
            out.append(notes)
        return "\n".join(out) + "\n"
    if fmt != "latex":
        raise ValueError(f"format must be 'markdown' or 'latex', got {fmt!r}")
    spec = "l l c|" + " ".join("c" for _ in columns)
    out.append(r"\begin{table*}[t]")
    out.append(r"  \centering")
    out.append(rf"  \caption{{{_latex(title)}}}")
    out.append(rf"  \begin{{tabular}}{{{spec}}}")
    out.append(r"    \hline")
    out.append("    " + " & ".join(_latex(h) for h in headers) + r" \\ \hline")
    for label, run, n, cells, ours in lines:
        best = best_ours if ours else best_paper
        body = [_cell(v, s, c, v is not None and round(v, c.decimals) == best[j], fmt)
                for j, ((v, s), c) in enumerate(zip(cells, columns))]
        out.append("    " + " & ".join([_latex(label), _latex(run), n] + body) + r" \\")
    out.append(r"    \hline")
    out.append(r"  \end{tabular}")
    out.append(r"\end{table*}")
    return "\n".join(out) + "\n"


def render_table(table: PaperTable, groups: Mapping[str, Sequence[RunResults]], fmt: str = "markdown",
                 paper_rows: bool = True) -> str:
    """The paper's table ``table`` with our results (from ``groups``: group name → runs) beside the paper's.

    Each reproducible row gives an "ours" line (mean ± std over the group's runs that have the result, ``n``
    the number of runs) and the paper's line; rows of other methods give the paper's line only.
    """
    lines = []
    for row in table.rows:
        if row.run is not None:
            members = groups.get(row.run, [])
            cells, ns = [], set()
            for col in table.columns:
                st = aggregate(members, col.source or row.result, col.key, col.scale)
                cells.append((st.mean, st.std) if st else (None, None))
                if st:
                    ns.add(st.n)
            n = "/".join(str(k) for k in sorted(ns)) if ns else "0"
            lines.append((row.label, row.run, n, cells, True))
        if paper_rows or row.run is None:
            tag = "paper" if row.run is not None else "paper (other code)"
            lines.append((row.label if row.run is None else f"↳ {row.label}", tag, "",
                          [(v, None) for v in row.paper], False))
    headers = [table.label_header or "Row", "run", "n"] + [c.header for c in table.columns]
    title = f"Table {table.number} ({table.label}): {table.title}"
    return _render(title, headers, lines, table.columns, fmt, table.notes)


def render_runs_table(groups: Mapping[str, Sequence[RunResults]], stem: str, fmt: str = "markdown") -> str:
    """Every group that has result ``stem``, as one table (for new ablations outside the paper's tables)."""
    if stem.startswith("depth_"):
        columns: Tuple[Column, ...] = DEPTH_COLUMNS
    elif stem.startswith("pose_"):
        columns = (Column("ate_mean", "ATE ↓", True, 4), Column("ate_std", "ATE std", True, 4),
                   Column("re_mean", "RE ↓", True, 4), Column("direction_cosine_median", "dir. cos ↑", False, 3),
                   Column("trajectory_rmse", "traj. RMSE ↓", True, 3))
    elif stem == "params":
        columns = PARAM_COLUMNS
    else:
        raise ResultsError(f"--stem {stem!r}: expected depth_<dataset>, pose_<sequence> or params")
    lines = []
    for name, members in sorted(groups.items()):
        if not any(stem in r.results for r in members):
            continue
        cells, ns = [], set()
        for col in columns:
            st = aggregate(members, stem, col.key, col.scale)
            cells.append((st.mean, st.std) if st else (None, None))
            if st:
                ns.add(st.n)
        lines.append((name, ", ".join(r.name for r in members if stem in r.results),
                      "/".join(map(str, sorted(ns))) or "0", cells, True))
    if not lines:
        raise ResultsError(f"no run has a result named {stem!r} (eval/{stem}.json)")
    return _render(f"All runs: {stem}", ["group", "runs", "n"] + [c.header for c in columns], lines, columns, fmt)



# ==================================================================================================
# the experiments document
# ==================================================================================================


def _join(args: Sequence[str], indent: str = "    ", width: int = 100) -> str:
    """Shell words wrapped with backslashes between options (an option stays with its values); words
    holding a shell variable are double-quoted."""
    units: List[List[str]] = []
    for a in args:
        w = f'"{a}"' if "$" in a else shlex.quote(a)
        if not units or a.startswith("--"):
            units.append([w])
        else:
            units[-1].append(w)
    lines, cur = [], ""
    for unit in units:
        piece = " ".join(unit)
        if cur and len(cur) + 1 + len(piece) > width:
            lines.append(cur + " \\")
            cur = indent + piece
        else:
            cur = piece if not cur else cur + " " + piece
    lines.append(cur)
    return "\n".join(lines)



def _overlay_options(path: str) -> Dict[str, Any]:
    with open(path) as f:
        return yaml.safe_load(f) or {}


def _repo_root() -> str:
    """The repository root (``configs/`` lies there)."""
    return os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def template(name: str) -> str:
    """The text of ``templates/<name>`` (a fixed block of docs/experiments.md)."""
    return resources.files(__package__).joinpath("templates").joinpath(name).read_text(encoding="utf-8")


def _commands_block(exp: Experiment) -> str:
    lines = ["```bash"]
    if exp.prepare:
        lines.append("# once, before training" if exp.trains else "# once, before evaluating")
        lines += list(exp.prepare)
    if exp.trains:
        lines.append(f"for SEED in {' '.join(map(str, SEEDS))}; do")
        lines.append("  " + _join(train_command(exp), indent="      "))
        lines.append(f"  W=$(python scripts/collect_results.py --best_weights \"runs/{run_name(exp)}\")")
        for cmd in evaluation_commands(exp):
            lines.append("  " + _join(cmd, indent="      "))
        lines.append("done")
    else:
        for cmd in evaluation_commands(exp):
            lines.append(_join(cmd))
    lines.append("```")
    return "\n".join(lines)


def _paper_markdown(table: PaperTable) -> str:
    head = [table.label_header or "Row", "run (experiment)"] + [c.header for c in table.columns]
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in table.rows:
        run = f"`{r.run}`" + ("" if r.result == "depth_scared" or table.key == "pose" else f" → `{r.result}`") \
            if r.run else "— (another method's code)"
        vals = ["–" if v is None else f"{v:.{c.decimals}f}" for v, c in zip(r.paper, table.columns)]
        out.append("| " + " | ".join([r.label, run] + vals) + " |")
    return "\n".join(out)


def _experiment_section(exp: Experiment, root: str) -> List[str]:
    """The ``### name`` section of one experiment in docs/experiments.md: what it changes, its commands."""
    out = [f"### `{exp.name}` — {exp.summary}\n"]
    if exp.overlay:
        opts = _overlay_options(os.path.join(root, exp.overlay))
        changes = ", ".join(f"`{k}: {json.dumps(v)}`" for k, v in opts.items())
        out.append(f"Overlay `{exp.overlay}`: {changes}.")
    elif exp.trains:
        out.append(f"Base config `{exp.base}` as it is.")
    else:
        out.append("Evaluation only (no training).")
    missing = [f"`--{c}`" for c in ALL_CKPTS if c not in exp.checkpoints]
    if exp.trains and missing:
        out.append(f"Not pretrained (left out of the command): {', '.join(missing)}.")
    if exp.extra_args:
        out.append(f"Extra options: `{' '.join(exp.extra_args)}`.")
    if exp.notes:
        out.append(exp.notes)
    out += ["", _commands_block(exp), ""]
    return out


def render_experiments_doc() -> str:
    """The whole ``docs/experiments.md`` (from the registry and the overlay files)."""
    root = _repo_root()
    out = [template("doc_header.md")]
    described: set = set()
    for t in PAPER_TABLES.values():
        out.append(f"## Table {t.number} — {t.title} (`{t.label}`; `--table {t.key}`)\n")
        out.append(_paper_markdown(t))
        out.append("")
        if t.notes:
            out.append(t.notes + "\n")
        earlier = sorted({r.run for r in t.rows if r.run in described})
        if earlier:
            out.append("Runs of earlier tables (their commands are above; the evaluations this table reads are "
                       "already in them): " + ", ".join(f"`{name}`" for name in earlier) + ".\n")
        for r in t.rows:
            if r.run is None or r.run in described:
                continue
            described.add(r.run)
            out.extend(_experiment_section(EXPERIMENTS[r.run], root))
    variants = [e for e in EXPERIMENTS.values() if e.name not in described]
    if variants:
        out.append("## Variants (not rows of the paper's tables)\n")
        for exp in variants:
            out.extend(_experiment_section(exp, root))
    out.append(template("discussion.md"))
    out.append(template("miniature.md"))
    out.append(template("not_reproducible.md"))
    return "\n".join(out).rstrip() + "\n"

