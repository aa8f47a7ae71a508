"""Reproduce the paper's Tables 1, 2, 4, 5 and 6 (and a whitening variant) with one command.

    python benchmarks/paper_tables.py [--tables 1 2 4 5 6 whitening] [--rows ROW ...] [--seeds 0 1 2]
        [--epochs N] [--data-root data/synthtown-demo-ag] [--results-root runs/paper_tables]
    python benchmarks/paper_tables.py --dry-run      # the rows, runs and estimated time; trains nothing
    python benchmarks/paper_tables.py --report-only  # the Markdown again from the JSON

Every row trains with the same budget (the dataset config's epochs unless --epochs, the same dataset and
seeds) and is evaluated on the test split with eval.py (R@1/5/10 at 25 m, test-time symmetries by
default). A row is a list of config files after the dataset config (configs/baselines/*.yaml,
configs/ablations/*.yaml; AGPlace is configs/synthtown.yaml itself) and CLI overrides, on a training
map-type set: as in the paper, each aerial map type column is its own model (data.maptypes [satellite]
and configs/model/aerial_sat.yaml; likewise road map); Table 6's both-map-types row is the dataset
config's model. Rows that need the same training share it: 23 trainings in all, x 3 seeds = 69 runs.

Table 2 (camera failing, LiDAR failing) and the whitening rows (eval.py --whiten) are evaluations of
trained runs, not new trainings. A row whose config file is missing is an error naming the file before
anything trains; run the others with --rows / --tables. If eval.py has no --whiten, the whitening rows
fail with that message and the rest go on.

Resumable: each run has its folder RESULTS_ROOT/<training>/seed<k>/ (spec.json with a hash of its config
files, overrides and budget; train/ with Lightning's checkpoints; trained.json; eval-<variant>/ and
eval-<variant>.json). A finished run whose hash matches is reused, a training cut off is resumed from its
last.ckpt (train.py fit ... --ckpt_path), an eval without its marker is rerun. After every finished run
benchmarks/results/paper_tables.json is rewritten (atomically) and the Markdown rendered from it, so the
partial table can be read at any time. Seeds finished on another machine (their run folders not
here): --carry-from THEIR_REPORT.json takes their evaluated runs from that report's JSON instead of
retraining them, when it was made with the same budget on the same dataset (name, map types, split
counts; and the same spec hash where the report records one); a run finished here wins. Each cell: mean +- sample sd over seeds; each of the paper's
comparative claims: holds / does not hold / within noise (the per-seed paired difference's mean against
two of its standard deviations), next to the paper's numbers. Exit status 0 when every step finished, 1
when some failed (listed in the report), 2 for a bad selection or a missing file.

Expected time on the 2-core reference machine: ~5.7 min per run (the demo's training + evaluation), 69
runs ~ 6.6 h for the whole set (--dry-run prints the estimate of a selection).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agplace.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2]))
