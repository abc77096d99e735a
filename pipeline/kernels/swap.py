"""Swapping a model's layers for their fused twins while it trains, and back."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from pipeline.kernels import fused
from pipeline.models.detector import SeparableConv
from pipeline.pretext.common import Decoder


def _fusable(x: torch.Tensor) -> bool:
    """What the kernels take: float32 CPU activations in channels_last memory."""
    return (x.device.type == "cpu" and x.dtype == torch.float32
            and x.is_contiguous(memory_format=torch.channels_last))


def _kernel_computes(layer: SeparableConv) -> str | None:
    """Why the fused kernel cannot compute ``layer``, or None: it takes GroupNorm and BatchNorm
    (affine, running statistics) layers whose residual comes before the ReLU."""
    norm = layer.norm
    if layer.after_relu:
        return "a residual added after the ReLU"
    if isinstance(norm, nn.GroupNorm) and norm.affine:
        return None
    if isinstance(norm, nn.BatchNorm2d) and norm.affine and norm.track_running_stats:
        return None
    return f"normalisation {type(norm).__name__}"


class FusedSeparableConv(nn.Module):
    """A ``SeparableConv``'s function through the fused kernel, on the layer's own parameter modules
    (the same names, so ``state_dict`` and the optimizer see no difference). Input the kernel does
    not take runs through the original layer."""

    def __init__(self, layer: SeparableConv):
        super().__init__()
        reason = _kernel_computes(layer)
        if reason:
            raise ValueError(f"the fused kernel does not compute this layer: {reason}")
        self.depthwise, self.pointwise, self.norm = layer.depthwise, layer.pointwise, layer.norm
        self.original = (layer,)  # a tuple: not registered as a submodule (its parameters are ours)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        layer = self.original[0]
        if not _fusable(x):
            return layer(x)
        if isinstance(self.norm, nn.BatchNorm2d):
            return fused.separable_batchnorm_forward(x, self.depthwise.weight, self.pointwise.weight, self.norm,
                                                     layer.residual, layer.act)
        return fused.separable_forward(x, self.depthwise.weight, self.pointwise.weight, self.norm.weight,
                                       self.norm.bias, self.norm.num_groups, self.norm.eps, layer.residual,
                                       layer.act)


class FusedDecoder(nn.Module):
    """The pretext ``Decoder``'s function through the fused kernel, on the decoder's own ``net``."""

    def __init__(self, decoder: Decoder):
        super().__init__()
        self.net = decoder.net
        self.original = (decoder,)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if not _fusable(features):
            return self.original[0](features)
        convs = self.net[0::2]  # the four convolutions between the ReLUs
        return fused.decoder_forward(features, [c.weight for c in convs], [c.bias for c in convs])


def _twin(module: nn.Module) -> nn.Module | None:
    if isinstance(module, SeparableConv) and _kernel_computes(module) is None:
        return FusedSeparableConv(module)
    if isinstance(module, Decoder):
        return FusedDecoder(module)
    return None


@contextlib.contextmanager
def fused_layers(model: nn.Module, enabled: bool = True) -> Iterator[bool]:
    """Inside the block, ``model``'s separable layers (GroupNorm, BatchNorm) and pretext decoders are their fused
    twins (same function and gradients; only the order of float operations differs). Yields
    whether they are: False when ``enabled`` is off or the kernels cannot be built here, and the
    model is left as it is. The original layers are back in place afterwards, whatever happened."""
    if not enabled or fused.load() is None:
        yield False
        return
    swapped = []  # (parent, child name, original)
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            twin = _twin(child)
            if twin is not None:
                swapped.append((parent, name, child))
                setattr(parent, name, twin)
    try:
        yield True
    finally:
        for parent, name, original in reversed(swapped):
            setattr(parent, name, original)
