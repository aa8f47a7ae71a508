"""Reading checkpoints without running code from them, and writing them so that a kill or a full disk
never destroys the one already there.

A Lightning checkpoint is a pickle, and a pickle can name any callable to run while it is read. Every
checkpoint agplace opens (``eval.py --ckpt``, ``train.py fit --ckpt_path``, :func:`load_checkpoint`) goes
through ``torch.load(..., weights_only=True)``: only tensors, containers and primitive types are rebuilt,
plus the few classes in :data:`SAFE_GLOBALS` that Lightning puts into checkpoints' hyper-parameters.
Anything else (a class or a function named by the file) is refused before it is called. The refusal names
the callable the file asks for, read from the pickle's opcodes (:func:`pickle_globals`): torch names it
only for the GLOBAL opcode of protocols 1-3, and stops earlier, at an opcode it does not support, for a
protocol 0 file (MARK/DICT) or a protocol 4-5 one (STACK_GLOBAL).

Lightning's own writer stages a save in fsspec's temporary folder and, when that folder is on another
filesystem than the run, copies it over the checkpoint in place, truncating it first: a kill or a full
disk mid-copy leaves neither the old checkpoint nor the new one. :class:`AtomicCheckpointIO` (the
trainer's checkpoint IO plugin, set by ``train.py``) writes a hidden temporary file beside the checkpoint
(:func:`partial_name`: its name, the host and the writer's PID), flushes it to the disk and renames it into
place, so the name always holds a whole checkpoint; it checks the free space first. The temporaries of a
killed writer are removed at the next start (:func:`clean_partial_checkpoints`).
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import pathlib
import pickle
import pickletools
import re
import shutil
import socket
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import torch
from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO
from pytorch_lightning.utilities.parsing import AttributeDict

from agplace.common.files import current_umask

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
        raise _refusal(path, e) from None
    except Exception as e:
        raise UnsafeCheckpoint(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: "
                               f"{str(e).strip().splitlines()[0] if str(e).strip() else ''})") from None


def _refusal(path: Path, e: pickle.UnpicklingError) -> UnsafeCheckpoint:
    """Why torch's weights-only unpickler refused ``path``, in one line: the first callable outside the
    allow-list that the file names (read from its opcodes, else from torch's message), or what torch
    choked on when the file names none."""
    unsafe = [g for g in dict.fromkeys(checkpoint_globals(path)) if g not in _allowed_globals()]
    named = re.search(r"GLOBAL (\S+)", str(e))
    if not unsafe and not re.search(r"GLOBAL|[Uu]nsupported global|allowed global", str(e)):  # not even a pickle
        why = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", str(e))
        return UnsafeCheckpoint(f"{path}: not a readable PyTorch checkpoint "
                                f"({why[1].strip() if why else type(e).__name__})")
    what = f"'{unsafe[0]}'" if unsafe else f"'{named[1]}'" if named else "an object outside the allow-list"
    more = f" (and {len(unsafe) - 1} more outside the allow-list)" if len(unsafe) > 1 else ""
    return UnsafeCheckpoint(f"{path}: refused: the file asks to call {what}{more} while loading, which a "
                            "train.py checkpoint never does (it could run code); not loaded")


def _allowed_globals() -> set[str]:
    """The callables (``module.name``) torch's weights-only unpickler rebuilds here: its default
    allow-list, those added to it, and :data:`SAFE_GLOBALS` (torch keeps the first two lists private)."""
    from torch import _weights_only_unpickler as unpickler

    names = {f"{g.__module__}.{g.__qualname__}" for g in SAFE_GLOBALS}
    for private in ("_get_allowed_globals", "_get_user_allowed_globals"):
        names.update(getattr(unpickler, private, dict)())
    return names


#: how many pickles a legacy (non-zip) torch file starts with: magic number, protocol, system info, the
#: object, its storages' keys (raw storage bytes follow, which are no pickle)
_LEGACY_PICKLES = 5


def checkpoint_globals(path: Path) -> list[str]:
    """The callables a torch checkpoint's pickle names, in order (:func:`pickle_globals`): a zip
    checkpoint's ``data.pkl`` member, a legacy file's leading pickles; the scan ends at the first fault
    (an unreadable file or zip, a malformed pickle), with the names found before it."""
    found: list[str] = []
    try:
        with contextlib.ExitStack() as files:
            if zipfile.is_zipfile(path):
                z = files.enter_context(zipfile.ZipFile(path))
                member = next((n for n in z.namelist() if n == "data.pkl" or n.endswith("/data.pkl")), None)
                streams = [io.BytesIO(z.read(member))] if member else []
            else:
                streams = [files.enter_context(open(path, "rb"))] * _LEGACY_PICKLES  # pickle after pickle
            for stream in streams:
                found.extend(pickle_globals(stream))  # what it yielded before a fault stays
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):  # ValueError: genops' word for a malformed pickle
        pass
    return found


_STRINGS = frozenset({"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"})  # what STACK_GLOBAL takes
_MEMO_GETS = frozenset({"GET", "BINGET", "LONG_BINGET"})
_MEMO_PUTS = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})
_MARK = object()


def pickle_globals(stream: IO[bytes]) -> Iterator[str]:
    """The callables (``module.name``) the next pickle in ``stream`` names, in order: the argument of each
    GLOBAL and INST, and for each STACK_GLOBAL the two strings on the stack (pushed directly or taken from
    the memo), found by following the stack through ``pickletools.genops``' opcodes. Nothing is unpickled;
    a malformed pickle raises genops' ValueError after the names before the fault."""
    for name, arg, stack in _opcodes_with_stack(stream):
        if name in ("GLOBAL", "INST"):
            yield arg.replace(" ", ".", 1)
        elif name == "STACK_GLOBAL" and len(stack) >= 2 and all(isinstance(v, str) for v in stack[-2:]):
            yield f"{stack[-2]}.{stack[-1]}"


def _opcodes_with_stack(stream: IO[bytes]) -> Iterator[tuple[str, Any, list]]:
    """Each opcode's name and argument with the stack just before it: the strings pushed and taken from
    the memo as themselves, every other value as None, marks as a marker."""
    stack: list = []
    memo: dict[int, Any] = {}
    for op, arg, _ in pickletools.genops(stream):
        yield op.name, arg, stack
        top = stack[-1] if stack else None
        if op.name == "MEMOIZE":
            memo[len(memo)] = top
            continue
        if op.name in _MEMO_PUTS:
            memo[arg] = top
            continue
        value = arg if op.name in _STRINGS else memo.get(arg) if op.name in _MEMO_GETS else None
        before = op.stack_before
        if pickletools.markobject in before:  # everything above the topmost mark, and the mark
            while stack and stack.pop() is not _MARK:
                pass
            before = before[:before.index(pickletools.markobject)]
        del stack[max(0, len(stack) - len(before)):]
        stack.extend(_MARK if item is pickletools.markobject else top if op.name == "DUP" else value
                     for item in op.stack_after)


# ------------------------------------------------------------------------------------------------- writing
PARTIAL = re.compile(r"^\.(?P<name>.+)\.(?P<host>[^.]+)\.(?P<pid>\d+)\.partial$")
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


class CheckpointNotSaved(RuntimeError):
    """A checkpoint could not be written (no space, an unwritable folder); the previous one is intact."""


def partial_name(path: Path) -> Path:
    """The temporary file a save of ``path`` writes before its rename: ``.<name>.<host>.<pid>.partial``."""
    host = socket.gethostname().split(".")[0] or "host"
    return path.parent / f".{path.name}.{host}.{os.getpid()}.partial"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def clean_partial_checkpoints(root: Path | str) -> list[Path]:
    """Remove the temporary files that saves killed mid-write left under ``root`` (those of this host
    whose writer is no longer running; a running writer's, or another host's, are left); returns them."""
    host = socket.gethostname().split(".")[0] or "host"
    removed = []
    for p in Path(root).rglob(".*.partial") if Path(root).is_dir() else ():
        m = PARTIAL.match(p.name)
        if m and p.is_file() and m["host"] == host and not _alive(int(m["pid"])):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def write_durably(path: Path, data) -> None:
    """Write ``data`` to a new file ``path`` (mode 0666 minus the umask) and flush it to the disk."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666 & ~current_umask())
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO with a save that is a temporary file in the checkpoint's own folder, flushed
    to the disk and renamed into place (see the module docstring). A full disk or an unwritable folder is
    :class:`CheckpointNotSaved`, one line naming the folder (and the space needed), with the previous
    checkpoint left as it was. Loading is Lightning's (``train.py`` checks the file weights-only first)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:  # Lightning's refusal, word for word
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        data = buffer.getbuffer()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            free = shutil.disk_usage(path.parent).free
        except OSError as e:
            raise CheckpointNotSaved(f"{path.parent}: cannot save checkpoint {path.name} there "
                                     f"({e.strerror or e})") from None
        if free < len(data):
            raise CheckpointNotSaved(f"{path.parent}: no space to save checkpoint {path.name}: it needs "
                                     f"{_mb(len(data))}, {_mb(free)} free; the previous checkpoint is kept")
        tmp = partial_name(path)
        try:
            write_durably(tmp, data)
            os.replace(tmp, path)
        except BaseException as e:
            tmp.unlink(missing_ok=True)
            if isinstance(e, OSError):
                why = (f"the disk is full (it needs {_mb(len(data))})" if e.errno in DISK_FULL
                       else e.strerror or str(e))
                raise CheckpointNotSaved(f"{path.parent}: checkpoint {path.name} not saved: {why}; the previous "
                                         "checkpoint is kept") from None
            raise
        return None
