model:
  ground:
    init_args:
      fusion:
        init_args:
          update: {class_path: agplace.models.MLPUpdate}
