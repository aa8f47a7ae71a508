"""Train and evaluate AGPlace on several synthetic towns, resumably, and report the mean ± sd over towns.

    python benchmarks/towns.py --seeds 11 12 13 [--preset demo] [--config configs/synthtown.yaml ...]
        [--train-seeds 0 ...] [--root runs/towns] [--tile-size 512] [--grid 12.5] [--epochs N]
        [--variants frames frames-tta grid grid-tta] [--cross 11:12 ...] [--tuning-seeds 1 2]
        [--config-args ARGS] [--train-args ARGS] [--eval-args ARGS] [--town-workers N]
    python benchmarks/towns.py --seeds 11 12 13 --dry-run   # the steps, their state, the estimated time
    python benchmarks/towns.py --report-only                # the Markdown again from the JSON

For each town seed: the town (python -m datasets_tools synthtown --preset P --seed S into
ROOT/towns/<preset>-<seed>), its aerial-ground dataset (datasets_tools build --source local from the town's
own tile pyramid: satellite + road map, zoom 20, --tile-size px, a grid database every --grid m; then
datasets_tools verify; into ROOT/towns/<preset>-<seed>-ag), one training per training seed (train.py fit
with the --config files in ROOT/runs/<preset>-<seed>/seed<k>/) and the eval variants (eval.py on the test
split, satellite / road map / both, camera + LiDAR / camera failing / LiDAR failing, R@1/5/10 at 25 m):
frames (the frames database, with the geometric baseline), frames-tta (--tta dihedral), grid (the grid
database, with the geometric baseline), grid-tta. A variant whose eval.py option `eval.py --help` does not
list is left out with a note. --cross A:B also evaluates town A's model (first training seed) on town B's
dataset with the frames variants, reported beside the same model on its own town. --tuning-seeds records
the towns the choices (configs, options) were made on, so the report says which towns are held out.

Resumable: every finished step leaves a marker (the town's and dataset's ROOT/towns/<name>.json, runs.py's
spec.json + trained.json, eval-<variant>.json with a hash of the run, checkpoint and eval arguments). A rerun
skips what is finished, resumes a cut-off training from its last.ckpt (--ckpt_path) and redoes an eval
whose marker is missing or whose hash changed. After every finished step benchmarks/results/towns.json and
towns.md are rewritten (atomically): per variant, map type and sensors the R@K of every town and training
seed, mean ± sample sd over towns (of each town's mean over its training seeds) and over training seeds,
the geometric floor and chance per town and aggregated, the cross-town rows, the failed steps. A failing
step leaves its town's later steps out; the other towns go on. Progress lines go to stderr.

Exit status 0 when every step finished, 1 when some failed (listed in the report), 2 for bad arguments.
Expected time of a demo town on the 2-core reference machine: ~1.6 min for the town, ~0.5 min for the
dataset, ~5.5 min per training, ~1 min per eval variant (--dry-run adds up what is left).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agplace.experiments.towns import main

if __name__ == "__main__":
    sys.exit(main(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1]))
