# AGPlace on nuScenes-AG with the paper's settings. The dataset as the paper builds it (docs/datasets.md,
# "nuScenes-AG"):
#   python -m datasets_tools build --dataset nuscenes --root /data/nuscenes --out data/nuscenes-ag \
#     --reader-opt version=v1.0-trainval,v1.0-test --reader-opt camera=panorama \
#     --reader-opt panorama_height=192 --reader-opt positions=official --split official \
#     --source ... --maptypes satellite,roadmap
# i.e. one sequence per scene, the official split (every v1.0-trainval scene train, every v1.0-test scene
# test), per keyframe one panorama of the six cameras, each resized to 192 px high and put side by side
# (front-left, front, front-right, back-left, back, back-right), with the LIDAR_TOP keyframe cloud, and
# tiles centred where the official code centres them (positions=official; the default is the devkit's
# export_poses.py conversion; docs/datasets.md, "nuScenes positions").
# `--split train-val` (the devkit's 700 / 150 scenes of v1.0-trainval) or the default per-scene ratio
# (first 85 % of each scene train) are the alternatives without v1.0-test. A validation split (last 10 % of
# each sequence's training frames) picks the checkpoint, never the test split. Tiles 320 px at zoom 20
# centre-cropped to 256, batch 16. The official nuScenes path quantises the LIDAR_TOP clouds at 2 m:
# voxel_size 2.0 here.
# Query images: the official code gives the network the six 192 px high cameras concatenated along the
# width, not resized again; six 1600 x 900 cameras at 192 px are a 2046 x 192 panorama, whose short side
# is 192: image_short_side 192 keeps it as built (the base's 256 would scale it to 2728 x 256).
# The model (its ResNet-18s from ImageNet), mining, learning rates and trainer are the paper's recipe,
# configs/base/paper.yaml; this file states what is nuScenes-AG's (kitti360_ag.yaml says how to
# change a section of the base from here).
config: base/paper.yaml
model.voxel_size: 2.0
data.image_short_side: 192
trainer.default_root_dir: runs/nuscenes_ag
trainer.logger.init_args.save_dir: runs/nuscenes_ag
data.root: data/nuscenes-ag
