# AGPlace's loss (loss_agplace.yaml: MVMM + triplet) plus a symmetric InfoNCE term over the batch's ground
# descriptors and aerial tiles (positives and mined negatives; temperature 0.1, label smoothing 0.1,
# tiles within 25 m of a query masked out), weight 1. Not in the paper: the demo recipe's, see
# configs/synthtown.yaml.
class_path: agplace.losses.AGPlaceLoss
init_args:
  mvmm: {class_path: agplace.losses.MVMMLoss, init_args: {pos_threshold: 10.0, neg_threshold: 25.0, weight: 0.01}}
  triplet: {class_path: agplace.losses.TripletLoss, init_args: {margin: 0.1}}
  alpha: 1.0
  contrastive: {class_path: agplace.losses.InfoNCELoss, init_args: {temperature: 0.1, label_smoothing: 0.1, exclusion_radius: 25.0}}
  beta: 1.0
