"""The repository stands on its own files: nothing it tracks points at a design document or paper copies
outside it. The design document is docs/architecture.md; papers are cited by title and venue."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = (b"ARCHITECTURE.md", b"papers/0", b"../shared", b"/work/shared")
"""What only a file outside the repository would answer to."""
SKIP_DIRS = {".git", ".venv", "data", "runs", "reports", "lightning_logs", "__pycache__"}


def tracked_files() -> list[Path]:
    """The files git tracks; without git (an unpacked archive), the tree's files outside the folders that
    are never tracked."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        return [ROOT / name for name in out.decode().split("\0") if name]
    except (OSError, subprocess.CalledProcessError):
        return [p for p in ROOT.rglob("*") if p.is_file() and not SKIP_DIRS & set(p.relative_to(ROOT).parts)]


def test_no_tracked_file_points_outside_the_repository():
    me = Path(__file__).resolve()
    files = [p for p in tracked_files() if p.resolve() != me and p.is_file()]
    assert any(p.name == "architecture.md" for p in files)  # the list is the repository's
    found = [f"{p.relative_to(ROOT)}: {needle.decode()}" for p in files for needle in OUTSIDE
             if needle in p.read_bytes()]
    assert not found, f"references to files outside the repository (cite docs/architecture.md, or a paper by " \
                      f"title and venue): {found}"
