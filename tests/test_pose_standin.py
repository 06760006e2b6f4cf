"""The pose stand-in (docs/standin.md, "The pose stand-in"): the shipped file and its manifest, the strict
``--pose_ckpt`` loader for both layouts, ``--train_pose false``, and the script that makes the file."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from data_fixtures import sha256_file

from endoufm.checkpoints import network_state
from endoufm.networks.build import build_networks
from endoufm.networks.pose import PoseNet
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.networks.pretrained.resnet import load_pose_checkpoint
from endoufm.options import parse_options

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRETRAINED = os.path.join(ROOT, "pretrained")
POSE_FILE = os.path.join(PRETRAINED, "standin_pose_tiny.pth")
CONFIG = os.path.join(ROOT, "configs", "tiny_standin.yaml")



def test_the_shipped_pose_stand_in_matches_its_manifest_and_loads_strictly_as_a_whole_pose_net():
    with open(os.path.join(PRETRAINED, "standin_pose.json")) as f:
        manifest = json.load(f)
    assert manifest["file"]["file"] == os.path.basename(POSE_FILE)
    assert sha256_file(POSE_FILE) == manifest["file"]["sha256"]
    net = PoseNet("tiny", output_scale=manifest["settings"]["pose_output_scale"])
    assert load_pose_checkpoint(net, POSE_FILE) == "whole" and net.whole_pretrained
    state = torch.load(POSE_FILE, map_location="cpu", weights_only=True)
    for key, value in net.state_dict().items():
        assert torch.equal(value, state[key]), key
    # what it learned on held-out source pairs, as its log says: it reads the motion (cosine) and halves the
    # pixel motion error of predicting none
    last = manifest["log"][-1]
    assert last["step"] == manifest["settings"]["steps"]
    assert last["direction_cosine"] > 0.8 and last["flow_error_px"] < 0.5 * last["no_motion_flow_px"]


def test_the_scripts_defaults_rebuild_the_shipped_pose_settings():
    from scripts import pretrain_pose_standin

    with open(os.path.join(PRETRAINED, "standin_pose.json")) as f:
        shipped = json.load(f)["settings"]
    args = vars(pretrain_pose_standin.parse_args(["--out", "x"]))
    assert set(shipped) == set(args) - {"out", "overwrite"}
    for key, value in shipped.items():
        assert args[key] == value, key


def test_pose_ckpt_loads_a_torchvision_resnet_into_the_encoder_and_refuses_other_keys(tmp_path):
    net = PoseNet("tiny")
    resnet = {k: v.clone() for k, v in net.encoder.state_dict().items()}
    resnet["conv1.weight"] = torch.randn(16, 3, 7, 7)  # an RGB conv1: duplicated along the frames and halved
    resnet["fc.weight"] = torch.zeros(10, 128)  # ignored by name
    assert load_pose_checkpoint(net, resnet) == "resnet" and not net.whole_pretrained
    torch.testing.assert_close(net.encoder.conv1.weight, torch.cat([resnet["conv1.weight"]] * 2, 1) / 2)
    whole = PoseNet("tiny").state_dict()
    del whole[next(k for k in whole if k.startswith("decoder."))]
    with pytest.raises(CheckpointKeyError, match="missing keys"):
        load_pose_checkpoint(PoseNet("tiny"), whole)
    extra = dict(PoseNet("tiny").state_dict(), **{"decoder.extra": torch.zeros(1)})
    with pytest.raises(CheckpointKeyError, match="unexpected keys .*decoder.extra"):
        load_pose_checkpoint(PoseNet("tiny"), extra)
    wrong = PoseNet("resnet18").state_dict()
    with pytest.raises(CheckpointKeyError, match="shape mismatches"):
        load_pose_checkpoint(PoseNet("tiny"), wrong)


def test_a_frozen_pose_net_trains_nothing_and_stays_in_evaluation_mode(tmp_path):
    net = PoseNet("tiny", frozen=True)
    assert net.trainable_parameters() == []
    net.train()
    assert not net.training and all(not m.training for m in net.modules())
    a, b = torch.rand(4, 3, 64, 80), torch.rand(4, 3, 64, 80)
    running = net.encoder.bn1.running_mean.clone()
    rot, trans = net(a, b)
    assert torch.equal(net.encoder.bn1.running_mean, running)  # BatchNorm statistics untouched
    # evaluation-mode BatchNorm: each pair's pose depends on that pair alone, not on the batch it came in
    rot_one, trans_one = net(a[:1], b[:1])
    torch.testing.assert_close(trans[:1], trans_one, rtol=1e-5, atol=1e-7)
    trained = PoseNet("tiny")
    trained.train()
    assert trained.training and len(trained.trainable_parameters()) == len(list(trained.parameters()))


def test_the_stand_in_config_loads_the_pose_stand_in_frozen_translation_only_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    opts = parse_options(["--config", CONFIG])
    assert os.path.samefile(opts.pose_ckpt, POSE_FILE) and opts.train_pose is False
    pose = build_networks(opts, ("pose",))["pose"]
    assert pose.whole_pretrained and pose.trainable_parameters() == []
    assert not any(p.requires_grad for p in pose.parameters())
    state = torch.load(POSE_FILE, map_location="cpu", weights_only=True)
    assert all(torch.equal(v, state[k]) for k, v in pose.state_dict().items())
    # the motion is the stand-in's translation alone (--pose_rotation none): a zero axis-angle, a translation
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        rotation, translation = pose(torch.rand(2, 3, 64, 80, generator=g), torch.rand(2, 3, 64, 80, generator=g))
    assert opts.pose_rotation == "none" and torch.equal(rotation, torch.zeros_like(rotation))
    assert translation.abs().max() > 0
    # a trainable-only checkpoint of the frozen stand-in keeps its BatchNorm statistics, not its parameters
    saved = network_state(pose, True, opts.pose_ckpt)
    assert set(saved["base_weights"]) == {n for n, _ in pose.named_parameters()}
    assert any(k.endswith("running_mean") for k in saved["own"])
    # trained (--train_pose true): the paper's, every parameter, the stand-in as its start
    opts = parse_options(["--config", CONFIG, "--train_pose", "true"])
    pose = build_networks(opts, ("pose",))["pose"]
    assert len(pose.trainable_parameters()) == len(list(pose.parameters()))
    assert network_state(pose, True, opts.pose_ckpt)["base_weights"] == []


def test_the_pose_script_writes_a_file_the_loader_accepts_and_refuses_to_replace_it(tmp_path):
    out = str(tmp_path / "pose")
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "pretrain_pose_standin.py"), "--out", out, "--pairs", "12",
           "--steps", "3", "--eval_every", "3", "--batch_size", "2", "--num_threads", "1"]
    subprocess.run(cmd, check=True, cwd=str(tmp_path), capture_output=True, text=True)
    with open(os.path.join(out, "standin_pose.json")) as f:
        manifest = json.load(f)
    path = os.path.join(out, manifest["file"]["file"])
    assert sha256_file(path) == manifest["file"]["sha256"]
    assert load_pose_checkpoint(PoseNet("tiny", output_scale=0.01), path) == "whole"
    assert [r["step"] for r in manifest["log"]] == [3] and np.isfinite(manifest["log"][0]["flow_error_px"])
    again = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True)
    assert again.returncode != 0 and "--overwrite" in again.stderr and again.stderr.count("\n") == 1


@pytest.mark.parametrize("bad, expected", [
    (["--pairs", "0"], "option --pairs: expected a positive number"),
    (["--val_fraction", "0.01", "--pairs", "20"], "option --val_fraction"),
    (["--pose_encoder", "huge"], "option --pose_encoder: 'huge' is not one of"),
])
def test_the_pose_script_refuses_bad_options_in_one_line(tmp_path, bad, expected):
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "pretrain_pose_standin.py"), "--out", str(tmp_path), *bad]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode != 0 and expected in result.stderr and result.stderr.count("\n") == 1
