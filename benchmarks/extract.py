"""Benchmark of ``extract`` on big logs: throughput, the cost ratio against the unavoidable work,
peak memory as the log grows, and the choice of the frames store's lossless codec.

    python benchmarks/extract.py                 # 1 GB B-Human log + 1 GB MCAP (a few minutes)
    python benchmarks/extract.py --gb 0.2        # quicker

For each log: ``ratio = extract / (read + kept decode/encode)`` where ``read`` is one raw
sequential read of the file and ``kept decode/encode`` is decoding and losslessly encoding
only the frames that are kept, on one thread. Target: ratio <= 1.5. Peak RSS of the extract
process is printed for growing log sizes and should stay flat.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import imaging, logs  # noqa: E402
from pipeline.logs import bhuman  # noqa: E402

DISTINCT = 48  # distinct rendered frames, repeated with fresh timestamps to reach the size
EVERY_NTH = 20


def rendered_frames(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(upper, lower) RGB pairs from the simulator, so JPEG sizes and codec costs are realistic."""
    from pipeline.simulate.render import simulate_sequence

    frames = []
    for env in ("indoor", "outdoor_sun", "dusk", "white_balance"):
        for i, (up, lo) in enumerate(simulate_sequence(7, env, n // 4 * 15)):
            if i % 15 == 0:
                frames.append((up.rgb, lo.rgb))
    return frames


def write_bhuman(path: Path, pairs, target_bytes: int) -> list[tuple[str, bytes, int, int]]:
    """A robot-style log of ``target_bytes``; returns the kept payloads (every Nth rule)."""
    payloads = [(bhuman.jpeg_image_payload(u, 0)[16:], bhuman.jpeg_image_payload(l, 0)[16:]) for u, l in pairs]
    kept: list[tuple[str, bytes, int, int]] = []

    def jpeg_message(jpeg: bytes, w: int, h: int, stamp: int) -> bytes:
        return struct.pack("<iiII", w // 2, h // 2, stamp | 0x80000000, len(jpeg)) + jpeg

    def frames():
        written, step = 0, 0
        while written < target_bytes:
            up, lo = payloads[step % len(payloads)]
            stamp = 10_000 + step * 33
            keep = (step + 1) % EVERY_NTH == 0
            for cam, jpeg, (w, h) in (("upper", up, (640, 480)), ("lower", lo, (320, 240))):
                yield bhuman.ThreadFrame(cam.capitalize(), [
                    ("idCameraInfo", bhuman.camera_info_payload(cam, w, h)),
                    ("idJPEGImage", jpeg_message(jpeg, w, h, stamp + (8 if cam == "lower" else 0)))])
                yield bhuman.ThreadFrame("Motion", [("idJointSensorData", bytes(96))])
                if keep:
                    kept.append(("bhuman_jpeg", jpeg, w, h))
                written += len(jpeg) + 150
            step += 1

    bhuman.write_log(path, frames())
    return kept


def write_mcap(path: Path, pairs, target_bytes: int) -> list[tuple[str, bytes, int, int]]:
    from pipeline.logs.mcap import McapImage, write_mcap as write

    jpegs = [(imaging.encode_compressed(u, "jpeg", 75), imaging.encode_compressed(l, "jpeg", 75)) for u, l in pairs]
    kept: list[tuple[str, bytes, int, int]] = []

    def images():
        written, step = 0, 0
        while written < target_bytes:
            up, lo = jpegs[step % len(jpegs)]
            stamp = (10_000 + step * 33) * 1_000_000
            keep = (step + 1) % EVERY_NTH == 0
            for cam, data, (w, h), delay in (("upper", up, (640, 480), 0), ("lower", lo, (320, 240), 8_000_000)):
                yield McapImage(camera=cam, timestamp_ns=stamp + delay, compressed=data, format="jpeg")
                if keep:
                    kept.append(("compressed", data, w, h))
                written += len(data) + 100
            step += 1

    write(path, images(), schema="foxglove_compressed", compression="none")
    return kept


def time_read(path: Path) -> float:
    """One raw sequential read (run twice; the second, warm-cache read is timed, as is extract)."""
    for _ in range(2):
        start = time.perf_counter()
        with open(path, "rb", buffering=0) as f:
            while f.read(8 << 20):
                pass
        elapsed = time.perf_counter() - start
    return elapsed


def time_kept_work(kept, codec: str = "png", level: int = 1) -> tuple[float, int]:
    """Decode + lossless encode of the kept frames only, one thread."""
    start = time.perf_counter()
    size = 0
    for encoding, payload, w, h in kept:
        rgb = logs.decode(encoding, payload, w, h)
        size += len(imaging.encode_lossless(rgb, codec, level))
    return time.perf_counter() - start, size


# Peak RSS of the child itself. (getrusage's ru_maxrss survives fork + exec on Linux and would
# report this benchmark's own memory; VmHWM belongs to the new address space.)
PEAK_RSS_MB = "int(next(l for l in open('/proc/self/status') if l.startswith('VmHWM')).split()[1]) / 1024"


def run_extract(log: Path, out: Path) -> tuple[float, int, dict]:
    """``extract`` in a fresh process: wall time and that process's peak RSS (MB)."""
    code = (
        "import json; from pathlib import Path;"
        "from pipeline.extract import extract; from pipeline.frames import ExtractConfig;"
        f"r = extract([Path({str(log)!r})], Path({str(out)!r}), ExtractConfig(every_nth={EVERY_NTH}), progress=False);"
        f"print(json.dumps({{'frames': r.frames, 'rss_mb': {PEAK_RSS_MB}}}))"
    )
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    elapsed = time.perf_counter() - start
    info = json.loads(done.stdout.strip().splitlines()[-1])
    return elapsed, info["rss_mb"], info


def interpreter_startup() -> tuple[float, float]:
    """Seconds and peak RSS (MB) of a process that only imports the extract stage."""
    code = f"import pipeline.extract; print({PEAK_RSS_MB})"
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True)
    return time.perf_counter() - start, float(done.stdout.strip())


def bench_log(kind: str, path: Path, kept, work: Path) -> dict:
    size = path.stat().st_size
    read_s = time_read(path)
    kept_s, _ = time_kept_work(kept)
    startup, import_rss = interpreter_startup()
    total_s, rss, info = run_extract(path, work / f"frames-{kind}")
    extract_s = total_s - startup  # imports are not per-log work
    assert info["frames"] == len(kept), (info, len(kept))
    ratio = extract_s / (read_s + kept_s)
    cores = os.cpu_count() or 1
    # The same work spread perfectly over every core: what extract's thread pool could reach.
    ratio_cores = extract_s / (read_s + kept_s / cores)
    print(f"{kind:7s} {size / 1e9:5.2f} GB  extract {extract_s:6.1f} s  {size / 1e6 / extract_s:7.1f} MB/s  "
          f"{len(kept) / extract_s:6.1f} kept frames/s  read {read_s:5.2f} s  kept decode+encode {kept_s:6.1f} s  "
          f"ratio {ratio:4.2f} (vs {cores} ideal cores {ratio_cores:4.2f})  "
          f"peak RSS {rss:5.0f} MB (imports alone {import_rss:.0f} MB)", flush=True)
    shutil.rmtree(work / f"frames-{kind}", ignore_errors=True)
    return {"kind": kind, "bytes": size, "extract_s": extract_s, "read_s": read_s, "kept_s": kept_s,
            "ratio": ratio, "ratio_all_cores": ratio_cores, "rss_mb": rss, "import_rss_mb": import_rss,
            "kept": len(kept)}


def codec_table(kept) -> None:
    """The store codec, chosen by measurement on the kept frames."""
    print("\nlossless codec of the frames store (kept frames, one thread):")
    print(f"{'codec':12s} {'encode ms/frame':>16s} {'decode ms/frame':>16s} {'MB':>8s}")
    rgbs = [logs.decode(e, p, w, h) for e, p, w, h in kept[:200]]
    for codec, level in (("png", 1), ("png", 3), ("png", 6), ("webp", 0), ("zstd", 1), ("zstd", 3)):
        start = time.perf_counter()
        blobs = [imaging.encode_lossless(rgb, codec, level) for rgb in rgbs]
        enc = (time.perf_counter() - start) / len(rgbs) * 1000
        start = time.perf_counter()
        for blob, rgb in zip(blobs, rgbs):
            imaging.decode_lossless(blob, codec, rgb.shape[1], rgb.shape[0])
        dec = (time.perf_counter() - start) / len(rgbs) * 1000
        name = f"{codec}-{level}" if codec != "webp" else "webp-lossless"
        print(f"{name:12s} {enc:16.2f} {dec:16.2f} {sum(map(len, blobs)) / 1e6:8.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gb", type=float, default=1.0, help="size of the big logs (default 1.0)")
    parser.add_argument("--work", default=None, help="scratch folder (default: a temp dir)")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-extract-"))
    work.mkdir(parents=True, exist_ok=True)
    target = int(args.gb * 1e9)
    print(f"rendering {DISTINCT} distinct frames ...", flush=True)
    pairs = rendered_frames(DISTINCT)
    try:
        print(f"writing logs of {args.gb} GB into {work} ...", flush=True)
        results = []
        for kind, write in (("bhuman", write_bhuman), ("mcap", write_mcap)):
            for fraction in (0.25, 0.5, 1.0):  # memory must stay flat as the log grows
                path = work / f"{kind}-{fraction}.{'log' if kind == 'bhuman' else 'mcap'}"
                kept = write(path, pairs, int(target * fraction))
                results.append(bench_log(kind, path, kept, work))
                if kind == "bhuman" and fraction == 1.0:
                    codec_table(kept)
                path.unlink()
        print("\n" + json.dumps(results, indent=1))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
