"""The refinement round trip: export -> (edit) -> import, the audit counts, and bad refined sets."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import imaging, schema
from pipeline.errors import InputError, ParamsError
from pipeline.extract import extract
from pipeline.frames import ExtractConfig
from pipeline.labels import RefineConfig, import_labels
from pipeline.params import build
from pipeline.refine import export_labels, truth_as_labels
from pipeline.store import FramesStore

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def _label(frame_id, cls, x1, y1, x2, y2, score, circle=(math.nan,) * 3):
    return {"frame_id": frame_id, "cls": cls, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "cx": circle[0],
            "cy": circle[1], "r": circle[2], "score": score, "backend": "classical", "backend_version": "2",
            "origin": "pseudo"}


@pytest.fixture
def frames(tmp_path):
    """Three 320x240 frames of an image folder, and pseudo-labels for two of them."""
    folder = tmp_path / "shots"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a_0001", "a_0002", "b_0001"):
        (folder / f"{name}.png").write_bytes(
            imaging.encode_compressed(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), "png"))
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    ids = {Path(n).stem: f for n, f in zip(FramesStore(tmp_path / "frames").index["original_name"],
                                          FramesStore(tmp_path / "frames").index["frame_id"])}
    pseudo = pd.DataFrame([
        _label(ids["a_0001"], "ball", 100, 100, 120, 120, 0.9, (110, 110, 10)),
        _label(ids["a_0001"], "robot", 10, 10, 60, 150, 0.7),
        _label(ids["a_0002"], "ball", 200, 50, 230, 80, 0.8, (215, 65, 15)),
        _label(ids["a_0002"], "ball", 0, 0, 12, 12, 0.65, (4, 4, 8)),  # mostly outside the frame
    ], columns=schema.LABELS.names)
    return tmp_path / "frames", pseudo, ids


def _boxes(table: pd.DataFrame) -> list[tuple]:
    return sorted((r.frame_id, r.cls, round(r.x1, 1), round(r.y1, 1), round(r.x2, 1), round(r.y2, 1))
                  for r in table.itertuples())


@pytest.mark.parametrize("fmt", ["cvat", "coco", "yolo", "labelstudio"])
def test_round_trip_without_edits_gives_back_the_same_boxes(frames, tmp_path, fmt):
    frames_dir, pseudo, _ = frames
    export_labels(frames_dir, pseudo, fmt, tmp_path / "export", progress=False)
    assert len(list((tmp_path / "export" / "images").iterdir())) == 3
    refined = tmp_path / "export"
    if fmt == "labelstudio":  # what a reviewer returns: the predictions accepted as annotations
        tasks = json.loads((refined / "tasks.json").read_text())
        for task in tasks:
            task["annotations"] = [{"id": 1, "result": p["result"]} for p in task.get("predictions", [])] or [
                {"id": 1, "result": []}]
        (refined / "tasks.json").write_text(json.dumps(tasks))
    result = import_labels(frames_dir, pseudo, refined, RefineConfig())
    assert _boxes(result.labels) == _boxes(pseudo)
    assert set(result.labels["origin"]) == {"refined"} and set(result.labels["score"]) == {1.0}
    assert sorted(result.frames["status"]) == ["reviewed"] * 3  # the frame with no boxes was reviewed too
    ball = result.audit["classes"]["ball"]
    assert (ball["kept"], ball["moved"], ball["deleted"], ball["added"]) == (3, 0, 0, 0)
    assert ball["precision"] == ball["recall"] == 1.0
    balls = result.labels[result.labels["cls"] == "ball"].sort_values("x1")
    # CVAT, Label Studio (ellipses) and COCO (a "circle" field) carry the circle; from a YOLO box
    # it is inscribed, or for the ball cut by the corner, half the longer side from the borders.
    corner = [6, 6, 6] if fmt == "yolo" else [4, 4, 8]
    assert np.allclose(balls[["cx", "cy", "r"]].to_numpy(), [corner, [110, 110, 10], [215, 65, 15]], atol=0.01)


def test_scripted_edits_give_the_audit_counts(frames, tmp_path):
    frames_dir, pseudo, ids = frames
    export_labels(frames_dir, pseudo, "cvat", tmp_path / "export", images=False, progress=False)
    path = tmp_path / "export" / "annotations.xml"
    tree = ET.parse(path)
    images = {im.get("name"): im for im in tree.getroot().iter("image")}
    a1, a2, b1 = images["a_0001.png"], images["a_0002.png"], images["b_0001.png"]
    robot = next(b for b in a1.iter("box") if b.get("label") == "robot")
    robot.set("xtl", "30")  # moved: IoU 30/50 = 0.6 < 0.9
    corner = [s for s in a2 if s.get("label") == "ball" and s.get("group_id") == "2"]
    for shape in corner:  # deleted: the false ball in the corner (box and its ellipse)
        a2.remove(shape)
    ET.SubElement(b1, "box", label="Sports Ball", xtl="50", ytl="60", xbr="70", ybr="80", occluded="0")  # added
    tree.write(path)
    result = import_labels(frames_dir, pseudo, tmp_path / "export", RefineConfig())
    classes = result.audit["classes"]
    assert {k: classes["ball"][k] for k in ("kept", "moved", "deleted", "added")} == {
        "kept": 2, "moved": 0, "deleted": 1, "added": 1}
    assert {k: classes["robot"][k] for k in ("kept", "moved", "deleted", "added")} == {
        "kept": 0, "moved": 1, "deleted": 0, "added": 0}
    assert classes["ball"]["precision"] == 2 / 3 and classes["ball"]["recall"] == 2 / 3
    per_frame = result.per_frame.set_index("frame_id")
    assert per_frame.loc[ids["b_0001"], "ball_added"] == 1 and per_frame.loc[ids["a_0002"], "ball_deleted"] == 1
    added = result.labels[result.labels["frame_id"] == ids["b_0001"]].iloc[0]
    assert (added["cls"], added["cx"], added["cy"], added["r"]) == ("ball", 60, 70, 10)  # via class_map, inscribed


def test_unreviewed_frames_are_left_out_or_keep_their_pseudo_labels(frames, tmp_path):
    frames_dir, pseudo, ids = frames
    export_labels(frames_dir, pseudo, "coco", tmp_path / "export", images=False, progress=False)
    path = tmp_path / "export" / "instances_default.json"
    coco = json.loads(path.read_text())
    gone = next(im["id"] for im in coco["images"] if im["file_name"].startswith("a_0002"))
    coco["images"] = [im for im in coco["images"] if im["id"] != gone]
    coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] != gone]
    path.write_text(json.dumps(coco))
    left_out = import_labels(frames_dir, pseudo, tmp_path / "export", RefineConfig())
    assert ids["a_0002"] not in set(left_out.frames["frame_id"]) and len(left_out.frames) == 2
    assert ids["a_0002"] not in set(left_out.labels["frame_id"])
    kept = import_labels(frames_dir, pseudo, tmp_path / "export", RefineConfig(keep_unreviewed=True))
    status = dict(zip(kept.frames["frame_id"], kept.frames["status"]))
    assert status[ids["a_0002"]] == "unreviewed"
    rows = kept.labels[kept.labels["frame_id"] == ids["a_0002"]]
    assert len(rows) == 2 and set(rows["origin"]) == {"pseudo"}
    assert kept.audit["frames_unreviewed"] == 1


def _cvat(tmp_path, body: str, width=320, height=240, name="a_0001.png") -> Path:
    path = tmp_path / "refined.xml"
    path.write_text(f'<annotations><version>1.1</version><image id="0" name="{name}" width="{width}" '
                    f'height="{height}">{body}</image></annotations>')
    return path


@pytest.mark.parametrize(("body", "kwargs", "message"), [
    ('<box label="ball" xtl="1" ytl="1" xbr="9" ybr="9"/>', {"name": "zzz.png"},
     r"image #0 'zzz.png' is not in the frames store"),
    ('<box label="ball" xtl="1" ytl="1" xbr="9" ybr="9"/>', {"width": 640, "height": 480},
     r"is 640x480 in the export but 320x240 in the frames store"),
    ('<box label="ball" xtl="300" ytl="10" xbr="400" ybr="30"/>', {}, r"box #0: .* lies outside the 320x240 image"),
    ('<box label="referee" xtl="1" ytl="1" xbr="9" ybr="9"/>', {}, r"box #0: unknown label 'referee'.*class_map"),
])
def test_bad_refined_sets_name_the_file_and_element(frames, tmp_path, body, kwargs, message):
    frames_dir, pseudo, _ = frames
    path = _cvat(tmp_path, body, **kwargs)
    with pytest.raises(InputError, match=message) as err:
        import_labels(frames_dir, pseudo, path, RefineConfig())
    assert err.value.path == path


def test_duplicate_names_empty_sets_and_malformed_files(frames, tmp_path):
    frames_dir, pseudo, _ = frames
    path = tmp_path / "dup.xml"
    path.write_text('<annotations><version>1.1</version><image id="0" name="a_0001.png" width="320" height="240"/>'
                    '<image id="1" name="sub/a_0001.jpg" width="320" height="240"/></annotations>')
    with pytest.raises(InputError, match="duplicate image names"):
        import_labels(frames_dir, pseudo, path, RefineConfig())
    path.write_text("<annotations><version>1.1</version></annotations>")
    with pytest.raises(InputError, match="holds no images"):
        import_labels(frames_dir, pseudo, path, RefineConfig())
    path.write_text("<annotations><image name='a'>")
    with pytest.raises(InputError, match="line 1"):
        import_labels(frames_dir, pseudo, path, RefineConfig())


def test_clipped_overflow_and_ignored_labels(frames, tmp_path):
    frames_dir, pseudo, ids = frames
    path = _cvat(tmp_path, '<box label="ball" xtl="-3" ytl="200" xbr="20" ybr="243"/>'
                           '<box label="goalpost" xtl="100" ytl="0" xbr="110" ybr="100"/>')
    result = import_labels(frames_dir, pseudo, path, RefineConfig())
    (row,) = result.labels.itertuples()
    assert (row.x1, row.y1, row.x2, row.y2) == (0, 200, 20, 240)
    assert (row.cx, row.cy, row.r) == (0.0, 220.0, 20.0)  # cut by two borders: half the longer side


def test_class_map_values_are_checked():
    with pytest.raises(ParamsError, match=r"class_map: values must be one of \['ball', 'robot', 'ignore'\]"):
        build(RefineConfig, {"class_map": {"ball": "football"}}, "refine")


def test_truth_of_the_stored_frames_only():
    truth = pd.DataFrame({"frame_id": ["f1", "f1", "f2", "f1"], "cls": ["ball", "goalpost", "ball", "robot"],
                          **{c: [1.0, 2.0, 3.0, 4.0] for c in ("x1", "y1", "cx", "cy", "r")},
                          **{c: [5.0, 6.0, 7.0, 8.0] for c in ("x2", "y2")}})
    rows = truth_as_labels(truth, {"f1"})
    assert list(rows["cls"]) == ["ball", "robot"] and set(rows["origin"]) == {"refined"}
    assert list(rows.columns) == schema.LABELS.names


@pytest.mark.skipif(not (SHARED / "data").is_dir(), reason="../shared/data (real NAO frames) is not here")
def test_real_frames_with_yolo_labels_as_the_refined_set(tmp_path):
    root = SHARED / "data" / "spl-roboeireann"
    extract([root / "images"], tmp_path / "frames", ExtractConfig(), progress=False)
    empty = pd.DataFrame(columns=schema.LABELS.names)
    result = import_labels(tmp_path / "frames", empty, root / "labels", RefineConfig())
    assert result.audit["frames_reviewed"] == 291
    assert (result.labels["cls"] == "ball").sum() == 261
    assert result.audit["classes"]["ball"]["added"] == 261


def test_cli_refuses_a_bad_refined_set_and_keeps_the_previous_outputs(frames, tmp_path, capsys):
    from pipeline.cli import main
    from pipeline.store import write_table

    frames_dir, pseudo, _ = frames
    write_table(tmp_path / "pseudo.parquet", pseudo, schema.LABELS)
    good = tmp_path / "good"
    export_labels(frames_dir, pseudo, "cvat", good, images=False, progress=False)
    args = ["--quiet", "import-labels", "--frames", str(frames_dir), "--pseudo", str(tmp_path / "pseudo.parquet"),
            "--out", str(tmp_path / "labels"), "--report", str(tmp_path / "report")]
    assert main([*args, "--refined", str(good)]) == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "labels").iterdir()}
    bad = _cvat(tmp_path, '<box label="ball" xtl="1" ytl="1" xbr="9" ybr="9"/>', name="unknown.png")
    assert main([*args, "--refined", str(bad)]) == 1
    assert "unknown.png' is not in the frames store" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in (tmp_path / "labels").iterdir()} == before


FORMATS = SHARED / "data" / "formats"


@pytest.mark.skipif(not (FORMATS / "cvat").is_dir(), reason="../shared/data/formats (real exports) is not here")
@pytest.mark.parametrize(("export", "images", "boxes", "class_map"), [
    # 12 street images, 125 boxes; their classes mapped through the params table.
    ("cvat/sivadhanya_street", 12, 71 + 29, {"car": "robot", "person": "ball", "building": "ignore", "road": "ignore",
                                         "roof": "ignore"}),
    # Datumaro's CVAT export of a project: subsets Train/Test/Validation with the same file names.
    ("cvat/datumaro_export_project", 3, 3, {"label1": "ball"}),
])
def test_real_cvat_exports_import_through_the_frames_store(tmp_path, export, images, boxes, class_map):
    import warnings

    from pipeline import annotations

    root = FORMATS / export
    extract([root / "images"], tmp_path / "frames", ExtractConfig(), progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shapes = annotations.read(root)
    kept = sum(1 for im in shapes for b in im.boxes if class_map[b.label.lower()] != "ignore")
    result = import_labels(tmp_path / "frames", pd.DataFrame(columns=schema.LABELS.names), root,
                           RefineConfig(class_map=class_map))
    assert result.audit["frames_reviewed"] == images
    assert len(result.labels) == kept == boxes
