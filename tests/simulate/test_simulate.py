"""Stage ``simulate``: the plan of logs, and the logs it records read back through the readers."""

from __future__ import annotations

import hashlib

import pytest

from pipeline import logs, schema
from pipeline.errors import ParamsError
from pipeline.logs.base import ReadReport
from pipeline.params import build
from pipeline.simulate import SimulateConfig, plan_logs, simulate
from pipeline.store import read_table


def test_every_condition_is_recorded_in_every_format():
    plans = plan_logs(SimulateConfig(logs=12))
    pairs = {(p.environment, p.format) for p in plans}
    assert pairs == {(e, f) for e in ("indoor", "outdoor_sun", "dusk", "white_balance") for f in ("bhuman", "mcap")}
    assert len({p.seed for p in plans}) == 12 and len({p.name for p in plans}) == 12


def test_config_is_validated():
    with pytest.raises(ParamsError) as err:
        build(SimulateConfig, {"logs": 0, "environments": ["moon"], "formats": ["rosbag"], "mcap_schema": "x"}, "simulate")
    for part in ("simulate.logs", "simulate.environments", "simulate.formats", "simulate.mcap_schema"):
        assert part in str(err.value)


def digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_recorded_logs_read_back_and_match_the_truth(tmp_path):
    config = SimulateConfig(logs=2, frames_per_log=6, environments=["dusk"], workers=1)
    result = simulate(tmp_path / "logs", tmp_path / "truth.parquet", config, progress=False)
    assert [p.suffix for p in result.logs] == [".log", ".mcap"]
    truth = read_table(tmp_path / "truth.parquet", schema.TRUTH)
    assert set(truth["condition"]) == {"dusk"}
    for path in result.logs:
        info, images = logs.detect(path).open(path, ReadReport())
        assert info.condition == "dusk"
        seen = [(im.camera, im.timestamp_ns) for im in images]
        assert [c for c, _ in seen] == ["upper", "lower"] * 6
        ids = {schema.frame_id(path.stem, c, n): t for n, (c, t) in enumerate(seen)}
        rows = truth[truth["source"] == path.stem]
        assert set(rows["frame_id"]) <= set(ids)
        assert all(ids[f] == t for f, t in zip(rows["frame_id"], rows["timestamp_ns"]))
    # The same logs whatever the number of worker processes.
    again = SimulateConfig(logs=2, frames_per_log=6, environments=["dusk"], workers=2)
    simulate(tmp_path / "logs2", tmp_path / "truth2.parquet", again, progress=False)
    assert digests(tmp_path / "logs") == digests(tmp_path / "logs2")
    assert (tmp_path / "truth.parquet").read_bytes() == (tmp_path / "truth2.parquet").read_bytes()
