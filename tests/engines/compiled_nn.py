"""B-Human's CompiledNN, built from ``../shared/vendor/CompiledNN`` with a small runner, for tests
that check what we export with the engine the robots run.

The library's build (cmake, g++, Debian's libhdf5-dev; a few minutes on 2 cores) goes to a cache
folder named by the vendored sources' content, the runner's beside it by its own, once per machine.
:func:`build` raises :class:`Unavailable` saying what is missing where it cannot be built (the
benchmarks say so); :func:`runner` skips the calling test instead.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT.parent / "shared" / "vendor" / "CompiledNN"
RUNNER_SOURCE = Path(__file__).with_name("compiled_nn_runner.cpp")
HDF5_SERIAL = Path("/usr/lib/x86_64-linux-gnu/hdf5/serial")  # Debian's libhdf5-dev


def _hdf5() -> tuple[list[str], list[str]] | None:
    """Include and link flags of the HDF5 C library, or None."""
    for include, lib in ((HDF5_SERIAL / "include", HDF5_SERIAL / "lib"), (Path("/usr/include"), None)):
        if (include / "hdf5.h").is_file():
            return [f"-I{include}"], ([f"-L{lib}"] if lib else []) + ["-lhdf5"]
    return None


class Unavailable(Exception):
    """CompiledNN cannot be built here; the message says what is missing."""


def _digest(root: Path, paths: list[Path]) -> str:
    """A short hash of the files' names (below ``root``) and contents: where they lie does not count."""
    digest = hashlib.sha1()
    for path in paths:
        digest.update(str(path.relative_to(root)).encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def _run(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{(done.stdout + done.stderr)[-4000:]}")


def build() -> Path:
    """The runner's executable, built on first use (CompiledNN's library first, once per machine)."""
    if not (VENDOR / "CMakeLists.txt").is_file():
        raise Unavailable(f"CompiledNN's source is not at {VENDOR} (the shared folder beside the repository)")
    missing = [tool for tool in ("cmake", "g++") if shutil.which(tool) is None]
    hdf5 = _hdf5()
    if missing or hdf5 is None:
        raise Unavailable("building CompiledNN needs " + ", ".join(missing + ([] if hdf5 else ["libhdf5-dev"])))
    sources = sorted(p for p in VENDOR.rglob("*") if p.is_file() and p.suffix in (".cpp", ".h", ".txt", ".cmake"))
    cache_root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ssl-ball"
    cache = cache_root / f"compiled_nn_{_digest(VENDOR, sources)}"
    exe = cache / f"compiled_nn_runner_{_digest(RUNNER_SOURCE.parent, [RUNNER_SOURCE])}"
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time; released if the process dies
        build_dir = cache / "build"
        if not (build_dir / "libCompiledNN.a").is_file():
            _run(["cmake", "-S", str(VENDOR), "-B", str(build_dir), "-DWITH_ONNX=OFF", "-DCMAKE_BUILD_TYPE=Release"])
            _run(["cmake", "--build", str(build_dir), "-j", str(os.cpu_count() or 1)])
        if not exe.is_file():
            includes, links = hdf5
            tmp = exe.with_name(f".{exe.name}.{os.getpid()}.tmp")
            _run(["g++", "-O2", "-std=c++14", str(RUNNER_SOURCE), "-o", str(tmp), f"-I{VENDOR / 'Src'}",
                  f"-I{VENDOR / '3rdParty' / 'B-Human'}", f"-I{VENDOR / '3rdParty' / 'asmjit' / 'src'}", *includes,
                  str(build_dir / "libCompiledNN.a"), *links])
            tmp.replace(exe)
    return exe


def runner() -> Path:
    """:func:`build`, the calling test skipped (with the reason) where CompiledNN cannot be built."""
    try:
        return build()
    except Unavailable as exc:
        import pytest

        pytest.skip(str(exc))


def _invoke(exe: Path, model: Path, inputs: np.ndarray, tmp: Path, *extra: str) -> tuple[np.ndarray, str]:
    inputs = np.ascontiguousarray(inputs, np.float32)
    (tmp / "in.f32").write_bytes(inputs.tobytes())
    done = subprocess.run([str(exe), str(model), str(tmp / "in.f32"), str(tmp / "out.f32"), *extra],
                          capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"CompiledNN failed on {model}:\n{done.stdout}\n{done.stderr}")
    return np.fromfile(tmp / "out.f32", np.float32).reshape(len(inputs), -1), done.stdout


def run(exe: Path, model: Path, inputs: np.ndarray, tmp: Path) -> np.ndarray:
    """``inputs`` [N, ...] (channels_last) through ``model`` in CompiledNN: [N, sum of output sizes]."""
    return _invoke(exe, model, inputs, tmp)[0]


def microseconds_per_sample(exe: Path, model: Path, inputs: np.ndarray, tmp: Path, repeats: int) -> float:
    """The best of ``repeats`` timed passes of ``inputs`` through ``model``, a sample at a time."""
    stdout = _invoke(exe, model, inputs, tmp, str(repeats))[1]
    return float(stdout.split("us_per_sample")[1].split()[0])
