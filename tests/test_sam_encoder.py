"""SAM image encoder: equality with segment_anything, plain vs fused attention, frozen blocks, checkpoints."""

import json
import math
import os
import warnings
from functools import partial

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from endoufm.networks import sam_attention
from endoufm.networks.adapters import attach_adapters, find_adapters
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.networks.pretrained.sam import load_sam_encoder
from endoufm.networks.sam_attention import attention_fused
from endoufm.networks.sam_encoder import SAM_PRESETS, SAMEncoderConfig, SAMImageEncoder

KEYS = os.path.join(os.path.dirname(__file__), "data", "checkpoint_keys", "sam_vit_b__medsam_vit_b.json")

# pretraining grid 6 with window 4: windowed blocks pad 6 -> 8; global blocks 1 and 3
CFG = SAMEncoderConfig(embed_dim=32, depth=4, num_heads=2, window_size=4, global_attn_indexes=(1, 3),
                       pretrain_img_size=96, out_chans=16)


def _randomize(module: nn.Module, scale: float = 0.2) -> None:
    """Non-zero everything (rel-pos tables, pos-embed, LoRA B included: zeros hide mistakes)."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p) * scale)
        for name, m in module.named_modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.add_(1.0)


def _reference(cfg: SAMEncoderConfig):
    sam = pytest.importorskip("segment_anything.modeling")
    return sam.ImageEncoderViT(
        img_size=cfg.pretrain_img_size, patch_size=cfg.patch_size, embed_dim=cfg.embed_dim, depth=cfg.depth,
        num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio, out_chans=cfg.out_chans,
        norm_layer=partial(nn.LayerNorm, eps=1e-6), qkv_bias=True, use_rel_pos=True,
        window_size=cfg.window_size, global_attn_indexes=cfg.global_attn_indexes)


def _block_outputs(ref: nn.Module, x: torch.Tensor):
    outs = []
    hooks = [b.register_forward_hook(lambda m, i, o: outs.append(o)) for b in ref.blocks]
    try:
        neck = ref(x)
    finally:
        for h in hooks:
            h.remove()
    return outs, neck


@pytest.mark.parametrize("impl", ["plain", "fused"])
def test_matches_segment_anything_at_pretraining_size(impl):
    ref = _reference(CFG)
    _randomize(ref)
    ours = SAMImageEncoder(CFG, attention=impl)
    ours.load_state_dict(ref.state_dict())  # same key names
    x = torch.rand(2, 3, 96, 96)
    with torch.no_grad():
        ref_blocks, ref_neck = _block_outputs(ref, x)
        out = ours(x, block_indices=range(CFG.depth), compute_neck=True)
    for i, (a, b) in enumerate(zip(out.blocks, ref_blocks)):
        assert a.shape == (2, 6, 6, 32)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=f"block {i}")
    torch.testing.assert_close(out.neck, ref_neck, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", ["plain", "fused"])
def test_matches_segment_anything_at_another_size(impl):
    """A 64×128 input (grid 4×8, non-square): reference = ImageEncoderViT with the pos-embed resized as ours
    (SAM resizes the rel-pos tables on the fly itself, and pads windows itself)."""
    ref = _reference(CFG)
    _randomize(ref)
    ours = SAMImageEncoder(CFG, attention=impl)
    ours.load_state_dict(ref.state_dict())
    pos = F.interpolate(ref.pos_embed.detach().permute(0, 3, 1, 2), size=(4, 8), mode="bicubic",
                        align_corners=False).permute(0, 2, 3, 1)
    torch.testing.assert_close(ours.resized_pos_embed(4, 8), pos)
    assert ours.resized_pos_embed(6, 6) is ours.pos_embed
    ref.pos_embed = nn.Parameter(pos)
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        ref_blocks, ref_neck = _block_outputs(ref, x)
        out = ours(x, block_indices=[-1], compute_neck=True)
    assert out.blocks[0].shape == (1, 4, 8, 32)
    torch.testing.assert_close(out.blocks[0], ref_blocks[-1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.neck, ref_neck, rtol=1e-5, atol=1e-5)


def _adapted_encoder():
    enc = SAMImageEncoder(CFG, attention="plain")
    attach_adapters(enc, ["blocks.1.attn.qkv", "blocks.2.mlp.lin1", "blocks.3.mlp.lin2"], "rvlora", 4, 4.0)
    _randomize(enc)
    return enc


def _outputs_and_grads(enc, x, impl):
    enc.set_attention(impl)
    enc.zero_grad(set_to_none=True)
    x.grad = None
    out = enc(x, block_indices=[1, 3])
    weights = torch.linspace(-1, 1, out.blocks[0].numel(), dtype=x.dtype).view_as(out.blocks[0])
    ((out.blocks[0] * weights).sum() + (out.blocks[1] ** 2).sum()).backward()
    return ([o.detach() for o in out.blocks], x.grad.clone(),
            {n: p.grad.clone() for n, p in enc.named_parameters() if p.grad is not None})


def test_plain_and_fused_attention_agree_in_outputs_and_gradients():
    """float64, so that the identity is checked to ~1e-12 (in fp32 only rounding differs)."""
    enc = _adapted_encoder().double()
    x = torch.rand(2, 3, 96, 128, dtype=torch.float64, requires_grad=True)  # grid 6×8: padding, rel-pos resize
    (po, px, pg), (fo, fx, fg) = (_outputs_and_grads(enc, x, impl) for impl in ("plain", "fused"))
    for a, b in zip(po, fo):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(px, fx, rtol=1e-10, atol=1e-10)
    assert pg.keys() == fg.keys()
    for name in ("blocks.1.attn.rel_pos_h", "blocks.1.attn.rel_pos_w", "blocks.0.attn.rel_pos_h",
                 "blocks.1.attn.qkv.base.weight", "blocks.1.attn.qkv.lora_A", "blocks.1.attn.qkv.lora_B",
                 "blocks.2.mlp.lin1.lora_A", "blocks.2.mlp.lin1.lora_B", "blocks.3.attn.proj.weight"):
        assert name in pg and pg[name].abs().sum() > 0, name
    for name in pg:
        torch.testing.assert_close(pg[name], fg[name], rtol=1e-10, atol=1e-10, msg=name)


def test_fused_attention_runs_the_flash_kernel_in_fp32():
    """The fused path needs no N×N bias, so SDPA's flash kernel (no N×N tensor) runs forward and backward."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    enc = _adapted_encoder()
    x = torch.rand(1, 3, 96, 128, requires_grad=True)
    po, px, pg = _outputs_and_grads(enc, x, "plain")
    with sdpa_kernel([SDPBackend.FLASH_ATTENTION]):
        fo, fx, fg = _outputs_and_grads(enc, x, "fused")
    for a, b in zip(po, fo):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert (px - fx).abs().max().item() <= 1e-5 * px.abs().max().item()
    for name in pg:  # fp32 rounding: compare relative to each gradient's magnitude
        scale = pg[name].abs().max().item()
        assert (pg[name] - fg[name]).abs().max().item() <= 1e-5 * scale + 1e-7, name


def test_fused_kernel_on_its_own_matches_materialised_bias():
    from endoufm.networks.sam_attention import attention_plain, decomposed_rel_pos_terms

    q, k, v = (torch.randn(3, 20, 8, requires_grad=True) for _ in range(3))
    rel_h_tab = torch.randn(9, 8, requires_grad=True)  # interpolated to 2*5-1 = 9 rows (already)
    rel_w_tab = torch.randn(5, 8, requires_grad=True)  # 5 -> 7 rows: interpolation
    grads = []
    for kernel in (attention_plain, attention_fused):
        rel_h, rel_w = decomposed_rel_pos_terms(q, rel_h_tab, rel_w_tab, (5, 4), (5, 4))
        out = kernel(q, k, v, 0.3, rel_h, rel_w)
        g = torch.autograd.grad(out.square().sum(), [q, k, v, rel_h_tab, rel_w_tab])
        grads.append((out.detach(), g))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-5, atol=1e-5)
    for a, b in zip(grads[0][1], grads[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_flex_attention_forward_matches_plain(monkeypatch):
    """Compiled FlexAttention (CPU forward) = SAM's plain attention in windowed and global blocks, with
    non-zero rel-pos tables; a forward that needs gradients on the CPU is refused naming the option.

    64×64 input: token grid 4×4 = one 4×4 window, so windowed and global blocks share one compiled shape
    (compiling takes ~10 s): the global blocks' 11-row tables are interpolated to 7 rows, the windowed
    blocks' 7-row tables used as they are."""
    pytest.importorskip("torch.nn.attention.flex_attention")
    enc = _adapted_encoder()
    for blk in enc.blocks:
        assert blk.attn.rel_pos_h.abs().min() > 0 and blk.attn.rel_pos_w.abs().min() > 0
    assert [blk.window_size > 0 for blk in enc.blocks] == [True, False, True, False]
    x = torch.rand(1, 3, 64, 64)
    seen = []
    real = sam_attention.attention_flex
    monkeypatch.setitem(sam_attention.KERNELS, "flex",
                        lambda q, k, v, *a: seen.append(tuple(q.shape)) or real(q, k, v, *a))
    with torch.no_grad():
        enc.set_attention("plain")
        plain = enc(x, block_indices=[0, 1, 2, 3]).blocks
        enc.set_attention("flex")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            flex = enc(x, block_indices=[0, 1, 2, 3]).blocks
    assert len(seen) == 4  # every block (windowed 0, 2 and global 1, 3) ran the flex kernel
    for i, (a, b) in enumerate(zip(plain, flex)):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, msg=f"block {i}")
    with pytest.raises(RuntimeError, match="--sam_attention flex: FlexAttention has no backward on the CPU"):
        enc(x.requires_grad_(True), block_indices=[3])


def test_frozen_leading_blocks_build_no_graph():
    enc = SAMImageEncoder("tiny")
    attach_adapters(enc, ["blocks.2.mlp.lin1"], "rvlora", 4, 4.0)
    enc.requires_grad_(False)
    for a in find_adapters(enc).values():
        for p in a.trainable_parameters():
            p.requires_grad_(True)
    grad_mode = {}
    for i, blk in enumerate(enc.blocks):
        blk.register_forward_pre_hook(lambda m, a, i=i: grad_mode.__setitem__(i, torch.is_grad_enabled()))
    out = enc(torch.rand(1, 3, 64, 80), block_indices=[0, 1, 2, 3])
    assert grad_mode == {0: False, 1: False, 2: True, 3: True}
    for t in out.blocks[:2]:
        assert t.grad_fn is None and not t.requires_grad
    assert out.blocks[2].grad_fn is not None and out.blocks[3].requires_grad
    # an input that needs grad makes every block record
    out = enc(torch.rand(1, 3, 64, 80, requires_grad=True), block_indices=[0])
    assert out.blocks[0].grad_fn is not None


def test_neck_only_when_asked_and_early_exit():
    enc = SAMImageEncoder("tiny")
    calls = []
    enc.neck.register_forward_hook(lambda m, i, o: calls.append("neck"))
    enc.blocks[3].register_forward_hook(lambda m, i, o: calls.append("block3"))
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        out = enc(x, block_indices=[1])
        assert out.neck is None and calls == []
        out = enc(x, block_indices=[-1], compute_neck=True)
    assert calls == ["block3", "neck"] and out.neck.shape == (1, SAM_PRESETS["tiny"].out_chans, 4, 4)


def test_activation_checkpointing_same_gradients():
    enc = _adapted_encoder()
    x = torch.rand(1, 3, 64, 64)
    grads = []
    for flag in (False, True):
        enc.checkpoint_blocks = flag
        enc.zero_grad(set_to_none=True)
        enc(x, block_indices=[3]).blocks[0].square().sum().backward()
        grads.append(enc.blocks[2].mlp.lin1.lora_B.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])


def test_bad_inputs_and_options_are_named():
    enc = SAMImageEncoder("tiny")
    with pytest.raises(ValueError, match="multiple of the patch size 16"):
        enc(torch.rand(1, 3, 70, 64))
    with pytest.raises(ValueError, match="B×3×H×W"):
        enc(torch.rand(1, 1, 64, 64))
    with pytest.raises(ValueError, match="out of range"):
        enc(torch.rand(1, 3, 64, 64), block_indices=[4])
    with pytest.raises(ValueError, match="unknown SAM attention"):
        enc.set_attention("bogus")
    with pytest.raises(ValueError, match="unknown SAM encoder preset"):
        SAMImageEncoder("sam_vit_q")


# --------------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------------


def _key_map():
    with open(KEYS) as f:
        return json.load(f)


def test_vit_b_key_layout_equals_official_sam_file():
    keys = _key_map()
    enc = SAMImageEncoder("sam_vit_b")
    ours = {k: list(v.shape) for k, v in enc.state_dict().items()}
    official = {k[len("image_encoder."):]: v for k, v in keys.items() if k.startswith("image_encoder.")}
    assert ours == official
    assert sum(math.prod(v) for v in official.values()) == 89_670_912


def test_vit_b_state_dict_in_official_layout_loads():
    keys = _key_map()
    enc = SAMImageEncoder("sam_vit_b")
    state = {k: torch.zeros(v) for k, v in keys.items()}
    state["image_encoder.pos_embed"] = torch.randn(keys["image_encoder.pos_embed"])
    state["image_encoder.blocks.11.attn.rel_pos_h"] = torch.randn(keys["image_encoder.blocks.11.attn.rel_pos_h"])
    ignored = load_sam_encoder(enc, state, source="sam_vit_b test dict")
    assert sorted(ignored) == sorted(k for k in keys if k.startswith(("prompt_encoder.", "mask_decoder.")))
    assert torch.equal(enc.pos_embed, state["image_encoder.pos_embed"])
    assert torch.equal(enc.blocks[11].attn.rel_pos_h, state["image_encoder.blocks.11.attn.rel_pos_h"])
    assert enc.blocks[0].mlp.lin1.weight.abs().sum() == 0


def _tiny_checkpoint():
    enc = SAMImageEncoder("tiny")
    _randomize(enc)
    state = {"image_encoder." + k: v.clone() for k, v in enc.state_dict().items()}
    state["prompt_encoder.no_mask_embed.weight"] = torch.zeros(1, 256)
    state["mask_decoder.iou_token.weight"] = torch.zeros(1, 256)
    return enc, state


def test_wrong_state_dict_names_the_keys(tmp_path):
    _, state = _tiny_checkpoint()
    del state["image_encoder.blocks.2.attn.rel_pos_w"]
    state["image_encoder.blocks.9.norm1.weight"] = torch.zeros(64)
    state["extra_head.weight"] = torch.zeros(3)
    state["image_encoder.neck.0.weight"] = torch.zeros(5, 64, 1, 1)
    path = tmp_path / "bad_sam.pth"
    torch.save(state, path)
    with pytest.raises(CheckpointKeyError) as err:
        load_sam_encoder(SAMImageEncoder("tiny"), str(path))
    msg = str(err.value)
    for needle in ("bad_sam.pth", "blocks.2.attn.rel_pos_w", "blocks.9.norm1.weight", "extra_head.weight",
                   "neck.0.weight"):
        assert needle in msg, needle
    assert "prompt_encoder" not in msg and "mask_decoder" not in msg


def test_checkpoint_file_loads_into_an_adapted_encoder(tmp_path):
    src, state = _tiny_checkpoint()
    path = tmp_path / "medsam_tiny.pth"
    torch.save(state, path)
    enc = SAMImageEncoder("tiny")
    adapters = attach_adapters(enc, ["blocks.3.mlp.lin1", "blocks.3.mlp.lin2"], "rvlora", 4, 4.0)
    lora_A = adapters["blocks.3.mlp.lin1"].lora_A.detach().clone()
    load_sam_encoder(enc, str(path))
    assert torch.equal(enc.blocks[3].mlp.lin1.base.weight, src.blocks[3].mlp.lin1.weight)
    assert torch.equal(enc.blocks[3].mlp.lin1.lora_A, lora_A)
    with torch.no_grad():  # B = 0: the adapted encoder equals the source encoder
        x = torch.rand(1, 3, 64, 64)
        torch.testing.assert_close(enc(x, block_indices=[3]).blocks[0], src(x, block_indices=[3]).blocks[0])
