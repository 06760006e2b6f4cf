"""Every experiment of docs/experiments.md parses, builds at tiny size, and is not a dead entry."""

import argparse
import copy
import glob
import importlib.util
import os

import pytest

from endoufm.experiments.commands import evaluation_commands, train_command
from endoufm.experiments.registry import (
    ALL_CKPTS,
    EVALUATIONS,
    EXPERIMENTS,
    PAPER_TABLES,
    experiment_evaluations,
)
from endoufm.experiments.render import render_experiments_doc
from endoufm.networks.adapters import find_adapters
from endoufm.networks.build import build_networks
from endoufm.options import (
    EVAL_DEPTH_GROUPS,
    EVAL_POSE_GROUPS,
    GROUPS,
    MASK_GROUPS,
    TRAIN_GROUPS,
    build_parser,
    parse_options,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAINED = [e for e in EXPERIMENTS.values() if e.trains]
TINY_BLOCKS = 4  # the tiny ViT / SAM encoders have 4 blocks
FULL_BLOCKS = 12
ADAPTER_CLASSES = {"lora": "LoRALinear", "vera": "VeRALinear", "dvlora": "DVLoRALinear", "rvlora": "RVLoRALinear"}


def _opts(configs, extra=()):
    argv = []
    for c in configs:
        argv += ["--config", os.path.join(ROOT, c)]
    return parse_options(argv + list(extra), groups=GROUPS.keys())


def _tiny_blocks(blocks):
    """Map 0-based blocks of a 12-block encoder to the 4-block tiny one (i -> i*4//12), keeping order."""
    out = []
    for b in blocks:
        t = b * TINY_BLOCKS // FULL_BLOCKS
        if t not in out:
            out.append(t)
    return out


def _tiny(opts: argparse.Namespace) -> argparse.Namespace:
    tiny = _opts(["configs/tiny.yaml"])
    o = copy.copy(opts)
    o.depth_encoder, o.decomp_encoder, o.pose_encoder = "tiny", "tiny", "tiny"
    o.height, o.width, o.sam_input_size = 64, 80, list(tiny.sam_input_size)  # a 4×5 token grid: fast
    o.res_dsc_blocks = _tiny_blocks(opts.res_dsc_blocks)
    o.decomp_res_dsc_blocks = _tiny_blocks(opts.decomp_res_dsc_blocks)
    o.decomp_adapter_blocks = min(opts.decomp_adapter_blocks, TINY_BLOCKS)
    for ckpt in ALL_CKPTS:
        setattr(o, ckpt, None)
    return o


@pytest.mark.parametrize("exp", TRAINED, ids=lambda e: e.name)
def test_rvlora_and_dvlora_keep_scale_one_at_every_rank(exp):
    """The authors build RVLoRA and DV-LoRA with lora_alpha = r (s = alpha / r = 1) at every rank (Table IX);
    the plain LoRA baseline is alpha 1 at r 4 (s = 0.25)."""
    opts = _opts(exp.configs)
    for kind, rank, alpha in ((opts.depth_adapter, opts.adapter_rank, opts.adapter_alpha),
                              (opts.decomp_adapter, opts.decomp_adapter_rank, opts.decomp_adapter_alpha)):
        if kind in ("rvlora", "dvlora"):
            assert alpha == rank, f"{exp.name}: {kind} rank {rank} with alpha {alpha} (s = {alpha / rank})"
        if kind == "lora":
            assert (rank, alpha) == (4, 1.0), exp.name
    if exp.name in ("rank2", "rank8"):
        assert opts.adapter_rank == int(exp.name[-1])


def test_every_overlay_file_belongs_to_one_experiment():
    files = sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "configs", "ablations", "*.yaml")))
    used = sorted(e.overlay for e in EXPERIMENTS.values() if e.overlay)
    assert used == sorted(set(used)), "an overlay is used by two experiments"
    assert files == used, f"overlay files without experiment: {set(files) - set(used)}; missing files: {set(used) - set(files)}"


def test_every_table_row_names_a_known_experiment_and_evaluation():
    for table in PAPER_TABLES.values():
        for row in table.rows:
            assert len(row.paper) == len(table.columns), (table.key, row.label)
            if row.run is None:
                continue
            assert row.run in EXPERIMENTS, (table.key, row.label)
            for col in table.columns:
                stem = col.source or row.result
                if stem in ("params", "pose_sequence3"):
                    continue
                assert stem in EVALUATIONS, (table.key, row.label, stem)
                assert stem in experiment_evaluations(row.run), (table.key, row.label, stem)


@pytest.mark.parametrize("exp", TRAINED, ids=[e.name for e in TRAINED])
def test_experiment_is_not_a_dead_entry(exp):
    """An ablation changes an option of its base config, a checkpoint or a path option; only the two paper
    configs themselves may change nothing."""
    base = vars(_opts([exp.base]))
    mine = vars(_opts(exp.configs))
    changed = {k for k in mine if k != "config" and mine[k] != base[k]}
    if exp.overlay is not None:
        import yaml

        with open(os.path.join(ROOT, exp.overlay)) as f:
            keys = set(yaml.safe_load(f))
        assert changed, f"{exp.overlay} changes no option of {exp.base}"
        assert changed <= keys
    differs = bool(changed) or set(exp.checkpoints) != set(ALL_CKPTS) or bool(exp.extra_args)
    if exp.name in ("endoufm_scared", "endoufm_hamlyn"):
        assert not differs
    else:
        assert differs, f"experiment {exp.name} is its base config with every checkpoint: a dead entry"


def _expected_adapters(kind: str) -> str:
    return ADAPTER_CLASSES[kind]


@pytest.mark.parametrize("exp", TRAINED, ids=[e.name for e in TRAINED])
def test_experiment_builds_at_tiny_size(exp):
    opts = _tiny(_opts(exp.configs))
    nets = build_networks(opts)
    depth, decomp = nets["depth"], nets["decomposition"]
    # the options reached the networks
    assert sorted(int(k) for k in depth.res_dsc.keys()) == sorted(opts.res_dsc_blocks)
    assert sorted(int(k) for k in decomp.res_dsc.keys()) == sorted(opts.decomp_res_dsc_blocks)
    depth_adapters = find_adapters(depth.encoder)
    if opts.depth_adapter == "none":
        assert not depth_adapters
    else:
        assert {type(a).__name__ for a in depth_adapters.values()} == {_expected_adapters(opts.depth_adapter)}
        leaves = {".".join(n.split(".")[-2:]) for n in depth_adapters}
        expected = {"mlp": {"mlp.fc1", "mlp.fc2"}, "attn": {"attn.qkv"},
                    "attn_mlp": {"attn.qkv", "mlp.fc1", "mlp.fc2"}}[opts.adapter_targets]
        assert leaves == expected
        assert {a.rank for a in depth_adapters.values()} == {opts.adapter_rank}
    decomp_adapters = find_adapters(decomp.encoder)
    assert bool(decomp_adapters) == (opts.decomp_adapter != "none")
    if opts.decomp_decoder_train == "all":
        assert any(p.requires_grad for p in decomp.decoder.parameters())
    else:
        assert not any(p.requires_grad for p in decomp.decoder.parameters())


def _substitute(args):
    values = {"$SCARED": "/data/SCARED", "$HAMLYN": "/data/hamlyn", "$SERVCT": "/data/servct",
              "$ENDONERF": "/data/endonerf", "$CKPT": "/ckpt", "$SEED": "314", "$W": "/runs/x/models/weights_1"}
    out = []
    for a in args:
        for k, v in values.items():
            a = a.replace(k, v)
        out.append(a)
    return out


@pytest.mark.parametrize("exp", TRAINED, ids=[e.name for e in TRAINED])
def test_train_command_parses_with_train_options(exp):
    cmd = _substitute(train_command(exp))
    assert cmd[:2] == ["python", "train.py"]
    argv = [a if not a.startswith("configs/") else os.path.join(ROOT, a) for a in cmd[2:]]
    opts = parse_options(argv)
    assert opts.model_name == f"{exp.name}_seed314" and opts.seed == 314
    for ckpt in ALL_CKPTS:
        assert (getattr(opts, ckpt) is not None) == (ckpt in exp.checkpoints)


def _load_script(path):
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_evaluation_commands_parse_with_the_scripts_options(name):
    from endoufm.options import add_evaluate_depth_options, add_evaluate_pose_options

    parsers = {
        "evaluate_depth.py": build_parser(EVAL_DEPTH_GROUPS, extra=add_evaluate_depth_options),
        "evaluate_pose.py": build_parser(EVAL_POSE_GROUPS, extra=add_evaluate_pose_options),
    }
    count_params = _load_script(os.path.join(ROOT, "scripts", "count_params.py"))
    parsers["scripts/count_params.py"] = build_parser(TRAIN_GROUPS, extra=count_params._extra)
    cmds = evaluation_commands(EXPERIMENTS[name])
    assert cmds
    for cmd in cmds:
        cmd = _substitute(cmd)
        assert cmd[0] == "python" and cmd[1] in parsers, cmd
        args = parsers[cmd[1]].parse_args(cmd[2:])
        assert args.output_json.endswith(".json") and "/eval/" in args.output_json


def test_experiments_doc_is_the_rendering_of_the_registry():
    path = os.path.join(ROOT, "docs", "experiments.md")
    with open(path) as f:
        text = f.read()
    assert text == render_experiments_doc(), (
        "docs/experiments.md is out of date: python scripts/collect_results.py --write_experiments_doc "
        "docs/experiments.md")
    for exp in EXPERIMENTS.values():
        assert f"`{exp.name}`" in text


@pytest.mark.parametrize("exp", [e for e in EXPERIMENTS.values() if e.prepare], ids=lambda e: e.name)
def test_prepare_commands_parse_with_the_scripts_options(exp):
    import shlex

    generate_masks = _load_script(os.path.join(ROOT, "scripts", "generate_masks.py"))
    parser = build_parser(MASK_GROUPS, extra=generate_masks._extra)
    for line in exp.prepare:
        cmd = _substitute(shlex.split(line))
        if cmd[1] == "scripts/convert_checkpoint.py":  # a released method: converted, then evaluated
            args = _load_script(os.path.join(ROOT, "scripts", "convert_checkpoint.py")).build_parser().parse_args(cmd[2:])
            assert not exp.trains and args.out == _substitute(list(exp.eval_args))[1]
            continue
        assert cmd[:2] == ["python", "scripts/generate_masks.py"]
        args = parser.parse_args(cmd[2:])
        assert args.degrade and args.source_mask_dir and args.mask_dir
        # the degraded maps go where the train command reads them
        mask_dir = _substitute(list(exp.extra_args))[list(exp.extra_args).index("--mask_dir") + 1]
        assert args.mask_dir == mask_dir
