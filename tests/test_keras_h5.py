"""Keras HDF5 files for CompiledNN: what the file holds, and what B-Human's engine computes from it
against PyTorch on the same weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch import nn

from pipeline.keras_h5 import KerasGraph

sys.path.insert(0, str(Path(__file__).parent / "engines"))
import compiled_nn  # noqa: E402
from real_patches import REAL, SPQR_MODEL, real_grey_patches  # noqa: E402


class SpqrLayoutNet(nn.Module):
    """A small network of the paper's layout (a conv, pools after the early layers, a residual
    depthwise-separable layer, flatten, two heads), no normalisation: the layers our export to
    CompiledNN uses."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(1, 8, 3, padding=1)
        self.depthwise = nn.Conv2d(8, 8, 3, padding=1, groups=8, bias=False)
        self.pointwise = nn.Conv2d(8, 8, 1)
        self.bn = nn.BatchNorm2d(8)
        self.hidden = nn.Linear(8 * 8 * 8, 16)
        self.classifier = nn.Linear(16, 1)
        self.regressor = nn.Linear(16, 3)

    def features(self, x):
        x = torch.max_pool2d(torch.relu(self.stem(x)), 2)
        x = torch.relu(self.bn(self.pointwise(self.depthwise(x))) + x)
        return torch.relu(self.hidden(torch.max_pool2d(x, 2).flatten(1)))

    def forward(self, x):
        h = self.features(x)
        return torch.sigmoid(self.classifier(h)), self.regressor(h)


def export(net: SpqrLayoutNet, path: Path) -> None:
    p = {k: v.detach().numpy() for k, v in net.state_dict().items()}
    g = KerasGraph("spqr_layout")
    x = g.input((32, 32, 1))
    x = g.max_pool(g.conv2d(x, p["stem.weight"], p["stem.bias"], padding=1, activation="relu"))
    y = g.conv2d(g.depthwise_conv2d(x, p["depthwise.weight"], padding=1), p["pointwise.weight"], p["pointwise.bias"])
    y = g.batch_norm(y, p["bn.weight"], p["bn.bias"], p["bn.running_mean"], p["bn.running_var"], net.bn.eps)
    x = g.max_pool(g.relu(g.add(y, x)))
    h = g.dense(g.flatten(x), p["hidden.weight"], p["hidden.bias"], activation="relu")
    prob = g.dense(h, p["classifier.weight"], p["classifier.bias"], activation="sigmoid", name="classifier")
    xyr = g.dense(h, p["regressor.weight"], p["regressor.bias"], name="regressor")
    g.write(path, [prob, xyr])


@pytest.fixture
def net() -> SpqrLayoutNet:
    torch.manual_seed(0)
    net = SpqrLayoutNet().eval()
    with torch.no_grad():  # statistics that are not the identity, so a wrong BatchNorm shows
        net.bn.running_mean.uniform_(-1, 1)
        net.bn.running_var.uniform_(0.5, 2)
        net.bn.weight.uniform_(0.5, 1.5)
        net.bn.bias.uniform_(-0.5, 0.5)
        # Logits of the test patches centred with a spread of about 3: probabilities over (0, 1),
        # where CompiledNN's approximate sigmoid is used, not one saturated value.
        logits = net.classifier(net.features(torch.from_numpy(patches()).permute(0, 3, 1, 2)))[:, 0]
        net.classifier.weight.mul_(3 / logits.std())
        net.classifier.bias.sub_(logits.mean() * 3 / logits.std())
    return net


def patches(n: int = 200) -> np.ndarray:
    """Grey patches 0..255 [N, 32, 32, 1] with structure (smooth blobs, not white noise)."""
    g = torch.Generator().manual_seed(1)
    low = torch.rand(n, 1, 6, 6, generator=g) * 255
    return torch.nn.functional.interpolate(low, size=32, mode="bilinear").permute(0, 2, 3, 1).numpy()


def test_the_file_holds_keras_2_layers_and_weights_in_keras_layout(net, tmp_path):
    export(net, tmp_path / "m.h5")
    with h5py.File(tmp_path / "m.h5") as f:
        assert f.attrs["keras_version"].startswith("2.")
        config = json.loads(f.attrs["model_config"])
        kinds = [layer["class_name"] for layer in config["config"]["layers"]]
        assert kinds[:3] == ["InputLayer", "Conv2D", "MaxPooling2D"] and kinds.count("Dense") == 3
        assert config["config"]["output_layers"] == [["classifier", 0, 0], ["regressor", 0, 0]]
        kernel = f["model_weights/conv2d_1/conv2d_1/kernel:0"][()]
        assert kernel.shape == (3, 3, 1, 8)  # HWIO
        np.testing.assert_array_equal(kernel[1, 2, 0, 5], net.stem.weight[5, 0, 1, 2].item())
        names = [n.decode() for n in f["model_weights/depthwiseconv2d_1"].attrs["weight_names"]]
        assert names == ["depthwiseconv2d_1/depthwise_kernel:0"]


def test_dense_after_flatten_reads_the_channels_last_order(net):
    # Keras flattens [H, W, C]; the PyTorch layer read [C, H, W]: the columns are reordered.
    g = KerasGraph()
    x = g.flatten(g.input((2, 3, 4)))
    weight = np.arange(5 * 24, dtype=np.float32).reshape(5, 24)
    g.dense(x, weight)
    kernel = dict(g.weights["dense_1"])["kernel"]  # [in (h, w, c), out]
    chw = np.arange(24).reshape(4, 2, 3)  # PyTorch's column index of each (c, h, w)
    assert kernel[(1 * 3 + 2) * 4 + 3, 2] == weight[2, chw[3, 1, 2]]


def test_layers_that_keras_would_compute_otherwise_are_refused():
    g = KerasGraph()
    x = g.input((32, 32, 3))
    with pytest.raises(ValueError, match="strided 'same'"):
        g.conv2d(x, np.zeros((8, 3, 3, 3), np.float32), stride=2, padding=1)
    with pytest.raises(ValueError, match="the input has 3"):
        g.conv2d(x, np.zeros((8, 1, 3, 3), np.float32))
    with pytest.raises(ValueError, match="used twice"):
        g.relu(x, name="input")


def test_compiled_nn_computes_what_pytorch_computes(net, tmp_path):
    exe = compiled_nn.runner()
    export(net, tmp_path / "m.h5")
    x = patches()
    got = compiled_nn.run(exe, tmp_path / "m.h5", x, tmp_path)
    with torch.no_grad():
        prob, xyr = net(torch.from_numpy(x).permute(0, 3, 1, 2))
    assert got.shape == (len(x), 4)
    np.testing.assert_allclose(got[:, 1:], xyr.numpy(), rtol=0, atol=1e-4 * float(xyr.abs().max()))
    np.testing.assert_allclose(got[:, 0], prob[:, 0].numpy(), rtol=0, atol=1e-2)  # CompiledNN's sigmoid is approximate
    assert np.ptp(prob.numpy()) > 0.1  # the comparison covers more than one saturated value


def test_compiled_nn_sigmoid_breaks_beyond_88_and_clipped_logits_fix_it(tmp_path):
    # Why exports clip their logits: CompiledNN's approximate sigmoid of 100 is 0, of -100 is 1.
    exe = compiled_nn.runner()
    logits = np.array([-1000, -100, -20, -5, 0, 5, 20, 100, 1000], np.float32)
    expected = 1 / (1 + np.exp(-logits.astype(np.float64).clip(-80, 80)))
    outputs = {}
    for clipped in (False, True):
        g = KerasGraph()
        x = g.flatten(g.input((1, 1, 1)))
        x = g.clip(x, -80, 80) if clipped else x
        g.write(tmp_path / f"{clipped}.h5", [g.activation(x, "sigmoid")])
        outputs[clipped] = compiled_nn.run(exe, tmp_path / f"{clipped}.h5", logits.reshape(-1, 1, 1, 1), tmp_path)[:, 0]
    assert outputs[False][logits == -100] > 0.5 and outputs[False][logits == 100] < 0.5  # the quirk
    np.testing.assert_allclose(outputs[True], expected, rtol=0, atol=1e-2)


@pytest.mark.skipif(not (SPQR_MODEL / "feature_extractor_spqr.onnx").is_file() or not REAL.is_dir(),
                    reason="SPQR's published model or the RoboEireann frames are not in ../shared")
def test_spqr_published_files_in_compiled_nn_match_onnx_runtime_on_real_patches(tmp_path):
    from pipeline import spqr
    from pipeline.keras_h5 import from_onnx

    exe = compiled_nn.runner()
    files = [SPQR_MODEL / spqr.FILES[part] for part in ("features", "classifier", "detector")]
    graph, outputs = from_onnx(files[0], files[1:], "spqr")
    graph.write(tmp_path / "spqr.h5", outputs)
    patches = real_grey_patches()
    got = compiled_nn.run(exe, tmp_path / "spqr.h5", patches[..., None], tmp_path)
    prob, xyr = spqr.SpqrModel(SPQR_MODEL)(patches[:, None])
    assert (prob > 0.5).sum() > 100 and (prob < 0.5).sum() > 100  # balls and background both
    np.testing.assert_allclose(got[:, 1:], xyr, rtol=0, atol=1e-4 * spqr.PATCH)  # x, y, r: 1e-4 of the side
    np.testing.assert_allclose(got[:, 0], prob, rtol=0, atol=1e-2)  # CompiledNN's approximate sigmoid


def test_an_onnx_operator_without_a_compiled_nn_layer_is_refused_by_name(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node("Tanh", ["x"], ["y"], name="squash")
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8])])
    onnx.save(helper.make_model(graph), tmp_path / "t.onnx")
    from pipeline.keras_h5 import from_onnx

    with pytest.raises(ValueError, match=r"t\.onnx: operator Tanh \(squash\)"):
        from_onnx(tmp_path / "t.onnx", [])
