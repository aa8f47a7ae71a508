"""Writing outputs safely: atomic writes that honour the umask, stale temporaries, one writer per folder.

It lives in :mod:`agplace.common` because both packages write with it: the dataset tools (build, fetch,
synthtown) and agplace (eval.py's reports and plots, the dataset check's cache).

- :func:`atomic_write_bytes` writes through a hidden temporary file in the target's folder and a rename,
  so a reader never sees half a file; the result gets the mode an ordinary ``open(path, 'w')`` would
  (0666 minus the umask: 0644 under the usual 022), not the temporary file's 0600.
- :func:`clean_stale_temporaries` removes the temporaries a killed run left behind; call it while
  holding the folder's :class:`OutputLock`, when no other writer can be mid-write.
- :class:`OutputLock` makes a second writer into the same folder stop with a message naming the holder's
  PID. The lock file holds the holder's PID and host; the lock itself is an ``flock`` on it, which the
  kernel drops when the holder dies, so a lock file left by a killed run is detected as stale and taken
  over.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import socket
import tempfile
import threading
from pathlib import Path

LOCK_NAME = ".agplace.lock"
# mkstemp(prefix=".<name>.", suffix=".tmp") names: the target's name, then 8 random characters
_TEMP = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
_umask_lock = threading.Lock()
_umask: int | None = None


def current_umask() -> int:
    """The process's umask: from /proc where available (reading it there changes nothing another thread
    could see), else by setting and restoring it once."""
    global _umask
    try:
        return int(re.search(r"^Umask:\s*([0-7]+)", Path("/proc/self/status").read_text(), re.M)[1], 8)
    except (OSError, TypeError):
        pass
    with _umask_lock:
        if _umask is None:
            _umask = os.umask(0o022)
            os.umask(_umask)
        return _umask


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename; the file's mode
    is 0666 minus the umask."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path | str, text: str) -> None:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def disk_full(e: BaseException) -> str:
    """For an OSError of a full disk or an exhausted quota: one line naming the file it was writing and
    saying that what was done is kept; else an empty string."""
    if not (isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)):
        return ""
    where = f" writing {e.filename}" if e.filename else ""
    return f"no space left on the device{where}: free some space (what was already written is kept)"


def is_temporary(path: Path) -> bool:
    """Whether ``path`` is named like one of :func:`atomic_write_bytes`'s temporary files."""
    return bool(_TEMP.match(path.name))


def clean_stale_temporaries(root: Path | str) -> int:
    """Remove the temporary files of :func:`atomic_write_bytes` under ``root``; returns how many."""
    n = 0
    for p in Path(root).rglob(".*.tmp"):
        if p.is_file() and is_temporary(p):
            p.unlink(missing_ok=True)
            n += 1
    return n


class FolderLocked(RuntimeError):
    """Another live process holds the folder's lock."""


class OutputLock:
    """An exclusive lock on ``folder`` for one writer (``with OutputLock(out, "build"):``).

    Raises :class:`FolderLocked` naming the holder's PID when another process holds it. ``stale`` is the
    PID line of a lock file left by a process that died without releasing it (``None`` when there was
    none); it is taken over. The lock file is removed on release.
    """

    def __init__(self, folder: Path | str, what: str = "run") -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.what = what
        self.stale: str | None = None
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666 & ~current_umask())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = _read(fd)
                os.close(fd)
                if e.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                raise FolderLocked(f"{self.folder}: another {self.what} is writing here ({holder or 'PID unknown'}, "
                                   f"lock {self.path}); wait for it to finish or stop it, then rerun") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the holder released (and removed) the file between our open and flock: retry
        self.stale = _read(fd) or None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"PID {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read(fd: int) -> str:
    try:
        return os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        return ""
