"""The console scripts' entry points. ``--version`` alone is answered here, before the command's module
imports torch and Lightning (6 s on a 2-core CPU); any other arguments go to the command itself."""

from __future__ import annotations

import sys

from agplace import __version__

VERSION_FLAGS = (["--version"], ["-V"])


def _version_asked(prog: str) -> bool:
    if sys.argv[1:] in VERSION_FLAGS:
        print(f"{prog} {__version__}")
        return True
    return False


def train() -> None:
    """``agplace-train``: :func:`agplace.commands.train.cli`."""
    if not _version_asked("agplace-train"):
        from .train import cli

        cli()


def evaluate() -> None:
    """``agplace-eval``: :func:`agplace.commands.evaluate.cli`."""
    if not _version_asked("agplace-eval"):
        from .evaluate import cli

        cli()
