"""``python eval.py ...`` in a clone is the installed ``agplace-eval ...``: :mod:`agplace.commands.evaluate`."""

import sys

from agplace.commands.evaluate import *  # noqa: F403 - the command's names, for ``import eval``
from agplace.commands.evaluate import main

if __name__ == "__main__":
    sys.exit(0 if main() else 1)
