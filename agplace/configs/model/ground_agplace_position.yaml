# AGPlace's ground model (configs/model/ground_agplace.yaml) for voxels with 4 input channels: the
# ones feature and the position relative to the sensor (model.voxel_features: [ones, position]).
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
      update:
        class_path: agplace.models.ODEUpdate
        init_args: {method: euler, step_size: 0.1, t_end: 1.0, adjoint: false}
  stage2:
    class_path: agplace.models.Stage2
  lambda_fuse: 1.0
  lambda_modal: 0.1
