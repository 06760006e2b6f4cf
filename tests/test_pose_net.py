"""PoseNet (ResNet-18 pair encoder + pose decoder) and the shading adjustment net Φ_L."""

import json
import os

import pytest
import torch

from endoufm.networks.adjust import ShadingAdjustNet
from endoufm.networks.build import build_adjust_net, build_pose_net
from endoufm.networks.pose import POSE_PRESETS, PoseNet
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.networks.pretrained.resnet import load_resnet_pose_encoder

KEYS = os.path.join(os.path.dirname(__file__), "data", "checkpoint_keys", "torchvision_resnet18.json")


def _torchvision_resnet18():
    models = pytest.importorskip("torchvision.models")
    tv = models.resnet18(weights=None)
    with torch.no_grad():  # non-trivial BN statistics
        for m in tv.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    return tv.eval()


def _tv_trunk(tv, x):
    x = tv.maxpool(tv.relu(tv.bn1(tv.conv1(x))))
    return tv.layer4(tv.layer3(tv.layer2(tv.layer1(x))))


def test_encoder_on_a_duplicated_frame_equals_torchvision_trunk():
    tv = _torchvision_resnet18()
    pose = PoseNet("resnet18").eval()
    ignored = load_resnet_pose_encoder(pose, tv.state_dict(), source="torchvision resnet18")
    assert sorted(ignored) == ["fc.bias", "fc.weight"]
    torch.testing.assert_close(pose.encoder.conv1.weight[:, :3] * 2, tv.conv1.weight)
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        ours = pose.encoder(torch.cat([x, x], dim=1))
        ref = _tv_trunk(tv, x)
    assert ours.shape == (2, 512, 2, 3)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)


def test_key_layout_equals_torchvision_file():
    with open(KEYS) as f:
        keys = json.load(f)
    pose = PoseNet("resnet18")
    ours = {k: list(v.shape) for k, v in pose.encoder.state_dict().items()}
    ours["conv1.weight"][1] = 3  # the file's RGB conv1, expanded to 6 channels by the loader
    official = {k: v for k, v in keys.items() if not k.startswith("fc.")}
    assert ours == official


def test_state_dict_in_file_layout_loads_and_a_wrong_one_names_keys(tmp_path):
    with open(KEYS) as f:
        keys = json.load(f)
    state = {k: torch.randn(v) if v else torch.tensor(0) for k, v in keys.items()}
    # torchvision's older releases have no num_batches_tracked
    old = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "resnet18-test.pth"
    torch.save(old, path)
    pose = PoseNet("resnet18")
    load_resnet_pose_encoder(pose, str(path))
    torch.testing.assert_close(pose.encoder.conv1.weight, torch.cat([state["conv1.weight"]] * 2, 1) / 2)
    assert torch.equal(pose.encoder.layer4[1].bn2.running_var, state["layer4.1.bn2.running_var"])
    bad = dict(state)
    del bad["layer3.0.downsample.1.weight"]
    bad["layer5.0.conv1.weight"] = torch.zeros(1)
    bad["layer1.0.conv2.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save(bad, path)
    with pytest.raises(CheckpointKeyError) as err:
        load_resnet_pose_encoder(PoseNet("resnet18"), str(path))
    for needle in ("resnet18-test.pth", "layer3.0.downsample.1.weight", "layer5.0.conv1.weight",
                   "layer1.0.conv2.weight"):
        assert needle in str(err.value), needle
    assert "fc." not in str(err.value)


def test_build_pose_net_loads_pose_ckpt(tiny_opts, tmp_path):
    tv = _torchvision_resnet18()
    path = tmp_path / "resnet18-rand.pth"
    torch.save(tv.state_dict(), path)
    tiny_opts.pose_encoder, tiny_opts.pose_ckpt = "resnet18", str(path)
    pose = build_pose_net(tiny_opts)
    torch.testing.assert_close(pose.encoder.layer2[0].conv1.weight, tv.layer2[0].conv1.weight)
    assert all(p.requires_grad for p in pose.parameters())
    tiny_opts.pose_encoder = "tiny"
    with pytest.raises(CheckpointKeyError, match="shape mismatches"):
        build_pose_net(tiny_opts)


def test_pose_outputs_shapes_scale_and_frame_zero(tiny_opts):
    pose = build_pose_net(tiny_opts)
    assert pose.encoder.num_ch_enc == [16, 16, 32, 64, 128]
    assert pose.decoder.squeeze.out_channels == POSE_PRESETS["tiny"].decoder_width == 64
    assert pose.decoder.pose_2.out_channels == 12
    raw = []
    pose.decoder.pose_2.register_forward_hook(lambda m, i, o: raw.append(o))
    a, b = torch.rand(3, 3, 128, 160), torch.rand(3, 3, 128, 160)
    axisangle, translation = pose(a, b)
    assert axisangle.shape == (3, 3) and translation.shape == (3, 3)
    expected = 0.001 * raw[0].mean(3).mean(2)[:, :6]  # the first 6 of 12 outputs = frame 0
    torch.testing.assert_close(axisangle, expected[:, :3])
    torch.testing.assert_close(translation, expected[:, 3:])
    swapped = pose(b, a)
    assert not torch.allclose(swapped[1], translation)
    translation.sum().backward()
    assert pose.encoder.conv1.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="two B×3×H×W frames"):
        pose(a, b[:, :, :64])


def test_pose_output_scale_multiplies_both_outputs(tiny_opts):
    # --pose_output_scale: the decoder's factor (0.001 IID-/AF-SfMLearner, monodepth2 0.01); same weights
    torch.manual_seed(0)
    a, b = torch.rand(2, 3, 128, 160), torch.rand(2, 3, 128, 160)
    base = build_pose_net(tiny_opts).eval()
    tiny_opts.pose_output_scale = 0.01
    scaled = build_pose_net(tiny_opts).eval()
    scaled.load_state_dict(base.state_dict())
    with torch.no_grad():
        (r0, t0), (r1, t1) = base(a, b), scaled(a, b)
    torch.testing.assert_close(r1, 10 * r0)
    torch.testing.assert_close(t1, 10 * t0)
    assert t0.abs().max() > 0


def test_resnet18_parameter_count():
    pose = PoseNet("resnet18")
    # torchvision trunk 11,176,512 + 3×64×7×7 extra conv1 inputs + decoder 1,314,572 (ref also keeps fc: +513,000)
    assert sum(p.numel() for p in pose.parameters()) == 12_500_492


def test_shading_adjust_net(tiny_opts):
    net = build_adjust_net(tiny_opts)
    assert isinstance(net, ShadingAdjustNet)
    assert sum(p.numel() for p in net.parameters()) == 19_425
    assert {id(p) for p in net.trainable_parameters()} == {id(p) for p in net.parameters()}
    x = torch.rand(2, 3, 32, 40) * 4 - 2
    out = net(x)
    assert out.shape == (2, 1, 32, 40) and (out.abs() < 1).all()
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError, match="B×3×H×W"):
        net(torch.rand(2, 1, 32, 40))
