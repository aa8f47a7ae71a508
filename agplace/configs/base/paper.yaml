# The paper's recipe (its official settings; docs/training.md, "Commands"), shared by the configs of the real
# datasets (kitti360_ag.yaml, nuscenes_ag.yaml). Each of them names this file with `config: base/paper.yaml`
# and states only its own facts: its dataset folder (data.root), query image size, voxel size and run
# folder. Not a config to train with alone (data.root is the dataset's).
# The model, mining, learning rates and trainer are in paper_recipe.yaml; this file adds what the model
# files (configs/model/*.yaml, shared with the demo, which trains from random initialisation) leave null:
# the image backbone and both aerial encoders start from torchvision's ImageNet ResNet-18
# (IMAGENET1K_V1), read from the torch hub cache ($TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth,
# by default under ~/.cache/torch) or downloaded into it. Offline with nothing cached, training stops at
# start naming that path; put the file there, or override a weights key with a local file or null.
config: paper_recipe.yaml
model.ground.init_args.image_backbone.init_args.weights: imagenet
model.aerial.init_args.encoders.satellite.init_args.weights: imagenet
model.aerial.init_args.encoders.roadmap.init_args.weights: imagenet
