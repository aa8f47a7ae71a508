# AGPlace on nuScenes-AG with the paper's settings (ARCHITECTURE.md section 5): built with
# `datasets_tools build --dataset nuscenes --reader-opt version=v1.0-trainval ...` (one sequence per
# scene; first 85 % of each scene train, last 15 % test); a validation split (last 10 % of each sequence's
# training frames) picks the checkpoint, never the test split. Query images 256 px on the short side,
# tiles 320 px at zoom 20 centre-cropped to 256, batch 16, 10 hard negatives from 1000 candidates
# refreshed every 4000 queries, Adam 1e-5 (image + fusion, aerial) / 1e-4 (voxel). The official nuScenes
# path quantises LIDAR_TOP sweeps at 2 m: voxel_size 2.0 here. For ImageNet initialisation
# put torchvision's resnet18 weights file in the torch hub cache (or pass a path) and set
# model.ground.init_args.image_backbone.init_args.weights / the aerial encoders' weights.
seed_everything: 0
model:
  ground: model/ground_agplace.yaml
  aerial: model/aerial_sat_road.yaml
  loss: model/loss_agplace.yaml
  voxel_size: 2.0
  n_candidates: 1000
  refresh_every: 4000
  n_negatives: 10
  exclusion_radius: 25.0
  lr_image: 1.0e-5
  lr_voxel: 1.0e-4
  lr_aerial: 1.0e-5
  eval_threshold: 25.0
data:
  root: data/nuscenes-ag
  maptypes: [satellite, roadmap]
  val_ratio: 0.1
  image_short_side: 256
  tile_crop: 256
  max_range: 100.0
  batch_size: 16
  eval_batch_size: 64
  num_workers: 8
trainer:
  accelerator: auto
  devices: auto
  max_epochs: 40
  precision: 32-true          # "16-mixed" on GPU halves memory for the 2D branches
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  default_root_dir: runs/nuscenes_ag
  logger:
    class_path: pytorch_lightning.loggers.CSVLogger
    init_args: {save_dir: runs/nuscenes_ag, name: logs}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {monitor: val/R@1, mode: max, save_top_k: 1, save_last: true, filename: "best-{epoch}-{step}"}
