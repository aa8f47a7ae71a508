# Not in the paper: with several map types, each training step computes the loss again with each map type's
# own descriptors in the fused descriptors' place and adds their mean at weight 1 (model.maptype_weight,
# agplace/module.py), so that each map type alone (eval.py --maptype satellite) is trained as a database
# and not only through the fused mean. Tuning town 1, two training seeds: satellite alone +16 points of
# validation R@1, the fused descriptor -3; the demo config leaves it off. Measured in docs/training.md,
# "Each map type trained as a database".
model:
  maptype_weight: 1.0
