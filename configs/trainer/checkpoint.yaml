# The checkpoints of every training config: the best validation R@1 (the validation split, never the
# test split) and the last one. A config names it as `trainer.callbacks: <path to this file>`.
- class_path: pytorch_lightning.callbacks.ModelCheckpoint
  init_args: {monitor: val/R@1, mode: max, save_top_k: 1, save_last: true, filename: "best-{epoch}-{step}"}
