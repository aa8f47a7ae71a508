# AGPlace on KITTI360-AG with the paper's settings: sequences 0000, 0003-0007, 0010 built with
# `datasets_tools build --dataset kitti360 --sequences ...` (first 85 % of each sequence train, last 15 %
# test); a validation split (last 10 % of each sequence's training frames) picks the checkpoint, never the
# test split. Query images 256 px on the short side, tiles 320 px at zoom 20 centre-cropped to 256, batch
# 16. The official KITTI-360 clouds were pre-downsampled at 0.5 m; voxels of 0.5 m here.
# The model (its ResNet-18s from ImageNet), mining, learning rates and trainer are the paper's recipe,
# configs/base/paper.yaml; this file states what is KITTI360-AG's. After `config:` a section of the base
# is changed by dotted keys (`trainer.max_epochs: 20`): written out as a mapping (`trainer:` ...) it would
# replace the base's whole section.
config: base/paper.yaml
model.voxel_size: 0.5
data.image_short_side: 256
trainer.default_root_dir: runs/kitti360_ag
trainer.logger.init_args.save_dir: runs/kitti360_ag
data.root: data/kitti360-ag
