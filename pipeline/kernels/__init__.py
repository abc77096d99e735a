"""Fused C++ CPU kernels for training: each separable layer of the detector, and the pretext
decoder, in one per-sample pass over cache-resident data instead of five or six torch kernels
(``benchmarks/train_throughput.py``, ``benchmarks/fused_layer.py``).

The models know nothing of them. The training loop swaps the layers of the model it trains for
fused twins that hold the same parameters (:func:`fused_layers`) and swaps them back after;
everywhere else (inference, ONNX export, MAML's second order, which the kernels cannot
differentiate twice) the PyTorch layers run.
"""

from pipeline.kernels.fused import load
from pipeline.kernels.swap import FusedDecoder, FusedSeparableConv, fused_layers

__all__ = ["FusedDecoder", "FusedSeparableConv", "fused_layers", "load"]
