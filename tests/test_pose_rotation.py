"""--pose_rotation none: the motion is the pose net's translation alone (docs/training.md, "The pose stand-in's
rotation on the lit scene")."""

import json

import pytest
import torch

from endoufm.checkpoints import load_networks, save_networks
from endoufm.networks.build import build_pose_net
from endoufm.networks.pose import PoseNet
from endoufm.options import OptionsError, load_options, options_from_dict, parse_options
from endoufm.training.step import predict_poses


def _pair(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)


def _twin_nets():
    """Two pose nets with the same weights, one predicting its rotation and one without (evaluation mode)."""
    torch.manual_seed(0)
    predicted = PoseNet("tiny", output_scale=0.01)
    without = PoseNet("tiny", output_scale=0.01, rotation="none")
    without.load_state_dict(predicted.state_dict())
    return predicted.eval(), without.eval()


def test_no_rotation_keeps_the_translation_and_zeroes_the_axis_angle():
    predicted, without = _twin_nets()
    a, b = _pair()
    with torch.no_grad():
        rot_p, trans_p = predicted(a, b)
        rot_n, trans_n = without(a, b)
    assert rot_p.abs().max() > 0  # else the test could not tell the two apart
    assert torch.equal(rot_n, torch.zeros_like(rot_p))
    assert torch.equal(trans_n, trans_p)


def test_the_steps_motion_is_a_pure_translation_of_the_predicted_vector():
    """T_{0→f} for f > 0 is [I | t]; for f < 0 the pair is reversed and inverted: [I | −t] (written out here)."""
    predicted, without = _twin_nets()
    frames = {f: torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(f + 5)) for f in (0, -1, 1)}
    inputs = {("color_aug", f, 0): x for f, x in frames.items()}
    with torch.no_grad():
        poses = predict_poses(without, inputs, [0, -1, 1])
        _, t_next = predicted(frames[0], frames[1])
        _, t_prev = predicted(frames[-1], frames[0])
    eye = torch.eye(3).expand(2, 3, 3)
    for f, t in ((1, t_next), (-1, -t_prev)):
        assert torch.allclose(poses[f][:, :3, :3], eye, atol=1e-6), f
        assert torch.allclose(poses[f][:, :3, 3], t, atol=1e-7), f
        assert torch.equal(poses[f][:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(2, 4)), f


def test_no_gradient_reaches_the_rotation_outputs():
    _, without = _twin_nets()
    without.train()
    a, b = _pair(1)
    rot, trans = without(a, b)
    (rot.sum() + trans.pow(2).sum()).backward()
    grad = without.decoder.pose_2.weight.grad  # 12 outputs: frame 0's axis-angle (0-2), translation (3-5), …
    assert grad[0:3].abs().max() == 0
    assert grad[3:6].abs().max() > 0


def test_the_option_builds_the_pose_net_and_rejects_other_values(tmp_path):
    assert parse_options([]).pose_rotation == "predicted"  # the paper
    opts = parse_options(["--pose_encoder", "tiny", "--pose_rotation", "none"])
    assert build_pose_net(opts).rotation == "none"
    with pytest.raises(SystemExit):
        parse_options(["--pose_rotation", "identity"])
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("pose_rotation: identity\n")
    with pytest.raises(OptionsError, match="identity"):
        parse_options(["--config", str(cfg)])
    with pytest.raises(ValueError, match="identity"):
        PoseNet("tiny", rotation="identity")


def test_a_weights_folder_rebuilds_the_pose_net_it_was_trained_with(tmp_path):
    """evaluate_pose.py reads a run through load_networks: a translation-only run stays translation-only."""
    opts = options_from_dict({"pose_encoder": "tiny", "pose_rotation": "none", "pose_output_scale": 0.01})
    torch.manual_seed(0)
    folder = save_networks(str(tmp_path / "weights_0"), {"pose": build_pose_net(opts)}, opts)
    _, nets = load_networks(folder, ("pose",))
    assert nets["pose"].rotation == "none"
    with torch.no_grad():
        rot, _ = nets["pose"].eval()(*_pair())
    assert torch.equal(rot, torch.zeros_like(rot))


def test_a_run_stored_before_the_option_predicted_its_rotation(tmp_path):
    data = {k: v for k, v in vars(options_from_dict({})).items() if k != "pose_rotation"}
    (tmp_path / "opts.json").write_text(json.dumps(data))
    assert load_options(str(tmp_path)).pose_rotation == "predicted"
