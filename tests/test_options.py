import json
import os

import pytest

from endoufm.options import (
    GROUPS,
    OptionsError,
    build_parser,
    list_options,
    load_config_file,
    load_options,
    options_from_dict,
    parse_options,
    save_options,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_config_then_command_line_override(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("batch_size: 3\nres_dsc_blocks: [1, 2]\nlambda_mes: 0.01\n")
    opts = parse_options(["--config", str(cfg), "--batch_size", "5"])
    assert opts.batch_size == 5  # the command line wins
    assert opts.res_dsc_blocks == [1, 2]
    assert opts.lambda_mes == pytest.approx(0.01)
    assert opts.learning_rate == pytest.approx(1e-4)  # untouched default


def test_unknown_key_names_file_and_key(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("batch_sise: 3\n")
    with pytest.raises(OptionsError, match=r"bad\.yaml.*batch_sise"):
        parse_options(["--config", str(cfg)])


def test_bad_value_and_choice_are_errors(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("batch_size: many\n")
    with pytest.raises(OptionsError, match="batch_size"):
        parse_options(["--config", str(cfg)])
    cfg.write_text("depth_adapter: lorax\n")
    with pytest.raises(OptionsError, match="lorax"):
        parse_options(["--config", str(cfg)])
    cfg.write_text("sam_input_size: [512]\n")
    with pytest.raises(OptionsError, match="sam_input_size.*2 values"):
        parse_options(["--config", str(cfg)])


def test_every_shipped_config_parses():
    parser = build_parser(GROUPS.keys())
    configs = []
    for dirpath, _, files in os.walk(os.path.join(ROOT, "configs")):
        configs += [os.path.join(dirpath, f) for f in files if f.endswith(".yaml")]
    assert len(configs) >= 3
    for path in configs:
        values = load_config_file(path, parser)
        assert values.pop("__other__") == {}


def test_paper_configs_hold_the_paper_settings():
    scared = parse_options(["--config", os.path.join(ROOT, "configs", "endoufm_scared.yaml")])
    assert (scared.height, scared.width, scared.learning_rate, scared.lambda_mes) == (256, 320, 1e-4, 0.003)
    assert scared.res_dsc_blocks == [2, 5, 8, 11] and scared.adapter_rank == 4
    hamlyn = parse_options(["--config", os.path.join(ROOT, "configs", "endoufm_hamlyn.yaml")])
    assert (hamlyn.height, hamlyn.width, hamlyn.learning_rate, hamlyn.lambda_mes) == (256, 288, 5e-5, 0.006)


def test_saved_options_round_trip(tmp_path):
    opts = options_from_dict({"batch_size": 2, "frame_ids": [0, -1, 1]})
    path = save_options(opts, str(tmp_path))
    assert json.load(open(path))["batch_size"] == 2
    back = load_options(str(tmp_path))
    assert vars(back) == vars(opts)


def test_stored_options_of_another_version_are_an_error(tmp_path):
    opts = options_from_dict({})
    data = dict(vars(opts), some_future_option=1)
    (tmp_path / "opts.json").write_text(json.dumps(data))
    with pytest.raises(OptionsError, match="some_future_option"):
        load_options(str(tmp_path))


def test_stored_options_with_the_retired_scheduler_step_size_still_load(tmp_path):
    # runs of older versions stored scheduler_step_size (replaced by lr_milestones): their weights still load
    data = dict(vars(options_from_dict({})), scheduler_step_size=10)
    (tmp_path / "opts.json").write_text(json.dumps(data))
    back = load_options(str(tmp_path))
    assert back.lr_milestones == [10] and not hasattr(back, "scheduler_step_size")


def test_pose_output_scale_defaults_to_the_authors_and_is_checked(tmp_path):
    assert parse_options([]).pose_output_scale == 0.001  # IID-/AF-SfMLearner's ×0.001
    assert parse_options(["--pose_output_scale", "0.01"]).pose_output_scale == 0.01
    with pytest.raises(OptionsError, match="--pose_output_scale"):
        parse_options(["--pose_output_scale", "0"])
    # a run stored before the option existed was built with ×0.001
    data = {k: v for k, v in vars(options_from_dict({})).items() if k != "pose_output_scale"}
    (tmp_path / "opts.json").write_text(json.dumps(data))
    assert load_options(str(tmp_path)).pose_output_scale == 0.001


def test_paper_configs_decay_the_learning_rate_once_after_epoch_10():
    for name in ("endoufm_scared.yaml", "endoufm_hamlyn.yaml"):
        opts = parse_options(["--config", os.path.join(ROOT, "configs", name)])
        assert opts.lr_milestones == [10] and opts.scheduler_gamma == 0.1 and opts.num_epochs == 30, name


def test_each_option_is_defined_once_with_help():
    parser = build_parser(GROUPS.keys())
    for action in parser._actions:
        if action.dest != "help":
            assert action.help, f"--{action.dest} has no help text"
    names = list_options()
    assert len(names) == len(set(names))


def test_several_configs_apply_in_order(tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text("batch_size: 3\nadapter_rank: 4\n")
    overlay = tmp_path / "overlay.yaml"
    overlay.write_text("adapter_rank: 8\n")
    opts = parse_options(["--config", str(base), "--config", str(overlay)])
    assert (opts.batch_size, opts.adapter_rank) == (3, 8)
    assert opts.config == [str(base), str(overlay)]


@pytest.mark.parametrize("off", ["none", "None", ""])
def test_a_checkpoint_a_config_names_is_taken_back_with_none(tmp_path, off):
    """``--pose_ckpt none`` (the help's 'none = random weights') over a config naming a file: no file is loaded,
    and the name 'none' is not looked up as a path."""
    ckpt = tmp_path / "pose.pth"
    ckpt.write_bytes(b"")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"pose_ckpt: {ckpt}\nmedsam_ckpt: {ckpt}\ndepth_anything_ckpt: none\n")
    opts = parse_options(["--config", str(cfg), "--pose_ckpt", off])
    assert opts.pose_ckpt is None
    assert opts.medsam_ckpt == str(ckpt)  # untouched
    assert opts.depth_anything_ckpt is None  # 'none' in a config file too
    for name in ("depth_anything_ckpt", "depth_resnet_ckpt", "medsam_ckpt", "pose_ckpt"):
        assert getattr(parse_options([f"--{name}", off]), name) is None


def test_none_in_a_config_is_not_looked_up_as_a_path(tmp_path):
    """A config's ``pose_ckpt: none`` means no file even where a file named ``none`` lies beside the config."""
    (tmp_path / "none").write_bytes(b"")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("pose_ckpt: none\n")
    assert parse_options(["--config", str(cfg)]).pose_ckpt is None
