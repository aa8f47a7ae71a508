# Sample4Geo-style training: a symmetric InfoNCE (temperature 0.1, label smoothing 0.1, tiles within 25 m of
# a query masked out) over the batch's positives and its mined negatives, on the descriptor alone.
class_path: agplace.losses.Sample4GeoLoss
init_args:
  contrastive: {class_path: agplace.losses.InfoNCELoss, init_args: {temperature: 0.1, label_smoothing: 0.1, exclusion_radius: 25.0}}
