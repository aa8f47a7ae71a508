"""Kept for the synthtown modules, which still import ``..files``: the writers live in
:mod:`agplace.common.files` (import them from there)."""

from agplace.common.files import FolderLocked, OutputLock, atomic_write_bytes, atomic_write_text, clean_stale_temporaries

__all__ = ["FolderLocked", "OutputLock", "atomic_write_bytes", "atomic_write_text", "clean_stale_temporaries"]
