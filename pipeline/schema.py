"""The on-disk schemas that stages pass to each other: defined once, imported everywhere.

Every artifact table is written and read through ``pipeline.store`` with these schemas, so a
column cannot change meaning or dtype between stages without a test noticing.
"""

from __future__ import annotations

import re

import pyarrow as pa

# One row per stored camera frame (the frames store's shards). ``image`` holds the pixels
# losslessly encoded with ``codec`` (see pipeline.imaging.STORE_CODECS), RGB.
FRAME_META = pa.schema(
    [
        ("frame_id", pa.string()),  # f"{source}_{camera}_{frame_number:06d}", unique in a store
        ("source", pa.string()),  # log / video / folder name (file stem), unique per extraction
        ("source_path", pa.string()),  # the path as given to extract
        ("source_format", pa.string()),  # reader name: bhuman, mcap, video, images, ...
        ("camera", pa.string()),  # upper / lower, or the stream name of non-NAO sources
        ("timestamp_ns", pa.int64()),  # capture time (B-Human: ms since framework start x 1e6)
        ("frame_number", pa.int64()),  # 0-based index of the image among all images of its source
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("condition", pa.string()),  # deployment condition where known (nullable)
        ("original_name", pa.string()),  # relative file path for image-folder sources (nullable)
        ("codec", pa.string()),
    ]
)
FRAMES = FRAME_META.append(pa.field("image", pa.binary()))
# index.parquet: the metadata of every frame plus where its pixels live.
FRAME_INDEX = FRAME_META.append(pa.field("shard", pa.string())).append(pa.field("row", pa.int64()))

# Ground truth of the simulator: one row per visible object per image.
TRUTH = pa.schema(
    [
        ("frame_id", pa.string()),
        ("source", pa.string()),
        ("camera", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("frame_number", pa.int64()),
        ("condition", pa.string()),
        ("cls", pa.string()),  # ball / robot / goalpost
        ("x1", pa.float32()),  # visible box, pixels, clipped to the image
        ("y1", pa.float32()),
        ("x2", pa.float32()),
        ("y2", pa.float32()),
        ("cx", pa.float32()),  # ball circle (unclipped), NaN for other classes
        ("cy", pa.float32()),
        ("r", pa.float32()),
        ("visible_fraction", pa.float32()),
        ("cut_by_border", pa.bool_()),
        ("occluded", pa.bool_()),
    ]
)

# Labels (pseudo from a labeller, or refined by people): one row per box. The same table feeds
# the patches stage whatever produced it.
LABELS = pa.schema(
    [
        ("frame_id", pa.string()),
        ("cls", pa.string()),  # ball / robot
        ("x1", pa.float32()),  # box, pixels, x2/y2 exclusive
        ("y1", pa.float32()),
        ("x2", pa.float32()),
        ("y2", pa.float32()),
        ("cx", pa.float32()),  # ball circle, pixels (NaN for other classes)
        ("cy", pa.float32()),
        ("r", pa.float32()),
        ("score", pa.float32()),  # 0..1; 1 for labels people made
        ("backend", pa.string()),  # classical / yolo_world / labels / a tool name
        ("backend_version", pa.string()),  # algorithm version or weights / file hash
        ("origin", pa.string()),  # pseudo / refined
    ]
)

# The frames whose labels are final after refinement: reviewed by people, or unreviewed frames
# that keep their pseudo-labels. Patches are cut from these frames only (a frame left out is
# not "a frame with no ball").
LABELLED_FRAMES = pa.schema([("frame_id", pa.string()), ("status", pa.string())])  # reviewed / unreviewed
# The split stage's manifest: each patch's split. Patches of unreviewed frames (pseudo-labels only)
# form the unlabelled pool, which only the stages that learn without labels read.
UNLABELLED = "unlabelled"
SPLITS = ("train", "val", "test")

# Ball / no-ball patches: fixed-size RGB crops (raw uint8 bytes, ``size`` x ``size`` x 3) with
# the ball's position normalised to the patch side, and everything needed to group or split
# them without leaking frames (source log, camera, condition, frame id).
PATCHES = pa.schema(
    [
        ("patch_id", pa.string()),  # f"{frame_id}_{kind}_{index}"
        ("frame_id", pa.string()),
        ("source", pa.string()),
        ("camera", pa.string()),
        ("condition", pa.string()),
        ("label", pa.int8()),  # 1 ball, 0 no ball
        ("kind", pa.string()),  # positive / random / hard
        ("x", pa.float32()),  # ball centre and radius as fractions of the patch side (NaN: no ball)
        ("y", pa.float32()),
        ("r", pa.float32()),
        ("cut_by_border", pa.bool_()),  # the ball's circle crosses the frame border
        ("window_x", pa.float32()),  # the crop in frame pixels: left, top, side
        ("window_y", pa.float32()),
        ("window_size", pa.float32()),
        ("origin", pa.string()),  # labels that produced it: pseudo / refined
        ("size", pa.int32()),
        ("pixels", pa.binary()),
    ]
)

# Predictions of the fine-tuned models on the val and test patches: one row per model and patch.
# The evaluate stage writes them; the report reads them (tables, curves, galleries).
PREDICTIONS = pa.schema(
    [
        ("run", pa.string()),  # <init>-<seed>-<fraction>
        ("init", pa.string()),
        ("seed", pa.int32()),
        ("fraction", pa.float32()),
        ("patch_id", pa.string()),
        ("split", pa.string()),  # val / test
        ("condition", pa.string()),
        ("kind", pa.string()),  # positive / random / hard
        ("label", pa.int8()),
        ("x", pa.float32()),  # true ball circle, fractions of the patch side (NaN: no ball)
        ("y", pa.float32()),
        ("r", pa.float32()),
        ("prob", pa.float32()),  # predicted ball probability
        ("px", pa.float32()),  # predicted circle
        ("py", pa.float32()),
        ("pr", pa.float32()),
    ]
)

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(name: str) -> str:
    """A file-system- and annotation-tool-safe version of a source or camera name."""
    return _UNSAFE.sub("-", name).strip("-") or "unnamed"


def frame_id(source: str, camera: str, frame_number: int, key: str | None = None) -> str:
    """The one definition of a frame's id; also the file stem when frames are exported and of
    detect's overlays. A log's frame: ``<source>_<camera>_<number>``; an image of a folder
    (``key``: its path in the folder) keeps its file's name, ``<source>_<path>``, so that every
    table row and overlay says which file a person should open."""
    if key:
        return f"{safe_name(source)}_{safe_name(key)}"
    return f"{safe_name(source)}_{safe_name(camera)}_{frame_number:06d}"

# Full-frame detections of the ball detector (``pipeline.detect``): one row per detected ball.
DETECTIONS = pa.schema(
    [
        ("frame_id", pa.string()),
        ("source", pa.string()),
        ("camera", pa.string()),
        ("cx", pa.float32()),  # ball circle, frame pixels
        ("cy", pa.float32()),
        ("r", pa.float32()),
        ("x1", pa.float32()),  # the circle's box clipped to the frame, pixels
        ("y1", pa.float32()),
        ("x2", pa.float32()),
        ("y2", pa.float32()),
        ("score", pa.float32()),  # ball probability of the window the circle came from
        ("generator", pa.string()),  # candidate generator: classical / sliding
        ("window_x", pa.float32()),  # that window in frame pixels: left, top, side
        ("window_y", pa.float32()),
        ("window_size", pa.float32()),
    ]
)
