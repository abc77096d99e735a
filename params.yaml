# Settings of every stage. DVC tracks each section (dvc.yaml `params:`); change a value here
# or with `dvc exp run -S section.key=value` and `dvc repro` re-runs what depends on it.

simulate:            # the built-in demo data (a fresh clone has no robot logs)
  seed: 2025
  logs: 12           # log i: environment i mod 4, format (i div 4) mod 2
  frames_per_log: 600  # 30 Hz time steps; each gives one upper (640x480) and one lower (320x240) image
  environments: [indoor, outdoor_sun, dusk, white_balance]
  formats: [bhuman, mcap]
  mcap_schema: foxglove_compressed   # or foxglove_raw, ros2_image, ros2_compressed
  jpeg_quality: 75   # B-Human's JPEGImage default
  workers: 0         # 0 = one process per CPU core

extract:
  input: data/sim/logs   # a log file or a folder of logs / videos / images: point this at your own
  every_nth: 20      # SimRobot's `log saveImages` rule: every 20th upper image + the lower after it
  codec: png         # lossless codec of stored frames (png, webp, zstd); see README for the measurement
  level: 1
  workers: 0         # threads for decode/encode; 0 = one per CPU core
  shard_mb: 256
