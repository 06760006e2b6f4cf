"""DepthNet (DINOv2 ViT + DPT + adapters + Res-DSC + heads), its builder, and Depth Anything checkpoint loading."""

import copy
import json
import os

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from endoufm.networks import depth_net as depth_net_module
from endoufm.networks.adapters import find_adapters, merge_adapters
from endoufm.networks.build import build_depth_net
from endoufm.networks.depth_net import ADAPTER_TARGETS, DepthNet, depth_taps
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.networks.pretrained.depth_anything import (
    IGNORED_PREFIXES,
    load_depth_anything_checkpoint,
    load_depth_anything_state,
    official_view,
)
from endoufm.networks.vit import VIT_PRESETS, Attention, DinoVisionTransformer, set_attention_impl
from endoufm.options import GROUPS, build_parser, load_config_file, options_from_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEY_DIRS = [os.path.join(ROOT, "tests", "data", "checkpoint_keys"),
            os.path.join(ROOT, "..", "shared", "data", "checkpoint_keys")]


def key_map(name):
    for d in KEY_DIRS:
        path = os.path.join(d, name)
        if os.path.isfile(path):
            with open(path) as f:
                return json.load(f)
    pytest.skip(f"key map {name} not found in tests/data/checkpoint_keys or ../shared/data/checkpoint_keys")


def random_state(keys):
    return {k: torch.randn(shape) for k, shape in keys.items()}


def pretrained_like(net):
    """LayerScale at 1 (a trained DINOv2 has O(1) gammas; the 1e-5 init would hide the blocks)."""
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith(("ls1.gamma", "ls2.gamma")):
                p.fill_(1.0)
    return net


def opts_from(config=None, **overrides):
    values = {}
    if config:
        parser = build_parser(GROUPS.keys())
        values = load_config_file(os.path.join(ROOT, "configs", config), parser)
        values.pop("__other__")
    values.update(overrides)
    return options_from_dict(values)


# ------------------------------------------------------------------------------------------ shapes


@pytest.mark.parametrize("size,internal", [((256, 320), (224, 280)), ((256, 288), (224, 252)),
                                           ((128, 160), (112, 140))])
def test_output_shapes_and_internal_grid(size, internal):
    net = DepthNet("tiny", res_dsc_blocks=[1, 3])
    net.attach_adapters("rvlora")
    seen = {}
    net.encoder.patch_embed.register_forward_hook(lambda m, i, o: seen.update(inp=tuple(i[0].shape[-2:]),
                                                                              grid=o[1]))
    H, W = size
    out = net(torch.rand(2, 3, H, W))
    assert seen["inp"] == internal and seen["grid"] == (H // 16, W // 16)
    assert set(out) == {("disp", s) for s in range(4)}
    for s in range(4):
        d = out[("disp", s)]
        assert d.shape == (2, 1, H // 2 ** s, W // 2 ** s)
        assert d.min() > 0 and d.max() < 1


def test_input_resize_is_bilinear_align_corners_true():
    net = DepthNet("tiny", res_dsc_blocks=[])
    seen = {}
    net.encoder.patch_embed.register_forward_hook(lambda m, i, o: seen.update(x=i[0]))
    x = torch.rand(1, 3, 128, 160)
    net(x)
    torch.testing.assert_close(seen["x"], F.interpolate(x, size=(112, 140), mode="bilinear", align_corners=True))


def test_bad_input_is_an_error():
    net = DepthNet("tiny", res_dsc_blocks=[])
    with pytest.raises(ValueError, match="multiples of 16"):
        net(torch.rand(1, 3, 120, 160))
    with pytest.raises(ValueError, match="B×3×H×W"):
        net(torch.rand(1, 1, 128, 160))


def test_taps():
    assert depth_taps("vitb", "v1", 12) == (8, 9, 10, 11)
    assert depth_taps("vits", "v2", 12) == (2, 5, 8, 11)
    assert depth_taps("vitb", "v2", 12) == (2, 5, 8, 11)
    assert depth_taps("vitl", "v2", 24) == (4, 11, 17, 23)
    assert depth_taps("vitl", "v1", 24) == (20, 21, 22, 23)
    assert depth_taps("tiny", "v2", 4) == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="v2"):
        depth_taps("vitg", "v2", 40)


def test_intermediate_layers_are_normed_patch_tokens_of_the_tapped_blocks():
    vit = pretrained_like(DinoVisionTransformer(VIT_PRESETS["tiny"]))
    x = torch.rand(1, 3, 112, 140)
    feats, grid = vit.get_intermediate_layers(x, (0, 2))
    tokens, _ = vit.prepare_tokens(x)
    manual = []
    for blk in vit.blocks:
        tokens = blk(tokens)
        manual.append(vit.norm(tokens)[:, 1:])
    assert grid == (8, 10)
    torch.testing.assert_close(feats[0], manual[0])
    torch.testing.assert_close(feats[1], manual[2])


def test_pos_embed_interpolation_as_dinov2():
    vit = DinoVisionTransformer(VIT_PRESETS["tiny"])
    assert vit.pos_embed.shape == (1, 1 + 37 * 37, 64)
    assert vit.interpolate_pos_encoding((37, 37)) is vit.pos_embed
    pe = vit.interpolate_pos_encoding((16, 20))
    assert pe.shape == (1, 1 + 16 * 20, 64)
    # DINOv2: rows scaled by (h + 0.1)/37, columns by (w + 0.1)/37, bicubic, no antialias
    grid = vit.pos_embed[:, 1:].reshape(1, 37, 37, 64).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, scale_factor=(16.1 / 37, 20.1 / 37), mode="bicubic", antialias=False)
    torch.testing.assert_close(pe[:, 1:], ref.permute(0, 2, 3, 1).reshape(1, 320, 64))
    torch.testing.assert_close(pe[:, :1], vit.pos_embed[:, :1])


# ------------------------------------------------------------------------------------------ attention


def test_plain_attention_matches_torch_multihead_attention():
    att = Attention(32, 4, impl="plain")
    mha = nn.MultiheadAttention(32, 4, batch_first=True)
    with torch.no_grad():
        mha.in_proj_weight.copy_(att.qkv.weight)
        mha.in_proj_bias.copy_(att.qkv.bias)
        mha.out_proj.weight.copy_(att.proj.weight)
        mha.out_proj.bias.copy_(att.proj.bias)
    x = torch.randn(2, 9, 32)
    torch.testing.assert_close(att(x), mha(x, x, x, need_weights=False)[0], atol=1e-5, rtol=1e-5)


def test_fused_and_plain_attention_give_the_same_depth():
    net = pretrained_like(DepthNet("tiny", res_dsc_blocks=[1]))
    net.attach_adapters("rvlora", targets="attn_mlp")
    x = torch.rand(1, 3, 128, 160)
    assert set_attention_impl(net, "plain") == 4
    plain = net(x)
    set_attention_impl(net, "fused")
    assert all(m.impl == "fused" for m in net.modules() if isinstance(m, Attention))
    fused = net(x)
    for k in plain:
        torch.testing.assert_close(fused[k], plain[k], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="plain"):
        set_attention_impl(net, "flash")


# ------------------------------------------------------------------------------------------ adapters, Res-DSC


def _copy_shared(dst, src):
    """Copy src's ViT/DPT/heads into dst (dst may have adapters and Res-DSC)."""
    load_depth_anything_state(dst, official_view(src).state_dict(), "test")
    dst.disp_heads.load_state_dict(src.disp_heads.state_dict())


@pytest.mark.parametrize("kind", ["lora", "vera", "dvlora", "rvlora"])
def test_adapters_and_res_dsc_leave_the_output_unchanged_at_init(kind):
    plain = pretrained_like(DepthNet("tiny", res_dsc_blocks=[]))
    adapted = DepthNet("tiny", res_dsc_blocks=[0, 2])
    adapted.attach_adapters(kind, targets="attn_mlp")
    _copy_shared(adapted, plain)
    x = torch.rand(1, 3, 128, 160)
    ref, out = plain(x), adapted(x)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-6, rtol=1e-6)
    # control: both additions are on the path
    with torch.no_grad():
        for ad in find_adapters(adapted).values():
            (ad.vec_b if kind == "vera" else ad.lora_B).normal_()
    assert (adapted(x)[("disp", 0)] - ref[("disp", 0)]).abs().max() > 1e-4
    for ad in find_adapters(adapted).values():
        with torch.no_grad():
            (ad.vec_b if kind == "vera" else ad.lora_B).zero_()
    with torch.no_grad():
        adapted.res_dsc["2"].norm4.weight.fill_(1.0)
    assert (adapted(x)[("disp", 0)] - ref[("disp", 0)]).abs().max() > 1e-4


def test_res_dsc_acts_on_patch_tokens_only():
    net = DepthNet("tiny", res_dsc_blocks=[1])
    with torch.no_grad():
        net.res_dsc["1"].norm4.weight.fill_(1.0)
    tokens = torch.randn(2, 1 + 8 * 10, 64)
    out = net._after_block(1, tokens, (8, 10))
    assert torch.equal(out[:, 0], tokens[:, 0])
    ref = net.res_dsc["1"](tokens[:, 1:].transpose(1, 2).reshape(2, 64, 8, 10)).flatten(2).transpose(1, 2)
    torch.testing.assert_close(out[:, 1:], ref)
    net.res_dsc_channels_last = False  # the authors' channels-first execution: the same tokens
    torch.testing.assert_close(net._after_block(1, tokens, (8, 10)), out)
    assert torch.equal(net._after_block(0, tokens, (8, 10)), tokens)


def test_merge_adapters_keeps_the_depth():
    net = pretrained_like(DepthNet("tiny", res_dsc_blocks=[1]))
    net.attach_adapters("rvlora", targets="attn_mlp")
    with torch.no_grad():
        for ad in net.adapters().values():
            ad.lora_B.normal_(0, 0.1)
    x = torch.rand(1, 3, 128, 160)
    before = net(x)
    merge_adapters(net)
    assert not net.adapters()
    after = net(x)
    for k in before:
        torch.testing.assert_close(after[k], before[k], atol=1e-5, rtol=1e-5)


def test_for_inference_merges_adapters_and_the_finest_scale_matches_training():
    net = pretrained_like(DepthNet("tiny", res_dsc_blocks=[1, 3]))
    net.attach_adapters("rvlora", targets="mlp")
    with torch.no_grad():
        for ad in net.adapters().values():
            ad.lora_B.normal_(0, 0.1)
        for block in net.res_dsc.values():
            block.norm4.weight.normal_(0, 0.5)
    x = torch.rand(2, 3, 128, 160)
    net.eval()
    with torch.no_grad():
        full = net(x)
    assert net.for_inference() is net
    assert not net.adapters() and not net.training and not any(p.requires_grad for p in net.parameters())
    with torch.no_grad():
        fine = net(x, scales=(0,))
    assert list(fine) == [("disp", 0)]
    torch.testing.assert_close(fine[("disp", 0)], full[("disp", 0)], atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------ builder, training


def test_builder_gradients_reach_exactly_the_trainable_parameters(tiny_opts):
    net = build_depth_net(tiny_opts)
    assert set(net.res_dsc.keys()) == {"1", "3"} and len(net.adapters()) == 2 * 4
    trainable = {id(p) for p in net.trainable_parameters()}
    # rvlora r=4 on fc1 (64→256) and fc2 (256→64) of 4 blocks
    adapter_count = sum(p.numel() for a in net.adapters().values() for p in a.trainable_parameters())
    assert adapter_count == 4 * 2 * 4 * (64 + 256)
    out = net(torch.rand(2, 3, tiny_opts.height, tiny_opts.width))
    sum(o.mean() for o in out.values()).backward()
    for name, p in net.named_parameters():
        assert (p.grad is not None) == (id(p) in trainable), name
        assert p.requires_grad == (id(p) in trainable), name
    assert all(m.impl == "fused" for m in net.modules() if isinstance(m, Attention))  # optimized: true


def test_train_dpt_adds_reassemble_fusion(tiny_opts):
    tiny_opts.train_dpt = True
    net = build_depth_net(tiny_opts)
    ids = {id(p) for p in net.trainable_parameters()}
    assert all(id(p) in ids for p in net.depth_head.parameters())
    assert not any(id(p) in ids for n, p in net.encoder.named_parameters() if ".base." in n or "lora" not in n)


def test_train_depth_encoder_trains_every_vit_weight(tiny_opts):
    tiny_opts.train_depth_encoder = True
    net = build_depth_net(tiny_opts)
    ids = {id(p) for p in net.trainable_parameters()}
    assert all(id(p) in ids and p.requires_grad for p in net.encoder.parameters())
    assert not any(id(p) in ids for p in net.depth_head.parameters())  # train_dpt still false
    out = net(torch.rand(1, 3, tiny_opts.height, tiny_opts.width))
    out[("disp", 0)].mean().backward()
    assert net.encoder.patch_embed.proj.weight.grad is not None
    tiny_opts.train_depth_encoder = False
    frozen = build_depth_net(tiny_opts)
    assert not frozen.encoder.patch_embed.proj.weight.requires_grad


def test_dvlora_through_the_builder_switches_phase(tiny_opts):
    tiny_opts.depth_adapter = "dvlora"
    tiny_opts.dvlora_warmup_steps = 3
    tiny_opts.optimized = False
    net = build_depth_net(tiny_opts)
    assert all(m.impl == "plain" for m in net.modules() if isinstance(m, Attention))
    ad = next(iter(net.adapters().values()))
    assert ad.lora_A.requires_grad and not ad.vec_u.requires_grad
    net.set_step(3)
    assert not ad.lora_A.requires_grad and ad.vec_u.requires_grad and ad.vec_v.requires_grad
    assert {id(p) for p in (ad.lora_A, ad.lora_B, ad.vec_u, ad.vec_v)} <= {id(p) for p in net.trainable_parameters()}


@pytest.mark.parametrize("targets", sorted(ADAPTER_TARGETS))
def test_adapter_targets(tiny_opts, targets):
    tiny_opts.adapter_targets = targets
    net = build_depth_net(tiny_opts)
    leaves = {name.split(".", 2)[2] for name in net.adapters()}
    assert leaves == set(ADAPTER_TARGETS[targets])


def test_builder_errors_name_the_option(tiny_opts, monkeypatch):
    tiny_opts.res_dsc_blocks = [1, 4]
    with pytest.raises(ValueError, match=r"res_dsc_blocks.*\[4\]"):
        build_depth_net(tiny_opts)
    tiny_opts.res_dsc_blocks = [1]
    tiny_opts.depth_anything_version = "v2"
    monkeypatch.delitem(depth_net_module.V2_TAPS, "tiny")
    with pytest.raises(ValueError, match="depth_anything_version"):
        build_depth_net(tiny_opts)


# ------------------------------------------------------------------------------------------ ViT-B sizes


@pytest.fixture(scope="module")
def scared_depth_net():
    return build_depth_net(opts_from("endoufm_scared.yaml"))


def test_vitb_parameter_counts_for_the_scared_config(scared_depth_net):
    net = scared_depth_net
    params = list(net.parameters())
    assert sum(p.numel() for p in params) == 99_096_368
    assert sum(p.numel() for p in params if p.requires_grad) == 1_671_696
    assert sum(p.numel() for p in net.trainable_parameters()) == 1_671_696
    parts = net.parameter_breakdown()
    assert parts["vit"]["total"] == 86_580_480
    assert parts["adapters"] == {"total": 368_640 + 46_176, "trainable": 368_640}
    assert parts["res_dsc"]["total"] == 933_900
    assert parts["dpt"] == {"total": 10_798_016, "trainable": 0}
    assert parts["heads"]["total"] == 369_156


@pytest.mark.parametrize("name", ["depth_anything_v1_vitb14.json", "depth_anything_v2_vitb.json"])
def test_vitb_layout_matches_the_official_key_map(scared_depth_net, name):
    keys = key_map(name)
    net = copy.deepcopy(scared_depth_net)
    merge_adapters(net)  # back to the plain nn.Linear names of the official layout
    own = {k: list(v.shape) for k, v in official_view(net).state_dict().items()}
    expected = {k: v for k, v in keys.items() if not k.startswith(IGNORED_PREFIXES)}
    assert own == expected


# ------------------------------------------------------------------------------------------ checkpoints


@pytest.fixture(scope="module")
def vits_net():
    return DepthNet("vits", res_dsc_blocks=[2, 5])


@pytest.fixture(scope="module")
def vits_v1_state():
    """Random tensors in the official V1 ViT-S layout (tests copy the dict, never the tensors in place)."""
    return random_state(key_map("depth_anything_v1_vits14.json"))


def _assert_loaded(net, state):
    own = official_view(net).state_dict()
    for k, v in state.items():
        if k.startswith(IGNORED_PREFIXES):
            continue
        own_key = k.replace("encoder.", "pretrained.", 1) if k.startswith("encoder.") else k
        assert torch.equal(own[own_key], v), k


@pytest.mark.parametrize("name", ["depth_anything_v1_vits14.json", "depth_anything_v2_vits.json"])
def test_official_layout_loads_and_reproduces_the_tensors(vits_net, name):
    keys = key_map(name)
    assert len(keys) == 239
    state = random_state(keys)
    ignored = load_depth_anything_state(vits_net, state, name)
    assert ignored == sorted(k for k in keys if k.startswith(IGNORED_PREFIXES)) and len(ignored) == 6
    _assert_loaded(vits_net, state)
    assert torch.equal(vits_net.encoder.pos_embed, state["pretrained.pos_embed"])


def test_encoder_rekeyed_variant_loads(vits_net, vits_v1_state):
    state = {("encoder." + k[len("pretrained."):] if k.startswith("pretrained.") else k): v
             for k, v in vits_v1_state.items()}
    load_depth_anything_state(vits_net, state, "rekeyed")
    _assert_loaded(vits_net, state)
    mixed = dict(state)
    mixed["pretrained.norm.weight"] = mixed["encoder.norm.weight"]
    with pytest.raises(CheckpointKeyError, match="mixes"):
        load_depth_anything_state(vits_net, mixed, "mixed")


@pytest.mark.parametrize("change,key", [
    ("extra", "pretrained.blocks.12.norm1.weight"),
    ("extra", "depth_head.scratch.refinenet5.out_conv.weight"),
    ("missing", "depth_head.scratch.layer3_rn.weight"),
    ("missing", "pretrained.blocks.4.ls2.gamma"),
    ("shape", "pretrained.pos_embed"),
    ("shape", "depth_head.projects.2.weight"),
])
def test_wrong_checkpoint_fails_naming_the_key(vits_net, vits_v1_state, change, key):
    state = dict(vits_v1_state)
    if change == "extra":
        state[key] = torch.zeros(3)
    elif change == "missing":
        del state[key]
    else:
        state[key] = torch.zeros(1, *state[key].shape[1:]) if state[key].shape[0] > 1 else torch.zeros(2)
    before = vits_net.encoder.norm.weight.clone()
    with pytest.raises(CheckpointKeyError, match=key.replace(".", r"\.")) as info:
        load_depth_anything_state(vits_net, state, "bad.pth")
    assert "bad.pth" in str(info.value)
    assert torch.equal(vits_net.encoder.norm.weight, before)  # nothing was loaded


def test_loading_into_adapter_wrapped_net():
    keys = key_map("depth_anything_v2_vits.json")
    net = DepthNet("vits", version="v2", res_dsc_blocks=[])
    ads = net.attach_adapters("rvlora", targets="attn_mlp")
    u_before = ads["blocks.0.mlp.fc1"].vec_u.clone()
    state = random_state(keys)
    load_depth_anything_state(net, state, "v2")
    assert torch.equal(net.encoder.blocks[3].mlp.fc1.base.weight, state["pretrained.blocks.3.mlp.fc1.weight"])
    assert torch.equal(net.encoder.blocks[0].attn.qkv.base.bias, state["pretrained.blocks.0.attn.qkv.bias"])
    assert torch.equal(ads["blocks.0.mlp.fc1"].vec_u, u_before)
    del state["pretrained.blocks.1.mlp.fc2.weight"]
    with pytest.raises(CheckpointKeyError, match=r"blocks\.1\.mlp\.fc2\.base\.weight"):
        load_depth_anything_state(net, state, "v2")


def test_builder_loads_a_checkpoint_file(tmp_path, vits_v1_state):
    state = vits_v1_state
    path = tmp_path / "depth_anything_vits14.pth"
    torch.save(state, path)
    opts = opts_from(None, depth_encoder="vits", depth_anything_ckpt=str(path), res_dsc_blocks=[11])
    net = build_depth_net(opts)
    assert torch.equal(net.encoder.blocks[7].mlp.fc2.base.weight, state["pretrained.blocks.7.mlp.fc2.weight"])
    assert torch.equal(net.depth_head.scratch.refinenet4.resConfUnit1.conv1.weight,
                       state["depth_head.scratch.refinenet4.resConfUnit1.conv1.weight"])
    assert not net.encoder.blocks[7].mlp.fc2.base.weight.requires_grad
    with pytest.raises(FileNotFoundError):
        load_depth_anything_checkpoint(net, str(tmp_path / "missing.pth"))
