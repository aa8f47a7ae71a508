# AGPlace on nuScenes-AG with the paper's settings: built with `datasets_tools build --dataset nuscenes
# --reader-opt version=v1.0-trainval ...` (one sequence per scene; first 85 % of each scene train, last
# 15 % test); a validation split (last 10 % of each sequence's training frames) picks the checkpoint, never
# the test split. Query images 256 px on the short side, tiles 320 px at zoom 20 centre-cropped to 256,
# batch 16. The official nuScenes path quantises LIDAR_TOP sweeps at 2 m: voxel_size 2.0 here.
# The model (its ResNet-18s from ImageNet), mining, learning rates and trainer are the paper's recipe,
# configs/base/paper.yaml; this file states what is nuScenes-AG's (kitti360_ag.yaml says how to change a
# section of the base from here).
config: base/paper.yaml
model.voxel_size: 2.0
trainer.default_root_dir: runs/nuscenes_ag
trainer.logger.init_args.save_dir: runs/nuscenes_ag
data.root: data/nuscenes-ag
