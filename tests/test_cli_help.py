"""Every command's --help: fast (parsed before torch loads), only the option groups that apply, one boolean
style, usage examples on their own lines, defaults shown once (issue: "What a researcher sees")."""

import json
import os
import re
import subprocess
import sys
import time

import pytest

from endoufm.options import BOOL_METAVAR, TRAIN_GROUPS, build_parser, load_config_file, parse_options

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# the group headings each command's --help may show ("options" = argparse's own -h and a plain parser's)
TRAINING = ["general", "data", "training data", "Depth Anything backbone", "depth network",
            "what trains (adapter initialisation, fine-tuning)", "decomposition network", "pose network",
            "losses", "training"]
EXPECTED_GROUPS = {
    "train.py": TRAINING,
    "evaluate_depth.py": ["general", "data", "Depth Anything backbone", "evaluation", "evaluate_depth"],
    "evaluate_pose.py": ["general", "data", "evaluate_pose"],
    "scripts/predict.py": ["general", "predict"],
    "scripts/convert_checkpoint.py": [],
    "scripts/count_params.py": TRAINING + ["count_params"],
    "scripts/export_gt_depth.py": ["general", "data", "export"],
    "scripts/generate_masks.py": ["general", "data", "training data", "masks"],
    "scripts/collect_results.py": [],
    "scripts/demo.py": [],
    "scripts/export_gt_pose.py": [],
    "scripts/make_hamlyn_split.py": [],
    "scripts/make_synthetic.py": [],
    "scripts/prepare_scared.py": [],
    "scripts/scale_robustness.py": [],
    "scripts/pretrain_standin.py": [],
    "scripts/pretrain_pose_standin.py": [],
    "benchmarks/ablations_miniature.py": [],
    "benchmarks/bench_inference.py": TRAINING + ["inference benchmark"],
    "benchmarks/bench_train_step.py": TRAINING + ["benchmark"],
    "benchmarks/checkpoint_sizes.py": TRAINING + ["checkpoint sizes"],
    "benchmarks/learning_check.py": [],
    "benchmarks/loss_diagnostics.py": [],
    "benchmarks/selection_criteria.py": [],
    "benchmarks/position_prior.py": [],
    "benchmarks/step_trajectory.py": [],
    "benchmarks/pose_supervised.py": [],
    "benchmarks/content_probe.py": [],
    "benchmarks/depth_head_start.py": [],
    "benchmarks/train_with_true_poses.py": TRAINING,
    "benchmarks/supervised_ceiling.py": [],
}

# runs the script's __main__ with --help, then reports whether torch got imported
_DRIVER = """
import json, runpy, sys
sys.argv = [sys.argv[1], "--help"]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as exc:
    code = exc.code
else:
    code = 0
print("@@" + json.dumps({"code": code, "torch": "torch" in sys.modules}))
"""


def test_every_cli_is_listed():
    found = ["train.py", "evaluate_depth.py", "evaluate_pose.py"]
    for folder in ("scripts", "benchmarks"):
        found += [f"{folder}/{f}" for f in os.listdir(os.path.join(ROOT, folder)) if f.endswith(".py")]
    assert sorted(found) == sorted(EXPECTED_GROUPS)


def _help(script):
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _DRIVER, os.path.join(ROOT, script)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    return out, time.perf_counter() - start


@pytest.mark.parametrize("script", sorted(EXPECTED_GROUPS))
def test_help_is_fast_lists_its_own_groups_and_formats_defaults_once(script):
    out, seconds = _help(script)
    text, _, status = out.stdout.rpartition("@@")
    assert out.returncode == 0 and status, out.stderr[-2000:]
    status = json.loads(status)
    assert status["code"] in (0, None)
    assert not status["torch"], f"{script} --help imported torch (parse first, import the heavy parts after)"
    assert seconds < 2.0, f"{script} --help took {seconds:.2f} s"
    listing = text[text.index("\noptions:\n"):]  # the description above may hold lines ending in ':'
    headings = [ln[:-1] for ln in listing.splitlines() if re.fullmatch(r"\S.*:", ln)]
    assert headings[0] == "options" and headings[1:] == EXPECTED_GROUPS[script]
    flat = " ".join(text.split())
    assert "(default: None)" not in flat
    assert not re.search(r"\(default: [^()]*\) \(default:", flat), "a default is stated twice"
    assert "--help" in text and "usage:" in text
    # a command of the docstring continued with a backslash keeps it: "\\" in the source, as a lone backslash
    # before the line break would join the two lines
    description = text[:text.index("\noptions:\n")]
    assert not re.search(r"\S {4,}--\w", description), f"{script}: a command line of its docstring lost its '\\'"


def test_evaluation_help_shows_no_training_options():
    for script in ("evaluate_depth.py", "evaluate_pose.py"):
        text = _help(script)[0].stdout
        for option in ("--scales", "--split ", "--train_dpt", "--learning_rate", "--lambda_mes", "--frame_ids"):
            assert option not in text, f"{script} --help shows the training option {option}"
    text = _help("evaluate_depth.py")[0].stdout
    # the usage examples of the docstring print as separate lines
    assert re.search(r"^\s+python evaluate_depth.py --ext_disp_to_eval", text, re.MULTILINE)
    assert re.search(r"^\s+python evaluate_depth.py --baseline", text, re.MULTILINE)


def test_required_options_have_no_default_in_help():
    text = _help("scripts/predict.py")[0].stdout
    flat = " ".join(text.split())
    for option in ("--input INPUT", "--load_weights_folder LOAD_WEIGHTS_FOLDER"):
        help_text = flat.split(option)[-1].split(" --")[0]
        assert "default" not in help_text, help_text
    assert "usage: predict.py --input INPUT --load_weights_folder LOAD_WEIGHTS_FOLDER [options]" in flat


def test_booleans_take_a_flag_or_a_value_everywhere(tmp_path):
    parser = build_parser(TRAIN_GROUPS)
    # a type=_bool option and a former store_true flag behave alike
    for name in ("train_dpt", "amp", "skip_nonfinite", "sync_bn"):
        assert getattr(parser.parse_args([f"--{name}"]), name) is True
        assert getattr(parser.parse_args([f"--{name}", "false"]), name) is False
        assert getattr(parser.parse_args([f"--{name}", "true"]), name) is True
        assert getattr(parser.parse_args([f"--{name}", "no"]), name) is False
    defaults = parser.parse_args([])
    assert (defaults.train_dpt, defaults.amp, defaults.sync_bn) == (False, False, True)
    with pytest.raises(SystemExit):
        parser.parse_args(["--amp", "maybe"])
    # configs keep working with either kind
    cfg = tmp_path / "c.yaml"
    cfg.write_text("amp: true\ntrain_dpt: true\nskip_nonfinite: false\n")
    values = load_config_file(str(cfg), parser)
    assert (values["amp"], values["train_dpt"], values["skip_nonfinite"]) == (True, True, False)
    opts = parse_options(["--config", str(cfg), "--amp", "false"])
    assert (opts.amp, opts.train_dpt) == (False, True)
    # the help shows one style for all of them
    help_text = parser.format_help()
    for name in ("train_dpt", "amp", "skip_nonfinite"):
        assert f"--{name} [{BOOL_METAVAR}]" in help_text


def test_a_new_boolean_of_a_script_group_is_converted_too():
    def extra(p):
        g = p.add_argument_group("x")
        g.add_argument("--flag", action="store_true", help="a flag")
        from endoufm.options import parse_bool as _bool
        g.add_argument("--switch", type=_bool, default=True, help="a switch")

    parser = build_parser(("general",), extra=extra)
    assert parser.parse_args(["--flag", "--switch", "off"]).flag is True
    assert parser.parse_args(["--flag", "false"]).flag is False
    assert parser.parse_args(["--switch"]).switch is True
    assert parser.parse_args([]).switch is True
