# Image-only baseline with MixVPR's feature mixer (configs/model/ground_image_mixvpr.yaml): ResNet-18 to
# layer3, four mixer blocks over the 4 x 4 positions, channel and row projections to 64 x 4 = 256,
# following Ali-bey, Chaib-draa, Giguere, "MixVPR: Feature Mixing for Visual Place Recognition" (WACV
# 2023). Pass it after the dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/image_mixvpr.yaml
# The mixer's spatial_size (4 x 4) is the demo's 64 px raster at layer3's stride 16; for other image sizes
# set model.ground.init_args.aggregator.init_args.spatial_size (a different map is average-pooled to it).
# The model reads the camera only and returns the descriptor alone (no modal embeddings): the loss keeps
# the demo's descriptor terms, triplet + InfoNCE, with the MVMM off (alpha 0, as ablations/no_mvmm.yaml).
# Sensor dropout off: dropping the camera would leave an empty query, and dropping the LiDAR does nothing
# to a model that never reads it.
model:
  ground: ../model/ground_image_mixvpr.yaml
  loss:
    init_args:
      alpha: 0.0
  sensor_dropout: 0.0
