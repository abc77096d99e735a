"""The detector in the robots' files: SPQR's three ONNX files (checked in ONNX Runtime as their
robot runs them) and the Keras HDF5 file (checked in B-Human's CompiledNN), against PyTorch; and
SPQR's published files read back into a detector."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from pipeline import spqr, targets
from pipeline.errors import InputError
from pipeline.models import BallDetector, ModelConfig, count_parameters

sys.path.insert(0, str(Path(__file__).parent / "engines"))
import compiled_nn  # noqa: E402
from real_patches import REAL, SPQR_MODEL, real_grey_patches  # noqa: E402

needs_spqr = pytest.mark.skipif(not (SPQR_MODEL / spqr.FILES["features"]).is_file(),
                                reason="SPQR's published model is not in ../shared")
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="the RoboEireann frames are not in ../shared")
DEPLOYABLE = dict(input="grey", norm="batch", pool_after=(1, 2, 3), xyr_output="linear")


def calibrated_batchnorm_detector(patches: np.ndarray) -> BallDetector:
    """A deployable detector whose BatchNorm statistics and affine are not the identity (so a wrong
    fold shows), with ball logits spread over (-3, 3) on ``patches`` (probabilities across (0, 1),
    where CompiledNN's approximate sigmoid is used)."""
    torch.manual_seed(0)
    detector = BallDetector(ModelConfig(**DEPLOYABLE))
    x = torch.from_numpy(patches)
    norms = [m for m in detector.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for module in norms:
            module.weight.uniform_(0.5, 1.5)
            module.bias.uniform_(-0.2, 0.2)
            module.momentum = None  # the running statistics: these patches' own
        detector.train()
        detector(x)
        detector.eval()
        logits, _ = detector(x)
        last = detector.classifier.net[-1]
        last.weight.mul_(1.5 / logits.std())
        last.bias.sub_(logits.mean() * 1.5 / logits.std())
    return detector


def test_a_group_norm_or_rgb_model_is_refused_with_the_setting_to_change():
    with pytest.raises(ValueError, match="GroupNorm.*norm: batch or none"):
        targets.spqr_files(BallDetector(ModelConfig(input="grey")))
    with pytest.raises(ValueError, match="input rgb.*input: grey"):
        targets.spqr_files(BallDetector(ModelConfig(norm="batch")))


def test_the_files_carry_spqrs_names_and_shapes(tmp_path):
    detector = calibrated_batchnorm_detector(np.random.default_rng(0).uniform(0, 255, (64, 1, 32, 32)).astype(np.float32))
    targets.write_spqr_folder(detector, tmp_path)
    graphs = {part: onnx.load(str(tmp_path / name)).graph for part, name in spqr.FILES.items()}

    def io(graph):
        dims = lambda v: [d.dim_value or d.dim_param for d in v.type.tensor_type.shape.dim]  # noqa: E731
        return (graph.input[0].name, dims(graph.input[0])), (graph.output[0].name, dims(graph.output[0]))

    assert io(graphs["features"]) == (("input", ["batch_size", 1, 32, 32]), ("/Reshape_output_0", ["batch_size", 512]))
    assert io(graphs["classifier"])[1] == ("output_classification", ["batch_size", 1])
    assert io(graphs["detector"])[1] == ("output_detection", ["batch_size", 3])
    assert not {n.op_type for g in graphs.values() for n in g.node} & {"BatchNormalization", "InstanceNormalization"}


@needs_spqr
def test_spqrs_published_files_read_into_a_detector_of_their_size_and_function():
    detector = targets.read_spqr_folder(SPQR_MODEL)
    assert [count_parameters(m) for m in (detector.extractor, detector.classifier, detector.regressor)] == [
        13_025, 69_825, 332_547]
    patches = np.random.default_rng(1).uniform(0, 255, (100, 1, 32, 32)).astype(np.float32)
    prob, xyr = spqr.SpqrModel(SPQR_MODEL)(patches)
    want_prob, want_xyr = targets.reference_outputs(detector, patches)
    np.testing.assert_allclose(want_prob, prob, atol=1e-5)
    np.testing.assert_allclose(want_xyr, xyr, atol=1e-4)


@needs_spqr
def test_written_spqr_files_read_back_to_the_same_weights(tmp_path):
    detector = targets.read_spqr_folder(SPQR_MODEL)
    targets.write_spqr_folder(detector, tmp_path)
    again = targets.read_spqr_folder(tmp_path)
    for (key, a), b in zip(detector.state_dict().items(), again.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=key)


def test_a_folder_of_another_layout_is_refused(tmp_path):
    # The pools of the default layout: the weights fit, the function does not.
    detector = BallDetector(ModelConfig(**{**DEPLOYABLE, "pool_after": None, "norm": "none"}))
    targets.write_spqr_folder(detector, tmp_path)
    with pytest.raises(InputError, match="differs from the files"):
        targets.read_spqr_folder(tmp_path)
    (tmp_path / spqr.FILES["classifier"]).unlink()
    with pytest.raises(InputError, match="classification_spqr.onnx missing"):
        targets.read_spqr_folder(tmp_path)


def test_nothing_is_written_when_onnx_runtime_disagrees(tmp_path, monkeypatch):
    detector = BallDetector(ModelConfig(**DEPLOYABLE)).eval()
    monkeypatch.setattr(targets, "reference_outputs", lambda d, p: (np.zeros(len(p)) + 2, np.zeros((len(p), 3))))
    with pytest.raises(RuntimeError, match="not exported"):
        targets.write_spqr_folder(detector, tmp_path / "out")
    assert not (tmp_path / "out").exists()


@needs_real
@pytest.mark.parametrize("source", ["batchnorm", "spqr"])
def test_compiled_nn_and_onnx_runtime_give_pytorchs_outputs_on_real_patches(source, tmp_path):
    exe = compiled_nn.runner()
    patches = real_grey_patches()[:, None]  # [1000, 1, 32, 32]
    if source == "spqr":
        if not (SPQR_MODEL / spqr.FILES["features"]).is_file():
            pytest.skip("SPQR's published model is not in ../shared")
        detector = targets.read_spqr_folder(SPQR_MODEL)
    else:
        detector = calibrated_batchnorm_detector(patches)
    targets.write_spqr_folder(detector, tmp_path / "spqr")
    targets.write_compiled_nn(tmp_path / "spqr", tmp_path / targets.KERAS_FILE)
    want_prob, want_xyr = targets.reference_outputs(detector, patches)
    assert (want_prob > 0.5).sum() > 100 and (want_prob < 0.5).sum() > 100  # both sides of the threshold
    prob, xyr = spqr.SpqrModel(tmp_path / "spqr")(patches)
    np.testing.assert_allclose(xyr, want_xyr, rtol=0, atol=1e-4 * 32)  # 1e-4 of the side
    np.testing.assert_allclose(prob, want_prob, rtol=0, atol=1e-5)
    got = compiled_nn.run(exe, tmp_path / targets.KERAS_FILE, patches.transpose(0, 2, 3, 1), tmp_path)
    np.testing.assert_allclose(got[:, 1:], want_xyr, rtol=0, atol=1e-4 * 32)
    np.testing.assert_allclose(got[:, 0], want_prob, rtol=0, atol=1e-2)  # CompiledNN's approximate sigmoid


@needs_spqr
def test_import_spqr_writes_an_initialisation_that_fine_tuning_starts_from(tmp_path, capsys):
    from pipeline.cli import main
    from pipeline.finetune import initial_detector

    assert main(["import-spqr", "--model", str(SPQR_MODEL), "--out", str(tmp_path / "spqr.pt")]) == 0
    assert "415,397 weights" in capsys.readouterr().out
    detector, origin = initial_detector("spqr", 0, ModelConfig(), tmp_path)
    assert origin["kind"] == "spqr" and origin["not_transferred"] == 0
    assert detector.config.input == "grey" and detector.config.pool_after == (1, 2, 3)
    patches = np.random.default_rng(2).uniform(0, 255, (8, 1, 32, 32)).astype(np.float32)
    np.testing.assert_allclose(targets.reference_outputs(detector, patches)[1], spqr.SpqrModel(SPQR_MODEL)(patches)[1],
                               atol=1e-4)
