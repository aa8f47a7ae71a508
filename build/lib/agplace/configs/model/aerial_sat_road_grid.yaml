# configs/model/aerial_sat_road.yaml with each encoder's GeM taken per cell of a 2 x 2 grid over the tile
# (the counterpart of ground_agplace_grid.yaml's gridded fusion), concatenated before the MLP.
class_path: agplace.models.AerialModel
init_args:
  encoders:
    satellite: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256, grid: 2}}
    roadmap: {class_path: agplace.models.AerialEncoder, init_args: {weights: null, layers: 3, out_dim: 256, grid: 2}}
