# The late-fusion baseline (configs/model/ground_late_fusion.yaml) for voxels with 4 input channels: the
# ones feature and the position relative to the sensor (model.voxel_features: [ones, position], the demo's).
prior_init_args: discard   # replaces the dataset config's ground model whole (none of its init_args carried over)
class_path: agplace.models.LateFusionModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}
  voxel_backbone:
    class_path: agplace.models.VoxelBackbone
    init_args: {in_channels: 4, planes: [64, 128, 256], layers: [1, 1, 1], top_down: true, top_down_levels: 1}
  image_dim: 128
  cloud_dim: 128
