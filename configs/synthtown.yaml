# AGPlace on the built-in synthetic town (make demo). Runs on a laptop CPU in minutes, so it shrinks
# what the paper's settings make slow, and says so here:
#   - query images 64 px on the short side (paper: 256), tiles centre-cropped 256 of 320 then
#     resized to 96 px (paper: 256), batch 8 queries (paper: 16), 4 hard negatives (paper: 10) mined
#     from 200 candidates refreshed every 160 queries (paper: 1000 / 4000). From random initialisation
#     and at these learning rates the model changes so fast that a cache kept for 800 queries holds
#     stale descriptors whose "hard" negatives are easy (the triplet term drops to 0 within 20 steps and
#     the ground descriptors collapse onto a few tiles); refreshing every 20 steps costs ~15 % more time;
#   - voxels of 1 m (the official KITTI-360 clouds were pre-downsampled at 0.5 m, nuScenes at 2 m),
#     LiDAR cropped to 60 m;
#   - learning rates 10x the paper's (random initialisation, a few hundred steps instead of many
#     epochs from ImageNet weights), 2 epochs.
# The model itself is the paper's (configs/model/*.yaml).
seed_everything: 0
model:
  ground: model/ground_agplace.yaml
  aerial: model/aerial_sat_road.yaml
  loss: model/loss_agplace.yaml
  voxel_size: 1.0
  n_candidates: 200
  refresh_every: 160
  n_negatives: 4
  exclusion_radius: 25.0
  lr_image: 1.0e-4
  lr_voxel: 1.0e-3
  lr_aerial: 1.0e-4
  eval_threshold: 25.0
data:
  root: data/synthtown-demo-ag
  maptypes: [satellite, roadmap]
  val_ratio: 0.1
  image_short_side: 64
  tile_crop: 256
  tile_resize: 96
  max_range: 60.0
  batch_size: 8
  eval_batch_size: 32
  num_workers: 2
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 2
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  default_root_dir: runs/synthtown
  logger:
    class_path: pytorch_lightning.loggers.CSVLogger
    init_args: {save_dir: runs/synthtown, name: logs}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {monitor: val/R@1, mode: max, save_top_k: 1, save_last: true, filename: "best-{epoch}-{step}"}
