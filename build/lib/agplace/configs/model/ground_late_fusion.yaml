# MinkLoc++-style late fusion (agplace.models.LateFusionModel) at AGPlace's widths: ResNet-18 to layer3 +
# GeM + Linear to 128, the voxel backbone with MinkLoc3D's top-down path + GeM + Linear to 128, descriptor
# = the normalised concatenation (256). It has no modal embeddings: train it with loss_triplet.yaml or
# loss_sample4geo.yaml (model.loss). in_channels: 1 for voxel_features [ones], 4 for [ones, position].
class_path: agplace.models.LateFusionModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}
  voxel_backbone:
    class_path: agplace.models.VoxelBackbone
    init_args: {in_channels: 1, planes: [64, 128, 256], layers: [1, 1, 1], top_down: true, top_down_levels: 1}
  image_dim: 128
  cloud_dim: 128
