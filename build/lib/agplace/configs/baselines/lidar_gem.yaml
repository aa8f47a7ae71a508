# LiDAR-only baseline, MinkLoc3Dv2-style (configs/model/ground_lidar_gem.yaml): the sparse voxel backbone
# in MinkLoc3Dv2's layout with its GeM descriptor and a Linear to 256, following Komorowski, "Improving
# Point Cloud Based Place Recognition with Ranking-based Loss and Large Batch Training" (ICPR 2022); its
# truncated smooth-AP loss and large batches are not reproduced: it trains under the demo's descriptor
# terms. Pass it after the dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/lidar_gem.yaml
# 4 voxel input channels, the demo's voxel_features [ones, position]. The model reads the cloud only and
# returns the descriptor alone (no modal embeddings): triplet + InfoNCE with the MVMM off (alpha 0, as
# ablations/no_mvmm.yaml). Its whole network trains at model.lr_voxel. Sensor dropout off: dropping the
# LiDAR would leave an empty query, and dropping the camera does nothing to a model that never reads it.
model:
  ground: ../model/ground_lidar_gem.yaml
  loss:
    init_args:
      alpha: 0.0
  sensor_dropout: 0.0
