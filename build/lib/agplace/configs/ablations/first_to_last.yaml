model:
  ground:
    init_args:
      fusion:
        init_args:
          direction: first_to_last
