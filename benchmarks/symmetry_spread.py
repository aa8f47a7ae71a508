"""R@1 of a trained model under each of the 8 test-time symmetries alone, and of the mean over the first 1, 2,
4, 8 of them: how much of ``--tta dihedral``'s gain is an ensemble (agplace/experiments/symmetry_spread.py).

    python benchmarks/symmetry_spread.py --ckpt runs/.../best.ckpt [--split val] [--out results/x.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agplace.experiments.symmetry_spread import main

if __name__ == "__main__":
    main()
