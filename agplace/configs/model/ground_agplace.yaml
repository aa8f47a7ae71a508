# AGPlace's ground model (docs/architecture.md section 3): ResNet-18 image branch, MinkFPN-style voxel
# branch, ODE fusion manifold (stage 1), modal-wise fusion (stage 2); e_G = 1.0 e_fuse + 0.1 (e'_2D + e'_3D).
class_path: agplace.models.GroundModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" (base/paper.yaml) or a state-dict file
  voxel_backbone:
    class_path: agplace.models.VoxelBackbone
    init_args: {in_channels: 1, planes: [64, 128, 256], layers: [1, 1, 1], conv0_kernel_size: 5, top_down: false}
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
