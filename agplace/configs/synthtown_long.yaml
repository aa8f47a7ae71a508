# The demo recipe (configs/synthtown.yaml) trained for longer: up to 30 epochs, stopped at one hour
# of wall-clock time on a 2-core CPU (trainer.max_time), for those who want more than the demo's three.
# Pass it after the demo config:
#   python train.py fit --config configs/synthtown.yaml --config configs/synthtown_long.yaml
# and evaluate the best checkpoint with the same two configs (eval.py --config ... --config ...).
# Constant learning rates (the demo's cosine decay would be planned over 30 epochs and cut at the hour,
# near its middle), and the learning rates it was measured with (1e-4 for the image branch, the fusion and
# the aerial encoders; the demo's 3e-4 is tuned for its 3 epochs with the decay): the numbers in
# docs/training.md were measured so.
model:
  lr_scheduler: null
  lr_image: 1.0e-4
  lr_aerial: 1.0e-4
trainer:
  max_epochs: 30
  max_time: "00:01:00:00"
  default_root_dir: runs/synthtown-long
  logger:
    init_args: {save_dir: runs/synthtown-long}
