# One ResNet-18 + GeM + MLP encoder per map type; satellite and road-map descriptors averaged. weights: null
# (random initialisation, the demo's), "imagenet" (torchvision's; base/paper.yaml sets it) or a state-dict file.
class_path: agplace.models.AerialModel
init_args:
  encoders:
    satellite: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256}}
    roadmap: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256}}
