# The config train.py saved (logs/version_0/config.yaml) for the demo run trained at commit 6f5750a, before
# the optimiser and the schedule were components and before GroundModel derived its stages' widths:
# tests/test_config_migration.py reads it as today's code must (agplace/config_migration.py).
# pytorch_lightning==2.6.6
seed_everything: 0
trainer:
  accelerator: auto
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: null
  logger:
    class_path: pytorch_lightning.loggers.CSVLogger
    init_args:
      save_dir: runs/synthtown-demo
      name: logs
      version: null
      prefix: ''
      flush_logs_every_n_steps: 100
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: best-{epoch}-{step}
      monitor: val/R@1
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: max
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: latest
      monitor: null
      verbose: false
      save_last: link
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  fast_dev_run: false
  max_epochs: 3
  min_epochs: null
  max_steps: -1
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: false
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: runs/synthtown-demo
  enable_autolog_hparams: true
  model_registry: null
model:
  ground:
    class_path: agplace.models.GroundModel
    init_args:
      image_backbone:
        class_path: agplace.models.ImageBackbone
        init_args:
          weights: null
          layers: 3
      voxel_backbone:
        class_path: agplace.models.VoxelBackbone
        init_args:
          in_channels: 4
          planes:
          - 64
          - 128
          - 256
          layers:
          - 1
          - 1
          - 1
          conv0_kernel_size: 5
          block: agplace.sparse.ECABasicBlock
          top_down: false
          top_down_levels: 1
          lateral_dim: null
          gem_p: 3.0
          bn_momentum: 0.1
      fusion:
        class_path: agplace.models.FusionManifold
        init_args:
          channels_2d:
          - 64
          - 128
          - 256
          channels_3d:
          - 64
          - 128
          - 256
          update:
            class_path: agplace.models.ODEUpdate
            init_args:
              method: euler
              step_size: 0.1
              t_end: 1.0
              adjoint: false
              rtol: 0.001
              atol: 0.001
              field:
                class_path: agplace.models.ReLULinearField
          dim: 256
          direction: last_to_first
          grid: 1
          grid_half_width: null
          voxel_size: null
      stage2:
        class_path: agplace.models.Stage2
        init_args:
          channels_2d: 256
          channels_3d: 256
          fusion_dim: 256
          out_dim: 256
          gem_p: 3.0
          bn_momentum: 0.1
      lambda_fuse: 1.0
      lambda_modal: 0.1
      normalize: true
      normalize_fusion: true
      embedding_dim: 256
  aerial:
    class_path: agplace.models.AerialModel
    init_args:
      encoders:
        satellite:
          class_path: agplace.models.AerialEncoder
          init_args:
            weights: null
            layers: 3
            out_dim: 256
            gem_p: 3.0
            grid: 1
        roadmap:
          class_path: agplace.models.AerialEncoder
          init_args:
            weights: null
            layers: 3
            out_dim: 256
            gem_p: 3.0
            grid: 1
      fuse: mean
  loss:
    class_path: agplace.losses.AGPlaceLoss
    init_args:
      mvmm:
        class_path: agplace.losses.MVMMLoss
        init_args:
          pos_threshold: 10.0
          neg_threshold: 25.0
          weight: 0.01
          exclude_self_pairs: true
          eps: 1.0e-12
      triplet:
        class_path: agplace.losses.TripletLoss
        init_args:
          margin: 0.1
          eps: 1.0e-12
      alpha: 1.0
      contrastive:
        class_path: agplace.losses.InfoNCELoss
        init_args:
          temperature: 0.1
          label_smoothing: 0.1
          exclusion_radius: 25.0
      beta: 1.0
      modal_beta: 0.0
  miner:
    class_path: agplace.mining.HardNegativeMining
    init_args:
      n_candidates: 200
      refresh_every: 160
      n_negatives: 2
      exclusion_radius: 25.0
      seed: 0
      n_near: 0
      near_band: 15.0
  voxel_size: 1.0
  voxel_features:
  - ones
  - position
  lr_image: 0.0003
  lr_voxel: 0.001
  lr_aerial: 0.0003
  weight_decay: 0.0
  eval_threshold: 25.0
  ks:
  - 1
  - 5
  - 10
  warmup_steps: 0
  cosine_schedule: true
  sensor_dropout: 0.2
  sensor_dropout_seed: 1
  diagnostics: true
  camera_only_weight: 0.0
data:
  root: data/synthtown-demo-ag
  maptypes:
  - satellite
  - roadmap
  val_ratio: 0.1
  val_gap: 25.0
  image_short_side: 64
  camera_view: bev
  camera_height: 1.65
  camera_bev_range: null
  tile_crop: 256
  tile_resize: 64
  max_range: 60.0
  remove_ground: false
  north_up: true
  crop_to_tile: true
  crop_margin: 0.0
  grid_downsample: 1.0
  cache_tiles: true
  augment_symmetry: true
  train_offset: 0.0
  grid_negatives: 0
  grid_negative_margin: 25.0
  batch_size: 16
  eval_batch_size: 32
  num_workers: 2
  source_root: null
  check_files: true
optimizer: null
lr_scheduler: null
ckpt_path: null
weights_only: null
