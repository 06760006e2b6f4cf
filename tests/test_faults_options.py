"""Fault injection (issue #13), options and the command line: a bad option is refused at parse time, naming it,
in one ``error:`` line."""

import os
import subprocess
import sys

import pytest
import torch

from endoufm.cli import run_cli
from endoufm.options import OptionsError, parse_options

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------- 11-12. options, CLI


BAD_OPTIONS = [
    (["--batch_size", "0"], r"^--batch_size: expected a value >= 1, got 0$"),
    (["--batch_size", "-2"], r"^--batch_size: expected a value >= 1, got -2$"),
    (["--save_every_steps", "-1"], r"^--save_every_steps: expected a value >= 0, got -1$"),
    (["--snapshot_every_steps", "-2"], r"^--snapshot_every_steps: expected a value >= 0, got -2$"),
    (["--keep_last_n", "-3"], r"^--keep_last_n: expected a value >= 0, got -3$"),
    (["--frame_ids", "0"], r"^--frame_ids: training needs at least one source frame"),
    (["--frame_ids", "-1", "0"], r"^--frame_ids: expected the target frame 0 first"),
    (["--scales", "0", "4"], r"^--scales: expected distinct values among 0\.\.3 .*got \[0, 4\]"),
    (["--height", "0"], r"^--height: expected a positive multiple of 16"),
    (["--width", "100"], r"^--width: expected a positive multiple of 16 .*got 100"),
    (["--learning_rate", "0"], r"^--learning_rate: expected a value > 0"),
    (["--resume", "--overwrite"], r"^--overwrite: cannot be combined with --resume"),
    (["--device", "gpu"], r"^--device: expected 'auto', 'cpu', 'cuda' or 'cuda:N'"),
]


@pytest.mark.parametrize("argv,message", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_options_are_refused_at_parse_time_naming_the_option(argv, message):
    with pytest.raises(OptionsError, match=message):
        parse_options(argv)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a CUDA GPU")
def test_device_cuda_without_a_gpu_is_refused():
    with pytest.raises(OptionsError, match=r"^--device cuda: no CUDA GPU is available"):
        parse_options(["--device", "cuda"])


def test_a_fractional_yaml_integer_is_refused(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("batch_size: 4.5\n")
    with pytest.raises(OptionsError, match=r"c\.yaml: option 'batch_size': expected an integer, got 4\.5"):
        parse_options(["--config", str(config)])
    config.write_text("batch_size: 4.0\n")
    assert parse_options(["--config", str(config)]).batch_size == 4


def test_user_errors_are_one_error_line_and_debug_shows_the_traceback(monkeypatch, capsys):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("ENDOUFM_DEBUG", None)
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--batch_size", "0"], cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == ["error: --batch_size: expected a value >= 1, got 0"]

    import evaluate_depth

    # "0" through monkeypatch, not delenv: teardown then removes the variable that run_cli(--debug) sets below
    monkeypatch.setenv("ENDOUFM_DEBUG", "0")
    with pytest.raises(SystemExit) as exit_info:
        run_cli(evaluate_depth.main, ["--ext_disp_to_eval", "d.npy", "--visualize_every", "0"])
    assert exit_info.value.code == 1
    assert capsys.readouterr().err == "error: --visualize_every: expected a value >= 1, got 0\n"
    with pytest.raises(OptionsError):  # --debug: the exception itself, with its traceback
        run_cli(evaluate_depth.main, ["--batch_size", "0", "--debug"])
    monkeypatch.setenv("ENDOUFM_DEBUG", "1")
    with pytest.raises(OptionsError):
        run_cli(evaluate_depth.main, ["--batch_size", "0"])



def test_paper_configs_save_trainable_only_checkpoints():
    for name in ("endoufm_scared.yaml", "endoufm_hamlyn.yaml"):
        opts = parse_options(["--config", os.path.join(ROOT, "configs", name)])
        assert opts.save_trainable_only is True and opts.keep_last_n == 0 and opts.save_every_steps == 0
    assert parse_options([]).save_trainable_only is False  # without the pretrained files nothing could be left out


def test_commands_that_draw_nothing_at_random_refuse_seed(capsys):
    import evaluate_pose
    from endoufm.options import add_predict_options

    for main in (evaluate_pose.main, lambda argv: parse_options(argv, groups=("general",), extra=add_predict_options)):
        with pytest.raises(SystemExit) as exit_info:
            main(["--seed", "3", "--input", "x", "--load_weights_folder", "w"])
        assert exit_info.value.code == 2 and "unrecognized arguments: --seed 3" in capsys.readouterr().err
    assert parse_options(["--seed", "3"]).seed == 3  # training still has it
