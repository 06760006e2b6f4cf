"""Trainable-only checkpoints are self-contained (issue #12 item 6): every tensor that is not in the official
pretrained files is saved (trained ones, RVLoRA's frozen random u/v, VeRA's shared A/B, the random frozen
decomposition decoder, BatchNorm statistics), so a network loaded alone, under another --seed, gives the outputs
of the network that was saved."""

import copy
import os

import pytest
import torch

from endoufm.checkpoints import NETWORK_NAMES, build_seeded, load_network_state, load_networks, save_networks
from endoufm.networks.depth_net import DepthNet
from endoufm.networks.pretrained.depth_anything import official_view
from endoufm.networks.sam_encoder import SAMImageEncoder


def _fake_pretrained_files(folder):
    """Official-layout files for the tiny networks: Depth Anything (``pretrained.*``, ``depth_head.*``) and
    SAM (``image_encoder.*``), random values from a seed of their own."""
    torch.manual_seed(1234)
    depth = official_view(DepthNet("tiny", res_dsc_blocks=[])).state_dict()
    depth_path = os.path.join(folder, "depth_anything_tiny.pth")
    torch.save(depth, depth_path)
    sam = {f"image_encoder.{k}": v for k, v in SAMImageEncoder("tiny").state_dict().items()}
    sam_path = os.path.join(folder, "sam_tiny.pth")
    torch.save(sam, sam_path)
    return depth_path, sam_path


def _inputs():
    g = torch.Generator().manual_seed(7)
    return torch.rand(2, 3, 64, 80, generator=g), torch.rand(2, 3, 64, 80, generator=g)


def _outputs(name, net, a, b):
    net.eval()
    with torch.no_grad():
        if name == "depth":
            return [net(a)[("disp", s)] for s in range(4)]
        if name == "decomposition":
            return list(net(a))
        if name == "pose":
            return list(net(a, b))
        return [net(a)]


def _train_a_little(nets):
    """Move every trainable tensor and the BatchNorm statistics away from their initial values."""
    a, b = _inputs()
    with torch.no_grad():
        for net in nets.values():
            for p in net.trainable_parameters():
                p.add_(0.05 * torch.randn_like(p))
    nets["pose"].train()
    nets["pose"](a, b)  # BatchNorm running statistics change


@pytest.mark.parametrize("adapter", ["rvlora", "vera", "dvlora"])
@pytest.mark.parametrize("pretrained", [True, False], ids=["pretrained_files", "random_weights"])
def test_trainable_only_checkpoint_loads_each_network_alone_under_another_seed(tiny_opts, tmp_path, adapter,
                                                                             pretrained):
    opts = copy.copy(tiny_opts)
    opts.height, opts.width, opts.sam_input_size = 64, 80, [64, 80]
    opts.depth_adapter = opts.decomp_adapter = adapter
    if pretrained:
        opts.depth_anything_ckpt, opts.medsam_ckpt = _fake_pretrained_files(str(tmp_path))
    nets = build_seeded(opts, NETWORK_NAMES)
    _train_a_little(nets)
    a, b = _inputs()
    expected = {name: _outputs(name, net, a, b) for name, net in nets.items()}
    folder = str(tmp_path / "weights_0")
    save_networks(folder, nets, opts, trainable_only=True)

    other = copy.copy(opts)
    other.seed = opts.seed + 1  # fine-tuning from --load_weights_folder under another seed
    for name in NETWORK_NAMES:
        obj = torch.load(os.path.join(folder, f"{name}.pth"), weights_only=True)
        assert set(obj) == {"own", "base_weights", "base_source"}
        alone = build_seeded(other, (name,))[name]  # built alone: another RNG stream than the saved one
        load_network_state(alone, os.path.join(folder, f"{name}.pth"))
        for got, want in zip(_outputs(name, alone, a, b), expected[name]):
            torch.testing.assert_close(got, want, rtol=0, atol=0, msg=name)
        _, loaded = load_networks(folder, (name,))  # the rebuild from the folder alone, too
        for got, want in zip(_outputs(name, loaded[name], a, b), expected[name]):
            torch.testing.assert_close(got, want, rtol=0, atol=0, msg=name)

    depth = torch.load(os.path.join(folder, "depth.pth"), weights_only=True)
    decomp = torch.load(os.path.join(folder, "decomposition.pth"), weights_only=True)
    if pretrained:  # what the files provide and never trains is left out; nothing else
        assert depth["base_weights"] and all(k.startswith(("encoder.", "depth_head.")) for k in depth["base_weights"])
        assert all(k.startswith("encoder.") for k in decomp["base_weights"]) and decomp["base_weights"]
        assert any(k.startswith("decoder.") for k in decomp["own"])  # random and frozen: saved
        assert any(k.endswith("mlp.fc1.base.weight") for k in depth["base_weights"])
        assert depth["base_source"] == opts.depth_anything_ckpt
    else:  # no pretrained file: every tensor is random, every tensor is saved
        assert depth["base_weights"] == [] and decomp["base_weights"] == []
    frozen_random = {"rvlora": "vec_u", "vera": "vera_A", "dvlora": "vec_v"}[adapter]
    assert any(k.endswith(frozen_random) for k in depth["own"]) and any(k.endswith(frozen_random) for k in decomp["own"])
    pose = torch.load(os.path.join(folder, "pose.pth"), weights_only=True)
    assert pose["base_weights"] == [] and any(k.endswith("running_mean") for k in pose["own"])


def test_checkpoints_of_the_older_trainable_key_still_load(tiny_opts, tmp_path):
    opts = copy.copy(tiny_opts)
    nets = build_seeded(opts, ("adjust",))
    state = nets["adjust"].state_dict()
    path = str(tmp_path / "adjust.pth")
    torch.save({"trainable": state, "base_weights": [], "base_source": None}, path)
    fresh = build_seeded(copy.copy(opts), ("adjust",))["adjust"]
    with torch.no_grad():
        for p in fresh.parameters():
            p.zero_()
    load_network_state(fresh, path)
    for k, v in fresh.state_dict().items():
        torch.testing.assert_close(v, state[k], rtol=0, atol=0, msg=k)
