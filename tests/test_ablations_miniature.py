"""benchmarks/ablations_miniature.py: every row is a valid change of configs/tiny_standin.yaml that does what its
name says (the options are parsed as train.py parses them; no training here)."""

import pytest

from benchmarks import ablations_miniature as ablations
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
        "random_decomposition_encoder": {"medsam_ckpt": ""},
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
                        run("lora", 1, 0.12, 0.10, 900, 90), run("lora", 2, 0.15, 0.14, 900, 110)]}
    lines = ablations.markdown_table(results).splitlines()
    assert lines[0].startswith("| row | last, seed 1 | last, seed 2 | last, mean | × EndoUFM |")
    endoufm = [c.strip() for c in lines[2].strip("|").split("|")]
    lora = [c.strip() for c in lines[3].strip("|").split("|")]
    assert endoufm[1:] == ["0.100", "0.080", "0.090", "1.00", "0.100", "1,000", "110"]
    # lora: mean last (0.12 + 0.15) / 2 = 0.135; / EndoUFM's 0.090 = 1.50; mean selected 0.12
    assert lora[1:] == ["0.120", "0.150", "0.135", "1.50", "0.120", "900", "100"]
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
    (tmp_path / "r.json").write_text('{"steps": 40, "runs": [], "zero_shot": {}}')
    with pytest.raises(SystemExit, match=r"r.json holds runs of --steps 40 --lr_milestones \[\] --selection_metric "
                                         r"auto, not 78 \[1\] photometric"):
        ablations.main(["--data", str(tmp_path), "--output_json", str(tmp_path / "r.json"), "--rows", "endoufm"])
