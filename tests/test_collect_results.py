"""scripts/collect_results.py (endoufm.experiments) on small JSON fixtures (tests/data/results/)."""

import json
import math
import os
import re
import shutil

import pytest

from endoufm.experiments.cli import collect_main as main
from endoufm.experiments.collect import ResultsError, aggregate, find_runs, group_runs, load_result_json
from endoufm.experiments.registry import PAPER_TABLES
from endoufm.experiments.render import render_runs_table, render_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data", "results")
RUNS = os.path.join(DATA, "runs")


def _row(text: str, label: str, run: str) -> list:
    """Cells of the Markdown line whose first two cells are ``label`` and ``run``."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0] == label and cells[1] == run:
            return cells
    raise AssertionError(f"no line {label!r} / {run!r} in\n{text}")


def test_runs_are_found_and_seeds_grouped():
    runs = find_runs([RUNS])
    assert sorted(r.name for r in runs) == ["endoufm_scared_seed314", "endoufm_scared_seed315",
                                            "lora_seed314", "lora_seed315"]
    groups = group_runs(runs)
    assert sorted(groups) == ["endoufm_scared", "lora"]
    assert sorted(r.seed for r in groups["lora"]) == [314, 315]


def test_seeds_are_averaged_with_sample_std():
    groups = group_runs(find_runs([RUNS]))
    st = aggregate(groups["endoufm_scared"], "depth_scared", "abs_rel")
    assert st.n == 2
    assert st.mean == pytest.approx(0.052)
    assert st.std == pytest.approx(math.sqrt(((0.050 - 0.052) ** 2 + (0.054 - 0.052) ** 2) / 1))
    one = aggregate(groups["lora"], "depth_servct", "rmse")  # only seed 314 has it
    assert one.n == 1 and one.std is None and one.mean == pytest.approx(10.923)
    assert aggregate(groups["lora"], "depth_endonerf", "rmse") is None


def test_markdown_table_bolds_the_best_and_keeps_the_paper_row():
    groups = group_runs(find_runs([RUNS]))
    text = render_table(PAPER_TABLES["adapters"], groups, "markdown")
    ours = _row(text, "LoRA methods: RVLoRA (Ours)", "endoufm_scared")
    lora = _row(text, "LoRA methods: LoRA", "lora")
    # columns: label, run, n, abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3
    assert ours[2] == "2" and lora[2] == "2"
    assert ours[3] == "**0.052** ± 0.003"  # mean of 0.050 / 0.054, the best abs_rel of our rows
    assert lora[3] == "0.057 ± 0.001"  # not bold
    assert lora[5].startswith("4.800") and ours[5].startswith("**4.221**")
    assert ours[9].startswith("**1.000**") and not lora[9].startswith("**")  # higher is better for δ3
    # the paper's rows follow ours, with the paper's bolding among the paper rows
    paper_lora = _row(text, "↳ LoRA methods: LoRA", "paper")
    assert paper_lora[3:] == ["**0.050**", "0.321", "4.182", "**0.070**", "0.980", "0.998", "**1.000**"]
    paper_vera = _row(text, "↳ LoRA methods: VeRA", "paper")
    assert paper_vera[3] == "0.056"
    # rows without runs show n = 0 and dashes
    assert _row(text, "LoRA methods: VeRA", "vera")[2:4] == ["0", "–"]


def test_rows_from_other_files_and_pose_columns():
    groups = group_runs(find_runs([RUNS]))
    zero_shot = render_table(PAPER_TABLES["zeroshot_lora"], groups)
    assert _row(zero_shot, "SERV-CT: LoRA", "lora")[3] == "**0.103**"
    assert _row(zero_shot, "EndoNeRF: LoRA", "lora")[3] == "–"
    pose = render_table(PAPER_TABLES["pose"], groups)
    cells = _row(pose, "Ours (EndoUFM)", "endoufm_scared")
    assert cells[3] == "**0.0430** ± 0.0014" and cells[4] == "–"
    scared = render_table(PAPER_TABLES["scared"], groups)
    params = _row(scared, "Ours (EndoUFM)", "endoufm_scared")[-2:]
    assert params == ["99.10", "1.67"]  # parameter counts are never bold
    assert "| Monodepth2 | paper (other code) |" in scared


def test_latex_output():
    groups = group_runs(find_runs([RUNS]))
    tex = render_table(PAPER_TABLES["ablation"], groups, "latex")
    assert tex.startswith(r"\begin{table*}") and tex.rstrip().endswith(r"\end{table*}")
    line = next(ln for ln in tex.splitlines() if "endoufm\\_scared" in ln)
    assert r"\textbf{0.052} {\scriptsize$\pm$0.003}" in line
    assert "✓" not in tex and "↳" not in tex and r"\checkmark" in tex
    # every row has as many cells as the header
    rows = [ln for ln in tex.splitlines() if ln.rstrip().endswith(r"\\")]
    widths = {len(re.split(r"(?<!\\)&", ln)) for ln in rows}
    assert widths == {3 + 7}


def test_group_by_opts_ignores_seed_and_bookkeeping(tmp_path):
    base = {"seed": 1, "model_name": "a", "log_dir": "/x", "depth_adapter": "rvlora", "adapter_rank": 4,
            "depth_anything_ckpt": "/somewhere/depth_anything_vitb14.pth"}
    variants = {
        "first_try": dict(base),
        "second_try": dict(base, seed=2, model_name="b", log_dir="/y",
                           depth_anything_ckpt="/elsewhere/depth_anything_vitb14.pth"),
        "rank8": dict(base, adapter_rank=8),
    }
    for name, opts in variants.items():
        folder = tmp_path / name
        (folder / "eval").mkdir(parents=True)
        (folder / "opts.json").write_text(json.dumps(opts))
        shutil.copy(os.path.join(RUNS, "lora_seed314", "eval", "depth_scared.json"), folder / "eval")
    groups = group_runs(find_runs([str(tmp_path)]), by="opts")
    members = sorted(sorted(r.name for r in g) for g in groups.values())
    assert members == [["first_try", "second_try"], ["rank8"]]


def test_bad_result_files_are_errors_naming_the_file(tmp_path):
    bad = os.path.join(DATA, "invalid", "depth_scared.json")
    with pytest.raises(ResultsError, match=r"invalid/depth_scared.json.*missing \['sq_rel'"):
        load_result_json(bad)
    broken = tmp_path / "pose_sequence1.json"
    broken.write_text("{not json")
    with pytest.raises(ResultsError, match="pose_sequence1.json: not valid JSON"):
        load_result_json(str(broken))
    with pytest.raises(ResultsError, match="expected RUN=PATH"):
        find_runs(json_files=[bad])
    with pytest.raises(ResultsError, match="no evaluation results"):
        find_runs(run_dirs=[str(tmp_path)])


def test_single_files_attributed_to_runs():
    path = os.path.join(RUNS, "lora_seed314", "eval", "depth_servct.json")
    runs = find_runs(json_files=[f"my_lora_seed7={path}"])
    groups = group_runs(runs)
    assert list(groups) == ["my_lora"]
    text = render_runs_table(groups, "depth_servct")
    assert "my_lora_seed7" in text and "**10.923**" in text
    with pytest.raises(ResultsError, match="no run has a result named 'depth_hamlyn'"):
        render_runs_table(groups, "depth_hamlyn")


def test_command_line(tmp_path, capsys):
    out = tmp_path / "tables.md"
    text = main(["--runs_dir", RUNS, "--table", "rank", "--format", "both", "--output", str(out)])
    assert "Table IX (tabrankablation)" in text and r"\begin{table*}" in text
    assert out.read_text() == text
    assert "**0.052** ± 0.003" in capsys.readouterr().out
    with pytest.raises(ResultsError, match="--table 'nope'"):
        main(["--runs_dir", RUNS, "--table", "nope"])
    with pytest.raises(ResultsError, match="no results given"):
        main(["--table", "rank"])
