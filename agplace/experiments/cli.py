"""Command line of ``benchmarks/paper_tables.py`` (see its docstring)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from agplace.common.files import atomic_write_text

from .executor import InProcessExecutor, SubprocessExecutor
from .plan import TABLE_IDS, PlanError
from .report import load_report, render_markdown
from .runner import MINUTES_PER_RUN, TablesJob, TablesRunner
from .runs import Budget

REPO = Path(__file__).resolve().parents[2]


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)\n")


def parser(description: str = "", epilog: str = "") -> argparse.ArgumentParser:
    p = OneLineParser(prog="paper_tables.py", description=description, epilog=epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tables", nargs="+", choices=TABLE_IDS, default=None,
                   help=f"tables to run (default: all: {' '.join(TABLE_IDS)})")
    p.add_argument("--rows", nargs="+", default=None, metavar="ROW",
                   help="rows of those tables: TABLE:NAME (1:image_gem) or NAME for that row in every selected "
                        "table (agplace); default: all (--dry-run lists them)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds of every row (default: 0 1 2)")
    p.add_argument("--epochs", type=int, default=None,
                   help="training epochs of every row (default: the dataset config's trainer.max_epochs)")
    p.add_argument("--max-steps", type=int, default=None, help="also stop each training after this many steps")
    p.add_argument("--data-root", default="data/synthtown-demo-ag",
                   help="the aerial-ground dataset (default: the demo town's, data/synthtown-demo-ag)")
    p.add_argument("--dataset-config", default="configs/synthtown.yaml",
                   help="the dataset config every row starts from (default: configs/synthtown.yaml)")
    p.add_argument("--tta", default="dihedral", choices=("dihedral", "none"),
                   help="eval.py --tta of every evaluation (default: dihedral, the demo's protocol)")
    p.add_argument("--threshold", type=float, default=25.0, help="positive distance in metres (default: 25)")
    p.add_argument("--config-args", default="", metavar="ARGS",
                   help="extra --data.* / --model.* overrides for train.py and eval.py, one quoted string "
                        "(e.g. \"--data.num_workers 0\")")
    p.add_argument("--train-args", default="", metavar="ARGS", help="extra train.py arguments (--trainer.*)")
    p.add_argument("--eval-args", default="", metavar="ARGS", help="extra eval.py arguments")
    p.add_argument("--results-root", type=Path, default=Path("runs/paper_tables"),
                   help="one folder per run: ROOT/<training>/seed<k>/ (default: runs/paper_tables)")
    p.add_argument("--out-json", type=Path, default=Path("benchmarks/results/paper_tables.json"))
    p.add_argument("--out-md", type=Path, default=Path("benchmarks/results/paper_tables.md"))
    p.add_argument("--carry-from", type=Path, default=None, metavar="REPORT_JSON",
                   help="an earlier report (its JSON) whose evaluated runs stand in for the runs not finished under "
                        "--results-root, e.g. seeds run on another machine: they are not retrained. It must have "
                        "the same budget and dataset (name, map types, split counts); a run finished here wins")
    p.add_argument("--report-only", action="store_true",
                   help="render the Markdown from the JSON report and exit (no run is looked at)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the selected rows, trainings and runs with the estimated time, and what is "
                        "already finished; train nothing")
    p.add_argument("--in-process", action="store_true",
                   help="call train.py / eval.py in this process instead of one child process per step")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def job_of(args: argparse.Namespace, repo: Path = REPO) -> TablesJob:
    budget = Budget(data_root=str(Path(args.data_root).resolve()), dataset_config=args.dataset_config,
                    epochs=args.epochs, max_steps=args.max_steps, tta=args.tta, threshold=args.threshold,
                    config_args=tuple(shlex.split(args.config_args)), train_args=tuple(shlex.split(args.train_args)),
                    eval_args=tuple(shlex.split(args.eval_args)))
    return TablesJob(repo=repo, budget=budget, seeds=tuple(args.seeds),
                     tables=tuple(args.tables) if args.tables else None, rows=tuple(args.rows) if args.rows else None,
                     results_root=args.results_root.resolve(), out_json=args.out_json, out_md=args.out_md,
                     carry_from=args.carry_from)


def main(argv: list[str] | None = None, description: str = "", epilog: str = "", executor=None,
         repo: Path = REPO) -> int:
    """Run the command; 0 when every selected step finished, 1 when some failed (listed in the report),
    2 (one ``error:`` line) for a bad selection, a missing config file or dataset."""
    args = parser(description, epilog).parse_args(argv)
    if args.report_only:
        try:
            rep = load_report(args.out_json)
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        atomic_write_text(args.out_md, render_markdown(rep))
        print(f"wrote {args.out_md} from {args.out_json}")
        return 0
    job = job_of(args, repo)
    if executor is None:
        executor = InProcessExecutor(job.repo) if args.in_process else SubprocessExecutor(job.repo)
    runner = TablesRunner(job, executor, progress=not args.quiet)
    try:
        if args.dry_run:
            summary = runner.plan_summary()
            _statuses, runs = runner.statuses()
            wanted = set(summary["trainings"])
            summary["state"] = {f"{r['training']} seed {r['seed']}": r["state"] for r in runs
                                if r["training"] in wanted}
            print(json.dumps(summary, indent=2))
            print(f"{summary['runs']} runs x ~{MINUTES_PER_RUN} min = ~{summary['estimated_hours']} h on the "
                  "2-core reference machine (finished runs are reused)")
            return 0
        if not (Path(job.budget.data_root) / "meta.json").is_file():
            raise PlanError(f"--data-root {job.budget.data_root}: no meta.json (build the dataset first: make demo)")
        rep = runner.run()
    except PlanError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {job.out_json} and {job.out_md}")
    for c in rep["claims"]:
        print(f"  {c['verdict']:>24}: {c['claim']}")
    if runner.failures:
        print(f"{len(runner.failures)} step(s) failed (listed in the report)", file=sys.stderr)
        return 1
    return 0
