"""Stage export: the ONNX contract, ONNX Runtime vs PyTorch parity, the model card, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pipeline.checkpoints import save_checkpoint
from pipeline.errors import InputError
from pipeline.export import ExportConfig, best_checkpoint, export, load_detector, parity
from pipeline.inference import ort_session
from pipeline.limits import problems_of
from pipeline.models import BallDetector, ModelConfig, split_state
from pipeline.windows import crop, hard_candidates

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "spl-roboeireann"



def _checkpoint(path: Path, seed: int = 0, config: ModelConfig | None = None) -> Path:
    torch.manual_seed(seed)
    detector = BallDetector(config or ModelConfig())
    with torch.no_grad():  # non-trivial norm affine parameters, so the parity test sees them
        for name, p in detector.named_parameters():
            if "norm" in name:
                p.add_(torch.randn_like(p) * 0.2)
    extractor, heads = split_state(detector)
    save_checkpoint(path, kind="detector", extractor_state=extractor, heads_state=heads, config=detector.config,
                    extra={"seed": seed})
    return path


def _results(path: Path, checkpoint: Path | None, **best) -> Path:
    data = {"protocol": {"test_patches": 10, "balls": 5, "random_negatives": 3, "hard_negatives": 2,
                         "negatives_per_ball": 1.0},
            "runs": [{"run": "random-0-1", "test": {"f1": 0.9, "map_70_95": 0.5}, "train_patches": 100}],
            "summary": {"1": {"random": {"f1": {"mean": 0.9, "n": 1}, "map_70_95": {"mean": 0.5, "n": 1}}}}}
    if checkpoint is not None:
        data["best"] = {"checkpoint": str(checkpoint), "run": "random-0-1", "init": "random", "val_loss": 0.1,
                        "chosen_by": "lowest mean validation loss", **best}
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    ckpt = _checkpoint(root / "models" / "random-0-1.pt")
    results = _results(root / "results.json", ckpt)
    detect = root / "detect.json"
    detect.write_text(json.dumps({"name": "demo test frames", "generator": "classical", "frames": 10,
                                  "full_frame": {"ap50": 0.5, "ap75": 0.25, "map_70_95": 0.125, "frames": 10,
                                                 "balls": 8}}))
    result = export(results, root / "out" / "ball_detector.onnx", root / "out" / "model_card.md",
                    ExportConfig(torchscript=True), detect_metrics=[detect])
    return result, load_detector(ckpt)


def _dims(value_info) -> list:
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


def test_the_onnx_contract(exported):
    result, _ = exported
    model = onnx.load(str(result.onnx))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["patch"]
    assert [o.name for o in model.graph.output] == ["ball_prob", "xyr"]
    f32 = onnx.TensorProto.FLOAT
    assert all(v.type.tensor_type.elem_type == f32 for v in [*model.graph.input, *model.graph.output])
    assert _dims(model.graph.input[0]) == ["N", 3, 32, 32]
    assert _dims(model.graph.output[0]) == ["N"]
    assert _dims(model.graph.output[1]) == ["N", 3]
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    # channels_last / addcmul in the PyTorch model must not leak into the graph.
    ops = {n.op_type for n in model.graph.node}
    assert "Transpose" not in ops and "Conv" in ops
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["patch_size"] == "32" and meta["run"] == "random-0-1"
    session = ort_session(result.onnx)
    for n in (1, 7, 16):  # the batch axis is dynamic
        prob, xyr = session.run(None, {"patch": np.zeros((n, 3, 32, 32), np.float32)})
        assert prob.shape == (n,) and xyr.shape == (n, 3)
        assert prob.dtype == np.float32 and xyr.dtype == np.float32
        assert ((prob >= 0) & (prob <= 1)).all() and ((xyr >= 0) & (xyr <= 1)).all()


def test_onnx_runtime_equals_pytorch_on_random_patches(exported):
    result, detector = exported
    session = ort_session(result.onnx)
    rng = np.random.default_rng(1)
    for n in (1, 16, 33):
        assert parity(detector, session, rng.uniform(0, 255, (n, 3, 32, 32))) <= 1e-5
    assert parity(detector, session, np.full((2, 3, 32, 32), 255.0)) <= 1e-5  # saturated input
    assert result.max_diff <= 1e-5


def _real_patches(frames: list[np.ndarray], per_frame: int = 12) -> np.ndarray:
    """Patches cut from frames as the pipeline cuts them (window at ball-like blobs, ``windows.crop``)."""
    out = []
    for rgb in frames:
        for cx, cy, r in hard_candidates(rgb, limit=per_frame):
            side = max(4 * max(r, 3.0), 8.0)
            out.append(crop(rgb, cx - side / 2, cy - side / 2, side, 32))
    return np.stack(out).transpose(0, 3, 1, 2).astype(np.float32)


def test_onnx_runtime_equals_pytorch_on_real_patches_of_a_made_frame(exported):
    from pipeline.simulate.render import simulate_sequence

    result, detector = exported
    upper, lower = next(iter(simulate_sequence(3, "indoor", 1)))
    patches = _real_patches([upper.rgb, lower.rgb])
    assert len(patches) >= 10
    assert parity(detector, ort_session(result.onnx), patches) <= 1e-5


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/spl-roboeireann (real NAO frames) is not here")
def test_onnx_runtime_equals_pytorch_on_real_nao_patches(exported):
    result, detector = exported
    files = sorted((SHARED / "images").glob("*.jpg"))[:4]
    frames = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    assert parity(detector, ort_session(result.onnx), _real_patches(frames)) <= 1e-5


def test_torchscript_and_model_card(exported):
    result, detector = exported
    traced = torch.jit.load(str(result.torchscript))
    x = torch.rand(5, 3, 32, 32) * 255
    with torch.no_grad():
        prob, xyr = traced(x)
        logits, ref = detector(x)
    assert torch.allclose(prob, torch.sigmoid(logits), atol=1e-6) and torch.allclose(xyr, ref, atol=1e-6)
    card = result.card.read_text()
    for text in ("`patch`", "`ball_prob`", "`xyr`", "float32", "[N, 3, 32, 32]", "0..255", "onnxruntime",
                 "python -m pipeline detect", "random-0-1", "validation", "never by test",
                 "| demo test frames | 10 | 10 | 8 | 0.500 | 0.250 | 0.125 | classical |"):
        assert text in card, text
    assert card.index("Full-frame ball detection") < card.index("Patch level")


def test_other_patch_sizes_export(tmp_path):
    ckpt = _checkpoint(tmp_path / "m.pt", config=ModelConfig(patch_size=24))
    r = export(_results(tmp_path / "results.json", ckpt), tmp_path / "o.onnx", tmp_path / "card.md", ExportConfig())
    assert _dims(onnx.load(str(r.onnx)).graph.input[0]) == ["N", 3, 24, 24]


def test_the_final_model_is_exported_and_its_card_says_what_it_learnt_from(tmp_path):
    chosen = _checkpoint(tmp_path / "random-0-1.pt", seed=0)
    final = tmp_path / "final.pt"
    torch.manual_seed(1)
    detector = BallDetector(ModelConfig())
    extractor, heads = split_state(detector)
    save_checkpoint(final, kind="detector", extractor_state=extractor, heads_state=heads, config=detector.config,
                    extra={"seed": 0, "splits": ["train", "val", "test"], "train_patches": 140})
    r = export(_results(tmp_path / "results.json", chosen), tmp_path / "o.onnx", tmp_path / "card.md",
               ExportConfig(), model=final)
    session = ort.InferenceSession(str(r.onnx), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).uniform(0, 255, (4, 3, 32, 32)).astype(np.float32)
    with torch.no_grad():
        expected = torch.sigmoid(detector.eval()(torch.from_numpy(x))[0]).numpy()
    assert np.allclose(session.run(["ball_prob"], {"patch": x})[0], expected, atol=1e-5)
    card = (tmp_path / "card.md").read_text()
    assert "the final model of that choice" in card and "train + val + test splits (140 patches)" in card


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(InputError, match=r"nothere\.json: no such results file"):
        best_checkpoint(tmp_path / "nothere.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match=r"bad\.json: not valid JSON"):
        best_checkpoint(bad)
    with pytest.raises(InputError, match=r"nobest\.json: has no best\.checkpoint"):
        best_checkpoint(_results(tmp_path / "nobest.json", None))
    missing = _results(tmp_path / "missing.json", tmp_path / "gone.pt")
    with pytest.raises(InputError, match=r"gone\.pt: the best checkpoint named in .*missing\.json does not exist"):
        export(missing, tmp_path / "o.onnx", tmp_path / "c.md", ExportConfig())
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match=r"junk\.pt: not a checkpoint"):
        export(_results(tmp_path / "junk.json", junk), tmp_path / "o.onnx", tmp_path / "c.md", ExportConfig())
    assert not (tmp_path / "o.onnx").exists() and not (tmp_path / "c.md").exists()


def test_export_config_validates():
    assert problems_of(ExportConfig()) == []
    assert any("opset" in p for p in problems_of(ExportConfig(opset=13)))


def test_the_proposer_is_exported_beside_the_detector_and_proposes_as_in_pytorch(tmp_path):
    from pipeline.models import BallProposer, ProposerConfig
    from pipeline.proposals import LearnedProposals

    torch.manual_seed(0)
    proposer = BallProposer(ProposerConfig(input_size=(160, 128)))
    with torch.no_grad():  # BatchNorm statistics away from 0 / 1, so parity sees them
        for name, b in proposer.named_buffers():
            if name.endswith("running_mean"):
                b.normal_(0, 0.5)
            elif name.endswith("running_var"):
                b.uniform_(0.5, 2.0)
    save_checkpoint(tmp_path / "proposer.pt", kind="proposer", extractor_state=proposer.state_dict(),
                    config=proposer.config)
    chosen = _checkpoint(tmp_path / "random-0-1.pt")
    r = export(_results(tmp_path / "results.json", chosen), tmp_path / "ball_detector.onnx", tmp_path / "card.md",
               ExportConfig(), proposer=tmp_path / "proposer.pt")
    assert r.proposer_onnx == tmp_path / "ball_proposer.onnx" and r.proposer_diff < 1e-3
    model = onnx.load(str(r.proposer_onnx))
    assert [i.name for i in model.graph.input] == ["frame"] and _dims(model.graph.input[0]) == ["N", 3, 128, 160]
    frames = np.zeros((3, 3, 128, 160), np.float32)
    assert ort_session(r.proposer_onnx).run(["map"], {"frame": frames})[0].shape == (3, 4, 16, 20)
    assert "ball_proposer.onnx" in (tmp_path / "card.md").read_text()
    # detect takes either file: the same candidates.
    rgb = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    from_torch = LearnedProposals(tmp_path / "proposer.pt", max_candidates=30)(rgb)
    from_onnx = LearnedProposals(r.proposer_onnx, max_candidates=30)(rgb)
    assert from_onnx.shape == from_torch.shape == (30, 3)
    assert np.allclose(from_onnx, from_torch, atol=1e-2)
    with pytest.raises(InputError, match=r"ball_detector\.onnx: not an exported proposer"):
        LearnedProposals(tmp_path / "ball_detector.onnx")


def test_a_deployable_model_goes_to_the_robots_folder_folded_and_grey(tmp_path):
    from pipeline import spqr
    from pipeline.inference import OnnxScorer
    from pipeline.targets import reference_outputs

    config = ModelConfig(input="grey", norm="batch", pool_after=(1, 2, 3), xyr_output="linear")
    torch.manual_seed(0)
    detector = BallDetector(config)
    with torch.no_grad():
        for m in detector.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
    extractor, heads = split_state(detector)
    ckpt = tmp_path / "final.pt"
    save_checkpoint(ckpt, kind="detector", extractor_state=extractor, heads_state=heads, config=config)
    result = export(_results(tmp_path / "results.json", ckpt), tmp_path / "ball_detector.onnx",
                    tmp_path / "card.md", ExportConfig(), robot=tmp_path / "robot")
    assert result.robot_problems == [] and result.robot_diff < 1e-4
    assert sorted(p.name for p in (tmp_path / "robot" / "spqr").iterdir()) == sorted(spqr.FILES.values())
    assert (tmp_path / "robot" / "compiled_nn" / "ball_detector.h5").is_file()
    model = onnx.load(str(tmp_path / "ball_detector.onnx"))
    assert _dims(model.graph.input[0]) == ["N", 1, 32, 32]
    assert "BatchNormalization" not in {n.op_type for n in model.graph.node}
    # The single file, the three files and PyTorch agree; the scorer feeds the single file grey.
    rgb = np.random.default_rng(0).integers(0, 256, (16, 32, 32, 3), dtype=np.uint8)
    grey = np.stack([spqr.grey(p) for p in rgb])[:, None].astype(np.float32)
    detector.eval()
    want_prob, want_xyr = reference_outputs(detector, grey)
    prob, xyr = OnnxScorer(tmp_path / "ball_detector.onnx")(rgb)
    np.testing.assert_allclose(prob, want_prob, atol=1e-5)
    np.testing.assert_allclose(xyr * 32, want_xyr, atol=1e-4)
    prob3, xyr3 = spqr.SpqrModel(tmp_path / "robot" / "spqr")(grey)
    np.testing.assert_allclose(xyr3, want_xyr, atol=1e-4)
    card = (tmp_path / "card.md").read_text()
    assert "## On the robot" in card and "Config/NeuralNets/BallPerceptor/" in card
    assert "(int(3.5 r) + 4) & ~3" in (tmp_path / "robot" / "README.md").read_text()


def test_a_group_norm_model_gets_a_robots_folder_that_says_why_it_is_empty(tmp_path):
    ckpt = _checkpoint(tmp_path / "m.pt")
    result = export(_results(tmp_path / "results.json", ckpt), tmp_path / "m.onnx", tmp_path / "card.md",
                    ExportConfig(), robot=tmp_path / "robot")
    assert [p.name for p in (tmp_path / "robot").iterdir()] == ["README.md"]
    assert any("GroupNorm" in p for p in result.robot_problems) and any("input rgb" in p for p in result.robot_problems)
    assert "norm: batch" in (tmp_path / "robot" / "README.md").read_text()
