# Image-only baseline, GeM (agplace.models.ImageOnlyModel + GeMLinear): ResNet-18 to layer3 (256 channels,
# AGPlace's image branch), GeM pooling with a learnable exponent, a learned Linear to 256 (Radenovic et al.'s
# end-to-end whitening), L2-normalised. Reads the camera only (its clouds are never voxelised); no modal
# embeddings: train it with a loss that reads the descriptor (configs/baselines/image_gem.yaml).
prior_init_args: discard   # replaces the dataset config's ground model whole (none of its init_args carried over)
class_path: agplace.models.ImageOnlyModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" or a state-dict file
  aggregator:
    class_path: agplace.models.GeMLinear
    init_args: {in_channels: 256, out_channels: 256, p: 3.0}
