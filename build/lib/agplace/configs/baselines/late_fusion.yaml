# Late-fusion baseline (configs/model/ground_late_fusion_position.yaml): one GeM descriptor per modality,
# 128 + 128 concatenated and L2-normalised, following Komorowski, Wysoczanska, Trzcinski, "MinkLoc++: Lidar
# and Monocular Image Fusion for Place Recognition" (IJCNN 2021), at AGPlace's widths and with the demo's
# 4 voxel input channels. Pass it after the dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/late_fusion.yaml
# The model returns the descriptor alone (no modal embeddings): the loss keeps the demo's descriptor terms,
# triplet + InfoNCE, with the MVMM off (alpha 0, as ablations/no_mvmm.yaml). It reads both sensors, so the
# demo's sensor dropout (0.2) is kept: each branch must carry the place when the other fails.
model:
  ground: ../model/ground_late_fusion_position.yaml
  loss:
    init_args:
      alpha: 0.0
