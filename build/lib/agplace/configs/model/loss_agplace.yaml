# MVMM (paper eq. 14; positives < 10 m, negatives > 25 m, each term x 0.01) + triplet (margin 0.1).
class_path: agplace.losses.AGPlaceLoss
init_args:
  mvmm: {class_path: agplace.losses.MVMMLoss, init_args: {pos_threshold: 10.0, neg_threshold: 25.0, weight: 0.01}}
  triplet: {class_path: agplace.losses.TripletLoss, init_args: {margin: 0.1}}
  alpha: 1.0
