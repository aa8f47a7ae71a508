"""Loading checkpoints without running code from them.

A Lightning checkpoint is a pickle, and a pickle can name any callable to run while it is read. Every
checkpoint agplace opens (``eval.py --ckpt``, ``train.py fit --ckpt_path``, :func:`load_checkpoint`) goes
through ``torch.load(..., weights_only=True)``: only tensors, containers and primitive types are rebuilt,
plus the few classes in :data:`SAFE_GLOBALS` that Lightning puts into checkpoints' hyper-parameters.
Anything else (a class or a function named by the file) is refused before it is called.
"""

from __future__ import annotations

import pathlib
import pickle
import re
from pathlib import Path
from typing import Any

import torch
from pytorch_lightning.utilities.parsing import AttributeDict

#: classes a train.py checkpoint may hold beyond tensors and primitive types: Lightning's hyper-parameter
#: container and paths given as hyper-parameters (rebuilding them runs no user code)
SAFE_GLOBALS: tuple[type, ...] = (AttributeDict, pathlib.PosixPath, pathlib.PurePosixPath)


class UnsafeCheckpoint(ValueError):
    """The checkpoint asks to rebuild something outside the allow-list (or is not a checkpoint at all)."""


def allow_checkpoint_classes() -> None:
    """Add :data:`SAFE_GLOBALS` to torch's weights-only allow-list for this process, so that Lightning's
    own ``torch.load`` calls (resuming with ``ckpt_path``) accept them too."""
    torch.serialization.add_safe_globals(list(SAFE_GLOBALS))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with :data:`SAFE_GLOBALS` allowed.

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpoint: one line naming the file and what it tried to rebuild, or why it is unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if not re.search(r"GLOBAL|[Uu]nsupported global|allowed global", str(e)):  # not even a pickle
            why = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", str(e))
            raise UnsafeCheckpoint(f"{path}: not a readable PyTorch checkpoint "
                                   f"({why[1].strip() if why else type(e).__name__})") from None
        named = re.search(r"GLOBAL (\S+)", str(e))
        what = f"'{named[1]}'" if named else "an object outside the allow-list"
        raise UnsafeCheckpoint(f"{path}: refused: the file asks to call {what} while loading, which a train.py "
                               "checkpoint never does (it could run code); not loaded") from None
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file: any failure means it is unusable
        raise UnsafeCheckpoint(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: "
                               f"{str(e).strip().splitlines()[0] if str(e).strip() else ''})") from None
