"""The ball detector of the paper: a ~13k-parameter depthwise-separable feature extractor and two
fully connected heads (ball / no ball, and the ball's x, y, r inside the patch).

Layout of the extractor for a 32x32 patch (12 depthwise-separable layers, 3 stages, each
ending in a 2x2 max pool):

    stage 1 @ 32x32: conv1 3->8, conv2 8->16                      -> pool -> 16x16
    stage 2 @ 16x16: conv3 16->32, 3 residual 32->32 layers       -> pool -> 8x8
    stage 3 @  8x8 : 6 residual 32->32 layers                     -> pool -> 32x4x4

The paper fixes the layers, not where the pools go; this grouping keeps the cheap stem at full
resolution and gives the backbone two resolutions to work at.

Each layer is a 3x3 depthwise conv then a 1x1 pointwise conv, both without bias, then a
normalisation layer (whose affine shift plays the bias's part) and ReLU; the nine 32->32
layers add their input before the ReLU. Normalisation defaults to GroupNorm: it keeps no
running statistics, so train and eval behave alike, results do not depend on the batch size
(P x K triplet batches, MAML support sets of a few patches) and ``torch.func.functional_call``
needs no buffer juggling. BatchNorm is available as ``norm="batch"``.

The model takes raw RGB values (0..255, uint8 or float, [N, 3, S, S]) and normalises them
itself with fixed mean / std, so a deployed model needs no separate preprocessing.

Speed (``benchmarks/train_throughput.py``; same function and parameters as the plain layers,
only the order of floating-point operations differs):

* Activations run in channels_last memory format (no NCHW <-> NHWC copies between layers): on
  the CPU torch's depthwise convs and pools are much faster so.
* In training on the CPU (``pipeline.training.fit``, ``train.fused_kernels``) the loop swaps each
  separable layer and the pretext decoder for fused C++ twins (``pipeline.kernels``): one
  per-sample pass over cache-resident data instead of five or six torch kernels (each a memory
  pass over the batch, and oneDNN convs cost ~50 us per call before any work). This module
  knows nothing of them.
* The residual add is in place on the norm's output (whose backward needs its input only) and
  ReLU is in place.
* The last layer of each stage leaves its ReLU to the stage, which applies it after the max
  pool: ``relu(maxpool(x)) == maxpool(relu(x))`` and the gradients agree too (the argmax of a
  window with a positive maximum is the same; a window without one gets no gradient either
  way), on a quarter of the elements.
* ``pipeline.training.make_optimizer`` uses the fused AdamW (one kernel for all tensors).

Against the same layers as a plain NCHW nn.Sequential with the same GroupNorm and torch's
default AdamW (2-core CPU, 2 threads, batches 64-512, the detector and the three pretext
models; the table is in the benchmark's docstring): 2.15-3.43x (geometric means 2.61x and
2.52x in two runs) with the fused kernels, 1.41-1.97x (1.60x) without them.

Tried and not kept: fusing depthwise and pointwise into one dense 3x3 conv (slower for every
layer but the 3-channel first one); a depthwise conv with a hand-written backward (input
gradient as the flipped-kernel conv: ~1%); GroupNorm statistics from per-sample Gram matrices
fused into the pointwise matmul (slower at 32 channels); a max pool from four strided views
(backward 2x slower); sub-pixel convs for the decoders' transposed convs, NCHW decoders, a
padded 8->3 output conv (all slower); the 1x1 conv as ``F.linear`` over the NHWC rows (slower);
glibc malloc thresholds (helped both sides alike); torch.compile (51 s to compile, then slower
than eager on this CPU); splitting the batch over threads that each run one core (~15%).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

NORMS = ("group", "batch")


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild the model; stored with every checkpoint."""

    patch_size: int = 32  # input side in pixels; a multiple of 8 (three 2x2 pools)
    channels: tuple[int, int, int] = (8, 16, 32)  # outputs of conv1..conv3; the backbone keeps the last
    backbone_layers: int = 9  # residual layers after conv3: a third in stage 2, the rest in stage 3
    norm: str = "group"  # "group" (no running statistics) or "batch"
    norm_groups: int = 4  # GroupNorm groups per layer
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # RGB, 0..255 scale (ImageNet)
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    classifier_hidden: tuple[int, ...] = (128, 32)
    regressor_hidden: tuple[int, ...] = (512, 128)

    def __post_init__(self):
        problems = self.validate()
        if problems:
            raise ValueError("invalid model config: " + "; ".join(problems))

    def validate(self) -> list[str]:
        problems = []
        if self.patch_size < 8 or self.patch_size % 8:
            problems.append(f"patch_size: must be a positive multiple of 8, got {self.patch_size}")
        if len(self.channels) != 3 or min(self.channels) < 1:
            problems.append(f"channels: must be three positive numbers, got {self.channels}")
        if self.backbone_layers < 0:
            problems.append(f"backbone_layers: must be >= 0, got {self.backbone_layers}")
        if self.norm not in NORMS:
            problems.append(f"norm: must be one of {NORMS}, got {self.norm!r}")
        elif self.norm == "group" and any(c % self.norm_groups for c in self.channels):
            problems.append(f"norm_groups: {self.norm_groups} must divide every channel count {self.channels}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            problems.append("mean/std: must be three values each, std > 0")
        return problems

    @property
    def feature_dim(self) -> int:
        """Length of the flattened feature map (512 for a 32x32 patch)."""
        return self.channels[-1] * (self.patch_size // 8) ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        """Inverse of ``to_dict``; unknown keys are an error (a config from another program)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def _norm(config: ModelConfig, channels: int) -> nn.Module:
    if config.norm == "group":
        return nn.GroupNorm(config.norm_groups, channels)
    return nn.BatchNorm2d(channels)


class SeparableConv(nn.Module):
    """3x3 depthwise (stride 1, pad 1) + 1x1 pointwise, normalisation, ReLU; optional residual.

    ``act=False`` leaves the ReLU out: the last layer of a stage, whose ReLU the stage applies
    after its max pool instead (ReLU and max commute, gradients included; a quarter of the work).
    """

    def __init__(self, config: ModelConfig, cin: int, cout: int, residual: bool = False, act: bool = True):
        super().__init__()
        assert not residual or cin == cout, "a residual layer keeps the channel count"
        self.depthwise = nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False)
        self.pointwise = nn.Conv2d(cin, cout, 1, bias=False)
        self.norm = _norm(config, cout)
        self.residual = residual
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm(self.pointwise(self.depthwise(x)))
        if self.residual:
            y = y.add_(x)  # in place: the norm's backward needs its input, not its output
        return F.relu(y, inplace=True) if self.act else y


class FeatureExtractor(nn.Module):
    """Raw RGB patches [N, 3, S, S] (0..255) -> feature map [N, C, S/8, S/8] (32x4x4 for S=32)."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        c1, c2, c3 = config.channels
        split = config.backbone_layers // 3
        res = [SeparableConv(config, c3, c3, residual=True) for _ in range(config.backbone_layers)]
        layers = [
            [SeparableConv(config, 3, c1), SeparableConv(config, c1, c2)],
            [SeparableConv(config, c2, c3), *res[:split]],
            res[split:],
        ]
        for stage in layers:
            if stage:
                stage[-1].act = False  # ReLU after the pool: relu(maxpool(x)) == maxpool(relu(x))
        self.stages = nn.ModuleList(
            nn.Sequential(*stage, nn.MaxPool2d(2), *([nn.ReLU(inplace=True)] if stage else [])) for stage in layers)
        # Fixed input normalisation folded into one multiply-add: x * scale + shift.
        mean = torch.tensor(config.mean).view(1, 3, 1, 1)
        std = torch.tensor(config.std).view(1, 3, 1, 1)
        self.register_buffer("scale", 1.0 / std, persistent=False)
        self.register_buffer("shift", -mean / std, persistent=False)
        self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = torch.addcmul(self.shift, images.float(), self.scale)
        x = x.contiguous(memory_format=torch.channels_last)
        for stage in self.stages:
            x = stage(x)
        return x


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ClassificationHead(nn.Module):
    """Flattened features -> ball logit [N] (512->128->32->1: 69,825 parameters)."""

    def __init__(self, in_features: int = 512, hidden: tuple[int, ...] = (128, 32)):
        super().__init__()
        self.net = _mlp([in_features, *hidden, 1])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features.flatten(1))[:, 0]


class RegressionHead(nn.Module):
    """Flattened features -> (x, y, r) [N, 3] as fractions of the patch side
    (512->512->128->3: 328,707 parameters).

    A sigmoid bounds the output to 0..1: centres lie inside the patch and radii below its side by
    construction of the patches, so nothing valid is cut off and nothing absurd can come out.
    """

    def __init__(self, in_features: int = 512, hidden: tuple[int, ...] = (512, 128)):
        super().__init__()
        self.net = _mlp([in_features, *hidden, 3])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(features.flatten(1)))


class BallDetector(nn.Module):
    """Feature extractor + both heads: raw RGB patches -> (ball logits [N], xyr [N, 3])."""

    def __init__(self, config: ModelConfig | None = None, extractor: FeatureExtractor | None = None):
        super().__init__()
        config = config or (extractor.config if extractor is not None else ModelConfig())
        if extractor is not None and extractor.config != config:
            raise ValueError("the extractor was built with another config than the detector's")
        self.config = config
        self.extractor = extractor or FeatureExtractor(config)
        self.classifier = ClassificationHead(config.feature_dim, config.classifier_hidden)
        self.regressor = RegressionHead(config.feature_dim, config.regressor_hidden)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.extractor(images)
        return self.classifier(features), self.regressor(features)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
