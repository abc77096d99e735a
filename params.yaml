# Settings of every stage. DVC tracks each section (dvc.yaml `params:`); change a value here
# or with `dvc exp run -S section.key=value` and `dvc repro` re-runs what depends on it.

simulate:            # the built-in demo data (a fresh clone has no robot logs)
  seed: 2025
  logs: 48           # log i: environment i mod 4, format (i div 4) mod 2 (twelve logs per condition)
  frames_per_log: 150  # 30 Hz time steps (5 s); each gives one upper (640x480) and one lower (320x240) image
  environments: [indoor, outdoor_sun, dusk, white_balance]
  formats: [bhuman, mcap]
  mcap_schema: foxglove_compressed   # or foxglove_raw, ros2_image, ros2_compressed
  jpeg_quality: 75   # B-Human's JPEGImage default
  workers: 0         # 0 = one process per CPU core

extract:
  input: data/sim/logs   # a log file or a folder of logs / videos / images: point this at your own
  every_nth: 20      # SimRobot's `log saveImages` rule: every 20th upper image + the lower after it
  codec: png         # lossless codec of stored frames (png, webp, zstd); measured in docs/benchmarks.md
  level: 1
  workers: 0         # threads for decode/encode; 0 = one per CPU core
  shard_mb: 256

prelabel:
  backend: classical     # classical (no weights), yolo_world (the paper's; extra .[yolo-world]), or labels
  score_threshold: 0.6
  nms_iou: 0.5
  batch_size: 16
  labels_path: ""        # backend labels: folder of YOLO txt files or a COCO JSON file
  yolo_names: [ball, robot, goalpost, goalspot]   # class ids of YOLO txt files without a names file
  weights: models/yolov8s-worldv2.pt   # yolo_world: a local checkpoint (nothing is downloaded); detector: .onnx, checkpoint, or a folder of SPQR's three files
  prompts: {ball: [soccer ball], robot: [robot]}
  clip_weights: ""       # local CLIP ViT-B-32.pt to set the prompts; empty: the checkpoint's own vocabulary
  device: auto           # auto = CUDA when present, else CPU
  image_size: 640
  proposals: classical   # detector: its candidates (the study's proposer is trained later, from these labels); learned reads detect.proposer

patches:
  size: 32               # the model's input side
  ball_share: 0.625      # ball diameter / patch side, jittered by share_jitter (0.44-0.81: side 1.2-2.3 diameters)
  share_jitter: 0.3
  offset_jitter: 0.2     # ball centre shift from the patch centre (fraction of the side)
  positives_per_ball: 4  # jittered windows per labelled ball: labels are scarce, crops are free
  edge_share: 0.125      # of those, with the ball centre 0.05-0.3 side from an edge: balls cut by the frame border
  negatives_per_frame: 8
  hard_fraction: 0.5     # negatives at robots' feet, then ball-like blobs: line crossings, spots, posts
  max_overlap: 0.05
  min_ball_radius: 2.0
  seed: 0

refine:                  # manual refinement: the corrected export comes back here
  refined: data/sim/refined   # your annotation tool's export (CVAT XML, COCO JSON, YOLO folder, Label Studio JSON)
  keep_unreviewed: false # frames absent from the refined set keep their pseudo-labels (else they are left out)
  class_map:             # export label (any case) -> ball / robot / ignore
    ball: ball
    sports ball: ball
    soccer ball: ball
    robot: robot
    nao: robot
    goalpost: ignore
    goal post: ignore
    goalspot: ignore
    penalty spot: ignore
  yolo_names: [ball, robot, goalpost, goalspot]   # YOLO class ids when the export has no names file
  moved_iou: 0.9         # audit: a corrected box below this IoU with its pseudo box counts as moved
  pair_iou: 0.1          # audit: below this IoU two boxes are different objects (deleted + added)

split:
  fractions: {train: 0.7, val: 0.15, test: 0.15}
  group_by: source       # source (log / video / folder), sequence (image-name prefix), frame (independent stills)
  seed: 0

pretext:
  tasks: [colorization, edge, triplet]   # one pretrain@<task> stage each: add or drop names here
  model: {input: grey, norm: batch, xyr_output: linear}   # ModelConfig overrides shared by every task: what the robots run (README "On the robot")
  colorization: {}
  edge: {}
  triplet: {embedding_dim: 64, margin: 0.2, ball_anchors_only: true}   # a task may add train: {epochs: ...}

train:                   # the one training loop (pretext, fine-tuning)
  epochs: 10
  steps: 400             # > 0: a budget of optimizer steps instead of epochs (pretext tasks; fine-tuning sets its own)
  batch_size: 64         # the demo's ~4,500 train patches: 70 steps an epoch
  lr: 0.002
  weight_decay: 0.0001
  schedule: cosine       # or constant; per step, after warmup
  warmup_epochs: 1
  early_stopping: 3      # epochs without a better val loss; 0 = off
  seed: 0
  device: auto           # auto = CUDA when present
  amp: true              # mixed precision, CUDA only
  threads: 2             # fixed, so a study trains the same bytes on any machine; 0 = every core (results then follow the core count)
  fused_kernels: true    # CPU: fused C++ kernel for the separable layers (built on first use; falls back)
  max_batches_per_epoch: 0   # 0 = all

maml:                    # meta-learning over deployment conditions -> models/pretext/maml.pt
  init: random           # or a checkpoint, e.g. models/pretext/edge.pt (then add it to the stage's deps)
  model: {}              # init random: ModelConfig overrides on top of pretext.model (BatchNorm: transductive batch statistics)
  conditions: auto       # auto: the condition metadata, else k-means on frame colour statistics; metadata / kmeans
  n_conditions: 4        # k of the k-means fallback
  holdout: [dusk]        # left out of meta-training: `adapt --condition dusk` shows adaptation to a new condition
  meta_iterations: 40
  meta_batch: 3
  support: 16
  query: 32
  ball_fraction: 0.5     # support sets (and adapt shots): half balls where possible
  query_ball_fraction: null   # query sets: the condition's own share of balls
  inner_steps: 1         # K
  adapt_steps: 5         # default steps of `adapt` from this initialisation
  inner_lr: 0.02
  inner_layers: all      # or heads (ANIL)
  first_order: false
  outer_lr: 0.001
  grad_clip: 10.0
  reg_weight: 1.0
  val_every: 10
  val_episodes: 2
  checkpoint_every: 10
  seed: 0
  device: auto
  threads: 2             # fixed, as train.threads (both cores of this machine: 40 iterations in ~20 s); 0 = every core

finetune:                # one finetune@<init> stage per initialisation (every seed, every label fraction)
  inits: [random, colorization, edge, triplet, maml]   # random, or models/pretext/<name>.pt
  seeds: [0, 1, 2]
  label_fractions: [0.1, 1.0]    # nested subsets of the train split (label efficiency)
  reg_weight: 10.0       # (x, y, r) L1 against the BCE: circle IoU and mAP rise with it (benchmarks/real_frames.py)
  ball_weight: 1.0       # BCE weight of ball patches against no-ball ones
  final_splits: [train, val, test]   # stage final: the deployed model, the chosen init and seed trained on these
  pseudo_labels: true    # the unlabelled pool (refine.keep_unreviewed) trains beside the refined patches: self-training
  workers: 2             # label fractions fine-tuned side by side (CPU), each process on a share of train.threads
  # Stage final, then: rounds of detect on those frames, its wrong detections >= threshold as no-ball
  # patches (per_frame strongest a frame), and the model trained again from its initialisation on
  # everything (pipeline/hard_negatives.py).
  hard_negatives: {rounds: 1, threshold: 0.3, per_frame: 4}
  # A budget in optimizer steps, the same for every label fraction and initialisation; the last
  # epoch's weights (a small val split is a noisy judge of the best epoch).
  # The demo's budget fits its 15 minutes; real frames want more (the README's recipe: 1500).
  # lr 0.006, 3x the pretext tasks': measured on benchmarks/real_frames.py (docs/experiments.md).
  train: {steps: 500, early_stopping: 0, keep: last, lr: 0.006}

proposer:                # the network that proposes ball candidates on whole frames (detect.proposals: learned)
  input_size: [320, 240] # (width, height) every frame is resized to: a quarter of the upper camera
  splits: [train, unlabelled]   # frames it learns from (every labelled ball, pseudo-labels of the pool too); validated on val
  zoom: [0.3, 1.5]       # augmentation: zoom range; below 1 makes far balls of near ones
  reg_weight: 1.0        # L1 of centre offset and log radius against the focal loss
  train: {steps: 800, batch_size: 16, lr: 0.003, early_stopping: 0, keep: last, fused_kernels: false}

detect:                  # full-frame detection with the patch model
  proposals: learned     # learned (the proposer stage's network), classical (blob + circle evidence) or sliding (dense, slow)
  proposer: models/proposer.pt   # learned: the proposer checkpoint
  learned_scales: [0.7, 1.0, 1.4, 2.0]  # learned: window side x (2 r / patches.ball_share) around each proposed ball
  classical_scales: [0.8, 1.25, 2.0]   # window side x (2 r / patches.ball_share) around each blob
  max_candidates: 64     # learned / classical windows per frame (strongest first)
  sliding_scales: [0.05, 0.1, 0.2, 0.4]  # sliding window side / frame height (24..192 px at 480)
  sliding_stride: 0.5    # step / side
  score_threshold: 0.1   # kept in detections.parquet (low: AP integrates over scores)
  draw_threshold: 0.5    # drawn on overlays
  nms_iou: 0.3           # circle IoU; a circle holding another's centre is suppressed too
  refine_passes: 2       # re-cut each detection's window around its circle at the trained scale; mean of the views
  batch_size: 64
  every_nth: 1           # logs / videos: every Nth upper frame (extract's rule; 20 = the frames store's ids)
  # Real labelled frames (images + any annotation export) that stage detect-real scores the chosen
  # model on; skipped, not failed, where the paths are absent. Point them at your own set.
  real_name: RoboEireann
  real_images: ../shared/data/spl-roboeireann/images
  real_labels: ../shared/data/spl-roboeireann/labels

export:
  opset: 17
  torchscript: false     # also models/ball_detector.pt (torch.jit.trace)
  tolerance: 1.0e-5      # ONNX Runtime vs PyTorch parity required at export
