"""PoseNet: ResNet-18 on two stacked frames + monodepth2's pose decoder (IID-SfMLearner / AF-SfMLearner).

The encoder is torchvision's ResNet (built as monodepth2's ``ResNetMultiImageInput``), so it has its key
layout (``conv1``, ``bn1``, ``layer1..4.N.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}``), with a 6-channel
``conv1`` so that an ImageNet ``resnet18-*.pth`` loads
(``endoufm.networks.pretrained.resnet``: conv1 duplicated along the input channels and halved). No input
normalisation (as the authors' IID-SfMLearner lineage).

Decoder (monodepth2 ``PoseDecoder`` with ``num_input_features=1, num_frames_to_predict_for=2``, the way
monodepth2 / IID-SfMLearner / EndoUFM instantiate it): Conv1×1(512→256)+ReLU, Conv3×3(256→256)+ReLU,
Conv3×3(256→256)+ReLU, Conv1×1(256→12), spatial mean, ×0.001. The 12 outputs are 2 frames × 6 (view
``B×2×1×6``); the trainers use only frame 0 (``axisangle[:, 0]``, ``translation[:, 0]``), so the second 6
are computed and never used (their weights get no gradient) — kept for parity with the authors' model.
That model also keeps torchvision's unused ``fc`` (512→1000, 513,000 parameters: 13,013,492 in all);
ours drops it (12,500,492) and the loader ignores ``fc.*`` by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

import torch
from torch import nn
from torchvision import models as tv_models
from torchvision.models.resnet import BasicBlock

from .resnet_depth import normalise_input

__all__ = ["PoseEncoderConfig", "POSE_PRESETS", "POSE_ROTATIONS", "BasicBlock", "ResNetPairEncoder", "PoseDecoder", "PoseNet"]


@dataclass(frozen=True)
class PoseEncoderConfig:
    """ResNet with BasicBlocks: ``base_width`` channels after conv1, doubled per stage; decoder width
    ``decoder_width`` (256 for ResNet-18, scaled with the base width for test models)."""

    base_width: int = 64
    layers: Tuple[int, int, int, int] = (2, 2, 2, 2)
    decoder_width: int = 256
    num_input_frames: int = 2


POSE_PRESETS: Dict[str, PoseEncoderConfig] = {
    "resnet18": PoseEncoderConfig(base_width=64, decoder_width=256),
    "tiny": PoseEncoderConfig(base_width=16, decoder_width=64),
}

POSE_ROTATIONS = ("predicted", "none")
"""``--pose_rotation``: the decoder's axis-angle is the motion's rotation (the paper), or the motion is the predicted
translation alone (docs/training.md, "The pose stand-in's rotation on the lit scene")."""


class ResNetPairEncoder(tv_models.ResNet):
    """torchvision's ResNet (BasicBlocks, its own key names) on ``num_input_frames`` stacked RGB frames, as
    monodepth2's ``ResNetMultiImageInput``: ``conv1`` takes ``3·n`` channels; no ``avgpool``/``fc``.

    ``forward(x: B×3n×H×W) -> B×8·base×H/32×W/32`` (the last stage; 512 channels for ResNet-18).
    Stage widths are ``base, 2·base, 4·base, 8·base`` (64… for ResNet-18, smaller for test models).
    Initialisation as torchvision (kaiming-normal fan_out convs, BN 1/0).
    """

    def __init__(self, config: PoseEncoderConfig) -> None:
        nn.Module.__init__(self)  # not ResNet.__init__: that would build (and initialise) a full ResNet-18 first
        self.config = config
        w = config.base_width
        self.num_ch_enc = [w, w, 2 * w, 4 * w, 8 * w]
        # the attributes ResNet._make_layer reads (torchvision's defaults for BasicBlock ResNets)
        self._norm_layer, self.dilation, self.groups, self.base_width, self.inplanes = nn.BatchNorm2d, 1, 1, 64, w
        self.conv1 = nn.Conv2d(3 * config.num_input_frames, w, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        for stage, (blocks, stride) in enumerate(zip(config.layers, (1, 2, 2, 2))):
            self.add_module(f"layer{stage + 1}", self._make_layer(BasicBlock, w * 2 ** stage, blocks, stride))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def features(self, x: torch.Tensor) -> List[torch.Tensor]:
        """All five feature maps (monodepth2 order): conv1 (H/2), layer1 (H/4) … layer4 (H/32)."""
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)[-1]


class PoseDecoder(nn.Module):
    """monodepth2's PoseDecoder (1 input feature, 2 frames predicted, frame 0 used), ×0.001.

    ``forward(f: B×C×h×w) -> (axisangle B×3, translation B×3)`` for frame 0 of the 2 predicted.
    """

    num_frames_to_predict_for = 2

    def __init__(self, in_channels: int, width: int = 256, output_scale: float = 0.001) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(in_channels, width, 1)
        self.pose_0 = nn.Conv2d(width, width, 3, 1, 1)
        self.pose_1 = nn.Conv2d(width, width, 3, 1, 1)
        self.pose_2 = nn.Conv2d(width, 6 * self.num_frames_to_predict_for, 1)
        self.relu = nn.ReLU()
        self.output_scale = output_scale

    def raw(self, f: torch.Tensor) -> torch.Tensor:
        """The 12 scaled outputs ``B×2×6`` (frame, [axis-angle, translation])."""
        out = self.relu(self.squeeze(f))
        out = self.relu(self.pose_0(out))
        out = self.relu(self.pose_1(out))
        out = self.pose_2(out).mean(3).mean(2)
        return self.output_scale * out.view(-1, self.num_frames_to_predict_for, 6)

    def forward(self, f: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        out = self.raw(f)[:, 0]
        return out[:, :3], out[:, 3:]


class PoseNet(nn.Module):
    """``PoseNet(a, b)`` on two ``B×3×H×W`` frames in [0, 1] → ``(axisangle B×3, translation B×3)``.

    The caller orders the pair (monodepth2: ``[I_f, I_0]`` for f < 0, then invert; ``[I_0, I_f]`` for f > 0).
    Every parameter trains, unless ``frozen`` (``--train_pose false``): then none does and the network stays in
    evaluation mode while the others train (its BatchNorm keeps the statistics it was pretrained with; docs/
    standin.md, "The pose stand-in"). ``input_norm``: "none" ([0, 1] frames, IID-SfMLearner / EndoUFM) or "monodepth2"
    (``(x − 0.45) / 0.225``, monodepth2's ResnetEncoder, for pose files of repositories that keep it).
    ``output_scale``: the decoder's output factor (0.001 IID-/AF-SfMLearner; monodepth2 0.01). ``rotation``:
    "predicted" (the paper) or "none": the axis-angle returned is zero (no gradient reaches the decoder's rotation
    outputs), so every caller — the training step, ``evaluate_pose.py``, the benchmarks — gets the translation-only
    motion the run was trained with.
    """

    def __init__(self, config: "PoseEncoderConfig | str" = "resnet18", input_norm: str = "none",
                 output_scale: float = 0.001, frozen: bool = False, rotation: str = "predicted") -> None:
        super().__init__()
        if rotation not in POSE_ROTATIONS:
            raise ValueError(f"pose rotation {rotation!r} is not one of {list(POSE_ROTATIONS)}")
        self.rotation = rotation
        self.frozen = bool(frozen)
        self.whole_pretrained = False  # set by pretrained.resnet.load_pose_checkpoint for a whole pose-net file
        normalise_input(torch.zeros(1), input_norm)  # checks the value
        self.input_norm = input_norm
        if isinstance(config, str):
            if config not in POSE_PRESETS:
                raise ValueError(f"unknown pose encoder preset {config!r}; expected one of {sorted(POSE_PRESETS)}")
            config = POSE_PRESETS[config]
        self.config = config
        self.encoder = ResNetPairEncoder(config)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1], config.decoder_width, output_scale)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        if a.shape != b.shape or a.dim() != 4 or a.shape[1] != 3:
            raise ValueError(f"PoseNet expects two B×3×H×W frames of one shape, got {tuple(a.shape)} and "
                             f"{tuple(b.shape)}")
        axisangle, translation = self.decoder(self.encoder(normalise_input(torch.cat([a, b], dim=1), self.input_norm)))
        if self.rotation == "none":
            axisangle = torch.zeros_like(axisangle)
        return axisangle, translation

    def train(self, mode: bool = True) -> "PoseNet":
        """``nn.Module.train``; a frozen pose net stays in evaluation mode."""
        return super().train(mode and not self.frozen)

    def trainable_parameters(self) -> List[nn.Parameter]:
        return [] if self.frozen else list(self.parameters())

    def pretrained_tensors(self) -> List[torch.Tensor]:
        """The weights the ``--pose_ckpt`` file provides: the encoder's parameters for a torchvision ResNet file,
        every parameter for a whole pose network (the stand-in). BatchNorm statistics are not among them (they
        change in training), so a checkpoint keeps them."""
        return list(self.parameters()) if self.whole_pretrained else list(self.encoder.parameters())

    def set_step(self, step: int) -> None:
        """No phase-dependent tensors."""
