# PDPR-style late fusion (agplace.models.PDPRModel; Alfaro, Cabrera, Gil, Reinoso, Payá, "PDPR:
# Panoramic-depth place recognition through the fusion of visual and geometric-aware features"): the camera
# image through one ResNet-18 (to layer3) + GeM + Linear to 128 + L2, the LiDAR's range panorama (32 x 256,
# +2 to -24.9 degrees, range / 20 m) false-coloured with jet through a second ResNet-18 of its own + GeM +
# Linear to 128 + L2, descriptor = the two concatenated and normalised (256). It reads images and the raw
# clouds (the contract's "points"), never voxels, and has no modal embeddings: train it with a loss that
# reads the descriptor (configs/baselines/pdpr.yaml).
class_path: agplace.models.PDPRModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}
  depth_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}
  height: 32
  width: 256
  fov_up: 2.0
  fov_down: -24.9
  max_range: 20.0
  colormap: jet
  image_dim: 128
  depth_dim: 128
