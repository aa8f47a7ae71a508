# configs/model/aerial_sat_road.yaml with the satellite encoder only: a model trained and evaluated on one
# aerial map type (the paper's Table 1 / Table 4 / Table 5 "satellite" columns; pair it with
# data.maptypes: [satellite]). weights: null (random initialisation, the demo's).
class_path: agplace.models.AerialModel
init_args:
  encoders:
    satellite: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256}}
