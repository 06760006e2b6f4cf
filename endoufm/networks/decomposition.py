"""DecompositionNet (paper §III-B): SAM/MedSAM encoder + adapters + DPT-style decoder + reflectance/shading heads.

As the authors' code (paper §III-A; docs/paper_vs_code.md):

- input ``B×3×H×W`` in [0, 1]; it is resized (bilinear, align_corners=True) first to the depth network's
  internal size (H/16·14 × W/16·14, e.g. 224×280) and then to ``sam_input_size`` (1024×1024: aspect
  distorted, no mean/std, as MedSAM's preprocessing minus its min-max). ``input_resize="direct"`` resizes
  once (the paper's description);
- taps: raw outputs of the last 4 SAM blocks, each ``B×h'×w'×C`` resized (bilinear, align_corners=True) to
  the depth network's token grid H/16×W/16 and fed channels-first to ``DPTReassembleFusion`` with the depth
  network's configuration (``DPT_PRESETS["vitb"]`` for SAM ViT-B);
- heads on path_1 (H/2×W/2) and the input frame: up ×2 (bilinear, align_corners=True) → Conv3×3(F→16) → ReLU;
  Conv3×3(3→16)(image) → ReLU; concat → Conv1×1(32→3 | 1) → sigmoid = reflectance R | shading S;
- adapters on ``mlp.lin1``/``mlp.lin2`` of the last ``adapter_blocks`` blocks (RVLoRA r4 on blocks 9–11:
  92,160 trainable parameters); optional Res-DSC after ``res_dsc_blocks`` (paper ablation; ref: none);
- ``decoder_train="heads"`` reproduces the authors' quirk: reassemble/fusion random and frozen, only the two
  heads (and adapters) train; ``"all"`` trains the decoder too.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from .adapters import Adapter, attach_adapters, find_adapters
from .dpt import DPT_PRESETS, DPTReassembleFusion
from .res_dsc import ResDSC
from .sam_encoder import SAM_PRESETS, SAMImageEncoder, call_recomputing_input

__all__ = ["DECOMP_DPT_PRESETS", "DECODER_TRAIN_MODES", "INPUT_RESIZE_MODES", "DecompositionHead",
           "TokenResDSC", "DecompositionNet"]

# SAM encoder preset -> DPT preset of the matching depth network
DECOMP_DPT_PRESETS: Dict[str, str] = {"sam_vit_b": "vitb", "tiny": "tiny", "standin": "standin"}
DECODER_TRAIN_MODES = ("heads", "all")
INPUT_RESIZE_MODES = ("reference", "direct")
DEPTH_PATCH, DEPTH_TOKEN_STRIDE = 14, 16  # depth net: 14-px patches on a grid of one token per 16 input px


def _upsample(path_1: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(path_1, size=tuple(size), mode="bilinear", align_corners=True)


class DecompositionHead(nn.Module):
    """``forward(path_1 B×F×h×w, image B×3×H×W) -> B×out×H×W`` in (0, 1).

    ``feature_conv``: bilinear resize to H×W (align_corners=True; ×2 for path_1) → Conv3×3(F→hidden) → ReLU;
    ``image_conv``: Conv3×3(3→hidden) → ReLU; ``out_conv``: Conv1×1(2·hidden→out) on the concat → sigmoid.
    """

    def __init__(self, features: int, out_channels: int, hidden: int = 16) -> None:
        super().__init__()
        self.feature_conv = nn.Conv2d(features, hidden, kernel_size=3, padding=1)
        self.image_conv = nn.Conv2d(3, hidden, kernel_size=3, padding=1)
        self.out_conv = nn.Conv2d(2 * hidden, out_channels, kernel_size=1)

    def forward(self, path_1: torch.Tensor, image: torch.Tensor, upsampled: Optional[torch.Tensor] = None,
                recompute_upsampled: bool = False) -> torch.Tensor:
        """``upsampled``: ``path_1`` already resized to H×W (both heads share it); computed when None.
        ``recompute_upsampled``: ``feature_conv`` keeps ``path_1`` (4× smaller) instead of the resized map
        for its backward and resizes again there (same values)."""
        up = upsampled
        if up is None:
            up = _upsample(path_1, image.shape[-2:])
        if (recompute_upsampled and torch.is_grad_enabled() and up.is_contiguous() and up.storage_offset() == 0
                and (up.requires_grad or self.feature_conv.weight.requires_grad)):
            size = tuple(image.shape[-2:])
            conv = call_recomputing_input(self.feature_conv, up, path_1, lambda p: _upsample(p, size))
        else:
            conv = self.feature_conv(up)
        feat = F.relu(conv)
        img = F.relu(self.image_conv(image))
        return torch.sigmoid(self.out_conv(torch.cat([feat, img], dim=1)))


class TokenResDSC(ResDSC):
    """``ResDSC`` applied to channels-last SAM tokens: ``B×h×w×C -> B×h×w×C`` (same parameter names)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_channels_last(x)


def _preset_name(encoder: SAMImageEncoder) -> Optional[str]:
    for name, cfg in SAM_PRESETS.items():
        if cfg == encoder.config:
            return name
    return None


class DecompositionNet(nn.Module):
    """``DecompositionNet(x B×3×H×W in [0,1]) -> (reflectance B×3×H×W, shading B×1×H×W)``, both sigmoid.

    H, W: multiples of 16. ``encoder``: a ``SAM_PRESETS`` name or a built (possibly pretrained-loaded)
    ``SAMImageEncoder``; adapters are attached here. ``dpt_preset``: DPT configuration (default: the one
    matching the encoder preset, ``DECOMP_DPT_PRESETS``). ``optimized``: true =
    ``"auto"`` SAM attention (the blocked exact kernel on the CPU, the augmented-q/k fused kernel on CUDA) and
    no neck; false = the authors' execution (plain attention, neck computed and discarded); same outputs.
    """

    def __init__(self, encoder: Union[str, SAMImageEncoder] = "sam_vit_b",
                 sam_input_size: Sequence[int] = (1024, 1024), adapter: str = "rvlora", adapter_rank: int = 4,
                 adapter_alpha: float = 4.0, adapter_init: str = "kaiming_uniform", adapter_blocks: int = 3,
                 dvlora_warmup_steps: int = 20000, res_dsc_blocks: Sequence[int] = (),
                 decoder_train: str = "heads", dpt_preset: Optional[str] = None, optimized: bool = True,
                 input_resize: str = "reference", checkpoint_sam: bool = False) -> None:
        super().__init__()
        if isinstance(encoder, str):
            encoder = SAMImageEncoder(encoder)
        self.encoder = encoder
        depth, dim = encoder.depth, encoder.embed_dim
        if dpt_preset is None:
            preset = _preset_name(encoder)
            if preset is None:
                raise ValueError("DecompositionNet: the SAM encoder is no SAM_PRESETS entry; pass dpt_preset")
            dpt_preset = DECOMP_DPT_PRESETS[preset]
        if dpt_preset not in DPT_PRESETS:
            raise ValueError(f"unknown DPT preset {dpt_preset!r}; expected one of {sorted(DPT_PRESETS)}")
        size = tuple(int(s) for s in sam_input_size)
        p = encoder.config.patch_size
        if len(size) != 2 or min(size) <= 0 or size[0] % p or size[1] % p:
            raise ValueError(f"sam_input_size must be two positive multiples of {p} (H W), got {list(sam_input_size)}")
        if decoder_train not in DECODER_TRAIN_MODES:
            raise ValueError(f"decomp_decoder_train must be one of {DECODER_TRAIN_MODES}, got {decoder_train!r}")
        if input_resize not in INPUT_RESIZE_MODES:
            raise ValueError(f"input_resize must be one of {INPUT_RESIZE_MODES}, got {input_resize!r}")
        if not 0 <= int(adapter_blocks) <= depth:
            raise ValueError(f"decomp_adapter_blocks must be in 0..{depth}, got {adapter_blocks}")
        bad = [i for i in res_dsc_blocks if not 0 <= i < depth]
        if bad:
            raise ValueError(f"decomp_res_dsc_blocks {bad} out of range for a {depth}-block SAM encoder")
        self.sam_input_size: Tuple[int, int] = size
        self.decoder_train = decoder_train
        self.input_resize = input_resize
        self.tap_blocks: Tuple[int, ...] = tuple(range(depth - 4, depth))
        encoder.checkpoint_blocks = bool(checkpoint_sam)

        adapted = [f"blocks.{i}.mlp.{name}" for i in range(depth - int(adapter_blocks), depth)
                   for name in ("lin1", "lin2")]
        attach_adapters(encoder, adapted if adapter != "none" else [], adapter, adapter_rank, adapter_alpha,
                        adapter_init, dvlora_warmup_steps)
        self.res_dsc = nn.ModuleDict({str(i): TokenResDSC(dim, dim // 8) for i in sorted(set(res_dsc_blocks))})

        features, out_channels = DPT_PRESETS[dpt_preset]
        self.decoder = DPTReassembleFusion(dim, features, out_channels)
        self.reflectance_head = DecompositionHead(features, 3)
        self.shading_head = DecompositionHead(features, 1)
        self.optimized = optimized

    # ----------------------------------------------------------------------------------------------

    @property
    def optimized(self) -> bool:
        return self._optimized

    @optimized.setter
    def optimized(self, flag: bool) -> None:
        """True: memory-lean exact attention (``"auto"``: blocked on the CPU, fused on CUDA), neck skipped,
        the MLPs' GELU outputs / LayerNorm'd inputs and the heads' upsampled path_1 recomputed in backward
        instead of kept, that upsampling done once for both heads;
        False: the authors' execution (plain attention, neck run, everything kept)."""
        self._optimized = bool(flag)
        self.encoder.set_attention("auto" if self._optimized else "plain")
        self.encoder.recompute_mlp_activation = self._optimized

    def adapters(self) -> Dict[str, Adapter]:
        return find_adapters(self.encoder)

    def trainable_parameters(self) -> List[nn.Parameter]:
        """Adapter tensors, Res-DSC, both heads, and the DPT decoder when ``decoder_train == "all"`` (less
        ``scratch.refinenet4.resConfUnit1``, which the forward never uses)."""
        params: List[nn.Parameter] = []
        for adapter in self.adapters().values():
            params += adapter.trainable_parameters()
        params += list(self.res_dsc.parameters())
        if self.decoder_train == "all":
            # refinenet4.resConfUnit1 exists (Depth Anything's key layout) but is never used: no gradient
            unused = {id(p) for p in self.decoder.scratch.refinenet4.resConfUnit1.parameters()}
            params += [p for p in self.decoder.parameters() if id(p) not in unused]
        params += list(self.reflectance_head.parameters()) + list(self.shading_head.parameters())
        return params

    def set_step(self, step: int) -> None:
        for adapter in self.adapters().values():
            adapter.set_step(step)

    def pretrained_tensors(self) -> List[torch.Tensor]:
        """The tensors a SAM / MedSAM file provides: the image encoder (adapted layers' ``base`` included);
        not the adapters' own tensors, Res-DSC, the (randomly initialised) DPT decoder or the heads."""
        own = {id(p) for a in self.adapters().values() for p in a.own_parameters()}
        return [t for t in (*self.encoder.parameters(), *self.encoder.buffers()) if id(t) not in own]

    def sam_input(self, x: torch.Tensor) -> torch.Tensor:
        """The encoder input ``B×3×sam_H×sam_W``: the authors' double resize (via the depth net's
        H/16·14×W/16·14) or a single one (``input_resize="direct"``); bilinear, align_corners=True."""
        H, W = x.shape[-2:]
        if self.input_resize == "reference":
            mid = (H // DEPTH_TOKEN_STRIDE * DEPTH_PATCH, W // DEPTH_TOKEN_STRIDE * DEPTH_PATCH)
            if mid != (H, W):
                x = F.interpolate(x, size=mid, mode="bilinear", align_corners=True)
        if tuple(x.shape[-2:]) != self.sam_input_size:
            x = F.interpolate(x, size=self.sam_input_size, mode="bilinear", align_corners=True)
        return x

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"DecompositionNet expects B×3×H×W images, got shape {tuple(x.shape)}")
        H, W = x.shape[-2:]
        if H % DEPTH_TOKEN_STRIDE or W % DEPTH_TOKEN_STRIDE:
            raise ValueError(f"DecompositionNet input {H}x{W}: height and width must be multiples of "
                             f"{DEPTH_TOKEN_STRIDE}")
        grid = (H // DEPTH_TOKEN_STRIDE, W // DEPTH_TOKEN_STRIDE)
        hooks = {int(i): m for i, m in self.res_dsc.items()}
        out = self.encoder(self.sam_input(x), block_indices=self.tap_blocks, compute_neck=not self.optimized,
                           after_block=hooks)
        maps = []
        for tokens in out.blocks:
            fmap = tokens.permute(0, 3, 1, 2)
            if tuple(fmap.shape[-2:]) != grid:
                fmap = F.interpolate(fmap, size=grid, mode="bilinear", align_corners=True)
            maps.append(fmap)
        path_1 = self.decoder(maps)[0]
        if not self.optimized:
            return self.reflectance_head(path_1, x), self.shading_head(path_1, x)
        up = _upsample(path_1, x.shape[-2:])  # one resize for both heads (the authors resize in each head)
        return (self.reflectance_head(path_1, x, up, recompute_upsampled=True),
                self.shading_head(path_1, x, up, recompute_upsampled=True))
