# The study, stage by stage. `dvc repro` rebuilds what changed; `dvc dag` draws it.
stages:
  simulate:
    desc: Render the demo NAO logs (B-Human .log + MCAP) of a simulated SPL field, with ground truth
    cmd: python -m pipeline simulate --out data/sim/logs --truth data/sim/truth.parquet
    deps:
      - pipeline/simulate
      - pipeline/logs/bhuman.py
      - pipeline/logs/mcap.py
      - pipeline/imaging.py
    params:
      - simulate
    outs:
      - data/sim/logs
      - data/sim/truth.parquet

  extract:
    desc: Every 20th upper camera frame (and the lower frame after it) -> frames store
    cmd: python -m pipeline extract --input ${extract.input} --out data/frames
    deps:
      - ${extract.input}
      - pipeline/extract.py
      - pipeline/logs
      - pipeline/imaging.py
      - pipeline/store.py
      - pipeline/schema.py
    params:
      - extract
    outs:
      - data/frames
