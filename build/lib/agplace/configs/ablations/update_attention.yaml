model:
  ground:
    init_args:
      fusion:
        init_args:
          update: {class_path: agplace.models.AttentionUpdate, init_args: {heads: 4}}
