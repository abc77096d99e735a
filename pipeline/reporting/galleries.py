"""The page's image galleries: the worst test patches of the best model, upscaled with the true
and the predicted circle drawn in, and a mix of the detect stage's whole-frame overlays (hits,
misses, false positives); each an HTML block of PNG files beside the page."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from pipeline import store
from pipeline.reporting.document import escape, relative_src


def gallery_rows(predictions: pd.DataFrame, run: str, per_gallery: int = 12) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(highest-prob no-ball test patches, lowest-prob ball test patches) of ``run``."""
    test = predictions[(predictions["run"] == run) & (predictions["split"] == "test")]
    fp = test[test["label"] == 0].sort_values(["prob", "patch_id"], ascending=[False, True]).head(per_gallery)
    fn = test[test["label"] == 1].sort_values(["prob", "patch_id"]).head(per_gallery)
    return fp, fn


def read_pixels(splits_dir: Path, patch_ids: list[str]) -> dict[str, np.ndarray]:
    if not patch_ids:
        return {}
    path = Path(splits_dir) / "patches.parquet"
    table = pq.read_table(path, columns=["patch_id", "size", "pixels"], filters=[("patch_id", "in", list(patch_ids))])
    d = table.to_pydict()
    return {p: np.frombuffer(px, np.uint8).reshape(s, s, 3) for p, s, px in zip(d["patch_id"], d["size"], d["pixels"])}


def _circle(img: np.ndarray, xyr, rgb: tuple[int, int, int]) -> None:
    x, y, r = (float(v) for v in xyr)
    if not all(math.isfinite(v) for v in (x, y, r)):
        return
    side = img.shape[0]
    cx, cy = x * side, y * side
    rr = min(max(r * side, 1.0), 4.0 * side)
    if abs(cx) > 8 * side or abs(cy) > 8 * side:
        return
    # shift=4: centre and radius in 1/16 pixels
    cv2.circle(img, (int(round(cx * 16)), int(round(cy * 16))), int(round(rr * 16)), rgb, 1, cv2.LINE_AA, 4)


def draw_patch(rgb: np.ndarray, true_xyr, pred_xyr, zoom: int = 4) -> np.ndarray:
    """The patch upscaled ``zoom`` times (nearest), predicted circle red, true circle green."""
    big = np.ascontiguousarray(cv2.resize(rgb, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST))
    _circle(big, true_xyr, (0, 255, 0))
    _circle(big, pred_xyr, (255, 0, 0))
    return big


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode {path}")
    with store.atomic_file(path) as f:
        f.write(buf.tobytes())


def write_gallery(rows: pd.DataFrame, pixels: dict[str, np.ndarray], folder: Path, prefix: str,
                  zoom: int = 4) -> list[dict]:
    """One PNG per patch in ``folder``; returns [{file, caption, patch_id}]."""
    items = []
    for k, r in enumerate(rows.itertuples(index=False)):
        if r.patch_id not in pixels:
            continue
        img = draw_patch(pixels[r.patch_id], (r.x, r.y, r.r), (r.px, r.py, r.pr), zoom)
        path = Path(folder) / f"{prefix}-{k:02d}.png"
        _write_png(path, img)
        items.append({"file": path, "patch_id": r.patch_id,
                      "caption": f"p={float(r.prob):.3f} · {r.condition} · {r.kind}"})
    return items


def gallery_html(title: str, items: list[dict], base: Path, note: str) -> str:
    out = [f"<h3>{escape(title)}</h3>", f"<p>{escape(note)}</p>"]
    if not items:
        out.append("<p>Not available.</p>")
        return "\n".join(out)
    out.append('<div class="gallery">')
    for it in items:
        src = relative_src(it["file"], base)
        out.append(f'<figure><img src="{escape(src)}" alt="{escape(it["patch_id"])}" title="{escape(it["patch_id"])}">'
                   f"<figcaption>{escape(it['caption'])}</figcaption></figure>")
    out.append("</div>")
    return "\n".join(out)


def overlay_items(folders: list[Path], per_folder: int = 6) -> list[dict]:
    """Up to ``per_folder`` overlay PNGs of each detect output folder. Where its frames.csv has
    the labelled outcome of each frame: a mix, in turn a frame with a hit, a miss and a false
    positive (each kind spread over the frames), then any; else evenly spread over its frames."""
    items = []
    for folder in folders:
        folder = Path(folder)
        files = {f.stem: f for f in sorted((folder / "overlays").glob("*.png"))}
        if not files:
            continue
        outcomes = _frame_outcomes(folder / "frames.csv", files)
        if outcomes is None:
            step = max(1, len(files) // per_folder)
            chosen = list(files)[::step][:per_folder]
        else:
            kinds = [outcomes.index[outcomes["hits"] > 0], outcomes.index[outcomes["misses"] > 0],
                     outcomes.index[outcomes["false_positives"] > 0], outcomes.index]
            queues = [list(_spread(list(k), per_folder)) for k in kinds]
            chosen = []
            while len(chosen) < min(per_folder, len(outcomes)) and any(queues):
                for queue in queues:
                    while queue and queue[0] in chosen:
                        queue.pop(0)
                    if queue and len(chosen) < per_folder:
                        chosen.append(queue.pop(0))
        for stem in chosen:
            caption = f"{folder.name}: {stem}"
            if outcomes is not None and stem in outcomes.index:
                o = outcomes.loc[stem]
                caption += (f" ({_count(o['hits'], 'hit')}, {_count(o['misses'], 'miss', 'misses')}, "
                            f"{_count(o['false_positives'], 'false positive')})")
            items.append({"file": files[stem], "patch_id": stem, "caption": caption})
    return items


def _frame_outcomes(frames_csv: Path, files: dict) -> pd.DataFrame | None:
    """The labelled frames' hits / misses / false positives of a detect folder that have an overlay."""
    try:
        table = pd.read_csv(frames_csv, dtype={"frame_id": str})
    except (OSError, ValueError):
        return None
    if not {"hits", "misses", "false_positives"} <= set(table.columns):
        return None
    table = table.dropna(subset=["hits"])
    table = table[table["frame_id"].isin(files)]
    return table.set_index("frame_id")[["hits", "misses", "false_positives"]].astype(int) if len(table) else None


def _spread(ids: list, n: int) -> list:
    """Up to ``n`` of ``ids``, evenly spaced (the first, then every len/n-th)."""
    return ids[::max(1, len(ids) // n)][:n] if ids else []


def _count(n, one: str, many: str | None = None) -> str:
    return f"{int(n)} {one if int(n) == 1 else many or one + 's'}"
