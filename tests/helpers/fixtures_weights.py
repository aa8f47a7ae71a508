"""A stand-in for torchvision's ImageNet ResNet-18 file, made in the test: the tests never download.

``weights: imagenet`` reads ``$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth`` through torchvision's
weights API; a test points ``TORCH_HOME`` at a temporary folder, writes there a state dict of the right
names and shapes (seeded random values, only the stages a test needs, so the file stays small) and refuses
every download."""

from __future__ import annotations

from pathlib import Path
from urllib.error import URLError

import torch
import torchvision

STAGES = ("conv1", "bn1", "layer1", "layer2", "layer3", "layer4", "fc")


def resnet18_state(layers: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A torchvision ResNet-18 state dict (seeded random init) with the stem and ``layer1..layer{layers}``."""
    torch.manual_seed(seed)
    keep = STAGES[: 2 + layers]
    state = torchvision.models.resnet18(weights=None).state_dict()
    return {k: v for k, v in state.items() if k.split(".", 1)[0] in keep}


def refuse_download(url, dst, *args, **kwargs):
    """In place of ``torch.hub.download_url_to_file``: the network is not there."""
    raise URLError(f"no network in the tests ({url})")


def write_imagenet_stand_in(state: dict[str, torch.Tensor] | None = None) -> Path:
    """Writes ``state`` (default: :func:`resnet18_state`) where the current ``TORCH_HOME`` caches the
    ImageNet ResNet-18; returns that path."""
    from agplace.models.image_backbone import imagenet_cache_path

    path = imagenet_cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(resnet18_state() if state is None else state, path)
    return path
