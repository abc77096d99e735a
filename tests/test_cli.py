"""The command line: --help everywhere, clear errors and exit codes, no traceback for user errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def commands() -> list[str]:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(sub.choices)


def test_every_command_has_help():
    assert {"simulate", "extract", "prelabel", "patches", "export-labels", "import-labels", "split", "pretrain",
            "maml", "adapt", "finetune", "final", "evaluate", "report", "detect", "export"} <= set(commands())
    for command in commands():
        done = subprocess.run([sys.executable, "-m", "pipeline", command, "--help"], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert f"usage: python -m pipeline {command}" in done.stdout and "options:" in done.stdout


def test_console_script_is_declared():
    assert 'ssl-ball = "pipeline.cli:main"' in (ROOT / "pyproject.toml").read_text()


@pytest.mark.parametrize("argv0, prog", [("/venv/bin/ssl-ball", "ssl-ball"),
                                         (str(ROOT / "pipeline" / "__main__.py"), "python -m pipeline")])
def test_usage_names_the_command_the_user_typed_and_the_description_is_whole(monkeypatch, capsys, argv0, prog):
    monkeypatch.setattr(sys, "argv", [argv0])
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {prog} ")
    description = " ".join(out.split("\n\n")[1].split())
    assert description.endswith(".") and "params file" in description


def test_log_messages_reach_stderr_while_a_command_runs(capsys):
    import logging

    from pipeline.cli import logging_to_stderr

    log = logging.getLogger("pipeline.somewhere")
    before = logging.getLogger("pipeline").level
    with logging_to_stderr():
        log.info("building something")
        log.debug("epoch 3")
    with logging_to_stderr(verbose=True):
        log.debug("epoch 4")
    with logging_to_stderr(quiet=True):
        log.info("hidden")
        log.warning("a warning")
    err = capsys.readouterr().err
    assert err.splitlines() == ["building something", "epoch 4", "a warning"]
    assert logging.getLogger("pipeline").level == before and not logging.getLogger("pipeline").handlers


def test_bad_input_exits_non_zero_with_the_file_named(tmp_path, capsys):
    bad = tmp_path / "broken.log"
    bad.write_bytes(b"\x09not a log at all")
    params = tmp_path / "params.yaml"
    params.write_text("extract:\n  every_nth: 20\n")
    code = main(["--params", str(params), "--quiet", "extract", "--input", str(bad), "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 1
    assert f"error: {bad}: unknown log format" in err and "Traceback" not in err
    assert not (tmp_path / "f").exists()


def test_final_says_what_its_hard_negative_rounds_need(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("finetune:\n  hard_negatives: {rounds: 1}\n")
    results = tmp_path / "results.json"
    results.write_text('{"best": {"init": "random", "run": "random-0-1"}}')
    code = main(["--params", str(params), "--quiet", "final", "--results", str(results), "--splits", str(tmp_path),
                 "--out", str(tmp_path / "m"), "--curves", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 1 and "give --frames (the frames store) and --labels" in err and "Traceback" not in err
    assert not (tmp_path / "m").exists()


def test_invalid_params_are_listed_together(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("extract:\n  every_nth: -1\n  codec: gif\n")
    code = main(["--params", str(params), "extract", "--input", str(tmp_path), "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err
    assert code == 1 and "extract.every_nth" in err and "extract.codec" in err


@pytest.mark.parametrize("text,message", [("extract: [1, 2]\n", "must be a mapping"), ("a: b: c\n", "not valid YAML")])
def test_malformed_params_file(tmp_path, capsys, text, message):
    params = tmp_path / "params.yaml"
    params.write_text(text)
    assert main(["--params", str(params), "extract", "--out", str(tmp_path / "f")]) == 1
    assert message in capsys.readouterr().err
