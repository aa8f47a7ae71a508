# Table 4 "w/o stage 1": no fusion manifold. The ground model then builds stage 2 without the charts that
# inject e_fuse (agplace.models.GroundModel), and e_G = 0.1 (e'_2D + e'_3D).
model:
  ground:
    init_args:
      fusion: null
