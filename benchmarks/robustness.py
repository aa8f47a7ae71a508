"""The robustness table: the demo recipe on towns made with each nuisance of real data (GNSS error, aerial
misregistration, camera and tile nuisances, all of them), beside the clean town, with the floor and chance.

    python benchmarks/robustness.py [--seeds 11] [--conditions clean gnss misregistration sensors realism]
        [--root runs/robust] [--clean-json benchmarks/results/towns.json] [--report-only]

Each condition runs the multi-town runner (benchmarks/towns.py, the frames variant) on towns made with its
synthtown options, in ROOT-<condition>, resumably; the table goes to benchmarks/results/robustness.{json,md}.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agplace.experiments.robustness import main

if __name__ == "__main__":
    sys.exit(main())
