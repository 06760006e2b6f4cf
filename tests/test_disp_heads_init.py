"""--disp_heads_init depth_anything: every disparity head starts as the checkpoint's relative head."""

import os

import pytest
import torch
import torch.nn.functional as F

from endoufm.networks.build import build_depth_net
from endoufm.networks.depth_anything import DepthAnythingRelative
from endoufm.networks.depth_net import DepthNet
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.networks.pretrained.depth_anything import load_depth_anything_state
from endoufm.options import OptionsError, check_options, parse_options
from tests.test_depth_net import ROOT, key_map, opts_from, random_state

# Depth Anything's relative head (official key names) → the disparity head's three convolutions, written out here
# rather than read from the code under test
OFFICIAL_TO_HEAD = {"depth_head.scratch.output_conv1": "conv1", "depth_head.scratch.output_conv2.0": "conv2",
                    "depth_head.scratch.output_conv2.2": "conv3"}


@pytest.fixture(scope="module")
def v1_vits_state():
    torch.manual_seed(0)
    return random_state(key_map("depth_anything_v1_vits14.json"))


def test_every_head_starts_as_the_relative_head(v1_vits_state):
    net = DepthNet("vits", res_dsc_blocks=[])
    ignored = load_depth_anything_state(net, dict(v1_vits_state), "v1", disp_heads_init="depth_anything")
    assert ignored == []
    for head in net.disp_heads:
        for official, conv in OFFICIAL_TO_HEAD.items():
            for t in ("weight", "bias"):
                assert torch.equal(getattr(getattr(head, conv), t), v1_vits_state[f"{official}.{t}"]), (conv, t)


def test_the_default_keeps_the_new_heads(v1_vits_state):
    net = DepthNet("vits", res_dsc_blocks=[])
    before = [h.conv3.weight.clone() for h in net.disp_heads]
    ignored = load_depth_anything_state(net, dict(v1_vits_state), "v1")
    assert len(ignored) == 6
    assert all(torch.equal(h.conv3.weight, b) for h, b in zip(net.disp_heads, before))


def test_a_copied_head_is_the_relative_head_with_a_sigmoid_for_its_relu(v1_vits_state):
    """Same convolutions, the head's ×2 upsampling (align_corners=True) where Depth Anything resizes to the input."""
    net = DepthNet("vits", res_dsc_blocks=[])
    load_depth_anything_state(net, dict(v1_vits_state), "v1", disp_heads_init="depth_anything")
    official = DepthAnythingRelative("vits")
    official.load_state_dict(v1_vits_state)
    s = official.depth_head.scratch
    x = torch.randn(2, 64, 5, 6)
    with torch.no_grad():
        y = s.output_conv1(x)
        y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=True)
        y = s.output_conv2[2](F.relu(s.output_conv2[0](y)))
        expected = torch.sigmoid(y)
        for head in net.disp_heads:
            assert torch.allclose(head(x), expected, atol=1e-6)


@pytest.mark.parametrize("change,key", [("missing", "depth_head.scratch.output_conv2.2.bias"),
                                        ("missing", "depth_head.scratch.output_conv1.weight"),
                                        ("extra", "depth_head.scratch.output_conv2.4.weight")])
def test_a_head_that_does_not_fit_is_named(v1_vits_state, change, key):
    state = dict(v1_vits_state)
    if change == "missing":
        del state[key]
    else:
        state[key] = torch.zeros(1, 1, 1, 1)
    net = DepthNet("vits", res_dsc_blocks=[])
    with pytest.raises(CheckpointKeyError, match=key.replace(".", r"\.")) as info:
        load_depth_anything_state(net, state, "bad.pth", disp_heads_init="depth_anything")
    assert "bad.pth" in str(info.value)
    # the default does not read the head, so the same file loads
    load_depth_anything_state(DepthNet("vits", res_dsc_blocks=[]), state, "bad.pth")


def test_the_builder_copies_the_head_and_the_heads_train(tmp_path, v1_vits_state):
    path = tmp_path / "depth_anything_vits14.pth"
    torch.save(v1_vits_state, path)
    net = build_depth_net(opts_from(None, depth_encoder="vits", depth_anything_ckpt=str(path), res_dsc_blocks=[11],
                                    disp_heads_init="depth_anything"))
    assert torch.equal(net.disp_heads[3].conv2.weight, v1_vits_state["depth_head.scratch.output_conv2.0.weight"])
    assert all(p.requires_grad for p in net.disp_heads.parameters())
    assert not any(p.requires_grad for p in net.depth_head.parameters())


def test_without_a_checkpoint_it_is_an_option_error():
    with pytest.raises(OptionsError, match=r"--disp_heads_init depth_anything.*--depth_anything_ckpt"):
        parse_options(["--data_path", "/nonexistent", "--disp_heads_init", "depth_anything"])
    with pytest.raises(OptionsError, match="--depth_net depth_anything"):
        check_options(opts_from(None, depth_net="resnet18", disp_heads_init="depth_anything",
                                depth_anything_ckpt="x.pth"))
    with pytest.raises(OptionsError, match="--depth_anything_ckpt"):
        build_depth_net(opts_from(None, depth_encoder="tiny", res_dsc_blocks=[1], disp_heads_init="depth_anything"))


def test_a_weights_folder_of_such_a_run_loads_without_the_stand_in(tmp_path):
    """A full weights folder holds the heads: it loads where the Depth Anything file it was started from is gone."""
    import shutil

    from endoufm.checkpoints import build_seeded, load_networks, save_networks

    ckpt = tmp_path / "standin.pth"
    shutil.copy(os.path.join(ROOT, "pretrained", "standin_depth_anything_vit_standin.pth"), ckpt)
    opts = opts_from("tiny_standin.yaml", depth_anything_ckpt=str(ckpt), disp_heads_init="depth_anything")
    nets = build_seeded(opts, ("depth",))
    save_networks(str(tmp_path / "weights_0"), nets, opts)
    ckpt.unlink()
    _, loaded = load_networks(str(tmp_path / "weights_0"))
    saved = nets["depth"].state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in loaded["depth"].state_dict().items())
