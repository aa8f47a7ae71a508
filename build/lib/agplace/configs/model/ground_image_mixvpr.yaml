# Image-only baseline, MixVPR's feature mixer (agplace.models.ImageOnlyModel + MixVPR): ResNet-18 to layer3
# (256 channels), the map pooled to 4 x 4 positions (the demo's 64 px raster at stride 16 already is: the
# pooling is then the identity), 4 mixer blocks over the 16 positions of each channel (MLP ratio 1), a
# channel projection 256 -> 64 and a row projection 16 -> 4, flattened to 64 x 4 = 256, L2-normalised.
# spatial_size must follow the image size: ResNet-18 layer3 has stride 16.
prior_init_args: discard   # replaces the dataset config's ground model whole (none of its init_args carried over)
class_path: agplace.models.ImageOnlyModel
init_args:
  image_backbone:
    class_path: agplace.models.ImageBackbone
    init_args: {weights: null, layers: 3}      # weights: null (random init), "imagenet" or a state-dict file
  aggregator:
    class_path: agplace.models.MixVPR
    init_args: {in_channels: 256, out_channels: 256, spatial_size: [4, 4], mix_depth: 4, mlp_ratio: 1.0, out_rows: 4}
