# The paper's recipe (its official settings; docs/training.md, "Commands") but for where its ResNet-18s start:
# named by base/paper.yaml, which adds the ImageNet weights (a file's section paths can be changed by dotted
# keys only in a file that names it with `config:`). Not a config to train with alone (data.root is the
# dataset's); the dataset configs name base/paper.yaml.
# Mining: 10 hard negatives from 1000 candidates refreshed every 4000 queries, none within 25 m; Adam 1e-5
# (image + fusion, aerial) / 1e-4 (voxel); validation recall within 25 m.
seed_everything: 0
model:
  ground: ../model/ground_agplace.yaml
  aerial: ../model/aerial_sat_road.yaml
  loss: ../model/loss_agplace.yaml
  miner:
    class_path: agplace.mining.HardNegativeMining
    init_args: {n_candidates: 1000, refresh_every: 4000, n_negatives: 10, exclusion_radius: 25.0}
  lr_image: 1.0e-5
  lr_voxel: 1.0e-4
  lr_aerial: 1.0e-5
  eval_threshold: 25.0
trainer:
  accelerator: auto
  devices: auto
  max_epochs: 40
  precision: 32-true          # "16-mixed" on GPU halves memory for the 2D branches
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: pytorch_lightning.loggers.CSVLogger
    init_args: {name: logs}   # save_dir: the dataset config's run folder
  callbacks: ../trainer/checkpoint.yaml
data:          # tiles centre-cropped to 256 px; the query image size is each dataset's (image_short_side)
  maptypes: [satellite, roadmap]
  val_ratio: 0.1
  tile_crop: 256
  max_range: 100.0
  batch_size: 16
  eval_batch_size: 64
  num_workers: 8
