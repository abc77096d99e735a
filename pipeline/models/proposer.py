"""The ball proposer: a small fully convolutional network that looks at a whole (downscaled) frame
once and marks where balls are, so that full-frame detection classifies a few dozen windows
instead of every place a ball could be.

A frame resized to ``input_size`` (320x240 by default, a quarter of the NAO's upper camera)
goes through a depthwise-separable backbone down to 1/16 of the input, whose coarse features
are added back onto the 1/8 grid (one lateral 1x1 conv, nearest upsampling): the fine grid
resolves far balls, the coarse one sees a near ball whole. Every cell of the 1/8 grid predicts
four numbers, CenterNet-style:

    0: logit that a ball's centre lies in the cell
    1, 2: the centre's offset inside the cell (x, y, in cells, 0..1; beyond for a ball whose
          centre lies outside the frame, at the edge cell nearest it)
    3: log of the ball's radius in input pixels

Trained with the penalty-reduced focal loss of CornerNet / CenterNet on a Gaussian around each
ball's centre, plus L1 on offset and log radius at every cell near a centre (not the centre cell
alone: a near ball's peak often lands one cell beside it). :func:`peaks` turns the
map into circles: local maxima of the probability (3x3), best first.

Pure PyTorch: no I/O. The input is raw RGB (0..255), normalised inside, as the detector does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.models.task import Task

STRIDE = 8  # input pixels per cell of the output grid


@dataclass(frozen=True)
class ProposerConfig:
    """Everything needed to rebuild the proposer; stored with its checkpoint."""

    input_size: tuple[int, int] = (320, 240)  # (width, height) every frame is resized to; multiples of 16
    channels: tuple[int, int, int, int] = (16, 24, 32, 48)  # at 1/2, 1/4, 1/8, 1/16 of the input
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)

    def __post_init__(self):
        problems = self.validate()
        if problems:
            raise ValueError("invalid proposer config: " + "; ".join(problems))

    def validate(self) -> list[str]:
        problems = []
        if len(self.input_size) != 2 or min(self.input_size) < 32 or any(s % 16 for s in self.input_size):
            problems.append(f"input_size: (width, height), multiples of 16 and >= 32, got {self.input_size}")
        if len(self.channels) != 4 or min(self.channels) < 1:
            problems.append(f"channels: four positive numbers, got {self.channels}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            problems.append("mean/std: three values each, std > 0")
        return problems

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ProposerConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown proposer config keys: {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def _separable(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cin, 3, stride, dilation, dilation=dilation, groups=cin, bias=False),
        nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BallProposer(nn.Module):
    """Raw RGB frames [N, 3, H, W] (``config.input_size``) -> map [N, 4, H/8, W/8] (see the module)."""

    def __init__(self, config: ProposerConfig | None = None):
        super().__init__()
        self.config = config = config or ProposerConfig()
        c2, c4, c8, c16 = config.channels
        self.stem = nn.Sequential(nn.Conv2d(3, c2, 3, 2, 1, bias=False), nn.BatchNorm2d(c2), nn.ReLU(inplace=True))
        self.down4 = nn.Sequential(_separable(c2, c4, 2), _separable(c4, c4))
        self.down8 = nn.Sequential(_separable(c4, c8, 2), _separable(c8, c8), _separable(c8, c8))
        # Dilations widen the coarse level's view to a near ball's whole silhouette.
        self.down16 = nn.Sequential(_separable(c8, c16, 2), _separable(c16, c16), _separable(c16, c16, dilation=2),
                                    _separable(c16, c16, dilation=4))
        self.lateral = nn.Conv2d(c16, c8, 1)
        self.head = nn.Sequential(_separable(c8, c8), nn.Conv2d(c8, 4, 1))
        self.register_buffer("scale", 1.0 / torch.tensor(config.std).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("shift", -torch.tensor(config.mean).view(1, 3, 1, 1) * self.scale, persistent=False)
        with torch.no_grad():  # start from "no ball anywhere" (CenterNet's prior): a stable focal loss
            self.head[-1].bias[0].fill_(-4.6)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = torch.addcmul(self.shift, frames.float(), self.scale)
        fine = self.down8(self.down4(self.stem(x)))
        coarse = self.lateral(self.down16(fine))
        return self.head(fine + F.interpolate(coarse, size=fine.shape[-2:], mode="nearest"))


def heatmap_targets(balls: torch.Tensor, grid: tuple[int, int], near: float = 0.5) -> dict[str, torch.Tensor]:
    """Targets on a (rows, cols) grid for balls [N, M, 3] (cx, cy, r in input pixels; NaN rows
    are padding): ``heat`` [N, rows, cols], a Gaussian of sd max(r/3, half a cell) around each
    centre and 1 at its cell (``centre``, bool); ``reg`` [N, 3, rows, cols], the centre's offset
    from the cell (x, y, in cells) and log r of the ball whose Gaussian is highest there, trained
    wherever ``heat`` >= ``near`` (``regress``, bool): a peak one cell beside the centre, common
    for a near ball, still gives its centre and size."""
    rows, cols = grid
    n = balls.shape[0]
    device = balls.device
    valid = torch.isfinite(balls).all(-1)
    b = torch.nan_to_num(balls)
    # A ball cut by the frame's edge with its centre outside belongs to the edge cell nearest its
    # centre (the offset then reaches past the cell): without a target its visible part would
    # train as background.
    gx = (b[..., 0] / STRIDE).floor().long().clamp(0, cols - 1)
    gy = (b[..., 1] / STRIDE).floor().long().clamp(0, rows - 1)
    ys = (torch.arange(rows, device=device, dtype=torch.float32) + 0.5) * STRIDE
    xs = (torch.arange(cols, device=device, dtype=torch.float32) + 0.5) * STRIDE
    sd = torch.clamp(b[..., 2] / 3, min=STRIDE / 2)
    d2 = (xs.view(1, 1, 1, cols) - b[..., 0, None, None]) ** 2 + (ys.view(1, 1, rows, 1) - b[..., 1, None, None]) ** 2
    gauss = torch.exp(-d2 / (2 * sd[..., None, None] ** 2)) * valid[..., None, None]
    if balls.shape[1] == 0:
        gauss = torch.zeros(n, 1, rows, cols, device=device)
    heat, owner = gauss.max(1)
    i, m = torch.nonzero(valid, as_tuple=True)
    centre = torch.zeros(n, rows, cols, dtype=torch.bool, device=device)
    centre[i, gy[i, m], gx[i, m]] = True
    heat = torch.where(centre, torch.ones_like(heat), heat)
    regress = heat >= near
    own = torch.gather(b, 1, owner.flatten(1)[..., None].expand(-1, -1, 3)).view(n, rows, cols, 3)
    reg = torch.stack([own[..., 0] / STRIDE - torch.arange(cols, device=device).view(1, 1, cols),
                       own[..., 1] / STRIDE - torch.arange(rows, device=device).view(1, rows, 1),
                       torch.log(own[..., 2].clamp(min=0.5))], 1)
    return {"heat": heat, "reg": reg * regress[:, None], "centre": centre, "regress": regress}


def focal_loss(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """CornerNet's penalty-reduced focal loss (alpha 2, beta 4), over the number of centres."""
    centre = heat >= 1.0
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)
    p = log_p.exp()
    positive = ((1 - p) ** 2 * log_p)[centre].sum()
    negative = ((1 - heat) ** 4 * p ** 2 * log_not_p)[~centre].sum()
    return -(positive + negative) / centre.sum().clamp(min=1)


def peaks(maps: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` strongest local maxima (3x3) of each map [N, 4, rows, cols]: (circles [N, k, 3]
    as cx, cy, r in input pixels; probabilities [N, k]), best first. Fewer cells than k: all."""
    n, _, rows, cols = maps.shape
    prob = torch.sigmoid(maps[:, 0])
    local_max = F.max_pool2d(prob[:, None], 3, 1, 1)[:, 0] == prob
    score = torch.where(local_max, prob, torch.zeros_like(prob)).flatten(1)
    top, cell = torch.topk(score, min(k, rows * cols), dim=1)
    flat = maps[:, 1:].flatten(2)
    picked = torch.gather(flat, 2, cell[:, None].expand(n, 3, -1))
    cx = ((cell % cols).float() + picked[:, 0]) * STRIDE
    cy = ((cell // cols).float() + picked[:, 1]) * STRIDE
    r = picked[:, 2].clamp(-2.0, 8.0).exp()
    return torch.stack([cx, cy, r], -1), top


def augment_frames(frames: torch.Tensor, balls: torch.Tensor, generator: torch.Generator,
                   zoom: tuple[float, float] = (0.3, 1.5), flip: float = 0.5, gain: tuple[float, float] = (0.7, 1.3),
                   shift: float = 20.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Training views of a batch: horizontal flip, a zoom about a random point (log-uniform in
    ``zoom``: below 1 far balls are made from near ones, the frame's edge replicated outward),
    brightness gain and a per-channel shift. Balls [N, M, 3] follow; one that leaves the view
    whole (its centre more than r past an edge) becomes padding (NaN). All draws come from
    ``generator``, on the CPU."""
    n, _, height, width = frames.shape
    device = frames.device

    def uniform(lo, hi, *shape):
        return torch.empty(*shape).uniform_(lo, hi, generator=generator).to(device)

    b = balls.clone()
    flipped = (torch.rand(n, generator=generator) < flip).to(device)
    b[..., 0] = torch.where(flipped[:, None], width - b[..., 0], b[..., 0])
    s = uniform(math.log(zoom[0]), math.log(zoom[1]), n).exp()
    reach = (1 - 1 / s).abs().clamp(max=1)  # how far the centre of the view may move, in half-frames
    tx, ty = uniform(-1, 1, n) * reach, uniform(-1, 1, n) * reach
    # Where each view pixel samples the frame, in normalised coordinates (pixel centres at
    # (2 i + 1) / size - 1): u / s + t, mirrored for a flipped view. Separable, so built by
    # broadcasting rather than affine_grid's matrix product; the flip costs no pass of its own.
    u = (torch.arange(width, device=device) * 2 + 1) / width - 1
    v = (torch.arange(height, device=device) * 2 + 1) / height - 1
    mirror = torch.where(flipped, -1.0, 1.0).view(n, 1, 1)
    s_, tx_, ty_ = s.view(n, 1, 1), tx.view(n, 1, 1), ty.view(n, 1, 1)
    grid = torch.stack([((u.view(1, 1, width) / s_ + tx_) * mirror).expand(n, height, width),
                        (v.view(1, height, 1) / s_ + ty_).expand(n, height, width)], -1)
    x = F.grid_sample(frames.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    # A point at normalised input u appears at (u - t) * s in the view.
    b[..., 0] = ((b[..., 0] / width * 2 - 1 - tx[:, None]) * s[:, None] + 1) / 2 * width
    b[..., 1] = ((b[..., 1] / height * 2 - 1 - ty[:, None]) * s[:, None] + 1) / 2 * height
    b[..., 2] = b[..., 2] * s[:, None]
    r = b[..., 2]
    gone = (b[..., 0] < -r) | (b[..., 0] >= width + r) | (b[..., 1] < -r) | (b[..., 1] >= height + r)
    b[gone] = float("nan")
    gains = uniform(gain[0], gain[1], n, 1, 1, 1)
    x = torch.addcmul(uniform(-shift, shift, n, 3, 1, 1), x, gains)
    return x.clamp_(0, 255).contiguous(memory_format=torch.channels_last), b


class ProposalTask(Task):
    """Training the proposer with the one training loop: frames [B, 3, H, W] and ``balls`` [B, M, 3]."""

    name = "proposer"

    def __init__(self, reg_weight: float = 1.0, zoom_min: float = 0.3, zoom_max: float = 1.5):
        self.reg_weight = reg_weight
        self.zoom_min = zoom_min
        self.zoom_max = zoom_max

    def targets(self, images: torch.Tensor, labels: Mapping[str, torch.Tensor] | None) -> dict[str, torch.Tensor]:
        height, width = images.shape[-2:]
        return heatmap_targets(labels["balls"].to(images.device).float(), (height // STRIDE, width // STRIDE))

    def loss(self, outputs, targets):
        heat = focal_loss(outputs[:, 0], targets["heat"])
        cells = targets["regress"]
        predicted = outputs[:, 1:].permute(0, 2, 3, 1)[cells]
        wanted = targets["reg"].permute(0, 2, 3, 1)[cells]
        reg = F.l1_loss(predicted, wanted, reduction="sum") / (3 * cells.sum().clamp(min=1))
        loss = heat + self.reg_weight * reg
        return loss, {"loss": loss.item(), "focal": heat.item(), "l1": reg.item()}

    def augment(self, images, labels, generator):
        frames, balls = augment_frames(images, labels["balls"], generator, zoom=(self.zoom_min, self.zoom_max))
        return frames, {**labels, "balls": balls}
