# Baseline: PDPR-style late fusion of the camera and a false-colour depth panorama, after Alfaro, Cabrera,
# Gil, Reinoso, Payá, "PDPR: Panoramic-depth place recognition through the fusion of visual and
# geometric-aware features"; here the depth panorama is the LiDAR's range image (PDPR estimates it from
# the panorama with a monocular network). The model is configs/model/ground_pdpr.yaml. Pass it after the
# dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/pdpr.yaml
# What it changes:
#   - the ground model (the dataset config's image branch is not shared with it);
#   - the loss keeps the demo's descriptor terms, triplet + InfoNCE, without MVMM (alpha 0, as
#     configs/ablations/no_mvmm.yaml): the model has no modal embeddings;
#   - the clouds reach it as scanned (data.grid_downsample null): the demo's 1 m grid means leave ~600
#     points a tile, too few for a 32 x 256 panorama (~60,000 raw points); nothing is voxelised.
# The dataset config's sensor dropout stays (the demo's 0.2: a query loses its camera or its cloud), and so
# does its camera_only_weight (0 in the demo; a positive one needs AGPlace's forward_with_camera_only).
model:
  ground: ../model/ground_pdpr.yaml
  loss:
    init_args:
      alpha: 0.0
data:
  grid_downsample: null
