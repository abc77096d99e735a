"""The ball detector of the paper: a ~13k-parameter depthwise-separable feature extractor and two
fully connected heads (ball / no ball, and the ball's x, y, r inside the patch).

The extractor: 12 depthwise-separable layers (conv1 in->8, conv2 8->16, conv3 16->32, then nine
residual 32->32 layers) with three 2x2 max pools (32x32 -> 32x4x4). The paper fixes the layers,
not where the pools go; ``pool_after`` says which layers each is behind:

    (2, 6, 12), the default: stage 1 @ 32x32 conv1, conv2 | stage 2 @ 16x16 conv3 + 3 residual |
                stage 3 @ 8x8 6 residual: the cheap stem at full resolution, two resolutions
                for the backbone;
    (1, 2, 3), SPQR's deployed files: a pool behind each of conv1..conv3, the nine residual
                layers at 4x4 (a sixth of the extractor's multiply-adds).

Each layer is a 3x3 depthwise conv then a 1x1 pointwise conv, both without bias, then a
normalisation layer (whose affine shift plays the bias's part) and ReLU; the residual layers add
their input before the ReLU (``residual_after_relu``: after it, as SPQR's files do).
Normalisation (``norm``):

* ``group`` (default) keeps no running statistics, so train and eval behave alike, results do not
  depend on the batch size (P x K triplet batches, MAML support sets of a few patches) and
  ``torch.func.functional_call`` needs no buffer juggling;
* ``batch`` is what the robots' engines run (CompiledNN has no other normalisation):
  :func:`fold_batchnorm` turns the trained model into the ``none`` model it equals in eval mode;
* ``none``: no normalisation layer, the pointwise convs carry a bias (SPQR's files).

The model takes raw values (0..255, uint8 or float) and normalises them itself with a fixed mean
/ std, so a deployed model needs no separate preprocessing: ``input: rgb`` [N, 3, S, S], or
``input: grey`` [N, 1, S, S], the camera's Y as the NAO code bases feed their detectors (an RGB
batch given to a grey model is converted with OpenCV's integer BT.601 luma, bit for bit).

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

The speed-up over plain layers: docs/benchmarks.md (``benchmarks/train_throughput.py``); what was
tried and not kept: docs/experiments.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

NORMS = ("group", "batch", "none")
INPUTS = {"rgb": 3, "grey": 1}
XYR_OUTPUTS = ("sigmoid", "linear")
# Raw-value normalisation by input: ImageNet's RGB mean / std on the 0..255 scale, and for grey the
# BT.601 luma of that mean with the mean of the three stds.
DEFAULT_MEAN_STD = {"rgb": ((123.675, 116.28, 103.53), (58.395, 57.12, 57.375)), "grey": ((117.04,), (57.63,))}
# OpenCV's COLOR_RGB2GRAY on uint8: BT.601 weights in 15-bit fixed point, rounded (measured against
# cv2.cvtColor; its 14-bit constants elsewhere differ in 0.3 % of pixels).
LUMA_FIXED_POINT = (9798, 19235, 3735)


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild the model; stored with every checkpoint."""

    patch_size: int = 32  # input side in pixels; a multiple of 2 ** len(pool_after)
    channels: tuple[int, int, int] = (8, 16, 32)  # outputs of conv1..conv3; the backbone keeps the last
    backbone_layers: int = 9  # residual layers after conv3
    input: str = "rgb"  # "rgb" [N, 3, S, S] or "grey" [N, 1, S, S] (the camera's Y)
    # Layers (1-based: conv1..conv3, then the backbone's) each followed by a 2x2 max pool; None: (2,
    # 3 + a third of the backbone, the last layer). SPQR's files: (1, 2, 3).
    pool_after: tuple[int, ...] | None = None
    norm: str = "group"  # "group" (no running statistics), "batch" (folded at export) or "none"
    norm_groups: int = 4  # GroupNorm groups per layer
    residual_after_relu: bool = False  # True: relu(f(x)) + x, as SPQR's files; False: relu(f(x) + x)
    mean: tuple[float, ...] | None = None  # per input channel, 0..255 scale; None: DEFAULT_MEAN_STD
    std: tuple[float, ...] | None = None
    classifier_hidden: tuple[int, ...] = (128, 32)
    regressor_hidden: tuple[int, ...] = (512, 128)
    xyr_output: str = "sigmoid"  # "sigmoid" bounds x, y, r to 0..1; "linear" (SPQR's files)

    def __post_init__(self):
        for name in ("channels", "pool_after", "mean", "std", "classifier_hidden", "regressor_hidden"):
            if isinstance(getattr(self, name), list):  # from YAML or JSON
                object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.input in INPUTS:
            mean, std = DEFAULT_MEAN_STD[self.input]
            object.__setattr__(self, "mean", mean if self.mean is None else self.mean)
            object.__setattr__(self, "std", std if self.std is None else self.std)
        if self.pool_after is None and self.backbone_layers >= 0:
            object.__setattr__(self, "pool_after", (2, 3 + self.backbone_layers // 3, 3 + self.backbone_layers))
        problems = self.validate()
        if problems:
            raise ValueError("invalid model config: " + "; ".join(problems))

    def validate(self) -> list[str]:
        problems = []
        if self.input not in INPUTS:
            problems.append(f"input: must be one of {tuple(INPUTS)}, got {self.input!r}")
        pools = len(self.pool_after or ())
        if self.patch_size < 2 ** pools or self.patch_size % 2 ** pools:
            problems.append(f"patch_size: must be a positive multiple of {2 ** pools} ({pools} pools), "
                            f"got {self.patch_size}")
        if len(self.channels) != 3 or min(self.channels) < 1:
            problems.append(f"channels: must be three positive numbers, got {self.channels}")
        if self.backbone_layers < 0:
            problems.append(f"backbone_layers: must be >= 0, got {self.backbone_layers}")
        elif self.pool_after is not None and (
                list(self.pool_after) != sorted(self.pool_after)
                or not all(1 <= p <= 3 + self.backbone_layers for p in self.pool_after)):
            problems.append(f"pool_after: layer numbers in increasing order within 1..{3 + self.backbone_layers}, "
                            f"got {self.pool_after}")
        if self.norm not in NORMS:
            problems.append(f"norm: must be one of {NORMS}, got {self.norm!r}")
        elif self.norm == "group" and any(c % self.norm_groups for c in self.channels):
            problems.append(f"norm_groups: {self.norm_groups} must divide every channel count {self.channels}")
        if self.xyr_output not in XYR_OUTPUTS:
            problems.append(f"xyr_output: must be one of {XYR_OUTPUTS}, got {self.xyr_output!r}")
        channels = INPUTS.get(self.input, 0)
        if channels and (len(self.mean) != channels or len(self.std) != channels or min(self.std) <= 0):
            problems.append(f"mean/std: {channels} value(s) each for input {self.input}, std > 0")
        return problems

    @property
    def in_channels(self) -> int:
        return INPUTS[self.input]

    @property
    def feature_dim(self) -> int:
        """Length of the flattened feature map (512 for a 32x32 patch)."""
        return self.channels[-1] * (self.patch_size // 2 ** len(self.pool_after)) ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        """Inverse of ``to_dict``; unknown keys are an error (a config from another program)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {unknown}")
        return cls(**data)


def _norm(config: ModelConfig, channels: int) -> nn.Module:
    if config.norm == "group":
        return nn.GroupNorm(config.norm_groups, channels)
    if config.norm == "batch":
        return nn.BatchNorm2d(channels)
    return nn.Identity()


def luma(images: torch.Tensor) -> torch.Tensor:
    """Raw RGB [N, 3, S, S] -> the Y channel [N, 1, S, S] as OpenCV's COLOR_RGB2GRAY rounds it
    (exact on integer values: every partial sum stays below 2 ** 24)."""
    x = images.float()
    r, g, b = LUMA_FIXED_POINT
    return torch.floor(((x[:, 0:1] * r + x[:, 1:2] * g) + x[:, 2:3] * b + 16384) / 32768)


class SeparableConv(nn.Module):
    """3x3 depthwise (stride 1, pad 1) + 1x1 pointwise, normalisation, ReLU; optional residual.

    ``act=False`` leaves the ReLU out: the last layer of a stage, whose ReLU the stage applies
    after its max pool instead (ReLU and max commute, gradients included; a quarter of the work).
    Without a normalisation layer the pointwise conv has a bias.
    """

    def __init__(self, config: ModelConfig, cin: int, cout: int, residual: bool = False, act: bool = True):
        super().__init__()
        assert not residual or cin == cout, "a residual layer keeps the channel count"
        self.depthwise = nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False)
        self.pointwise = nn.Conv2d(cin, cout, 1, bias=config.norm == "none")
        self.norm = _norm(config, cout)
        self.residual = residual
        self.after_relu = residual and config.residual_after_relu
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm(self.pointwise(self.depthwise(x)))
        if self.after_relu:
            return F.relu(y, inplace=True) + x  # not in place: the ReLU's backward needs its output
        if self.residual:
            y = y.add_(x)  # in place: the norm's backward needs its input, not its output
        return F.relu(y, inplace=True) if self.act else y


class FeatureExtractor(nn.Module):
    """Raw patches [N, C, S, S] (0..255) -> feature map [N, 32, S/8, S/8] (32x4x4 for S=32)."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        c1, c2, c3 = config.channels
        # The residual layers are made first: the order in which the seeded initialisation draws them.
        residual = [SeparableConv(config, c3, c3, residual=True) for _ in range(config.backbone_layers)]
        layers = [SeparableConv(config, config.in_channels, c1), SeparableConv(config, c1, c2),
                  SeparableConv(config, c2, c3), *residual]
        stages, start = [], 0
        for end in config.pool_after:  # each stage: its layers, then a pool
            stage = layers[start:end]
            deferred = bool(stage) and not stage[-1].after_relu  # its ReLU comes last
            if deferred:
                stage[-1].act = False  # ReLU after the pool: relu(maxpool(x)) == maxpool(relu(x))
            stages.append(nn.Sequential(*stage, nn.MaxPool2d(2), *([nn.ReLU(inplace=True)] if deferred else [])))
            start = end
        if start < len(layers):
            stages.append(nn.Sequential(*layers[start:]))
        self.stages = nn.ModuleList(stages)
        # Fixed input normalisation folded into one multiply-add: x * scale + shift.
        mean = torch.tensor(config.mean).view(1, -1, 1, 1)
        std = torch.tensor(config.std).view(1, -1, 1, 1)
        self.register_buffer("scale", 1.0 / std, persistent=False)
        self.register_buffer("shift", -mean / std, persistent=False)
        self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if self.config.input == "grey" and images.shape[1] == 3:
            images = luma(images)
        images = images if images.dtype == torch.float32 else images.float()  # no Cast in an exported graph
        x = torch.addcmul(self.shift, images, self.scale)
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

    ``sigmoid`` bounds the output to 0..1: centres lie inside the patch and radii below its side by
    construction of the patches, so nothing valid is cut off and nothing absurd can come out.
    """

    def __init__(self, in_features: int = 512, hidden: tuple[int, ...] = (512, 128), output: str = "sigmoid"):
        super().__init__()
        self.net = _mlp([in_features, *hidden, 3])
        self.bounded = output == "sigmoid"

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        xyr = self.net(features.flatten(1))
        return torch.sigmoid(xyr) if self.bounded else xyr


class BallDetector(nn.Module):
    """Feature extractor + both heads: raw patches -> (ball logits [N], xyr [N, 3])."""

    def __init__(self, config: ModelConfig | None = None, extractor: FeatureExtractor | None = None):
        super().__init__()
        config = config or (extractor.config if extractor is not None else ModelConfig())
        if extractor is not None and extractor.config != config:
            raise ValueError("the extractor was built with another config than the detector's")
        self.config = config
        self.extractor = extractor or FeatureExtractor(config)
        self.classifier = ClassificationHead(config.feature_dim, config.classifier_hidden)
        self.regressor = RegressionHead(config.feature_dim, config.regressor_hidden, config.xyr_output)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.extractor(images)
        return self.classifier(features), self.regressor(features)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def fold_batchnorm(detector: BallDetector) -> BallDetector:
    """The ``norm: none`` detector that computes what ``detector`` (``norm: batch``) computes in eval
    mode: each BatchNorm's running statistics and affine folded into its pointwise conv's weight
    and bias. What the robots' engines run; a detector of another norm is returned unchanged."""
    config = detector.config
    if config.norm != "batch":
        return detector
    folded = BallDetector(ModelConfig(**{**config.to_dict(), "norm": "none"}))
    state = {k: v for k, v in detector.state_dict().items()
             if ".norm." not in k}  # norm tensors fold into the pointwise convs below
    with torch.no_grad():
        for name, module in detector.named_modules():
            if isinstance(module, SeparableConv):
                bn = module.norm
                factor = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                state[f"{name}.pointwise.weight"] = module.pointwise.weight * factor.view(-1, 1, 1, 1)
                state[f"{name}.pointwise.bias"] = bn.bias - bn.running_mean * factor
    folded.load_state_dict(state)
    return folded.eval()
