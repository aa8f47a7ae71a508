"""The package's commands, installed as console scripts (pyproject ``[project.scripts]``): ``agplace-train``
(:mod:`agplace.commands.train`, LightningCLI's fit / validate / test / predict), ``agplace-eval``
(:mod:`agplace.commands.evaluate`) and ``agplace-data`` (:mod:`datasets_tools.cli`). In a clone,
``python train.py`` and ``python eval.py`` at the root are the same commands; configs are found by path or
by name among those the package ships (:mod:`agplace.commands.configs`). The scripts enter through
:mod:`agplace.commands.launch`, which answers ``--version`` without importing torch."""
