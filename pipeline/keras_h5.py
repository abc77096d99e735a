"""Keras HDF5 model files, written without Keras or TensorFlow, for the engines on the robots.

B-Human's CompiledNN (B-Human, HULKs) loads a Keras 2 ``.h5``: the model's JSON in the
``model_config`` attribute, each layer's weights under ``model_weights/<layer>/<layer>/<weight>:0``
with their names in the group's ``weight_names``. :class:`KerasGraph` builds such a functional
model from PyTorch-layout weights (convolutions OIHW, linear layers [out, in]) and writes it with
h5py; it offers only the layers CompiledNN runs and refuses what it would compute otherwise
(strided "same" convolutions, which Keras pads unlike PyTorch; biased depthwise convolutions).

Tensors are channels_last, as Keras and CompiledNN hold them; :meth:`KerasGraph.flatten`
remembers the [H, W, C] shape it flattened so that the next :meth:`KerasGraph.dense` takes a
PyTorch layer that read the same tensor flattened as [C, H, W].
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import store

KERAS_VERSION = "2.15.0"  # the file format CompiledNN's loader reads best (Keras 3's .h5 it cannot)


@dataclass(frozen=True)
class Tensor:
    """A layer's output in the graph: its layer's name and its shape without the batch axis."""

    layer: str
    shape: tuple[int, ...]
    flattened_from: tuple[int, int, int] | None = None  # [H, W, C] when made by flatten()


@dataclass
class KerasGraph:
    """A functional Keras model under construction; :meth:`write` saves it."""

    name: str = "model"
    layers: list[dict] = field(default_factory=list)
    weights: dict[str, list[tuple[str, np.ndarray]]] = field(default_factory=dict)
    inputs: list[Tensor] = field(default_factory=list)
    _count: dict[str, int] = field(default_factory=dict)

    def _add(self, kind: str, config: dict, inputs: list[Tensor], shape: tuple[int, ...], name: str | None = None,
             weights: list[tuple[str, np.ndarray]] = (), flattened_from=None) -> Tensor:
        if name is None:
            self._count[kind] = self._count.get(kind, 0) + 1
            name = f"{kind.lower()}_{self._count[kind]}"
        if any(layer["name"] == name for layer in self.layers):
            raise ValueError(f"layer name {name!r} is used twice")
        nodes = [[[t.layer, 0, 0, {}] for t in inputs]] if inputs else []
        self.layers.append({"class_name": kind, "name": name, "config": {"name": name, "trainable": True,
                                                                           "dtype": "float32", **config},
                            "inbound_nodes": nodes})
        self.weights[name] = [(w, np.ascontiguousarray(v, dtype=np.float32)) for w, v in weights]
        return Tensor(name, tuple(int(s) for s in shape), flattened_from)

    def input(self, shape: tuple[int, ...], name: str = "input") -> Tensor:
        """The model's input, channels_last without the batch axis, e.g. (32, 32, 1)."""
        tensor = self._add("InputLayer", {"batch_input_shape": [None, *shape], "sparse": False, "ragged": False},
                           [], shape, name)
        self.inputs.append(tensor)
        return tensor

    @staticmethod
    def _spatial(x: Tensor, what: str) -> tuple[int, int, int]:
        if len(x.shape) != 3:
            raise ValueError(f"{what} needs an [H, W, C] input, got {x.shape}")
        return x.shape  # type: ignore[return-value]

    @staticmethod
    def _padding(kernel: tuple[int, int], stride: int, padding: int) -> str:
        if padding == 0:
            return "valid"
        if stride == 1 and all(k % 2 == 1 and padding == k // 2 for k in kernel):
            return "same"
        raise ValueError(f"padding {padding} with kernel {kernel} and stride {stride} has no Keras equivalent "
                         "(Keras pads a strided 'same' convolution unlike PyTorch)")

    @staticmethod
    def _out(size: int, kernel: int, stride: int, padding: str) -> int:
        return (size - 1) // stride + 1 if padding == "same" else (size - kernel) // stride + 1

    def conv2d(self, x: Tensor, weight: np.ndarray, bias: np.ndarray | None = None, *, stride: int = 1,
               padding: int = 0, activation: str = "linear", name: str | None = None) -> Tensor:
        """A PyTorch ``Conv2d`` (weight [O, I, kh, kw], groups 1)."""
        h, w, c = self._spatial(x, "conv2d")
        out, cin, kh, kw = weight.shape
        if cin != c:
            raise ValueError(f"conv2d weight takes {cin} channels, the input has {c}")
        pad = self._padding((kh, kw), stride, padding)
        config = {"filters": out, "kernel_size": [kh, kw], "strides": [stride, stride], "padding": pad,
                  "data_format": "channels_last", "dilation_rate": [1, 1], "groups": 1, "activation": activation,
                  "use_bias": bias is not None}
        weights = [("kernel", np.transpose(weight, (2, 3, 1, 0)))] + ([("bias", bias)] if bias is not None else [])
        shape = (self._out(h, kh, stride, pad), self._out(w, kw, stride, pad), out)
        return self._add("Conv2D", config, [x], shape, name, weights)

    def depthwise_conv2d(self, x: Tensor, weight: np.ndarray, *, stride: int = 1, padding: int = 0,
                         name: str | None = None) -> Tensor:
        """A PyTorch depthwise ``Conv2d`` (weight [C, 1, kh, kw], groups C) without bias: CompiledNN
        runs DepthwiseConv2D only without bias and activation (fold a bias into what follows)."""
        h, w, c = self._spatial(x, "depthwise_conv2d")
        channels, one, kh, kw = weight.shape
        if channels != c or one != 1:
            raise ValueError(f"depthwise weight {weight.shape} does not fit {c} channels")
        pad = self._padding((kh, kw), stride, padding)
        config = {"kernel_size": [kh, kw], "strides": [stride, stride], "padding": pad, "data_format": "channels_last",
                  "dilation_rate": [1, 1], "depth_multiplier": 1, "activation": "linear", "use_bias": False}
        shape = (self._out(h, kh, stride, pad), self._out(w, kw, stride, pad), c)
        return self._add("DepthwiseConv2D", config, [x], shape, name,
                         [("depthwise_kernel", np.transpose(weight, (2, 3, 0, 1)))])

    def max_pool(self, x: Tensor, size: int = 2, name: str | None = None) -> Tensor:
        h, w, c = self._spatial(x, "max_pool")
        config = {"pool_size": [size, size], "padding": "valid", "strides": [size, size],
                  "data_format": "channels_last"}
        return self._add("MaxPooling2D", config, [x], (h // size, w // size, c), name)

    def relu(self, x: Tensor, name: str | None = None) -> Tensor:
        return self._add("ReLU", {"max_value": None, "negative_slope": 0.0, "threshold": 0.0}, [x], x.shape, name)

    def activation(self, x: Tensor, kind: str, name: str | None = None) -> Tensor:
        """``sigmoid``, ``relu``, ``softmax``, ``linear``, ... CompiledNN approximates the sigmoid, and
        its approximation breaks down for inputs beyond about +-88 (100 gives 0, -100 gives 1,
        +-1000 gives -33.5: measured in ``tests/test_keras_h5.py``): :meth:`clip` logits first."""
        return self._add("Activation", {"activation": kind}, [x], x.shape, name)

    def clip(self, x: Tensor, low: float, high: float, name: str | None = None) -> Tensor:
        """``x`` clipped to [low, high], with layers CompiledNN runs (a flat tensor: identity
        Dense layers around a ReLU with a ceiling)."""
        if len(x.shape) != 1 or not low < high:
            raise ValueError(f"clip needs a flat tensor and low < high, got {x.shape}, {low}, {high}")
        eye = np.eye(x.shape[0], dtype=np.float32)
        shifted = self.dense(x, eye, np.full(x.shape[0], -low, np.float32))
        capped = self._add("ReLU", {"max_value": float(high - low), "negative_slope": 0.0, "threshold": 0.0},
                           [shifted], x.shape)
        return self.dense(capped, eye, np.full(x.shape[0], low, np.float32), name=name)

    def add(self, a: Tensor, b: Tensor, name: str | None = None) -> Tensor:
        if a.shape != b.shape:
            raise ValueError(f"add needs equal shapes, got {a.shape} and {b.shape}")
        return self._add("Add", {}, [a, b], a.shape, name)

    def batch_norm(self, x: Tensor, gamma: np.ndarray, beta: np.ndarray, mean: np.ndarray, var: np.ndarray,
                   eps: float = 1e-5, name: str | None = None) -> Tensor:
        """A PyTorch ``BatchNorm`` in eval mode, over the channel (last) axis."""
        config = {"axis": [len(x.shape)], "momentum": 0.99, "epsilon": float(eps), "center": True, "scale": True}
        weights = [("gamma", gamma), ("beta", beta), ("moving_mean", mean), ("moving_variance", var)]
        return self._add("BatchNormalization", config, [x], x.shape, name, weights)

    def scale_shift(self, x: Tensor, scale: np.ndarray | float, shift: np.ndarray | float,
                    name: str | None = None) -> Tensor:
        """``x * scale + shift`` per channel (the last axis; a scalar broadcasts): a BatchNormalization
        layer of unit variance and no epsilon on an image, a diagonal Dense layer on a flat tensor."""
        channels = x.shape[-1]
        scale = np.broadcast_to(np.asarray(scale, np.float32).reshape(-1), (channels,))
        shift = np.broadcast_to(np.asarray(shift, np.float32).reshape(-1), (channels,))
        if len(x.shape) == 1:
            return self.dense(x, np.diag(scale), shift, name=name)
        zeros = np.zeros(channels, np.float32)
        return self.batch_norm(x, scale, shift, zeros, zeros + 1, eps=0.0, name=name)

    def flatten(self, x: Tensor, name: str | None = None) -> Tensor:
        shape = self._spatial(x, "flatten")
        return self._add("Flatten", {"data_format": "channels_last"}, [x], (int(np.prod(shape)),), name,
                         flattened_from=shape)

    def dense(self, x: Tensor, weight: np.ndarray, bias: np.ndarray | None = None, *, activation: str = "linear",
              name: str | None = None) -> Tensor:
        """A PyTorch ``Linear`` (weight [out, in]). After :meth:`flatten`, its input columns are
        taken in PyTorch's [C, H, W] order and reordered to Keras's [H, W, C]."""
        if len(x.shape) != 1 or weight.shape[1] != x.shape[0]:
            raise ValueError(f"dense weight {weight.shape} does not fit an input of {x.shape}")
        kernel = np.asarray(weight, np.float32)
        if x.flattened_from is not None:
            h, w, c = x.flattened_from
            kernel = kernel.reshape(-1, c, h, w).transpose(0, 2, 3, 1).reshape(kernel.shape[0], -1)
        config = {"units": int(weight.shape[0]), "activation": activation, "use_bias": bias is not None}
        weights = [("kernel", kernel.T)] + ([("bias", bias)] if bias is not None else [])
        return self._add("Dense", config, [x], (int(weight.shape[0]),), name, weights)

    def model_config(self, outputs: list[Tensor]) -> dict:
        return {"class_name": "Functional", "config": {
            "name": self.name, "layers": self.layers,
            "input_layers": [[t.layer, 0, 0] for t in self.inputs],
            "output_layers": [[t.layer, 0, 0] for t in outputs]}}

    def write(self, path: str | Path, outputs: list[Tensor]) -> None:
        """The model with ``outputs`` as a Keras 2 HDF5 file, written atomically."""
        import h5py

        if not self.inputs or not outputs:
            raise ValueError("a model needs an input and at least one output")
        ascii_text = h5py.string_dtype("ascii")
        with store.atomic_file(Path(path), "w+b") as handle, h5py.File(handle, "w") as f:
            f.attrs.create("keras_version", KERAS_VERSION, dtype=ascii_text)
            f.attrs.create("backend", "tensorflow", dtype=ascii_text)
            f.attrs.create("model_config", json.dumps(self.model_config(outputs)), dtype=ascii_text)
            group = f.create_group("model_weights")
            group.attrs["layer_names"] = np.array([layer["name"].encode() for layer in self.layers])
            group.attrs.create("keras_version", KERAS_VERSION, dtype=ascii_text)
            group.attrs.create("backend", "tensorflow", dtype=ascii_text)
            for layer in self.layers:
                name = layer["name"]
                layer_group = group.create_group(name)
                entries = self.weights[name]
                layer_group.attrs["weight_names"] = np.array([f"{name}/{w}:0".encode() for w, _ in entries],
                                                             dtype="S" if entries else "S1")
                if entries:
                    inner = layer_group.create_group(name)
                    for w, value in entries:
                        inner.create_dataset(f"{w}:0", data=value)


def from_onnx(trunk: str | Path, heads: list[str | Path], name: str = "model", clip_logits: float = 80.0,
              ) -> tuple[KerasGraph, list[Tensor]]:
    """One Keras model of a chain of ONNX graphs: ``trunk`` (image in, features out) feeding each
    of ``heads`` (features in, one output each), such as SPQR's three files. Reads the operators
    such models are made of (Conv, Relu, MaxPool, Add, Reshape to flat, Gemm, Sigmoid, and Mul /
    Add by a per-channel constant: an input normalisation, a rescaled output) and refuses any
    other; a Sigmoid's input is clipped to +-``clip_logits`` first (see :meth:`KerasGraph.activation`). Returns the graph and its outputs, in the order of ``heads``."""
    import onnx
    from onnx import numpy_helper

    graph = KerasGraph(name)

    def convert(path: Path, feed: Tensor | None) -> Tensor:
        model = onnx.load(str(path))
        weights = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
        consts = {}
        inputs = [i for i in model.graph.input if i.name not in weights]
        if len(inputs) != 1 or len(model.graph.output) != 1:
            raise ValueError(f"{path}: a graph of one input and one output is needed")
        source = inputs[0]
        if feed is None:
            dims = [d.dim_value for d in source.type.tensor_type.shape.dim][1:]  # NCHW without N
            feed = graph.input((dims[1], dims[2], dims[0]) if len(dims) == 3 else tuple(dims))
        local = {source.name: feed}
        for node in model.graph.node:
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            args = [local[i] for i in node.input if i in local]
            if node.op_type == "Constant":
                consts[node.output[0]] = numpy_helper.to_array(attrs["value"])
                continue
            if node.op_type == "Identity" and node.input[0] in weights:  # equal initialisers, stored once
                weights[node.output[0]] = weights[node.input[0]]
                continue
            if node.op_type == "Conv":
                w = weights[node.input[1]]
                b = weights[node.input[2]] if len(node.input) > 2 else None
                if attrs.get("dilations", [1, 1]) != [1, 1] or len(set(attrs.get("pads", [0] * 4))) != 1:
                    raise ValueError(f"{path}: {node.name}: dilated or unevenly padded convolutions are not supported")
                stride, pad = attrs.get("strides", [1, 1])[0], attrs.get("pads", [0])[0]
                if attrs.get("group", 1) == 1:
                    out = graph.conv2d(args[0], w, b, stride=stride, padding=pad)
                elif attrs["group"] == w.shape[0] == args[0].shape[-1] and b is None:
                    out = graph.depthwise_conv2d(args[0], w, stride=stride, padding=pad)
                else:
                    raise ValueError(f"{path}: {node.name}: grouped convolutions other than bias-free depthwise")
            elif node.op_type == "Identity":
                out = args[0]
            elif node.op_type == "Relu":
                out = graph.relu(args[0])
            elif node.op_type == "MaxPool":
                size = attrs["kernel_shape"][0]
                if attrs["kernel_shape"] != [size, size] or attrs.get("strides") != [size, size] or any(
                        attrs.get("pads", [0])):
                    raise ValueError(f"{path}: {node.name}: only non-overlapping unpadded max pools are supported")
                out = graph.max_pool(args[0], size)
            elif node.op_type in ("Mul", "Add") and len(args) == 1:  # one operand a constant
                name = next(i for i in node.input if i not in local)
                value = consts.get(name, weights.get(name))
                channels, flat = args[0].shape[-1], len(args[0].shape) == 1
                per_channel = value is not None and value.size == channels and (
                    value.shape[-1] == channels if flat else value.ndim == 4 and value.shape[1] == channels)
                if value is None or not (value.size == 1 or per_channel):
                    raise ValueError(f"{path}: {node.name}: {node.op_type} by a constant other than per channel")
                out = (graph.scale_shift(args[0], value, 0.0) if node.op_type == "Mul"
                       else graph.scale_shift(args[0], 1.0, value))
            elif node.op_type == "Add":
                out = graph.add(args[0], args[1])
            elif node.op_type in ("Reshape", "Flatten"):
                shape = consts.get(node.input[1], weights.get(node.input[1])) if node.op_type == "Reshape" else [-1, -1]
                if shape is None or len(shape) != 2 or attrs.get("axis", 1) != 1:
                    raise ValueError(f"{path}: {node.name}: only a flattening to [N, features] is supported")
                out = args[0] if len(args[0].shape) == 1 else graph.flatten(args[0])  # flat already: nothing to do
            elif node.op_type == "Gemm":
                if attrs.get("transB", 0) != 1 or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0:
                    raise ValueError(f"{path}: {node.name}: only Gemm with transB=1, alpha = beta = 1 is supported")
                out = graph.dense(args[0], weights[node.input[1]], weights.get(node.input[2]) if len(node.input) > 2
                                  else None)
            elif node.op_type == "Sigmoid":
                out = graph.activation(graph.clip(args[0], -clip_logits, clip_logits), "sigmoid")
            else:
                raise ValueError(f"{path}: operator {node.op_type} ({node.name}) has no CompiledNN layer here")
            local[node.output[0]] = out
        return local[model.graph.output[0].name]

    features = convert(Path(trunk), None)
    return graph, [convert(Path(head), features) for head in heads]
