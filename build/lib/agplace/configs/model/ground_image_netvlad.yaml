# Image-only baseline, NetVLAD (agplace.models.ImageOnlyModel + NetVLAD): ResNet-18 to layer3 (256 channels),
# local features L2-normalised, softly assigned to 16 learned clusters, residual sums intra-normalised and
# L2-normalised (16 x 256 = 4096), a Linear to 256, L2-normalised. Centroids start random (no k-means on
# data). 16 clusters for the demo's 4 x 4 maps (the NetVLAD paper uses 64 on larger ones).
prior_init_args: discard   # replaces the dataset config's ground model whole (none of its init_args carried over)
class_path: agplace.models.ImageOnlyModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" or a state-dict file
  aggregator:
    class_path: agplace.models.NetVLAD
    init_args: {in_channels: 256, out_channels: 256, clusters: 16, alpha: 10.0, normalize_input: true}
