"""Image branch: a torchvision ResNet-18 cut after layer3 (AGPlace) or layer4, returning every block map.

Weights (``weights``): ``"imagenet"``, torchvision's ``ResNet18_Weights.IMAGENET1K_V1`` through its own
weights API (the torch hub cache when the file is there, otherwise downloaded into it, as torchvision
always does); a local state-dict file; or ``None``, random initialisation (said once in the log). When the
ImageNet weights cannot be had (no network and nothing cached), building the model stops with one
:class:`PretrainedWeightsUnavailable` naming the cache path to put the file in: nothing silently trains
from random initialisation instead.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
from collections.abc import Iterator, Mapping
from pathlib import Path
from urllib.parse import urlparse

import torch
import torchvision
from torch import Tensor, nn
from torchvision.models import ResNet18_Weights

logger = logging.getLogger(__name__)

RESNET18_WIDTHS = (64, 128, 256, 512)
"""Output widths of ResNet-18's layer1..layer4."""

IMAGENET = "imagenet"
"""``weights`` value meaning torchvision's ``ResNet18_Weights.IMAGENET1K_V1`` (cached or downloaded)."""
IMAGENET_WEIGHTS = ResNet18_Weights.IMAGENET1K_V1

_RESNET_PARTS = ("conv1", "bn1", "layer1", "layer2", "layer3", "layer4", "fc")


_DEFERRED: contextvars.ContextVar[bool] = contextvars.ContextVar("agplace_defer_pretrained", default=False)


class PretrainedWeightsUnavailable(RuntimeError):
    """``weights="imagenet"`` and torchvision's ImageNet file could not be had (offline, nothing cached, or
    an unreadable cached file); the message is one line naming the cache path to put the file in."""


def imagenet_cache_path() -> Path:
    """Where torchvision keeps ``ResNet18_Weights.IMAGENET1K_V1`` (``$TORCH_HOME/hub/checkpoints/...``, by
    default ``~/.cache/torch/hub/checkpoints/resnet18-f37072fd.pth``); not checked here."""
    name = Path(urlparse(IMAGENET_WEIGHTS.url).path).name
    return Path(torch.hub.get_dir()) / "checkpoints" / name


@contextlib.contextmanager
def defer_pretrained_weights() -> Iterator[None]:
    """Backbones built inside skip their ``weights`` (random initialisation, nothing read or downloaded):
    for a model whose every weight a checkpoint replaces next (evaluation, ``train.py --ckpt_path``), so
    that a run trained from ImageNet weights is evaluated or resumed without them."""
    token = _DEFERRED.set(True)
    try:
        yield
    finally:
        _DEFERRED.reset(token)


def imagenet_state_dict() -> dict[str, Tensor]:
    """torchvision's ImageNet ResNet-18 state dict, through its weights API (the hub cache, else a
    download into it, hash-checked); raises :class:`PretrainedWeightsUnavailable` in one line otherwise."""
    path = imagenet_cache_path()
    cached = path.is_file()
    try:
        state = IMAGENET_WEIGHTS.get_state_dict(progress=True, check_hash=True, map_location="cpu",
                                                weights_only=True)
    except Exception as err:  # no network (URLError, OSError), a bad hash, an unreadable file: one message
        reason = " ".join(str(err).split()) or type(err).__name__
        what = (f"the cached file {path} could not be read ({reason}): replace it with {IMAGENET_WEIGHTS.url}"
                if cached else f"they are not in the torch hub cache and could not be downloaded ({reason}): "
                f"put the file {IMAGENET_WEIGHTS.url} at {path}")
        raise PretrainedWeightsUnavailable(
            f"weights: imagenet: torchvision's ResNet-18 ImageNet weights (IMAGENET1K_V1) are unavailable; "
            f"{what}, or set weights to a local state-dict file, or to null to train from random "
            "initialisation"
        ) from None
    return _checked_state(state, path)


def _checked_state(state: object, source: Path) -> dict[str, Tensor]:
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in state.items()
    ):
        raise ValueError(f"weights file {source} does not hold a state dict (a mapping of names to tensors)")
    return dict(state)


def read_state_dict(path: Path) -> dict[str, Tensor]:
    """Loads a plain state dict (``str -> Tensor``) from ``path`` onto the CPU; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling errors come in many types; all mean "not a state dict file"
        raise ValueError(f"weights file {path} is not a readable torch state dict: {err}") from err
    return _checked_state(state, path)


class ImageBackbone(nn.Module):
    """ResNet-18 stem + ``layer1..layer{layers}``; forward returns the block maps, finest first.

    Args:
        weights: ``None`` (random init, logged), ``"imagenet"`` (torchvision's IMAGENET1K_V1 through its
            weights API: from the torch hub cache, downloaded into it when absent; when neither works,
            :class:`PretrainedWeightsUnavailable` naming :func:`imagenet_cache_path`), or a path to a state
            dict of a torchvision ResNet-18 or of this module (keys ``conv1.*, bn1.*, layerN.*``; ``fc``
            and the layers this module lacks are ignored).
        layers: how many residual stages to keep: 3 (AGPlace, widths 64/128/256) or 4 (adds 512).

    Attributes:
        level_channels: width of each returned map.
        out_channels: width of the last map.
        weights_source: what initialised the parameters: ``"random"``, the file that was loaded, or
            ``"deferred"`` (built under :func:`defer_pretrained_weights`: a checkpoint's weights follow).

    Input images are expected ImageNet-normalised, [B, 3, H, W]; map ``l`` has stride ``4 * 2^l``.
    """

    def __init__(self, weights: str | Path | None = None, layers: int = 3) -> None:
        super().__init__()
        if layers not in (1, 2, 3, 4):
            raise ValueError(f"layers must be 1..4 (ResNet-18 stages), got {layers}")
        resnet = torchvision.models.resnet18(weights=None)
        # torchvision's attribute names, so torchvision state dicts load without renaming.
        self.conv1, self.bn1, self.relu, self.maxpool = resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool
        self.num_layers = layers
        for i in range(1, layers + 1):
            self.add_module(f"layer{i}", getattr(resnet, f"layer{i}"))
        self.level_channels = RESNET18_WIDTHS[:layers]
        self.out_channels = self.level_channels[-1]
        self.weights_source = self._initialise(weights)

    def _stages(self) -> list[nn.Module]:
        return [getattr(self, f"layer{i}") for i in range(1, self.num_layers + 1)]

    def _initialise(self, weights: str | Path | None) -> str:
        if weights is None:
            logger.warning("ResNet-18 image backbone: random initialisation (no weights given)")
            return "random"
        if _DEFERRED.get():
            logger.info("ResNet-18 image backbone: weights %s not loaded, a checkpoint's follow", weights)
            return "deferred"
        if isinstance(weights, str) and weights == IMAGENET:
            path = imagenet_cache_path()
            self.load_state(imagenet_state_dict(), path)
        else:
            path = Path(weights).expanduser()
            self.load_weights(path)
        logger.info("ResNet-18 image backbone: weights loaded from %s", path)
        return str(path)

    def load_weights(self, path: str | Path) -> None:
        """Loads a ResNet-18 state dict file; raises naming the file when it is missing or does not fit."""
        path = Path(path)
        self.load_state(read_state_dict(path), path)

    def load_state(self, state: Mapping[str, Tensor], source: str | Path) -> None:
        """Loads a ResNet-18 state dict (``fc`` and the layers this module lacks are dropped); raises
        naming ``source`` when it does not fit."""
        absent = set(_RESNET_PARTS) - {name for name, _ in self.named_children()}
        state = {k: v for k, v in state.items() if k.split(".", 1)[0] not in absent}
        try:
            missing, unexpected = self.load_state_dict(state, strict=False)
        except RuntimeError as err:  # shape mismatches
            raise ValueError(f"weights file {source} does not match a ResNet-18: {err}") from err
        if missing or unexpected:
            raise ValueError(
                f"weights file {source} does not match a ResNet-18 through layer{self.num_layers}: "
                f"{len(missing)} missing keys (e.g. {missing[:3]}), "
                f"{len(unexpected)} unexpected keys (e.g. {unexpected[:3]})"
            )

    def forward(self, images: Tensor) -> list[Tensor]:
        """images [B, 3, H, W] -> maps [B, level_channels[l], H / 2^(l+2), W / 2^(l+2)], finest first (C
        channels instead of 3 where ``conv1`` was replaced for C: :func:`agplace.models.range_image_model.
        adapt_input_channels`)."""
        c = self.conv1.in_channels
        if images.ndim != 4 or images.shape[1] != c:
            raise ValueError(f"images must be [B, {c}, H, W], got shape {tuple(images.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        maps = []
        for stage in self._stages():
            x = stage(x)
            maps.append(x)
        return maps
