"""The whole params file checked at once: every problem of every section in one message, before
any stage works (stage check-params at the head of the DAG)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.check import SECTIONS, check_file

ROOT = Path(__file__).resolve().parents[1]


def _edited(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load((ROOT / "params.yaml").read_text())
    edit(data)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_the_shipped_params_are_valid():
    assert check_file(ROOT / "params.yaml") == []
    assert set(yaml.safe_load((ROOT / "params.yaml").read_text())) == set(SECTIONS)


def test_every_problem_of_every_section_in_one_message(tmp_path, capsys):
    def edit(d):
        d["train"]["lr"] = "fast"  # a type
        d["detect"]["nms_iou"] = 3  # a range
        d["simulate"]["logs"] = -1
        d["split"]["group_by"] = "robot"  # a name
        d["pretext"]["triplet"]["margin"] = -1  # a task's own settings
        d["finetune"]["inits"] = ["random", "colourization"]  # a name from another section
        d["maml"]["inner_lr"] = -0.1
        d["finetun"] = {"seeds": [0]}  # a misspelt section
        d["export"]["opset"] = 17.5
        d["finetune"]["hard_negatives"]["per_frame"] = 0  # a nested section's range
        d["finetune"]["hard_negatives"]["round"] = 1  # ... and its own names

    path = _edited(tmp_path, edit)
    problems = check_file(path)
    expected = ["train.lr", "detect.nms_iou", "simulate.logs", "split.group_by", "pretext.triplet",
                "finetune.inits", "maml.inner_lr", "finetun: unknown section", "export.opset",
                "finetune.hard_negatives.per_frame: must be >= 1",
                "finetune.hard_negatives.round: unknown setting (known: per_frame, rounds, threshold)"]
    for key in expected:
        assert sum(p.startswith(key) for p in problems) == 1, (key, problems)
    assert len(problems) == len(expected)
    assert main(["--params", str(path), "check-params", "--out", str(tmp_path / "ok.json")]) == 1
    err = capsys.readouterr().err
    assert f"{len(expected)} invalid setting(s)" in err and all(k in err for k in expected)
    assert "git checkout" in err  # how to undo what a failed `dvc exp run -S` left in params.yaml
    assert not (tmp_path / "ok.json").exists()


def test_a_section_that_is_not_a_mapping(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("pretext: 3\nfinetune: [1]\ndetect: {nms_iou: 2}\n")
    problems = check_file(path)
    assert sum("section 'pretext' must be a mapping" in p for p in problems) == 1
    assert any("section 'finetune' must be a mapping" in p for p in problems)
    assert any(p.startswith("detect.nms_iou") for p in problems)


@pytest.mark.parametrize("text, message", [("simulate: [1, 2\n", "not valid YAML"), ("- a\n", "mapping"),
                                           ("simulate: 3\n", "must be a mapping")])
def test_a_broken_file_is_one_clear_problem(tmp_path, text, message):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    (problem,) = check_file(path)
    assert str(path) in problem and message in problem
    assert "not found" in check_file(tmp_path / "absent.yaml")[0]


def test_the_dvc_metrics_are_the_headline_alone():
    """`dvc metrics show` prints one column per key of every metrics file: only the report's
    headline is one (results.json and the stage reports are plain outputs)."""
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    declared = [(name, next(iter(m)) if isinstance(m, dict) else m)
                for name, stage in dvc["stages"].items() for m in stage.get("do", stage).get("metrics", [])]
    assert declared == [("report", "metrics/headline.json")]


def test_check_params_heads_the_dag():
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    stages = dvc["stages"]
    check = stages.pop("check-params")
    assert set(check["params"]) == set(SECTIONS)
    for name, stage in stages.items():
        body = stage.get("do", stage)
        assert "reports/params/check.json" in body["deps"], name


def test_an_imported_checkpoint_in_models_pretext_is_a_valid_init(tmp_path):
    path = _edited(tmp_path, lambda d: d["finetune"].__setitem__("inits", ["random", "spqr"]))
    assert any(p.startswith("finetune.inits: ['spqr']") and "import-spqr" in p for p in check_file(path))
    (tmp_path / "models" / "pretext").mkdir(parents=True)
    (tmp_path / "models" / "pretext" / "spqr.pt").write_bytes(b"")
    assert check_file(path) == []


def test_an_override_sets_a_nested_value_parsed_as_yaml():
    from pipeline.errors import ParamsError
    from pipeline.params import set_setting

    params = {"detect": {"max_candidates": 64}}
    set_setting(params, "detect.max_candidates=16")
    set_setting(params, "detect.learned_scales=[0.85, 1.7]")
    set_setting(params, "pretext.model.pool_after=[1,2,3]")  # sections made as needed
    assert params == {"detect": {"max_candidates": 16, "learned_scales": [0.85, 1.7]},
                      "pretext": {"model": {"pool_after": [1, 2, 3]}}}
    with pytest.raises(ParamsError, match="expected section.key=value"):
        set_setting(params, "detect.max_candidates")
