# The demo recipe (configs/synthtown.yaml) trained for longer: up to 30 epochs, stopped at one hour
# of wall-clock time on a 2-core CPU (trainer.max_time), for those who want more than the demo's three.
# Pass it after the demo config:
#   python train.py fit --config configs/synthtown.yaml --config configs/synthtown_long.yaml
# and evaluate the best checkpoint with the same two configs (eval.py --config ... --config ...).
# Constant learning rates (the demo's cosine decay would be planned over 30 epochs and cut at the hour,
# near its middle); the numbers in the README and docs/training.md were measured so.
model:
  cosine_schedule: false
trainer:
  max_epochs: 30
  max_time: "00:01:00:00"
  default_root_dir: runs/synthtown-long
  logger:
    init_args: {save_dir: runs/synthtown-long}
