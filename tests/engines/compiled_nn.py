"""B-Human's CompiledNN, built from ``../shared/vendor/CompiledNN`` with a small runner, for tests
that check what we export with the engine the robots run.

The build (cmake, g++, Debian's libhdf5-dev; a few minutes on 2 cores) goes to a cache folder
named by the vendored sources' and the runner's content, once per machine; :func:`runner` skips
the calling test, saying what is missing, where it cannot be built.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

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


def _key() -> str:
    digest = hashlib.sha1(RUNNER_SOURCE.read_bytes())
    for path in sorted(VENDOR.rglob("*")):
        if path.is_file() and path.suffix in (".cpp", ".h", ".txt", ".cmake"):
            digest.update(str(path.relative_to(VENDOR)).encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def runner() -> Path:
    """The runner's executable, built on first use (the calling test is skipped where it cannot be)."""
    if not (VENDOR / "CMakeLists.txt").is_file():
        pytest.skip(f"CompiledNN's source is not at {VENDOR} (the shared folder beside the repository)")
    missing = [tool for tool in ("cmake", "g++") if shutil.which(tool) is None]
    hdf5 = _hdf5()
    if missing or hdf5 is None:
        pytest.skip("building CompiledNN needs " + ", ".join(missing + ([] if hdf5 else ["libhdf5-dev"])))
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ssl-ball" / f"compiled_nn_{_key()}"
    exe = cache / "compiled_nn_runner"
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time; released if the process dies
        if not exe.is_file():
            build = cache / "build"
            subprocess.run(["cmake", "-S", str(VENDOR), "-B", str(build), "-DWITH_ONNX=OFF",
                            "-DCMAKE_BUILD_TYPE=Release"], check=True, capture_output=True)
            subprocess.run(["cmake", "--build", str(build), "-j", str(os.cpu_count() or 1)], check=True,
                           capture_output=True)
            includes, links = hdf5
            tmp = exe.with_name(f".{exe.name}.{os.getpid()}.tmp")
            subprocess.run(["g++", "-O2", "-std=c++14", str(RUNNER_SOURCE), "-o", str(tmp),
                            f"-I{VENDOR / 'Src'}", f"-I{VENDOR / '3rdParty' / 'B-Human'}",
                            f"-I{VENDOR / '3rdParty' / 'asmjit' / 'src'}", *includes,
                            str(build / "libCompiledNN.a"), *links], check=True, capture_output=True)
            tmp.replace(exe)
    return exe


def run(exe: Path, model: Path, inputs: np.ndarray, tmp: Path) -> np.ndarray:
    """``inputs`` [N, ...] (channels_last) through ``model`` in CompiledNN: [N, sum of output sizes]."""
    inputs = np.ascontiguousarray(inputs, np.float32)
    (tmp / "in.f32").write_bytes(inputs.tobytes())
    done = subprocess.run([str(exe), str(model), str(tmp / "in.f32"), str(tmp / "out.f32")],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"CompiledNN failed on {model}:\n{done.stdout}\n{done.stderr}"
    return np.fromfile(tmp / "out.f32", np.float32).reshape(len(inputs), -1)
