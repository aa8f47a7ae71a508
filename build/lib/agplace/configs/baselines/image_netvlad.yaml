# Image-only baseline with NetVLAD (configs/model/ground_image_netvlad.yaml): ResNet-18 to layer3, NetVLAD
# over 16 clusters, a Linear to 256, following Arandjelovic, Gronat, Torii, Pajdla, Sivic, "NetVLAD: CNN
# architecture for weakly supervised place recognition" (CVPR 2016). Pass it after the dataset config:
#   python train.py fit --config configs/synthtown.yaml --config configs/baselines/image_netvlad.yaml
# The model reads the camera only and returns the descriptor alone (no modal embeddings): the loss keeps
# the demo's descriptor terms, triplet + InfoNCE, with the MVMM off (alpha 0, as ablations/no_mvmm.yaml).
# Sensor dropout off: dropping the camera would leave an empty query, and dropping the LiDAR does nothing
# to a model that never reads it.
model:
  ground: ../model/ground_image_netvlad.yaml
  loss:
    init_args:
      alpha: 0.0
  sensor_dropout: 0.0
