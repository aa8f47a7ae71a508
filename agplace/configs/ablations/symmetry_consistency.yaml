# Not in the paper: every training step also trains the batch under a second random symmetry of the
# square and asks both symmetries to score the step's tiles alike (agplace/symmetry_pair.py, weight 1), so
# that one forward pass scores as the mean over the 8 test-time symmetries does. The demo config
# (configs/synthtown.yaml) trains the second symmetry at weight 0 (without the term; tuning town 1 did as well
# in one pass and better with the symmetries); this file adds the term at weight 1, to the demo config or
# another dataset config (the reporting towns' runs of the term put it after the demo config of commit
# c393447). Measured in docs/training.md, "One pass that scores as the symmetries do" and "The second
# symmetry without the term". Needs north-up clouds (data.north_up).
model:
  symmetry_consistency: 1.0
