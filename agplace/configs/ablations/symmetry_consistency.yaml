# Not in the paper: every training step also trains the batch under a second random symmetry of the
# square and asks both symmetries to score the step's tiles alike (agplace/symmetry_pair.py, weight 1), so
# that one forward pass scores as the mean over the 8 test-time symmetries does. The demo config
# (configs/synthtown.yaml) has it since 2026-12-24; this file adds it to another dataset config (the
# reporting towns' runs put it after the demo config of commit c393447, which did not). Measured in
# docs/training.md, "One pass that scores as the symmetries do". Needs north-up clouds (data.north_up).
model:
  symmetry_consistency: 1.0
