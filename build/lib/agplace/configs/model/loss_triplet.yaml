# MinkLoc++-style training: the triplet loss (margin 0.1) on the descriptor alone, over the mined negatives.
# It reads only the descriptor, so it trains any ground model (late fusion, one modality).
class_path: agplace.losses.PlainTripletLoss
init_args:
  triplet: {class_path: agplace.losses.TripletLoss, init_args: {margin: 0.1}}
