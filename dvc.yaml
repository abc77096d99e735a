# The study, stage by stage. `dvc repro` rebuilds what changed; `dvc dag` draws it.
stages:
  check-params:
    desc: Every setting of params.yaml checked (types, ranges, names, unknown sections) before any stage works
    cmd: python -m pipeline check-params --out reports/params/check.json
    deps:
      - pipeline/bookkeeping.py
      - pipeline/check.py
      - pipeline/checkpoints.py
      - pipeline/conditions.py
      - pipeline/finetune.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/kernels
      - pipeline/labelers
      - pipeline/limits.py
      - pipeline/maml.py
      - pipeline/meta_learning.py
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/optimizer.py
      - pipeline/params.py
      - pipeline/patchset.py
      - pipeline/plots.py
      - pipeline/pretext
      - pipeline/pretrain.py
      - pipeline/proposals.py
      - pipeline/proposer.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/study.py
      - pipeline/training.py
      - pipeline/windows.py
      - pipeline/workers.py
    params:
      - simulate
      - extract
      - prelabel
      - patches
      - refine
      - split
      - pretext
      - train
      - maml
      - finetune
      - proposer
      - detect
      - export
    outs:
      - reports/params/check.json:
          cache: false

  simulate:
    desc: Render the demo NAO logs (B-Human .log + MCAP) of a simulated SPL field, with ground truth
    cmd: python -m pipeline simulate --out data/sim/logs --truth data/sim/truth.parquet
    deps:
      - reports/params/check.json
      - pipeline/imaging.py
      - pipeline/logs
      - pipeline/numerics.py
      - pipeline/schema.py
      - pipeline/simulate
      - pipeline/store.py
    params:
      - simulate
    outs:
      - data/sim/logs
      - data/sim/truth.parquet

  extract:
    desc: Every 20th upper camera frame (and the lower frame after it) -> frames store
    cmd: python -m pipeline extract --input ${extract.input} --out data/frames
    deps:
      - reports/params/check.json
      - ${extract.input}
      - pipeline/extract.py
      - pipeline/frames.py
      - pipeline/imaging.py
      - pipeline/logs
      - pipeline/numerics.py
      - pipeline/schema.py
      - pipeline/store.py
    params:
      - extract
    outs:
      - data/frames

  prelabel:
    desc: Pseudo-label every frame (ball, robot); ball precision / recall against the simulator's truth
    cmd: python -m pipeline prelabel --frames data/frames --out data/labels/pseudo.parquet --truth data/sim/truth.parquet --report reports/prelabel
    deps:
      - reports/params/check.json
      - data/frames
      - data/sim/truth.parquet
      - pipeline/annotations
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/labelers
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/patchset.py
      - pipeline/plots.py
      - pipeline/prelabel.py
      - pipeline/proposals.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/windows.py
    params:
      - prelabel
      - detect
      - patches.ball_share
    outs:
      - data/labels/pseudo.parquet
      - reports/prelabel/report.md
      - reports/prelabel/scores.png
      - reports/prelabel/quality.json:
          cache: false

  patches:
    desc: Ball / no-ball 32x32 patches from the pseudo-labels (positives, random and hard negatives)
    cmd: python -m pipeline patches --frames data/frames --labels data/labels/pseudo.parquet --out data/patches/pseudo
    deps:
      - reports/params/check.json
      - data/frames
      - data/labels/pseudo.parquet
      - pipeline/imaging.py
      - pipeline/numerics.py
      - pipeline/patches.py
      - pipeline/patchset.py
      - pipeline/schema.py
      - pipeline/store.py
      - pipeline/windows.py
    params:
      - patches
    outs:
      - data/patches/pseudo

  demo-refined:
    desc: The demo's "manual refinement" - the simulator's truth exported as CVAT, as an annotator returns it
    cmd: python -m pipeline export-labels --frames data/frames --labels data/sim/truth.parquet --from-truth --format cvat --no-images --out data/sim/refined
    deps:
      - reports/params/check.json
      - data/frames
      - data/sim/truth.parquet
      - pipeline/annotations
      - pipeline/imaging.py
      - pipeline/labelers
      - pipeline/labels.py
      - pipeline/metrics.py
      - pipeline/numerics.py
      - pipeline/refine.py
      - pipeline/schema.py
      - pipeline/store.py
    outs:
      - data/sim/refined

  refine:
    desc: Import the refined labels (CVAT / COCO / YOLO / Label Studio, from refine.refined) and audit the changes
    cmd: python -m pipeline import-labels --frames data/frames --pseudo data/labels/pseudo.parquet --out data/labels/refined --report reports/refine
    deps:
      - reports/params/check.json
      - data/frames
      - data/labels/pseudo.parquet
      - ${refine.refined}
      - pipeline/annotations
      - pipeline/imaging.py
      - pipeline/labelers/base.py
      - pipeline/labelers/from_files.py
      - pipeline/labels.py
      - pipeline/metrics.py
      - pipeline/numerics.py
      - pipeline/refine.py
      - pipeline/schema.py
      - pipeline/store.py
    params:
      - refine
    outs:
      - data/labels/refined
      - reports/refine/audit.md
      - reports/refine/per_frame.csv
      - reports/refine/audit.json:
          cache: false

  split:
    desc: Patches from the final labels, split into train / val / test by whole logs, per condition
    cmd: python -m pipeline split --frames data/frames --labels data/labels/refined --out data/splits --report reports/split
    deps:
      - reports/params/check.json
      - data/frames
      - data/labels/refined
      - pipeline/imaging.py
      - pipeline/numerics.py
      - pipeline/patchset.py
      - pipeline/schema.py
      - pipeline/split.py
      - pipeline/store.py
      - pipeline/windows.py
    params:
      - patches
      - split
    outs:
      - data/splits
      - reports/split/summary.json:
          cache: false

  pretrain:
    foreach: ${pretext.tasks}
    do:
      desc: Self-supervised pretraining of the feature extractor on the ${item} pretext task
      cmd: >-
        python -m pipeline pretrain --task ${item} --splits data/splits --out models/pretext/${item}.pt
        --metrics metrics/pretext/${item}.csv --figure reports/pretext/${item}.png
        --live metrics/pretext/${item} --resume
      deps:
        - reports/params/check.json
        - data/splits
        - pipeline/bookkeeping.py
        - pipeline/checkpoints.py
        - pipeline/imaging.py
        - pipeline/kernels
        - pipeline/models
        - pipeline/numerics.py
        - pipeline/optimizer.py
        - pipeline/patchset.py
        - pipeline/plots.py
        - pipeline/pretext
        - pipeline/pretrain.py
        - pipeline/schema.py
        - pipeline/store.py
        - pipeline/study.py
        - pipeline/training.py
        - pipeline/windows.py
      params:
        - train
        - pretext.model
        - pretext.${item}
      outs:
        - models/pretext/${item}.pt
        - reports/pretext/${item}.png
        - metrics/pretext/${item}/metrics.json:
            cache: false
      plots:
        - metrics/pretext/${item}.csv:
            cache: false
            x: epoch
            y: val_loss
        - metrics/pretext/${item}/plots/metrics:
            cache: false
            x: step

  maml:
    desc: MAML over deployment conditions (second order) -> the maml initialisation, in the pretext checkpoint format
    cmd: >-
      python -m pipeline maml --splits data/splits --out models/pretext/maml.pt --metrics reports/maml/curves.csv
      --figure reports/maml/curves.png --report reports/maml/summary.json --resume
    deps:
      - reports/params/check.json
      - data/splits
      - pipeline/bookkeeping.py
      - pipeline/checkpoints.py
      - pipeline/conditions.py
      - pipeline/imaging.py
      - pipeline/kernels
      - pipeline/maml.py
      - pipeline/meta_learning.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/optimizer.py
      - pipeline/patchset.py
      - pipeline/plots.py
      - pipeline/pretext
      - pipeline/schema.py
      - pipeline/store.py
      - pipeline/study.py
      - pipeline/training.py
      - pipeline/windows.py
    params:
      - maml
      - pretext.model
    outs:
      - models/pretext/maml.pt
      - reports/maml/curves.png
      - reports/maml/summary.json:
          cache: false
    plots:
      - reports/maml/curves.csv:
          x: iteration
          y: post_query_loss
          cache: false

  finetune:
    foreach: ${finetune.inits}
    do:
      desc: Fine-tune the detector from the ${item} initialisation, every seed at every label fraction
      cmd: >-
        python -m pipeline finetune --init ${item} --splits data/splits
        --pretext models/pretext --out models/finetuned/${item} --curves metrics/finetuned/${item} --resume
      deps:
        - reports/params/check.json
        - data/splits
        - models/pretext
        - pipeline/bookkeeping.py
        - pipeline/checkpoints.py
        - pipeline/finetune.py
        - pipeline/imaging.py
        - pipeline/kernels
        - pipeline/models
        - pipeline/numerics.py
        - pipeline/optimizer.py
        - pipeline/patchset.py
        - pipeline/pretext
        - pipeline/schema.py
        - pipeline/store.py
        - pipeline/study.py
        - pipeline/training.py
        - pipeline/windows.py
        - pipeline/workers.py
      params:
        - train
        - pretext.model
        - finetune.seeds
        - finetune.label_fractions
        - finetune.reg_weight
        - finetune.ball_weight
        - finetune.train
      outs:
        - models/finetuned/${item}
      plots:
        - metrics/finetuned/${item}:
            cache: false
            x: epoch
            y: val_loss

  evaluate:
    desc: Every fine-tuned model on the test split (the paper's tables, intervals over seeds); best init by val loss
    cmd: >-
      python -m pipeline evaluate --splits data/splits --models models/finetuned
      --results metrics/results.json --predictions metrics/predictions.parquet
    deps:
      - reports/params/check.json
      - data/splits
      - models/finetuned
      - pipeline/annotations
      - pipeline/bookkeeping.py
      - pipeline/checkpoints.py
      - pipeline/evaluate.py
      - pipeline/finetune.py
      - pipeline/frames.py
      - pipeline/imaging.py
      - pipeline/kernels
      - pipeline/labelers
      - pipeline/labels.py
      - pipeline/logs
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/optimizer.py
      - pipeline/patchset.py
      - pipeline/pretext
      - pipeline/schema.py
      - pipeline/store.py
      - pipeline/study.py
      - pipeline/training.py
      - pipeline/windows.py
      - pipeline/workers.py
    params:
      - finetune.inits
      - finetune.seeds
      - finetune.label_fractions
    outs:
      - metrics/predictions.parquet
      - metrics/results.json:
          cache: false

  final:
    desc: The deployed model - the initialisation and seed evaluate chose, fine-tuned on finetune.final_splits
    cmd: >-
      python -m pipeline final --results metrics/results.json --splits data/splits
      --pretext models/pretext --out models/final --curves models/final --resume
      --frames data/frames --labels data/labels/refined/labels.parquet
    deps:
      - reports/params/check.json
      - metrics/results.json
      - data/splits
      - data/frames
      - data/labels/refined
      - models/pretext
      - models/proposer.pt
      - pipeline/bookkeeping.py
      - pipeline/checkpoints.py
      - pipeline/finetune.py
      - pipeline/hard_negatives.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/kernels
      - pipeline/labelers
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/optimizer.py
      - pipeline/patchset.py
      - pipeline/pretext
      - pipeline/proposals.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/study.py
      - pipeline/training.py
      - pipeline/windows.py
      - pipeline/workers.py
    params:
      - train
      - pretext.model
      - finetune.reg_weight
      - finetune.ball_weight
      - finetune.final_splits
      - finetune.hard_negatives
      - finetune.train
      - detect
      - patches.ball_share
      - patches.max_overlap
    outs:
      - models/final

  report:
    desc: The study report - the paper's tables beside ours, plots, audit, galleries (reports/index.html)
    cmd: >-
      python -m pipeline report --results metrics/results.json --predictions metrics/predictions.parquet
      --splits data/splits --curves metrics/finetuned --pretext metrics/pretext --audit reports/refine/audit.json
      --quality reports/prelabel/quality.json --split-summary reports/split/summary.json
      --markdown metrics/results.md --plots metrics/plots --html reports/index.html --headline metrics/headline.json
      --detect reports/detect/metrics.json reports/detect/real.json --overlays reports/detect/demo reports/detect/real
      --coverage reports/proposer/coverage.json
    deps:
      - reports/params/check.json
      - reports/proposer/coverage.json
      - metrics/results.json
      - reports/detect/metrics.json
      - reports/detect/real.json
      - reports/detect/demo
      - reports/detect/real
      - metrics/predictions.parquet
      - data/splits
      - metrics/finetuned
      - metrics/pretext
      - reports/refine/audit.json
      - reports/prelabel/quality.json
      - reports/split/summary.json
      - pipeline/fullframe.py
      - pipeline/imaging.py
      - pipeline/metrics.py
      - pipeline/numerics.py
      - pipeline/plots.py
      - pipeline/report.py
      - pipeline/reporting
      - pipeline/schema.py
      - pipeline/store.py
    outs:
      - metrics/results.md:
          cache: false
      - metrics/plots:
          cache: false
      - reports/index.html
      - reports/figures
    metrics:
      - metrics/headline.json:
          cache: false

  proposer:
    desc: The ball proposer (whole frame -> where balls are) trained on the train split's frames; candidate coverage, learned against classical
    cmd: >-
      python -m pipeline proposer --frames data/frames --labels data/labels/refined/labels.parquet
      --manifest data/splits/manifest.csv --out models/proposer.pt --curves metrics/proposer.csv
      --report reports/proposer/coverage.json --resume
    deps:
      - reports/params/check.json
      - data/frames
      - data/labels/refined
      - data/splits
      - pipeline/bookkeeping.py
      - pipeline/checkpoints.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/kernels
      - pipeline/labelers
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/optimizer.py
      - pipeline/patchset.py
      - pipeline/pretext
      - pipeline/proposals.py
      - pipeline/proposer.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/training.py
      - pipeline/windows.py
    params:
      - train
      - proposer
      - detect.max_candidates
      - detect.learned_scales
      - detect.classical_scales
      - patches.ball_share
      - patches.share_jitter
    outs:
      - models/proposer.pt
      - reports/proposer/coverage.json:
          cache: false
    plots:
      - metrics/proposer.csv:
          cache: false
          x: epoch
          y: val_loss

  detect-demo:
    desc: Full-frame detection with the chosen model on the demo's test-split frames; overlays and full-frame AP
    cmd: >-
      python -m pipeline detect --chosen metrics/results.json --input data/frames
      --manifest data/splits/manifest.csv --split test --labels data/labels/refined/labels.parquet
      --out reports/detect/demo --draw --metrics reports/detect/metrics.json --name "test split"
    deps:
      - reports/params/check.json
      - models/proposer.pt
      - metrics/results.json
      - models/finetuned
      - data/frames
      - data/splits
      - data/labels/refined
      - pipeline/annotations
      - pipeline/detect.py
      - pipeline/export.py
      - pipeline/frame_eval.py
      - pipeline/frames.py
      - pipeline/fullframe.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/keras_h5.py
      - pipeline/labelers
      - pipeline/labels.py
      - pipeline/logs
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/overlays.py
      - pipeline/patchset.py
      - pipeline/proposals.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/targets.py
      - pipeline/windows.py
    params:
      - detect
      - patches.ball_share
    outs:
      - reports/detect/demo
      - reports/detect/metrics.json:
          cache: false

  detect-real:
    desc: The same on real labelled frames (detect.real_images / real_labels, RoboEireann by default; skipped where absent)
    cmd: >-
      python -m pipeline detect --chosen metrics/results.json --input ${detect.real_images}
      --labels ${detect.real_labels} --out reports/detect/real --draw --metrics reports/detect/real.json
      --name "${detect.real_name}" --skip-missing
    deps:
      - reports/params/check.json
      - models/proposer.pt
      - metrics/results.json
      - models/finetuned
      - pipeline/annotations
      - pipeline/detect.py
      - pipeline/export.py
      - pipeline/frame_eval.py
      - pipeline/frames.py
      - pipeline/fullframe.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/keras_h5.py
      - pipeline/labelers
      - pipeline/labels.py
      - pipeline/logs
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/overlays.py
      - pipeline/patchset.py
      - pipeline/proposals.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/targets.py
      - pipeline/windows.py
    params:
      - detect
      - patches.ball_share
      - refine.class_map
      - refine.yolo_names
    outs:
      - reports/detect/real
      - reports/detect/real.json:
          cache: false

  export:
    desc: The final model of the run chosen on validation loss -> models/ball_detector.onnx (dynamic batch, parity-checked), the robots' files -> models/robot (SPQR's three ONNX, CompiledNN's .h5), the proposer -> models/ball_proposer.onnx, + model card
    cmd: >-
      python -m pipeline export --results metrics/results.json --model models/final/final.pt
      --out models/ball_detector.onnx --card models/model_card.md
      --detect reports/detect/metrics.json reports/detect/real.json
      --proposer models/proposer.pt --proposer-out models/ball_proposer.onnx
      --robot-out models/robot
    deps:
      - reports/params/check.json
      - models/proposer.pt
      - metrics/results.json
      - models/finetuned
      - models/final
      - reports/detect/metrics.json
      - reports/detect/real.json
      - pipeline/export.py
      - pipeline/fullframe.py
      - pipeline/imaging.py
      - pipeline/inference.py
      - pipeline/keras_h5.py
      - pipeline/labelers
      - pipeline/metrics.py
      - pipeline/models
      - pipeline/numerics.py
      - pipeline/proposals.py
      - pipeline/schema.py
      - pipeline/spqr.py
      - pipeline/store.py
      - pipeline/targets.py
      - pipeline/windows.py
    params:
      - export
    outs:
      - models/ball_detector.onnx
      - models/ball_proposer.onnx
      - models/model_card.md
      - models/robot

# One chart per file of each folder (report writes one per initialisation of finetune.inits), each
# comparing revisions / experiments; the PNGs render offline in `dvc plots show` (the charts load
# Vega from a CDN there; reports/index.html is the offline report).
plots:
  - metrics/plots/val_loss:
      template: linear
      title: Validation loss of the fine-tuned detector, mean over seeds (largest label fraction)
      x: epoch
      y: val_loss
  - metrics/plots/label_efficiency:
      template: linear
      title: Test F1 and mAP@0.70-0.95 against the labelled fraction of the train split
      x: fraction
      y: [f1, map_70_95]
  - metrics/plots/pr:
      template: simple
      title: Precision-recall on the test patches (seeds pooled)
      x: recall
      y: precision
  - reports/figures/val_loss.png
  - reports/figures/label_efficiency.png
  - reports/figures/pr.png
  - reports/figures/per_condition.png
