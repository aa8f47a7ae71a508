# The checkpoints of every training config: the best validation R@1 (the validation split, never the
# test split), and the run's latest state, saved at every validation (latest.ckpt, with last.ckpt linked to
# it; `train.py fit --ckpt_path last` resumes from it). The best callback does not keep last.ckpt itself:
# Lightning's save_last writes it only when a best checkpoint is written, so a run whose last epochs did
# not improve would resume from its last improvement and train those epochs again.
# A config names this file as `trainer.callbacks: <path to this file>`.
- class_path: pytorch_lightning.callbacks.ModelCheckpoint
  init_args: {monitor: val/R@1, mode: max, save_top_k: 1, filename: "best-{epoch}-{step}"}
- class_path: pytorch_lightning.callbacks.ModelCheckpoint
  init_args: {save_top_k: 1, save_last: link, filename: latest}
