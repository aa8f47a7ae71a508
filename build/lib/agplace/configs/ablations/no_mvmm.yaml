model:
  loss:
    init_args:
      alpha: 0.0
