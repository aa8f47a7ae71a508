# configs/model/aerial_sat_road.yaml with the road-map encoder only: a model trained and evaluated on one
# aerial map type (the paper's Table 1 / Table 6 "road map" rows; pair it with data.maptypes: [roadmap]).
# weights: null (random initialisation, the demo's).
class_path: agplace.models.AerialModel
init_args:
  encoders:
    roadmap: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256}}
