# LiDAR-only baseline, MinkLoc3Dv2-style (agplace.models.LidarOnlyModel): the sparse voxel backbone in
# MinkLoc3Dv2's layout (planes 64 / 128 / 64 / 32, one ECA block each, a kernel-5 first convolution, a
# top-down path of two levels at width 256), GeM over the final map's voxels, a Linear to 256,
# L2-normalised. Reads the cloud only. in_channels: 4 for voxel_features [ones, position] (the demo's),
# 1 for [ones].
prior_init_args: discard   # replaces the dataset config's ground model whole (none of its init_args carried over)
class_path: agplace.models.LidarOnlyModel
init_args:
  voxel_backbone:
    class_path: agplace.models.VoxelBackbone
    init_args: {in_channels: 4, planes: [64, 128, 64, 32], layers: [1, 1, 1, 1], conv0_kernel_size: 5,
                top_down: true, top_down_levels: 2, lateral_dim: 256}
  out_channels: 256
