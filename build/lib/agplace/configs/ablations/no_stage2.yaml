model:
  ground:
    init_args:
      stage2: null
