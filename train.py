"""``python train.py ...`` in a clone is the installed ``agplace-train ...``: :mod:`agplace.commands.train`."""

from agplace.commands.train import *  # noqa: F403 - the command's names, for ``import train``
from agplace.commands.train import main

if __name__ == "__main__":
    main()
