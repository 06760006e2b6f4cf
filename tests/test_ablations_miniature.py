"""benchmarks/ablations_miniature.py: every row is a valid change of configs/tiny_standin.yaml that does what its
name says (the options are parsed as train.py parses them; no training here)."""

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
