"""DecompositionNet: shapes, ranges, the authors' input path, trainable sets, gradients, options, checkpoint."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from endoufm.networks.build import build_decomposition_net
from endoufm.networks.decomposition import DecompositionNet
from endoufm.networks.dpt import DPT_PRESETS
from endoufm.networks.sam_encoder import SAMImageEncoder


def _opts(tiny_opts, **kw):
    for k, v in kw.items():
        setattr(tiny_opts, k, v)
    return tiny_opts


def _names(net, params):
    ids = {id(p) for p in params}
    return {n for n, p in net.named_parameters() if id(p) in ids}


@pytest.mark.parametrize("hw, sam_size", [((256, 320), [128, 160]), ((256, 288), [128, 144])])
def test_output_shapes_and_ranges(tiny_opts, hw, sam_size):
    net = build_decomposition_net(_opts(tiny_opts, height=hw[0], width=hw[1], sam_input_size=sam_size))
    x = torch.rand(2, 3, *hw)
    with torch.no_grad():
        R, S = net(x)
    assert R.shape == (2, 3, *hw) and S.shape == (2, 1, *hw)
    for t in (R, S):
        assert torch.isfinite(t).all() and (t > 0).all() and (t < 1).all()


def test_reference_input_path_is_the_double_resize(tiny_opts):
    net = build_decomposition_net(_opts(tiny_opts, height=256, width=320, sam_input_size=[128, 160]))
    x = torch.rand(1, 3, 256, 320)
    mid = F.interpolate(x, size=(224, 280), mode="bilinear", align_corners=True)
    expected = F.interpolate(mid, size=(128, 160), mode="bilinear", align_corners=True)
    torch.testing.assert_close(net.sam_input(x), expected)
    net.input_resize = "direct"
    direct = F.interpolate(x, size=(128, 160), mode="bilinear", align_corners=True)
    torch.testing.assert_close(net.sam_input(x), direct)
    assert not torch.allclose(direct, expected, atol=1e-4)


def test_taps_are_the_last_four_blocks_resized_to_the_depth_grid(tiny_opts):
    net = build_decomposition_net(_opts(tiny_opts, height=128, width=160, sam_input_size=[128, 128]))
    seen = []
    net.decoder.register_forward_pre_hook(lambda m, args: seen.append([t.shape for t in args[0]]))
    x = torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        net(x)
        taps = net.encoder(net.sam_input(x), block_indices=[0, 1, 2, 3]).blocks
    assert net.tap_blocks == (0, 1, 2, 3)
    assert seen == [[torch.Size([1, 64, 8, 10])] * 4]
    assert taps[0].shape == (1, 8, 8, 64)


@pytest.mark.parametrize("mode", ["heads", "all"])
def test_trainable_parameters_and_gradients(tiny_opts, mode):
    net = build_decomposition_net(_opts(tiny_opts, decomp_decoder_train=mode))
    adapter_params = {f"encoder.blocks.{b}.mlp.{l}.lora_{m}" for b in (2, 3) for l in ("lin1", "lin2")
                      for m in "AB"}
    heads = {n for n, _ in net.named_parameters() if n.startswith(("reflectance_head.", "shading_head."))}
    decoder = {n for n, _ in net.named_parameters() if n.startswith("decoder.")
               and not n.startswith("decoder.scratch.refinenet4.resConfUnit1.")}  # unused by DPT's forward
    expected = adapter_params | heads | (decoder if mode == "all" else set())
    assert _names(net, net.trainable_parameters()) == expected
    assert {n for n, p in net.named_parameters() if p.requires_grad} == expected
    grad_mode = {}
    for i, blk in enumerate(net.encoder.blocks):
        blk.register_forward_pre_hook(lambda m, a, i=i: grad_mode.__setitem__(i, torch.is_grad_enabled()))
    R, S = net(torch.rand(2, 3, 128, 160))
    assert grad_mode == {0: False, 1: False, 2: True, 3: True}  # frozen leading blocks: no autograd graph
    (R.mean() + S.square().mean()).backward()
    assert {n for n, p in net.named_parameters() if p.grad is not None} == expected
    for n, p in net.named_parameters():
        if n.endswith("lora_B") or n.startswith("shading_head.") or n.startswith("reflectance_head."):
            assert p.grad.abs().sum() > 0, n


def test_sam_vit_b_rvlora_counts():
    """RVLoRA r4 on lin1/lin2 of blocks 9–11: 92,160 trainable; with the two heads 130,084 (REFERENCE §10)."""
    net = DecompositionNet("sam_vit_b")
    adapters = net.adapters()
    assert sorted(adapters) == sorted(f"blocks.{b}.mlp.{l}" for b in (9, 10, 11) for l in ("lin1", "lin2"))
    assert sum(p.numel() for a in adapters.values() for p in a.trainable_parameters()) == 92_160
    assert sum(p.numel() for p in net.trainable_parameters()) == 130_084
    assert net.decoder.features == DPT_PRESETS["vitb"][0]
    assert sum(p.numel() for p in net.decoder.parameters()) == 10_798_016


def test_optimized_and_authors_execution_agree(tiny_opts):
    net = build_decomposition_net(tiny_opts)
    with torch.no_grad():
        for a in net.adapters().values():
            a.lora_B.normal_()
        for blk in net.encoder.blocks:
            blk.attn.rel_pos_h.normal_()
            blk.attn.rel_pos_w.normal_()
    necks = []
    net.encoder.neck.register_forward_hook(lambda m, i, o: necks.append(o))
    x = torch.rand(1, 3, 128, 160)
    outs = []
    for flag in (True, False):
        net.optimized = flag
        net.zero_grad(set_to_none=True)
        R, S = net(x)
        (R.square().mean() + S.mean()).backward()
        outs.append((R.detach(), S.detach(), net.encoder.blocks[3].mlp.lin2.lora_B.grad.clone()))
    assert net.encoder.attention == "plain" and len(necks) == 1  # neck only in the authors' execution
    for a, b in zip(outs[0], outs[1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_res_dsc_option_identity_at_init_and_trained(tiny_opts):
    net = build_decomposition_net(_opts(tiny_opts, decomp_res_dsc_blocks=[1]))
    assert list(net.res_dsc.keys()) == ["1"]
    res_names = {n for n, _ in net.named_parameters() if n.startswith("res_dsc.")}
    assert res_names <= _names(net, net.trainable_parameters())
    x = torch.rand(1, 3, 128, 160)
    R, S = net(x)
    saved = net.res_dsc
    net.res_dsc = nn.ModuleDict()
    with torch.no_grad():
        R0, S0 = net(x)
    net.res_dsc = saved
    torch.testing.assert_close(R.detach(), R0)
    torch.testing.assert_close(S.detach(), S0)
    (R.mean() + S.mean()).backward()
    assert net.res_dsc["1"].norm4.weight.grad.abs().sum() > 0


def test_dvlora_set_step_switches_phase(tiny_opts):
    net = build_decomposition_net(_opts(tiny_opts, decomp_adapter="dvlora", dvlora_warmup_steps=5))
    a = net.encoder.blocks[3].mlp.lin1
    assert a.lora_A.requires_grad and not a.vec_u.requires_grad
    net.set_step(5)
    assert not a.lora_A.requires_grad and a.vec_u.requires_grad


def test_no_adapter_and_bad_options(tiny_opts):
    net = build_decomposition_net(_opts(tiny_opts, decomp_adapter="none"))
    assert net.adapters() == {}
    with pytest.raises(ValueError, match="decomp_res_dsc_blocks"):
        build_decomposition_net(_opts(tiny_opts, decomp_adapter="rvlora", decomp_res_dsc_blocks=[4]))
    with pytest.raises(ValueError, match="sam_input_size"):
        build_decomposition_net(_opts(tiny_opts, decomp_res_dsc_blocks=[], sam_input_size=[100, 160]))
    with pytest.raises(ValueError, match="decomp_adapter_blocks"):
        build_decomposition_net(_opts(tiny_opts, sam_input_size=[128, 160], decomp_adapter_blocks=5))
    net = build_decomposition_net(_opts(tiny_opts, decomp_adapter_blocks=2))
    with pytest.raises(ValueError, match="multiples of 16"):
        net(torch.rand(1, 3, 120, 160))


def test_medsam_checkpoint_option_loads_strictly(tiny_opts, tmp_path):
    src = SAMImageEncoder("tiny")
    with torch.no_grad():
        for p in src.parameters():
            p.normal_()
    state = {"image_encoder." + k: v for k, v in src.state_dict().items()}
    state["mask_decoder.iou_token.weight"] = torch.zeros(1, 256)
    path = tmp_path / "medsam_tiny.pth"
    torch.save(state, path)
    net = build_decomposition_net(_opts(tiny_opts, medsam_ckpt=str(path)))
    assert torch.equal(net.encoder.blocks[3].mlp.lin2.base.weight, src.blocks[3].mlp.lin2.weight)
    assert torch.equal(net.encoder.pos_embed, src.pos_embed)
    del state["image_encoder.blocks.0.norm1.bias"]
    torch.save(state, path)
    with pytest.raises(Exception, match="blocks.0.norm1.bias"):
        build_decomposition_net(_opts(tiny_opts, medsam_ckpt=str(path)))
