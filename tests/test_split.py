"""Stage ``split``: grouping keys, group assignment per condition, leak-free and stratified splits."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.errors import ParamsError, PipelineError
from pipeline.params import build
from pipeline.split import SplitConfig, assign, group_keys, split_patches

FRACTIONS = {"train": 0.7, "val": 0.15, "test": 0.15}


def test_group_keys():
    index = pd.DataFrame({"frame_id": ["l_upper_1", "l_lower_2", "i_a", "i_b", "i_c", "i_d"],
                          "source": ["log1", "log1", "shots", "shots", "shots", "shots"],
                          "original_name": [None, None, "eliza_ball_line_0042.jpg", "sub/eliza_ball_line_0043.jpg",
                                            "mA3.png", "eliza_striker_82_upper.jpg"]})
    assert list(group_keys(index, "source")) == ["log1", "log1", "shots", "shots", "shots", "shots"]
    assert list(group_keys(index, "frame")) == list(index["frame_id"])
    assert list(group_keys(index, "sequence")) == ["log1", "log1", "shots/eliza_ball_line", "shots/eliza_ball_line",
                                                   "shots/mA", "shots/eliza_striker_82_upper"]


def _groups(per_condition: int, conditions=("indoor", "dusk"), size=(10, 30)) -> pd.DataFrame:
    return pd.DataFrame([{"group": f"{c}{i}", "condition": c, "positives": size[0], "negatives": size[1]}
                         for c in conditions for i in range(per_condition)])


@pytest.mark.parametrize(("per_condition", "expected"), [(3, [1, 1, 1]), (6, [4, 1, 1]), (10, [7, 2, 1])])
def test_equal_groups_are_dealt_out_by_the_fractions_per_condition(per_condition, expected):
    split_of = assign(_groups(per_condition), FRACTIONS, seed=0)
    for condition in ("indoor", "dusk"):
        mine = [s for g, s in split_of.items() if g.startswith(condition)]
        assert [mine.count(s) for s in ("train", "val", "test")] in (expected, [expected[0], *expected[:0:-1]])


def test_assignment_is_deterministic_for_a_seed_and_depends_on_it():
    groups = _groups(8, conditions=("indoor",))
    assert assign(groups, FRACTIONS, 3) == assign(groups, FRACTIONS, 3)
    assert any(assign(groups, FRACTIONS, s) != assign(groups, FRACTIONS, 0) for s in range(1, 6))


def _patches(logs: int, conditions=("indoor", "dusk")):
    rows, index = [], []
    for c in conditions:
        for i in range(logs):
            source = f"{c}_log{i}"
            for f in range(3):
                frame = f"{source}_upper_{f:06d}"
                index.append({"frame_id": frame, "source": source, "original_name": None})
                for k, label in enumerate([1, 0, 0, 0]):
                    rows.append({"patch_id": f"{frame}_{k}", "frame_id": frame, "condition": c, "label": label})
    return pd.DataFrame(rows), pd.DataFrame(index)


def test_no_group_in_two_splits_and_every_split_holds_every_condition():
    patches, index = _patches(6)
    result = split_patches(patches, index, SplitConfig())
    manifest = result.manifest
    assert len(manifest) == len(patches) and manifest["patch_id"].is_unique
    assert (manifest.groupby("group")["split"].nunique() == 1).all()
    assert (manifest.groupby("frame_id")["split"].nunique() == 1).all()
    for split in ("train", "val", "test"):
        part = manifest[manifest["split"] == split]
        assert set(part["condition"]) == {"indoor", "dusk"} and set(part["label"]) == {0, 1}
    assert result.summary["splits"]["train"]["groups"] == 8  # 4 of 6 logs per condition
    assert abs(result.summary["splits"]["train"]["share"] - 4 / 6) < 1e-3


def test_too_few_groups_is_a_clear_error():
    patches, index = _patches(1, conditions=("indoor", "dusk"))
    with pytest.raises(PipelineError, match="only 2 groups by 'source'.*group_by sequence"):
        split_patches(patches, index, SplitConfig())


def test_fractions_are_checked():
    with pytest.raises(ParamsError, match="fractions: must be positive and sum to 1"):
        build(SplitConfig, {"fractions": {"train": 0.8, "val": 0.15, "test": 0.15}}, "split")
    with pytest.raises(ParamsError, match="group_by: must be one of"):
        build(SplitConfig, {"group_by": "log"}, "split")


def test_unreviewed_frames_form_the_unlabelled_pool_and_never_reach_val_or_test():
    """Reviewed frames alone decide the split; an unreviewed frame joins the unlabelled pool where
    its recording is train or holds no reviewed frame, and is left out where it is val or test."""
    patches, index = _patches(6)
    # Frame 2 of every log unreviewed, and every frame of two more logs (no reviewed frame at all).
    extra, extra_index = _patches(1)
    extra = extra.assign(frame_id=extra["frame_id"].str.replace("_log0", "_pool"),
                         patch_id=extra["patch_id"].str.replace("_log0", "_pool"), label=1)
    extra_index = extra_index.assign(frame_id=extra_index["frame_id"].str.replace("_log0", "_pool"),
                                     source=extra_index["source"].str.replace("_log0", "_pool"))
    unreviewed = {f for f in index["frame_id"] if f.endswith("_000002")} | set(extra_index["frame_id"])
    alone = split_patches(patches[~patches["frame_id"].isin(unreviewed)], index, SplitConfig())
    split_of_group = dict(zip(alone.manifest["group"], alone.manifest["split"]))

    result = split_patches(pd.concat([patches, extra]), pd.concat([index, extra_index]), SplitConfig(),
                           frozenset(unreviewed))
    manifest = result.manifest.set_index("patch_id")
    for row in manifest.itertuples():
        if row.frame_id in unreviewed:
            assert row.split == "unlabelled"
            assert row.group.endswith("_pool") or split_of_group[row.group] == "train"
        else:
            assert row.split == split_of_group[row.group]
    left_out = [p for p, f in zip(patches["patch_id"], patches["frame_id"])
                if f in unreviewed and split_of_group[f.rsplit("_upper", 1)[0]] in ("val", "test")]
    assert left_out and not manifest.index.isin(left_out).any()
    assert len(manifest) == len(patches) + len(extra) - len(left_out)
    left_out_frames = {p.rsplit("_", 1)[0] for p in left_out}
    assert result.summary["splits"]["unlabelled"]["frames"] == len(unreviewed) - len(left_out_frames)
    assert result.summary["unreviewed_left_out"] == {"patches": len(left_out), "frames": len(left_out_frames)}


def test_a_split_of_unreviewed_frames_only_is_a_clear_error():
    patches, index = _patches(3)
    with pytest.raises(PipelineError, match="no patches of reviewed frames"):
        split_patches(patches, index, SplitConfig(), frozenset(index["frame_id"]))
