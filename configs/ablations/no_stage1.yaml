model:
  ground:
    init_args:
      fusion: null
      stage2:
        class_path: agplace.models.Stage2
        init_args: {channels_2d: 256, channels_3d: 256, fusion_dim: null, out_dim: 256}
