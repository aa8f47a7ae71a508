# LiDAR only, the scan as an image (agplace.models.RangeImageModel, after "Evaluation of
# Long-term LiDAR Place Recognition"): the cloud's spherical projection, range and intensity
# channels, 32 rows over the HDL-64E-like +2 to -24.9 degrees and 256 columns over the turn, range / 20 m
# (the synthtown demo's clouds are cropped to the 25 m tile: no range beyond ~18 m) -> ResNet-18 to
# layer3 (its first convolution taking the 2 channels) -> GeM + Linear to 256 -> L2. It reads the raw
# clouds (the contract's "points"), never voxels, and has no modal embeddings: train it with a loss that
# reads the descriptor (configs/baselines/lidar_range.yaml).
class_path: agplace.models.RangeImageModel
init_args:
  backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" or a state-dict file
  height: 32
  width: 256
  fov_up: 2.0
  fov_down: -24.9
  max_range: 20.0
  channels: [range, intensity]
  out_dim: 256
