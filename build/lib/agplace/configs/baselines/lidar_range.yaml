# Baseline: LiDAR place recognition on the range image with a 2-D image-retrieval network (ResNet-18 +
# GeM), after "Evaluation of Long-term LiDAR Place Recognition"; the model
# is configs/model/ground_lidar_range.yaml. Pass it after the dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/lidar_range.yaml
# What it changes:
#   - the ground model (prior_init_args: discard: none of AGPlace's arguments carried over);
#   - the loss keeps the demo's descriptor terms, triplet + InfoNCE, without MVMM (alpha 0, as
#     configs/ablations/no_mvmm.yaml): the model has no modal embeddings;
#   - no sensor dropout (model.sensor_dropout 0): the LiDAR is its only sensor, and a query whose cloud is
#     emptied has nothing left to place it by (a constant descriptor that only teaches the loss noise);
#   - the clouds reach it as scanned (data.grid_downsample null): the demo's 1 m grid means leave ~600
#     points a tile, too few for a 32 x 256 range image (~60,000 raw points); nothing is voxelised.
model:
  ground: ../model/ground_lidar_range.yaml
  loss:
    init_args:
      alpha: 0.0
  sensor_dropout: 0.0
data:
  grid_downsample: null
