"""Assemble EndoUFM's networks from options (one place; segment-anything's build_sam style).

``build_networks(opts)`` returns ``{"depth", "decomposition", "pose", "adjust"}``, each with random weights
unless the option naming its pretrained checkpoint is set, adapters attached, and trainable tensors marked
through the networks' own ``trainable_parameters()`` (``freeze_for_training``).

Also the one place that decides what ``--optimized`` / ``--checkpoint_sam`` / ``--sam_attention`` mean for
built networks: the builders apply it, and ``set_execution`` switches networks already built (the
benchmarks time both paths on the same weights).
"""

from __future__ import annotations

import argparse
from typing import Dict, Optional

from torch import nn

from ..errors import EndoUFMError
from ..options import OptionsError, check_disp_heads_init, check_values
from .adapters import ADAPTER_KINDS, VECTOR_INITS
from .adjust import ShadingAdjustNet
from .decomposition import DecompositionNet
from .depth_net import ADAPTER_TARGETS, DepthNet, depth_taps
from .pose import POSE_PRESETS, PoseNet
from .pretrained.depth_anything import load_depth_anything_checkpoint
from .pretrained.resnet import load_pose_checkpoint, load_resnet_depth_encoder
from .pretrained.sam import load_sam_encoder
from .resnet_depth import INPUT_NORMS, ResNetDepthNet
from .sam_encoder import SAM_PRESETS, SAMImageEncoder
from .vit import VIT_PRESETS, set_attention_impl


def freeze_for_training(net: nn.Module) -> nn.Module:
    """``requires_grad=False`` everywhere, then ``True`` exactly on ``net.trainable_parameters()``."""
    net.requires_grad_(False)
    for p in net.trainable_parameters():
        p.requires_grad_(True)
    net.set_step(0)
    return net


def set_depth_execution(net: nn.Module, optimized: bool) -> None:
    """The depth net's execution: the fast path (fused ViT attention, Res-DSC on channels-last tokens) or the
    authors' (plain attention, channels-first Res-DSC); the same math either way."""
    set_attention_impl(net, "fused" if optimized else "plain")
    net.res_dsc_channels_last = bool(optimized)


def set_sam_attention(net: nn.Module, optimized: bool, sam_attention: Optional[str]) -> None:
    """The fast path's SAM attention kernel (``sam_encoder.ATTENTION_IMPLS``) on a decomposition net; the
    authors' path keeps plain attention (``DecompositionNet.optimized``)."""
    if optimized and sam_attention:
        net.encoder.set_attention(sam_attention)


def set_execution(nets: Dict[str, nn.Module], optimized: bool, checkpoint_sam: bool = False,
                  sam_attention: Optional[str] = None) -> None:
    """Switch built networks between the authors' execution and the fast paths (what ``build_networks``
    sets from ``opts.optimized`` / ``opts.checkpoint_sam``), keeping their weights. ``sam_attention``
    overrides the fast path's SAM attention kernel (``sam_encoder.ATTENTION_IMPLS``; default ``"auto"``)."""
    if "depth" in nets:
        set_depth_execution(nets["depth"], optimized)
    if "decomposition" in nets:
        nets["decomposition"].optimized = optimized
        nets["decomposition"].encoder.checkpoint_blocks = bool(checkpoint_sam and optimized)
        set_sam_attention(nets["decomposition"], optimized, sam_attention)


def _check_blocks(option: str, blocks, depth: int, encoder: str) -> list:
    """A list of 0-based block indices of a ``depth``-block encoder, or ValueError naming ``option``."""
    blocks = list(blocks or [])
    bad = [b for b in blocks if not 0 <= b < depth]
    if bad:
        raise ValueError(f"option {option}: block(s) {bad} do not exist in {encoder} "
                         f"({depth} blocks, 0-based indices 0..{depth - 1})")
    if len(set(blocks)) != len(blocks):
        raise ValueError(f"option {option}: a block is listed twice: {blocks}")
    return blocks


def dvlora_switch_step(opts: argparse.Namespace) -> Optional[int]:
    """The step at which DV-LoRA switches from A, B to u, v: ``--dvlora_warmup_steps``, or None (never: the
    EndoUFM authors' trainer) with ``--dvlora_train_vectors false``."""
    return opts.dvlora_warmup_steps if getattr(opts, "dvlora_train_vectors", True) else None


def build_resnet_depth_net(opts: argparse.Namespace) -> nn.Module:
    """``--depth_net resnet18``: monodepth2's ResnetEncoder(18) + DepthDecoder, the torchvision ImageNet file
    of ``--depth_resnet_ckpt`` loaded strictly into the encoder. Every parameter trains (not the unused fc)."""
    norm = getattr(opts, "resnet_input_norm", "monodepth2")
    if norm not in INPUT_NORMS:
        raise ValueError(f"option resnet_input_norm: {norm!r} is not one of {list(INPUT_NORMS)}")
    bad = [f"--{k} {getattr(opts, k)}" for k in ("height", "width") if getattr(opts, k, 0) % 32]
    if bad:
        raise ValueError(f"depth_net resnet18 needs an input size in multiples of 32 (five stride-2 stages, as "
                         f"monodepth2), got {', '.join(bad)}")
    net = ResNetDepthNet(norm)
    if getattr(opts, "depth_resnet_ckpt", None):
        load_resnet_depth_encoder(net, opts.depth_resnet_ckpt)
    return freeze_for_training(net)


def build_depth_net(opts: argparse.Namespace) -> nn.Module:
    """The depth network of ``--depth_net``: ``build_resnet_depth_net`` for resnet18, else DepthNet from the depth
    options: ViT + Res-DSC + DPT + heads, the Depth Anything checkpoint loaded (strictly, before the adapters
    attach), adapters attached, attention implementation set, trainable tensors marked. Bad option values raise
    ValueError naming the option."""
    kind = getattr(opts, "depth_net", "depth_anything")
    if kind == "resnet18":
        return build_resnet_depth_net(opts)
    if kind != "depth_anything":
        raise ValueError(f"option depth_net: {kind!r} is not one of ['depth_anything', 'resnet18']")
    encoder = opts.depth_encoder
    if encoder not in VIT_PRESETS:
        raise ValueError(f"option depth_encoder: {encoder!r} is not one of {sorted(VIT_PRESETS)}")
    depth = VIT_PRESETS[encoder].depth
    try:
        taps = depth_taps(encoder, opts.depth_anything_version, depth)
    except ValueError as exc:
        raise ValueError(f"option depth_anything_version: {exc}") from None
    res_dsc_blocks = _check_blocks("res_dsc_blocks", opts.res_dsc_blocks, depth, encoder)
    late = [b for b in res_dsc_blocks if b > max(taps)]
    if late:
        raise ValueError(f"option res_dsc_blocks: block(s) {late} follow the last block the DPT reads "
                         f"({max(taps)}, depth_anything_version {opts.depth_anything_version}): no effect")
    if opts.depth_adapter not in ADAPTER_KINDS:
        raise ValueError(f"option depth_adapter: {opts.depth_adapter!r} is not one of {list(ADAPTER_KINDS)}")
    if opts.depth_adapter != "none":
        check_values(opts, ("adapter_rank",))
        if opts.adapter_targets not in ADAPTER_TARGETS:
            raise ValueError(f"option adapter_targets: {opts.adapter_targets!r} is not one of {sorted(ADAPTER_TARGETS)}")
        if opts.adapter_init not in VECTOR_INITS:
            raise ValueError(f"option adapter_init: {opts.adapter_init!r} is not one of {list(VECTOR_INITS)}")
        if opts.depth_adapter == "dvlora":
            check_values(opts, ("dvlora_warmup_steps",))

    net = DepthNet(encoder=encoder, version=opts.depth_anything_version, res_dsc_blocks=res_dsc_blocks,
                   train_dpt=bool(opts.train_dpt), imagenet_normalize=bool(opts.depth_imagenet_normalize),
                   train_encoder=bool(opts.train_depth_encoder), head_padding=opts.disp_head_padding)
    check_disp_heads_init(opts)
    if opts.depth_anything_ckpt:
        load_depth_anything_checkpoint(net, opts.depth_anything_ckpt, getattr(opts, "disp_heads_init", "random"))
    net.attach_adapters(opts.depth_adapter, rank=opts.adapter_rank, alpha=opts.adapter_alpha,
                        targets=opts.adapter_targets, init=opts.adapter_init,
                        dvlora_warmup_steps=dvlora_switch_step(opts))
    set_depth_execution(net, opts.optimized)
    return freeze_for_training(net)


def build_decomposition_net(opts: argparse.Namespace) -> nn.Module:
    """DecompositionNet from the decomposition options: SAM encoder (``decomp_encoder``), the MedSAM/SAM
    checkpoint loaded strictly before the adapters attach (``medsam_ckpt``), adapters on the last
    ``decomp_adapter_blocks`` blocks, optional Res-DSC, DPT decoder + R/S heads, trainable tensors marked.
    Bad option values raise ValueError naming the option."""
    if opts.decomp_encoder not in SAM_PRESETS:
        raise ValueError(f"option decomp_encoder: {opts.decomp_encoder!r} is not one of {sorted(SAM_PRESETS)}")
    check_values(opts, ("height", "width"))  # the decomposition net works on the depth net's token grid
    encoder = SAMImageEncoder(opts.decomp_encoder)
    depth = encoder.depth
    res_dsc_blocks = _check_blocks("decomp_res_dsc_blocks", opts.decomp_res_dsc_blocks, depth, opts.decomp_encoder)
    if not 0 <= opts.decomp_adapter_blocks <= depth:
        raise ValueError(f"option decomp_adapter_blocks: {opts.decomp_adapter_blocks} is not in 0..{depth}")
    size = list(opts.sam_input_size)
    if len(size) != 2 or any(s <= 0 or s % 16 for s in size):
        raise ValueError(f"option sam_input_size: expected two positive multiples of 16 (H W), got {size}")
    if opts.medsam_ckpt:
        load_sam_encoder(encoder, opts.medsam_ckpt)
    net = DecompositionNet(
        encoder, sam_input_size=size, adapter=opts.decomp_adapter, adapter_rank=opts.decomp_adapter_rank,
        adapter_alpha=opts.decomp_adapter_alpha, adapter_init=opts.adapter_init,
        adapter_blocks=opts.decomp_adapter_blocks, dvlora_warmup_steps=dvlora_switch_step(opts),
        res_dsc_blocks=res_dsc_blocks, decoder_train=opts.decomp_decoder_train,
        optimized=opts.optimized, input_resize=opts.decomp_input_resize, checkpoint_sam=opts.checkpoint_sam)
    if getattr(opts, "sam_attention", "auto") != "auto":
        set_sam_attention(net, opts.optimized, opts.sam_attention)
    return freeze_for_training(net)


def build_pose_net(opts: argparse.Namespace) -> nn.Module:
    """PoseNet (``pose_encoder``), ``pose_ckpt`` loaded strictly: a torchvision ResNet-18 into the encoder (conv1
    duplicated and halved) or a whole pose network (the stand-in). Every parameter trains unless ``train_pose``
    is false (frozen, evaluation mode); ``pose_rotation`` none: translation-only motion."""
    if opts.pose_encoder not in POSE_PRESETS:
        raise ValueError(f"option pose_encoder: {opts.pose_encoder!r} is not one of {sorted(POSE_PRESETS)}")
    norm = getattr(opts, "pose_input_norm", "none")
    if norm not in INPUT_NORMS:
        raise ValueError(f"option pose_input_norm: {norm!r} is not one of {list(INPUT_NORMS)}")
    net = PoseNet(opts.pose_encoder, input_norm=norm, output_scale=getattr(opts, "pose_output_scale", 0.001),
                  frozen=not getattr(opts, "train_pose", True), rotation=getattr(opts, "pose_rotation", "predicted"))
    if opts.pose_ckpt:
        load_pose_checkpoint(net, opts.pose_ckpt)
    return freeze_for_training(net)


def build_adjust_net(opts: argparse.Namespace) -> nn.Module:
    """ShadingAdjustNet Φ_L (3→32→32→32→1, tanh); every parameter trains."""
    return freeze_for_training(ShadingAdjustNet())


def build_networks(opts: argparse.Namespace, names=("depth", "decomposition", "pose", "adjust")
                   ) -> Dict[str, nn.Module]:
    """The networks ``names`` built from ``opts``, in that order (the seeded build order); a network that
    refuses an option value raises ``OptionsError`` naming it."""
    builders = {"depth": build_depth_net, "decomposition": build_decomposition_net,
                "pose": build_pose_net, "adjust": build_adjust_net}
    nets = {}
    for name in names:
        try:
            nets[name] = builders[name](opts)
        except ValueError as exc:  # a network's constructor refusing an option value: a user error
            if isinstance(exc, EndoUFMError):
                raise
            raise OptionsError(f"the options do not build the {name} network: {exc}") from exc
    return nets
