"""benchmarks/ablations_miniature.py: every row is a valid change of configs/tiny_standin.yaml that does what its
name says (the options are parsed as train.py parses them; no training here)."""

import json
import re

import numpy as np
import pytest

from benchmarks import ablations_miniature as ablations
from endoufm.datasets.splits import split_folder_fingerprint
from endoufm.networks.build import build_networks
from endoufm.options import parse_options


def _opts(extra):
    return parse_options(["--config", ablations.CONFIG, *extra])


def _trainable(net):
    return sum(p.numel() for p in net.trainable_parameters())


def test_every_row_parses_and_differs_from_the_reference_as_named():
    rows = ablations.rows(steps=90)
    base = _opts([])
    assert rows["endoufm"] == []
    expected = {
        "frozen": {"depth_adapter": "none"},
        "lora": {"depth_adapter": "lora", "decomp_adapter": "lora"},
        "vera": {"depth_adapter": "vera"},
        "dvlora": {"depth_adapter": "dvlora", "dvlora_warmup_steps": 30},
        "rank2": {"adapter_rank": 2, "decomp_adapter_rank": 2},
        "rank8": {"adapter_rank": 8, "decomp_adapter_rank": 8},
        "no_res_dsc": {"res_dsc_blocks": []},
        "no_mes": {"lambda_mes": 0.0},
        "random_decomposition_encoder": {"medsam_ckpt": None},  # no file: random weights
        "full_finetuning": {"train_depth_encoder": True, "train_dpt": True, "depth_adapter": "none"},
    }
    assert set(rows) == set(expected) | {"endoufm"}
    # DV-LoRA with EndoDAC's switch (the overlay alone never trains u, v: RVLoRA's network)
    assert _opts(rows["dvlora"]).dvlora_train_vectors is True
    assert _opts(ablations._overlay("dvlora")).dvlora_train_vectors is False
    for name, values in expected.items():
        opts = _opts(rows[name])
        for key, value in values.items():
            assert getattr(opts, key) == value, (name, key, getattr(opts, key))
            assert getattr(base, key) != value, (name, key)


def test_full_finetuning_trains_more_and_frozen_less_than_the_reference():
    rows = ablations.rows(steps=90)
    counts = {name: _trainable(build_networks(_opts(rows[name]), ("depth",))["depth"])
              for name in ("endoufm", "frozen", "full_finetuning")}
    assert counts["frozen"] < counts["endoufm"] < counts["full_finetuning"]


def test_markdown_table_means_over_seeds_and_ratio_to_endoufm():
    def run(row, seed, last, selected, params, seconds):
        return {"row": row, "seed": seed, "abs_rel_last": last, "abs_rel_selected": selected,
                "trainable_parameters": params, "train_seconds": seconds}

    results = {"zero_shot": {"median": 0.34, "lstsq": 0.075},
               "runs": [run("endoufm", 1, 0.10, 0.11, 1000, 100), run("endoufm", 2, 0.08, 0.09, 1000, 120),
                        run("lora", 1, 0.12, 0.10, 900, 90), run("lora", 2, 0.15, 0.14, 900, 110),
                        run("vera", 1, 0.09, 0.09, 800, 80), run("vera", 3, 0.20, 0.20, 800, 80)]}
    lines = ablations.markdown_table(results).splitlines()
    assert lines[0] == ("| row | last, seed 1 | last, seed 2 | last, seed 3 | last, mean ± sd | × EndoUFM | "
                        "worse than EndoUFM (same seed) | selected, mean | trainable | s / run |")
    endoufm, lora, vera = ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:5])
    # EndoUFM: mean 0.09, sample sd of (0.10, 0.08) = 0.01414
    assert endoufm[1:] == ["0.100", "0.080", "—", "0.090 ± 0.014", "1.00", "—", "0.100", "1,000", "110"]
    # lora: mean last (0.12 + 0.15) / 2 = 0.135, sd 0.0212; / EndoUFM's 0.090 = 1.50; worse on seeds 1 and 2;
    # mean selected 0.12
    assert lora[1:] == ["0.120", "0.150", "—", "0.135 ± 0.021", "1.50", "2 of 2", "0.120", "900", "100"]
    # vera: better on seed 1 (0.09 < 0.10); seed 3 has no EndoUFM run to pair with
    assert vera[1:] == ["0.090", "—", "0.200", "0.145 ± 0.078", "1.61", "0 of 1", "0.145", "800", "80"]
    assert "0.340 (median)" in lines[-1] and "0.075 (lstsq)" in lines[-1]


def test_runs_take_the_demos_schedule_and_a_results_file_of_another_is_refused(tmp_path):
    from scripts.demo import RECIPES

    args = ablations.parse_args(["--data", str(tmp_path), "--output_json", str(tmp_path / "r.json")])
    demo = RECIPES["standin"]
    assert (args.steps, args.lr_milestones, args.selection_metric) == (
        demo["steps"], demo["lr_milestones"], demo["selection_metric"]) == (78, [1], "photometric")
    argv = ablations.train_argv(args, ["--lambda_mes", "0"], "m", 3)
    opts = parse_options(argv)  # as train.py parses it
    assert (opts.max_steps, opts.lr_milestones, opts.selection_metric, opts.seed, opts.lambda_mes) == (
        78, [1], "photometric", 3, 0.0)
    none = ablations.parse_args(["--data", str(tmp_path), "--output_json", "x", "--lr_milestones"])
    assert parse_options(ablations.train_argv(none, [], "m", 1)).lr_milestones == _opts([]).lr_milestones == [2]
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "test_files.txt").write_text("dataset1/keyframe1 0 l\n")
    fingerprint = split_folder_fingerprint(str(tmp_path / "splits"))
    (tmp_path / "r.json").write_text(json.dumps({"steps": 40, "data_sha256": fingerprint, "cpu": ablations.this_cpu(),
                                                 "config_sha256": ablations.config_fingerprint(),
                                                 "runs": [], "zero_shot": {}}))
    with pytest.raises(SystemExit, match=r"r.json holds runs of --steps 40 --lr_milestones \[\] --selection_metric "
                                         r"auto --num_threads 2, not 78 \[1\] photometric 2"):
        ablations.main(["--data", str(tmp_path), "--output_json", str(tmp_path / "r.json"), "--rows", "endoufm"])


def _split_folder(folder, depth_value: float, lines: str = "dataset1/keyframe1 0 l\n", save=np.savez_compressed):
    folder.mkdir(parents=True)
    (folder / "test_files.txt").write_text(lines)
    save(folder / "gt_depths.npz", data=np.full((2, 4, 5), depth_value, np.float32))
    return str(folder)


def test_a_results_file_of_other_data_is_refused_before_any_run(tmp_path):
    """Runs appended to a results file must be on the data its runs were measured on: the split folder's
    fingerprint (split files and GT arrays) is recorded, and another is refused in one line, as is a file written
    before fingerprints; the same arrays in other .npz bytes (compression, write times) are the same data."""
    a = _split_folder(tmp_path / "a" / "splits", 10.0)
    same = _split_folder(tmp_path / "same" / "splits", 10.0, save=np.savez)  # other bytes, the same arrays
    other_gt = _split_folder(tmp_path / "gt" / "splits", 10.5)
    other_lines = _split_folder(tmp_path / "lines" / "splits", 10.0, "dataset1/keyframe1 1 l\n")
    assert split_folder_fingerprint(a) == split_folder_fingerprint(same)
    assert len({split_folder_fingerprint(f) for f in (a, other_gt, other_lines)}) == 3

    held = {"steps": 78, "lr_milestones": [1], "selection_metric": "photometric", "data": str(tmp_path / "a"),
            "data_sha256": split_folder_fingerprint(a), "cpu": ablations.this_cpu(),
            "config_sha256": ablations.config_fingerprint(), "runs": [], "zero_shot": {}}
    results = tmp_path / "r.json"
    results.write_text(json.dumps(held))
    for data in ("gt", "lines"):
        with pytest.raises(SystemExit, match=r"r.json holds runs on other data .*a: another split folder "
                                             rf"fingerprint\), not --data .*{data}: name another --output_json"):
            ablations.main(["--data", str(tmp_path / data), "--output_json", str(results), "--rows", "endoufm",
                            "--out", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()  # refused before any evaluation or training
    with pytest.raises(SystemExit, match=r"holds runs of .* --num_threads 2, not 78 \[1\] photometric 1"):
        ablations.main(["--data", str(tmp_path / "a"), "--output_json", str(results), "--rows", "endoufm",
                        "--num_threads", "1", "--out", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()
    # the same runs on another CPU end a few per cent apart: a file is one CPU's
    for cpu, what in (("Other CPU, AVX2 kernels", "was measured on Other CPU, AVX2 kernels"),
                      (None, "was written before CPU records")):
        results.write_text(json.dumps({k: v for k, v in dict(held, cpu=cpu).items() if v is not None}))
        with pytest.raises(SystemExit, match=rf"r.json {what}, not on this CPU \({re.escape(ablations.this_cpu())}\): "
                                             r"name another --output_json"):
            ablations.main(["--data", str(tmp_path / "a"), "--output_json", str(results), "--rows", "endoufm",
                            "--out", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()
    # a file is one config's (its settings and the stand-in files it names)
    for config, what in (("0" * 64, "holds runs of another configs/tiny_standin.yaml"),
                         (None, "was written before config records")):
        results.write_text(json.dumps({k: v for k, v in dict(held, config_sha256=config).items() if v is not None}))
        with pytest.raises(SystemExit, match=rf"r.json {what}.*: name another --output_json"):
            ablations.main(["--data", str(tmp_path / "a"), "--output_json", str(results), "--rows", "endoufm",
                            "--out", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()
    del held["data_sha256"]
    results.write_text(json.dumps(held))
    with pytest.raises(SystemExit, match="r.json was written before data fingerprints"):
        ablations.main(["--data", str(tmp_path / "a"), "--output_json", str(results), "--rows", "endoufm"])
    with pytest.raises(SystemExit, match="--data .*nowhere: expected a dataset folder holding splits/"):
        ablations.main(["--data", str(tmp_path / "nowhere"), "--output_json", str(results)])


def test_the_config_fingerprint_follows_its_settings_and_the_files_it_names(tmp_path):
    """``config_sha256``: a changed setting or changed bytes of a named checkpoint give another fingerprint;
    comments and key order do not, and neither does the folder the config is read from."""
    (tmp_path / "w.pth").write_bytes(b"weights")
    (tmp_path / "c.yaml").write_text("depth_anything_ckpt: w.pth\npose_rotation: none\n")
    base = ablations.config_fingerprint(str(tmp_path / "c.yaml"))
    (tmp_path / "c.yaml").write_text("# a comment\npose_rotation: none\ndepth_anything_ckpt: w.pth\n")
    assert ablations.config_fingerprint(str(tmp_path / "c.yaml")) == base
    (tmp_path / "copy").mkdir()
    (tmp_path / "copy" / "w.pth").write_bytes(b"weights")
    (tmp_path / "copy" / "c.yaml").write_text("depth_anything_ckpt: w.pth\npose_rotation: none\n")
    assert ablations.config_fingerprint(str(tmp_path / "copy" / "c.yaml")) == base
    (tmp_path / "c.yaml").write_text("depth_anything_ckpt: w.pth\npose_rotation: predicted\n")
    assert ablations.config_fingerprint(str(tmp_path / "c.yaml")) != base
    (tmp_path / "c.yaml").write_text("depth_anything_ckpt: w.pth\npose_rotation: none\n")
    (tmp_path / "w.pth").write_bytes(b"weights, rebuilt")
    assert ablations.config_fingerprint(str(tmp_path / "c.yaml")) != base


def test_the_config_fingerprint_covers_the_row_overlays(tmp_path):
    """A row's overlay (``configs/ablations/*.yaml``) is part of what its runs ran: an overlay's changed setting,
    or another overlay in its place, gives another fingerprint; the shipped config's default covers every overlay
    the rows name."""
    (tmp_path / "c.yaml").write_text("pose_rotation: none\n")
    (tmp_path / "lora.yaml").write_text("depth_adapter: lora\n")
    (tmp_path / "vera.yaml").write_text("depth_adapter: lora\n")
    config, lora, vera = (str(tmp_path / n) for n in ("c.yaml", "lora.yaml", "vera.yaml"))
    base = ablations.config_fingerprint(config, [lora])
    assert base != ablations.config_fingerprint(config, [])
    assert base != ablations.config_fingerprint(config, [vera])  # the same settings under another name
    (tmp_path / "lora.yaml").write_text("depth_adapter: lora\nadapter_rank: 8\n")
    assert ablations.config_fingerprint(config, [lora]) != base
    named = ablations.row_overlays()
    assert "configs/ablations/lora.yaml" in named and "configs/ablations/no_mes.yaml" in named
    assert len(named) == len(set(named)) == sum("--config" in argv for argv in ablations.rows(steps=9).values())
    assert ablations.config_fingerprint() == ablations.config_fingerprint(ablations.CONFIG, named)


def test_the_table_of_runs_already_there_reads_no_data(tmp_path, monkeypatch):
    """``--rows none --table_md`` redraws the table of a results file: it neither trains nor evaluates nor reads the
    data's GT arrays (their fingerprint is for runs to append); the same call without a results file starts one."""
    import endoufm.datasets.splits as splits

    _split_folder(tmp_path / "d" / "splits", 10.0)
    held = {"steps": 78, "data_sha256": "recorded", "zero_shot": {"median": 0.3, "lstsq": 0.1},
            "runs": [{"row": "endoufm", "seed": 1, "abs_rel_last": 0.2, "abs_rel_selected": 0.25,
                      "trainable_parameters": 10, "train_seconds": 5}]}
    (tmp_path / "r.json").write_text(json.dumps(held))

    def unread(folder):
        raise AssertionError(f"fingerprinted {folder}")

    monkeypatch.setattr(splits, "split_folder_fingerprint", unread)
    ablations.main(["--data", str(tmp_path / "d"), "--output_json", str(tmp_path / "r.json"), "--rows", "none",
                    "--table_md", str(tmp_path / "t.md"), "--out", str(tmp_path / "runs")])
    assert f"| {ablations.ROW_TEXT['endoufm']} | 0.200 |" in (tmp_path / "t.md").read_text()
    assert json.loads((tmp_path / "r.json").read_text()) == held
    assert not (tmp_path / "runs").exists()
    with pytest.raises(AssertionError, match="fingerprinted .*d.splits"):
        ablations.main(["--data", str(tmp_path / "d"), "--output_json", str(tmp_path / "new.json"),
                        "--rows", "none", "--out", str(tmp_path / "runs")])


def test_results_files_of_two_cpus_pool_into_one_table(tmp_path):
    """``--also_json``: seeds run on another CPU join the table, paired with EndoUFM's run of the same seed and
    file; each file's CPU and zero-shot are named; files of other data or schedules, a row and seed in two files
    and ``--also_json`` without ``--table_md`` are refused in one line."""
    def run(row, seed, last):
        return {"row": row, "seed": seed, "abs_rel_last": last, "abs_rel_selected": last,
                "trainable_parameters": 10, "train_seconds": 5}

    _split_folder(tmp_path / "d" / "splits", 10.0)
    base = {"steps": 78, "lr_milestones": [1], "selection_metric": "photometric", "num_threads": 2,
            "data_sha256": "same"}
    a = dict(base, cpu="CPU A", zero_shot={"median": 0.3, "lstsq": 0.1},
             runs=[run("endoufm", 1, 0.20), run("lora", 1, 0.30)])
    b = dict(base, cpu="CPU B", zero_shot={"median": 0.31, "lstsq": 0.11},
             runs=[run("endoufm", 5, 0.10), run("lora", 5, 0.05)])
    for name, held in (("a.json", a), ("b.json", b), ("old.json", dict(b, steps=40)),
                       ("twice.json", dict(b, runs=[run("lora", 1, 0.3)]))):
        (tmp_path / name).write_text(json.dumps(held))
    argv = ["--data", str(tmp_path / "d"), "--output_json", str(tmp_path / "a.json"), "--rows", "none",
            "--table_md", str(tmp_path / "t.md")]
    ablations.main(argv + ["--also_json", str(tmp_path / "b.json")])
    lines = (tmp_path / "t.md").read_text().splitlines()
    lora = [c.strip() for c in lines[3].strip("|").split("|")]
    # seeds 1 and 5; mean (0.30 + 0.05) / 2 = 0.175 against EndoUFM's 0.15; worse on seed 1 only
    assert lora[1:6] == ["0.300", "0.050", "0.175 ± 0.177", "1.17", "1 of 2"]
    assert "(seeds 1: a.json, CPU A): AbsRel 0.300 (median), 0.100 (lstsq)." in lines[-3]
    assert "(seeds 5: b.json, CPU B): AbsRel 0.310 (median), 0.110 (lstsq)." in lines[-1]
    with pytest.raises(SystemExit, match=r"old.json holds runs of other data, config or schedule than .*a.json"):
        ablations.main(argv + ["--also_json", str(tmp_path / "old.json")])
    with pytest.raises(SystemExit, match=r"lora seed 1 is in both .*a.json and .*twice.json"):
        ablations.main(argv + ["--also_json", str(tmp_path / "twice.json")])
    with pytest.raises(SystemExit, match="--also_json pools results files for the table: name --table_md"):
        ablations.main(argv[:-2] + ["--also_json", str(tmp_path / "b.json")])
