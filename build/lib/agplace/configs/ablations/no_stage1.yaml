model:
  ground:
    init_args:
      fusion: null
      stage2:
        init_args: {fusion_dim: null}   # the dataset config's stage 2, without the charts that inject e_fuse
