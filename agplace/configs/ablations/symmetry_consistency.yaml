# Not in the paper: every training step also trains the batch turned by a second random symmetry of the
# square and asks both symmetries to score the step's tiles alike (agplace/symmetry_pair.py, weight 1), so
# that one forward pass scores as the mean over the 8 test-time symmetries does. Measured in
# docs/training.md, "One pass that scores as the symmetries do". Needs north-up clouds (data.north_up).
model:
  symmetry_consistency: 1.0
