"""DepthNet: Depth Anything (DINOv2 ViT + DPT reassemble/fusion) + adapters + Res-DSC + four disparity heads.

Paper §III-A (docs/paper_vs_code.md). forward(x: B×3×H×W in [0, 1], H and W multiples of 16) →
{("disp", s): B×1×H/2^s×W/2^s sigmoid disparity} for s = 0..3 (``forward(x, scales=(0,))`` computes only
the finest, for inference).

- x is resized (bilinear, align_corners=True) to (H/16·14, W/16·14): an H/16 × W/16 token grid
  (256×320 → 224×280, 16×20). No ImageNet normalisation by default (the authors feed [0, 1]).
- Taps: "v1" = the last 4 blocks, "v2" = the blocks Depth Anything V2 uses (S/B 2,5,8,11; L 4,11,17,23;
  tiny 0..3); after the final norm, patch tokens only, reshaped to B×dim×h×w.
- Res-DSC after the configured blocks acts on the patch tokens (cls untouched); later blocks and the taps
  see its output.
- Fusion outputs path_1..path_4 feed heads 0..3 → scales 0..3.

Submodules (state-dict prefixes): ``encoder`` (the ViT, official ``pretrained.*``), ``depth_head`` (DPT
reassemble + fusion, official ``depth_head.*``), ``res_dsc.<block>``, ``disp_heads.<scale>``.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..options import NUM_OUTPUT_SCALES
from .adapters import Adapter, attach_adapters, find_adapters, merge_adapters
from .dpt import DPT_PRESETS, DepthHead, DPTReassembleFusion
from .res_dsc import ResDSC
from .vit import VIT_PRESETS, DinoVisionTransformer

__all__ = ["DepthNet", "V2_TAPS", "ADAPTER_TARGETS", "depth_taps", "IMAGENET_MEAN", "IMAGENET_STD"]

# the blocks Depth Anything V2's DPT head reads (its intermediate_layer_idx); tiny: every block
V2_TAPS: Dict[str, Tuple[int, ...]] = {
    "vits": (2, 5, 8, 11),
    "vitb": (2, 5, 8, 11),
    "vitl": (4, 11, 17, 23),
    "tiny": (0, 1, 2, 3),
    "standin": (1, 2, 4, 5),
}

# --adapter_targets → linear layers of every ViT block
ADAPTER_TARGETS: Dict[str, Tuple[str, ...]] = {
    "mlp": ("mlp.fc1", "mlp.fc2"),
    "attn": ("attn.qkv",),
    "attn_mlp": ("attn.qkv", "mlp.fc1", "mlp.fc2"),
}

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def depth_taps(encoder: str, version: str, depth: int) -> Tuple[int, ...]:
    """Tapped blocks (0-based) for ``version`` "v1" (last four) or "v2" (V2_TAPS)."""
    if version == "v1":
        if depth < 4:
            raise ValueError(f"depth_anything_version v1 taps the last 4 blocks; {encoder} has only {depth}")
        return tuple(range(depth - 4, depth))
    if version == "v2":
        if encoder not in V2_TAPS:
            raise ValueError(f"depth_anything_version v2: no known tapped blocks for encoder {encoder!r} "
                             f"(known: {sorted(V2_TAPS)})")
        return V2_TAPS[encoder]
    raise ValueError(f"depth_anything_version must be 'v1' or 'v2', got {version!r}")


def resize_to_patch_grid(x: torch.Tensor, patch_size: int, who: str) -> torch.Tensor:
    """B×3×H×W (H, W multiples of 16) → B×3×(H/16·patch)×(W/16·patch), bilinear, align_corners=True: the
    H/16 × W/16 token grid Depth Anything's ViT (patch 14) sees at EndoUFM's input sizes. ``who`` names the
    caller in the error."""
    H, W = x.shape[-2:]
    if H % 16 or W % 16:
        raise ValueError(f"{who}: input height and width must be multiples of 16, got {H}×{W}")
    return F.interpolate(x, size=(H // 16 * patch_size, W // 16 * patch_size), mode="bilinear",
                         align_corners=True)


def token_maps(feats: Sequence[torch.Tensor], grid: Tuple[int, int]) -> List[torch.Tensor]:
    """Patch tokens B×(h·w)×C of each tapped block → feature maps B×C×h×w (what the DPT reads)."""
    return [f.transpose(1, 2).reshape(f.shape[0], f.shape[-1], grid[0], grid[1]) for f in feats]


class DepthNet(nn.Module):
    """Depth network of EndoUFM (see the module docstring).

    Args:
        encoder: ViT size, a key of ``VIT_PRESETS`` (vits, vitb, vitl, tiny).
        version: "v1" or "v2" (which blocks feed the DPT).
        res_dsc_blocks: 0-based blocks followed by a Res-DSC module (bottleneck ``dim // 8``).
        train_dpt: whether ``trainable_parameters()`` includes the reassemble/fusion layers.
        train_encoder: whether ``trainable_parameters()`` includes every ViT weight (full fine-tuning, the
            baseline adapters are compared with; default False: only the adapters' own tensors train).
        imagenet_normalize: normalise the input with ImageNet mean/std before the ViT (Depth Anything's own
            training did; the authors do not: default False).
        head_padding: padding of the disparity heads' 3×3 convs, "zeros" (the authors') or "reflect"
            (``DepthHead``; no border line).
        taps: explicit tapped blocks (overrides ``version``).
    """

    def __init__(self, encoder: str = "vitb", version: str = "v1", res_dsc_blocks: Sequence[int] = (2, 5, 8, 11),
                 train_dpt: bool = False, imagenet_normalize: bool = False, train_encoder: bool = False,
                 taps: Optional[Sequence[int]] = None, res_dsc_bottleneck: Optional[int] = None,
                 head_padding: str = "zeros") -> None:
        super().__init__()
        if encoder not in VIT_PRESETS or encoder not in DPT_PRESETS:
            raise ValueError(f"depth_encoder must be one of {sorted(VIT_PRESETS)}, got {encoder!r}")
        cfg = VIT_PRESETS[encoder]
        self.encoder_name = encoder
        self.version = version
        self.taps = tuple(taps) if taps is not None else depth_taps(encoder, version, cfg.depth)
        if len(self.taps) != 4 or any(not 0 <= t < cfg.depth for t in self.taps):
            raise ValueError(f"DepthNet taps must be 4 block indices in 0..{cfg.depth - 1}, got {list(self.taps)}")
        blocks = [int(b) for b in res_dsc_blocks]
        bad = [b for b in blocks if not 0 <= b < cfg.depth]
        if bad:
            raise ValueError(f"res_dsc_blocks: block(s) {bad} do not exist in {encoder} "
                             f"({cfg.depth} blocks, indices 0..{cfg.depth - 1})")
        if len(set(blocks)) != len(blocks):
            raise ValueError(f"res_dsc_blocks: a block is listed twice: {blocks}")
        late = [b for b in blocks if b > max(self.taps)]
        if late:
            raise ValueError(f"res_dsc_blocks: block(s) {late} come after the last tapped block "
                             f"{max(self.taps)} and would have no effect")
        self.res_dsc_blocks = tuple(sorted(blocks))
        self.train_dpt = bool(train_dpt)
        self.train_encoder = bool(train_encoder)
        self.res_dsc_channels_last = True  # False: the authors' channels-first execution (same outputs)
        self.decoder_channels_last = False  # set by for_inference(): DPT and heads in channels-last format
        self.imagenet_normalize = bool(imagenet_normalize)
        features, out_channels = DPT_PRESETS[encoder]
        bottleneck = res_dsc_bottleneck if res_dsc_bottleneck is not None else cfg.dim // 8

        self.encoder = DinoVisionTransformer(cfg)
        self.res_dsc = nn.ModuleDict({str(b): ResDSC(cfg.dim, bottleneck) for b in self.res_dsc_blocks})
        self.depth_head = DPTReassembleFusion(cfg.dim, features, out_channels)
        self.disp_heads = nn.ModuleList(DepthHead(features, padding_mode=head_padding)
                                        for _ in range(NUM_OUTPUT_SCALES))
        self.register_buffer("_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # ---------------------------------------------------------------------------------------- adapters
    def adapter_linear_names(self, targets: str) -> List[str]:
        """Dotted names (relative to ``encoder``) of the linear layers ``targets`` selects in every block."""
        if targets not in ADAPTER_TARGETS:
            raise ValueError(f"adapter_targets must be one of {sorted(ADAPTER_TARGETS)}, got {targets!r}")
        return [f"blocks.{i}.{leaf}" for i in range(self.encoder.depth) for leaf in ADAPTER_TARGETS[targets]]

    def attach_adapters(self, kind: str, rank: int = 4, alpha: float = 4.0, targets: str = "mlp",
                        init: str = "kaiming_uniform", dvlora_warmup_steps: int = 20000) -> Dict[str, Adapter]:
        """Wrap the ``targets`` linears of every ViT block with adapters of ``kind`` (see adapters.py)."""
        return attach_adapters(self.encoder, self.adapter_linear_names(targets), kind, rank, alpha, init,
                               dvlora_warmup_steps)

    def adapters(self) -> Dict[str, Adapter]:
        return find_adapters(self.encoder)

    def for_inference(self, channels_last: bool = True) -> "DepthNet":
        """Fold every adapter into its base linear (``merge_adapters``: the ViT becomes a plain ViT, no
        adapter latency), switch to eval mode and stop gradients; with ``channels_last`` run the DPT
        reassemble/fusion layers and the heads in the channels-last memory format (faster convolutions on
        CPUs and tensor cores). In place, returns ``self``. Outputs are unchanged (to float rounding); call it
        on a loaded model, not on one that trains on."""
        merge_adapters(self.encoder)
        self.eval()
        self.requires_grad_(False)
        if channels_last:
            self.depth_head.to(memory_format=torch.channels_last)
            self.disp_heads.to(memory_format=torch.channels_last)
        self.decoder_channels_last = bool(channels_last)
        return self

    # ------------------------------------------------------------------------------------ training API
    def trainable_parameters(self) -> List[nn.Parameter]:
        """Adapter tensors (their own lists), Res-DSC, the four heads, reassemble/fusion if train_dpt, and
        every ViT weight if train_encoder."""
        params: List[nn.Parameter] = []
        if self.train_encoder:
            params.extend(self.encoder.parameters())
        for adapter in self.adapters().values():
            params.extend(adapter.trainable_parameters())
        params.extend(self.res_dsc.parameters())
        params.extend(self.disp_heads.parameters())
        if self.train_dpt:
            params.extend(self.depth_head.parameters())
        seen, unique = set(), []
        for p in params:
            if id(p) not in seen:
                seen.add(id(p))
                unique.append(p)
        return unique

    def set_step(self, step: int) -> None:
        for adapter in self.adapters().values():
            adapter.set_step(step)

    def pretrained_tensors(self) -> List[torch.Tensor]:
        """The tensors an official Depth Anything file provides: the ViT (adapted layers' ``base`` included)
        and the DPT reassemble/fusion; not the adapters' own tensors, Res-DSC or the four heads."""
        own = {id(p) for a in self.adapters().values() for p in a.own_parameters()}
        return [t for m in (self.encoder, self.depth_head) for t in (*m.parameters(), *m.buffers())
                if id(t) not in own]

    def parameter_breakdown(self) -> Dict[str, Dict[str, int]]:
        """Parameter counts per part: {"vit", "adapters", "res_dsc", "dpt", "heads"} → {"total", "trainable"}.

        "vit" excludes adapter tensors but includes the wrapped base layers.
        """
        adapter_params = {id(p): p for a in self.adapters().values()
                          for n, p in a.named_parameters() if not n.startswith("base.")}
        vit_params = [p for p in self.encoder.parameters() if id(p) not in adapter_params]
        parts = {"vit": vit_params, "adapters": list(adapter_params.values()),
                 "res_dsc": list(self.res_dsc.parameters()), "dpt": list(self.depth_head.parameters()),
                 "heads": list(self.disp_heads.parameters())}
        return {k: {"total": sum(p.numel() for p in v), "trainable": sum(p.numel() for p in v if p.requires_grad)}
                for k, v in parts.items()}

    # ---------------------------------------------------------------------------------------- forward
    def _after_block(self, index: int, tokens: torch.Tensor, grid: Tuple[int, int]) -> torch.Tensor:
        key = str(index)
        if key not in self.res_dsc:
            return tokens
        B, _, C = tokens.shape
        h, w = grid
        cls, patches = tokens[:, :1], tokens[:, 1:]
        if self.res_dsc_channels_last:  # same maths, no channels-first copies (ResDSC.forward_channels_last)
            patches = self.res_dsc[key].forward_channels_last(patches.reshape(B, h, w, C)).reshape(B, h * w, C)
        else:  # the authors' execution: tokens → B×C×h×w → Res-DSC → tokens
            patches = patches.transpose(1, 2).reshape(B, C, h, w)
            patches = self.res_dsc[key](patches).flatten(2).transpose(1, 2)
        return torch.cat((cls, patches), dim=1)

    def forward(self, x: torch.Tensor, scales: Optional[Sequence[int]] = None
                ) -> Dict[Tuple[str, int], torch.Tensor]:
        """``scales``: the disparity scales to compute (default all four; inference needs only ``(0,)``,
        which skips the three coarser heads — the encoder and fusion run in full either way)."""
        wanted = tuple(range(NUM_OUTPUT_SCALES)) if scales is None else tuple(int(s) for s in scales)
        bad = [s for s in wanted if not 0 <= s < NUM_OUTPUT_SCALES]
        if bad or not wanted:
            raise ValueError(f"DepthNet: scales must be a non-empty subset of 0..{NUM_OUTPUT_SCALES - 1}, got "
                             f"{list(wanted)}")
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"DepthNet expects B×3×H×W images, got {tuple(x.shape)}")
        x = resize_to_patch_grid(x, self.encoder.patch_size, "DepthNet")
        if self.imagenet_normalize:
            x = (x - self._mean) / self._std
        feats, grid = self.encoder.get_intermediate_layers(x, self.taps, after_block=self._after_block)
        maps = token_maps(feats, grid)
        if self.decoder_channels_last:
            maps = [m.contiguous(memory_format=torch.channels_last) for m in maps]
        paths = self.depth_head(maps)
        return {("disp", s): self.disp_heads[s](paths[s]).contiguous() for s in wanted}
