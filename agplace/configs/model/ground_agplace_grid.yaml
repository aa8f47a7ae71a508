# AGPlace's ground model for north-up clouds cropped to the tile's footprint (the demo recipe,
# configs/synthtown.yaml): voxels with 4 input channels (model.voxel_features: [ones, position]) and the
# fusion manifold's 3D side pooled per cell of a 2 x 2 grid over the footprint instead of globally
# (grid_half_width: the tile footprint's half width, 0.5 x tile_crop x metres per pixel; voxel_size: the
# module's), so e_fuse keeps where around the vehicle the structures are. Otherwise the paper's model.
class_path: agplace.models.GroundModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" (base/paper.yaml) or a state-dict file
  voxel_backbone:
    class_path: agplace.models.VoxelBackbone
    init_args: {in_channels: 4, planes: [64, 128, 256], layers: [1, 1, 1], conv0_kernel_size: 5, top_down: false}
  fusion:
    class_path: agplace.models.FusionManifold
    init_args:
      direction: last_to_first
      grid: 2
      grid_half_width: 12.54
      voxel_size: 1.0
      update:
        class_path: agplace.models.ODEUpdate
        init_args: {method: euler, step_size: 0.1, t_end: 1.0, adjoint: false}
  stage2:
    class_path: agplace.models.Stage2
  lambda_fuse: 1.0
  lambda_modal: 0.1
