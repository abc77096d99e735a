"""The README is the user's manual: every command it shows exists, every setting it names (and
every setting docs/params.md names) is in params.yaml, and it stays short. Neither it, nor
docs/*.md, nor any docstring or comment of pipeline/ names commit hashes. docs/params.md documents
every setting params.yaml has."""

from __future__ import annotations

import ast
import dataclasses
import io
import re
import shlex
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest
import yaml

from pipeline.models import ModelConfig

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PARAMS_DOC = ROOT / "docs" / "params.md"
PARAMS = yaml.safe_load((ROOT / "params.yaml").read_text())
MAX_LINES = 300

# `section.key` (or deeper) where section is a top-level key of params.yaml; not part of a path
# (pipeline/detect.py) or of a longer dotted name (cv2.detect.x).
SETTING = re.compile(r"(?<![\w./@-])(" + "|".join(map(re.escape, PARAMS)) + r")((?:\.[A-Za-z_]\w*)+)")
FILE_SUFFIXES = {"py", "md", "json", "yaml", "yml", "csv", "parquet", "pt", "onnx", "h5", "png", "html", "txt",
                 "xml", "log", "mcap", "tsv", "lock"}
# Where a section holds the detector's ModelConfig overrides: its fields count as settings.
MODEL_SECTIONS = {("pretext", "model"), ("maml", "model")}
MODEL_FIELDS = {f.name for f in dataclasses.fields(ModelConfig)}
# Mappings whose keys are data, not settings (label names, prompts per class, split names).
FREE_FORM = {("refine", "class_map"), ("prelabel", "prompts"), ("split", "fractions")}
COMMAND = re.compile(r"python -m pipeline ([a-z][a-z0-9-]*)")
# A short or full git commit id: 7 to 40 lowercase hex digits with both a digit and a letter (no
# `git cat-file` here: a CI checkout may be shallow). Words of that shape that are not commits
# (a file hash in an example) go in ALLOWED_HEX.
HASH = re.compile(r"\b[0-9a-f]{7,40}\b")
ALLOWED_HEX: frozenset[str] = frozenset()
DOCS = sorted((ROOT / "docs").glob("*.md"))


def readme() -> str:
    return README.read_text(encoding="utf-8")


def readme_commands() -> list[str]:
    return sorted(set(COMMAND.findall(readme())))


def named_settings(text: str) -> set[tuple[str, ...]]:
    found = set()
    for match in SETTING.finditer(text):
        path = (match.group(1), *match.group(2)[1:].split("."))
        if path[-1] in FILE_SUFFIXES:  # a file name such as split.py or export.onnx
            continue
        found.add(path)
    return found


def in_params(path: tuple[str, ...]) -> bool:
    """Whether ``path`` names a setting: a nested key of params.yaml, or a ModelConfig field
    under pretext.model / maml.model (which params.yaml lists only where it overrides them)."""
    node = PARAMS
    for depth, key in enumerate(path):
        if tuple(path[:depth]) in MODEL_SECTIONS:
            return key in MODEL_FIELDS and depth == len(path) - 1
        if not isinstance(node, dict) or key not in node:
            return False
        node = node[key]
    return True


def test_the_readme_shows_commands():
    assert {"extract", "prelabel", "export-labels", "detect"} <= set(readme_commands())


@pytest.mark.parametrize("command", readme_commands())
def test_every_readme_command_exists(command):
    done = subprocess.run([sys.executable, "-m", "pipeline", command, "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, f"`python -m pipeline {command} --help` failed:\n{done.stderr[-2000:]}"


def readme_command_lines() -> list[str]:
    """Every ``python -m pipeline ...`` the README shows, continuation lines joined, comments cut."""
    text = readme().replace("\\\n", " ")
    lines = [m.group(0) for m in re.finditer(r"python -m pipeline [a-z][^`\n]*", text)]
    return [re.split(r"\s+#", line)[0].strip() for line in lines]


def test_every_readme_command_line_parses():
    from pipeline.cli import build_parser

    lines = readme_command_lines()
    assert len(lines) >= len(readme_commands())
    for line in lines:
        try:
            build_parser().parse_args(shlex.split(line)[3:])
        except SystemExit:
            pytest.fail(f"the README's `{line}` is not a valid command line")


@pytest.mark.parametrize("doc", [README, PARAMS_DOC], ids=lambda p: p.name)
def test_every_documented_setting_is_in_params_yaml(doc):
    text = doc.read_text(encoding="utf-8")
    named = named_settings(text)
    assert named, f"{doc.name} names no settings: is the pattern still right?"
    missing = sorted(".".join(p) for p in named if not in_params(p))
    assert not missing, f"{doc.name} names settings that params.yaml does not have: {missing}"


def test_the_setting_pattern_skips_file_names_and_finds_nested_settings():
    text = "see `pipeline/detect.py`, split.py, `finetune.train.steps=1500` and `pretext.model.input: grey`"
    assert named_settings(text) == {("finetune", "train", "steps"), ("pretext", "model", "input")}
    assert in_params(("pretext", "model", "input")) and not in_params(("pretext", "model", "colour"))
    assert not in_params(("detect", "no_such_setting"))


def test_every_path_the_readme_points_at_exists():
    text = readme()
    paths = set(re.findall(r"\]\(((?:docs|benchmarks|tests|pipeline)/[^)#\s]+)", text))
    paths |= set(re.findall(r"(?<![\w/.])((?:benchmarks|tests|docs)/[\w/.-]+\.(?:py|md))", text))
    assert paths
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, f"README points at files that do not exist: {missing}"


def test_the_readme_is_short():
    lines = readme().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines; the limit is {MAX_LINES}"


def commit_hashes(text: str) -> list[str]:
    """The words of ``text`` that look like commit ids."""
    return sorted({w for w in HASH.findall(text)
                   if re.search(r"\d", w) and re.search(r"[a-f]", w) and w not in ALLOWED_HEX})


def docstrings_and_comments(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every comment and every module, class and function docstring of ``path``."""
    source = path.read_text(encoding="utf-8")
    found = [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(source).readline)
             if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source, str(path))):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc is not None:
                found.append((node.body[0].lineno, doc))
    return found


def test_the_hash_pattern_finds_commits_and_skips_numbers_and_words():
    assert commit_hashes("measured on 8f9ed9b and on 090db24fc53fe8a") == ["090db24fc53fe8a", "8f9ed9b"]
    assert commit_hashes("1,243 s, 1234567 frames, a deadbeef, 6c3b9a (six digits), x8f9ed9b_y") == []


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: p.name)
def test_the_docs_name_no_commit_hashes(doc):
    hashes = commit_hashes(doc.read_text(encoding="utf-8"))
    assert not hashes, f"{doc.relative_to(ROOT)} names what look like commit hashes: {hashes}"


def test_pipeline_docstrings_and_comments_name_no_commit_hashes():
    sources = sorted((ROOT / "pipeline").rglob("*.py"))
    assert len(sources) > 10
    found = [f"{path.relative_to(ROOT)}:{line}: {hashes}" for path in sources
             for line, text in docstrings_and_comments(path) if (hashes := commit_hashes(text))]
    assert not found, "docstrings and comments name what look like commit hashes:\n" + "\n".join(found)


def _sections(text: str) -> dict[str, str]:
    """``## name`` heading -> its text up to the next ``## `` heading (### subsections included)."""
    parts = re.split(r"^## +(.+?)\s*$", text, flags=re.M)
    return {title.strip("` "): body for title, body in zip(parts[1::2], parts[2::2])}


def _code_words(text: str) -> set[str]:
    return {w for span in re.findall(r"`([^`]+)`", text) for w in re.findall(r"[A-Za-z_]\w*", span)}


def test_params_doc_covers_every_setting_of_params_yaml():
    sections = _sections(PARAMS_DOC.read_text(encoding="utf-8"))
    missing = [s for s in PARAMS if s not in sections]
    assert not missing, f"docs/params.md has no section for {missing}"
    undocumented = []
    for section, values in PARAMS.items():
        words = _code_words(sections[section])
        for key, value in values.items():
            if key not in words:
                undocumented.append(f"{section}.{key}")
            if isinstance(value, dict) and (section, key) not in FREE_FORM:
                undocumented += [f"{section}.{key}.{k}" for k in value if k not in words]
    words = _code_words(sections["pretext"])
    undocumented += [f"model setting {f}" for f in sorted(MODEL_FIELDS) if f not in words]
    assert not undocumented, f"docs/params.md does not document: {undocumented}"
