"""The multi-town benchmark (``benchmarks/towns.py``): one synthetic town per seed, its aerial-ground
dataset, one training per training seed and the eval variants of :data:`VARIANTS`, then the cross-town rows
(a model of town A evaluated on town B's dataset). A town is the replicate the report averages over: a
number that holds on one town only is a property of that town.

Every step leaves a marker once it finished, so a rerun does only what is missing; the report
(:mod:`.towns_report`) is rewritten after each step. Under ROOT:

- ``towns/<preset>-<seed>/``: the town (``python -m datasets_tools synthtown``);
  ``towns/<preset>-<seed>.json``
  its marker, ``.log`` the tool's output;
- ``towns/<preset>-<seed>-ag/``: the dataset (``build`` from the town's local pyramid, then ``verify``);
  ``towns/<preset>-<seed>-ag.json`` its marker, written once verify passed;
- ``runs/<preset>-<seed>/seed<k>/``: the training, a :class:`agplace.experiments.runs.Run` (spec.json, train/,
  trained.json; resumed from last.ckpt), with ``eval-<variant>/`` + ``eval-<variant>.json`` per variant and
  ``cross-<town B>-<variant>/`` + ``.json`` for the cross-town rows (the first training seed's model).

An eval marker holds the recall cells, the geometric floor and chance read from its metrics.json and a hash
of the run, the checkpoint and the eval.py arguments: it is redone when that hash changes.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from agplace.common.conditions import DROPS
from agplace.common.files import atomic_write_text

from .cli import OneLineParser
from .executor import Executor, InProcessExecutor, StepFailed, SubprocessExecutor, step_failure
from .plan import Method, PlanError, Training
from .runner import cpu_of, git_describe, town_identity
from .runs import Budget, EvalResult, Run, RunStatus, cell_key, read_cells, read_json, spec_hash, write_json
from .towns_report import MAPTYPES, build_report, load_report, render_markdown, write_report

REPO = Path(__file__).resolve().parents[2]
THRESHOLD = 25.0
ZOOM = 20
MINUTES = {"town": 1.6, "dataset": 0.5, "train": 5.5, "eval": 1.0}
"""Minutes per step of a demo-preset town on the 2-core reference machine (``--dry-run``'s estimate)."""


@dataclass(frozen=True)
class Variant:
    """One evaluation of every trained model: extra eval.py ``args``,
    whether the geometric baseline's rows are
    requested, and the eval.py options it ``needs``: a variant one of them is missing from (``eval.py --help``
    does not list it, e.g. an older checkout) is skipped with a note instead of failing every run.
    ``grid_multiple`` k > 0 makes it a grid-database variant at k x the job's grid stride (``--grid-stride``),
    with the baseline's shift search widened to half that stride (from a grid point half-way to the next)."""

    name: str
    args: tuple[str, ...]
    baseline: bool = False
    needs: tuple[str, ...] = ()
    grid_multiple: int = 0

    def eval_args(self, grid_m: float) -> tuple[str, ...]:
        """``args`` with the grid database's stride and the baseline's search
        filled in for a ``grid_m`` grid."""
        if not self.grid_multiple:
            return self.args
        stride = self.grid_multiple * grid_m
        geo = ("--geo-search", f"{stride / 2:g}") if self.baseline else ()
        return ("--database", "grid", "--grid-stride", f"{stride:g}", *geo, *self.args)


OFFSETS = ("--offset-curve", "0", "2.5", "5", "10")
RERANK = ("--rerank", "geometric")
VARIANTS: tuple[Variant, ...] = (
    Variant("frames", ("--database", "frames", *OFFSETS, *RERANK), baseline=True,
            needs=("--offset-curve", "--baseline")),
    Variant("frames-tta", ("--database", "frames", "--tta", "dihedral"), needs=("--database", "--tta")),
    # the floor is left out on the grid as built (12.5 m: ~10x the frames database's pairs, each with a wider
    # shift search; minutes per town on two cores) and kept on the 2x grid
    Variant("grid", RERANK, needs=("--grid-stride", "--rerank"), grid_multiple=1),
    Variant("grid-tta", ("--tta", "dihedral"), needs=("--grid-stride", "--tta"), grid_multiple=1),
    Variant("grid2x", RERANK, baseline=True, needs=("--grid-stride", "--rerank"), grid_multiple=2),
    Variant("grid2x-tta", ("--tta", "dihedral"), needs=("--grid-stride", "--tta"), grid_multiple=2),
    # the grid's road cells, entries along every road centreline 2.5 m apart (agplace.data.road_grid): each
    # place on a road has one within ~2 m, so the re-ranking and the floor search +-3 m; the top 30 are
    # re-ranked (chosen on tuning town 1: 13.0 at 10, 23.5 at 30, 23.1 at 100; docs/training.md); the floor's
    # and the model's scores fused at weight 1 (tuning town 1, road map: the floor 43.7, fused 50.2)
    Variant("roads", ("--database", "grid", "--grid-on-roads", "--road-spacing", "2.5", *RERANK,
                      "--rerank-k", "30", "--rerank-search", "3", "--geo-search", "3", "--fuse-floor", "1"),
            baseline=True, needs=("--grid-on-roads", "--road-spacing", "--rerank", "--fuse-floor")),
)
VARIANT_NAMES = tuple(v.name for v in VARIANTS)
CROSS_VARIANTS = ("frames", "frames-tta")
"""The variants of the cross-town rows (the grid database of another town says nothing more)."""
def missing_options(variant: Variant, help_text: str) -> list[str]:
    """The options ``variant`` needs that ``help_text`` (``eval.py --help``) does not list."""
    return [o for o in variant.needs if not re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", help_text)]


@dataclass
class TownsJob:
    """What to run and where."""

    seeds: tuple[int, ...]
    repo: Path = REPO
    preset: str = "demo"
    configs: tuple[str, ...] = ("configs/synthtown.yaml",)
    train_seeds: tuple[int, ...] = (0,)
    root: Path = Path("runs/towns")
    tile_size: int = 512
    grid: float = 12.5
    epochs: int | None = None
    town_workers: int | None = None
    town_args: tuple[str, ...] = ()
    """Extra ``datasets_tools synthtown`` arguments (a nuisance such as ``--realism``): part of the town's
    command, so towns made with other ones are made again."""
    build_args: tuple[str, ...] = ()
    """Extra ``datasets_tools build`` arguments (``--position-offsets FILE``): part of the dataset's
    command, so datasets built with other ones are built again. ``{seed}`` in one stands for the town's
    seed (``--position-offsets offsets/demo-{seed}.csv``: each town its own file)."""
    config_args: tuple[str, ...] = ()
    train_args: tuple[str, ...] = ()
    eval_args: tuple[str, ...] = ()
    variants: tuple[str, ...] = VARIANT_NAMES
    cross: tuple[tuple[int, int], ...] = ()
    tuning_seeds: tuple[int, ...] = ()
    out_json: Path = Path("benchmarks/results/towns.json")
    out_md: Path = Path("benchmarks/results/towns.md")

    towns_root: Path | None = None
    """Where the towns and their datasets live (default ROOT/towns):
    benchmarks of other recipes can share them."""

    def __post_init__(self) -> None:
        # Both resolved: the tools run in the repository root, train.py here, and a step's commands (its
        # identity) name these paths, so a towns folder reached through a link is the same folder.
        self.root = Path(self.root).resolve()
        self.towns_root = Path(self.towns_root).resolve() if self.towns_root else self.root / "towns"

    def town_dir(self, seed: int) -> Path:
        return self.towns_root / f"{self.preset}-{seed}"

    def ag_dir(self, seed: int) -> Path:
        return self.towns_root / f"{self.preset}-{seed}-ag"

    def run_dir(self, seed: int, train_seed: int) -> Path:
        return self.root / "runs" / f"{self.preset}-{seed}" / f"seed{train_seed}"

    def selected(self) -> list[Variant]:
        return [v for v in VARIANTS if v.name in self.variants]

    def cross_variants(self) -> list[Variant]:
        return [v for v in self.selected() if v.name in CROSS_VARIANTS]


def check_job(job: TownsJob) -> None:
    """PlanError naming every option or file of ``job`` that cannot run (before anything runs)."""
    bad = []
    for flag, seeds in (("--seeds", job.seeds), ("--train-seeds", job.train_seeds)):
        if not seeds:
            bad.append(f"{flag}: give at least one seed")
        elif len(set(seeds)) < len(seeds):
            bad.append(f"{flag} {' '.join(map(str, seeds))}: a seed is repeated")
    if job.tile_size <= 0 or job.grid <= 0:
        bad.append(f"--tile-size {job.tile_size} / --grid {job.grid:g}: must be positive")
    bad += [f"--config {c}: file not found" for c in job.configs if not (job.repo / c).is_file()]
    for a, b in job.cross:
        if a not in job.seeds or b not in job.seeds or a == b:
            bad.append(f"--cross {a}:{b}: two different towns of --seeds ({' '.join(map(str, job.seeds))})")
    if job.cross and not job.cross_variants():
        bad.append(f"--cross needs one of the variants {', '.join(CROSS_VARIANTS)} in --variants")
    if bad:
        raise PlanError("; ".join(bad))


# ---------------------------------------------------------------------------------------------- steps
class DatasetTools:
    """``python -m datasets_tools COMMAND ...`` in a child process in the repository root, its output appended
    to a log; :class:`StepFailed` with the log's last lines on a non-zero exit (the executors of
    :mod:`.executor` run script files; the town and dataset steps are this package's module)."""

    def __init__(self, repo: Path = REPO, python: str = sys.executable) -> None:
        self.repo, self.python = Path(repo), python
        self.calls: list[list[str]] = []

    def run(self, args: list[str], log: Path) -> None:
        self.calls.append(list(args))
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a", encoding="utf-8") as f:
            f.write(f"$ python -m datasets_tools {' '.join(args)}\n")
            f.flush()
            status = subprocess.run([self.python, "-m", "datasets_tools", *args], cwd=self.repo, stdout=f,
                                    check=False, stderr=subprocess.STDOUT,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1")).returncode
        if status != 0:
            raise step_failure(f"datasets_tools {args[0]}", status, log)


@dataclass
class ToolStep:
    """A town or dataset step: its datasets_tools commands, the file the finished step leaves (``product``),
    its marker (written once every command succeeded) and log. ``extra``: arguments of the first command that
    do not change what it makes (not in the hash)."""

    commands: list[list[str]]
    product: Path
    marker: Path
    log: Path
    extra: list[str] = field(default_factory=list)

    def hash(self) -> str:
        return spec_hash(self.commands)

    def done(self) -> bool:
        marker = read_json(self.marker)
        return bool(marker) and marker.get("hash") == self.hash() and self.product.is_file()

    def run(self, tools: DatasetTools) -> None:
        t0 = time.time()
        for i, cmd in enumerate(self.commands):
            tools.run([*cmd, *(self.extra if i == 0 else [])], self.log)
        write_json(self.marker, {"hash": self.hash(), "commands": self.commands,
                                  "seconds": round(time.time() - t0, 1),
                                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})


def town_step(job: TownsJob, seed: int) -> ToolStep:
    town = job.town_dir(seed)
    cmd = ["synthtown", "--out", str(town), "--preset", job.preset, "--seed", str(seed), *job.town_args]
    workers = [] if job.town_workers is None else ["--workers", str(job.town_workers)]
    return ToolStep([cmd], town / "synthtown.json", town.parent / f"{town.name}.json",
                    town.parent / f"{town.name}.log", workers)


def dataset_step(job: TownsJob, seed: int) -> ToolStep:
    town, ag = job.town_dir(seed), job.ag_dir(seed)
    build = ["build", "--dataset", "synthtown", "--root", str(town), "--out", str(ag), "--source", "local",
             "--tiles", str(town / "tiles"), "--maptypes", "satellite,roadmap", "--zoom", str(ZOOM),
             "--size", str(job.tile_size), "--rate", "0", "--grid", f"{job.grid:g}",
             *(a.replace("{seed}", str(seed)) for a in job.build_args)]
    return ToolStep([build, ["verify", str(ag)]], ag / "meta.json", ag.parent / f"{ag.name}.json",
                    ag.parent / f"{ag.name}.log")


def training_run(job: TownsJob, seed: int, train_seed: int) -> Run:
    """runs.py's run (spec and hash, resume from last.ckpt, checkpoint choice) of town ``seed``'s dataset, in
    this benchmark's folder ROOT/runs/<preset>-<seed>/seed<k>/."""
    budget = Budget(data_root=str(job.ag_dir(seed)), dataset_config=job.configs[0], epochs=job.epochs,
                    threshold=THRESHOLD, config_args=job.config_args, train_args=job.train_args,
                    eval_args=job.eval_args)
    training = Training(Method(f"{job.preset}-{seed}", f"town {seed}", tuple(job.configs[1:])), "both")
    return Run(training, train_seed, budget, job.repo, job.root / "runs",
               folder=job.run_dir(seed, train_seed))


def _recall(block: dict) -> dict[str, float]:
    return {f"R@{k}": float(v) for k, v in block.items()}


def read_eval(metrics_json: Path) -> dict:
    """The cells (:func:`runs.read_cells`), the geometric floor by map type
    and chance at 25 m of a metrics.json;
    PlanError naming the file when they are not there."""
    cells = read_cells(metrics_json, THRESHOLD)
    metrics, t = read_json(metrics_json), f"{THRESHOLD:g}"
    try:
        floor = {r["maptype"]: _recall(r["thresholds"][t]["recall"])
                 for r in metrics.get("baseline_results", [])}
        position = {cell_key(r): r["position_error_m"] for r in metrics["results"]
                    if r.get("position_error_m")}
        return {"cells": cells, "floor": floor, "chance": _recall(metrics["chance"][t]["recall"]),
                "position": position, "offset_curve": metrics.get("offset_curve")}
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise PlanError(f"{metrics_json}: no baseline or chance recall at {t} m "
                        f"({type(e).__name__}: {e})") from None


@dataclass
class EvalStep:
    """One eval.py report of a run: a variant on the run's own town (``eval-<variant>``) or on another town's
    dataset (``cross-<town>-<variant>``, without the baseline: it is that town's own floor)."""

    run: Run
    variant: Variant
    name: str
    data_root: Path
    baseline: bool
    grid_m: float

    @property
    def marker_path(self) -> Path:
        return self.run.dir / f"{self.name}.json"

    def args(self, checkpoint: str) -> list[str]:
        return [*self.run.config_file_args(), "--ckpt", checkpoint, "--data.root", str(self.data_root),
                "--split", "test",
                "--maptype", *MAPTYPES, "--drop", *DROPS, "--thresholds", f"{THRESHOLD:g}",
                "--out", str(self.run.dir / self.name), "--quiet", *self.variant.eval_args(self.grid_m),
                *(["--baseline", "geometric"] if self.baseline else []), *self.run.budget.config_args,
                *self.run.budget.eval_args]

    def hash(self, trained: dict) -> str:
        return spec_hash({"run": trained["hash"], "checkpoint": trained["checkpoint"],
                     "args": self.args(trained["checkpoint"])})

    def done(self) -> dict | None:
        """The marker when it matches the run's current checkpoint and these arguments."""
        trained, marker = self.run.trained(), read_json(self.marker_path)
        return marker if trained and marker and marker.get("hash") == self.hash(trained) else None

    def evaluate(self, executor: Executor) -> None:
        trained = self.run.trained()
        if trained is None:
            raise PlanError(f"{self.run.dir}: not trained")
        self.marker_path.unlink(missing_ok=True)
        t0 = time.time()
        executor.run("eval.py", self.args(trained["checkpoint"]), self.run.dir / f"{self.name}.log")
        report = self.run.dir / self.name / "metrics.json"
        write_json(self.marker_path, {"hash": self.hash(trained), **read_eval(report), "report": str(report),
                                       "checkpoint": trained["checkpoint"],
                                       "seconds": round(time.time() - t0, 1)})


def own_evals(job: TownsJob, seed: int, run: Run) -> list[EvalStep]:
    """The selected variants of ``run`` on its own town ``seed``."""
    return [EvalStep(run, v, f"eval-{v.name}", job.ag_dir(seed), v.baseline, job.grid)
            for v in job.selected()]


def cross_evals(job: TownsJob, a: int, b: int) -> list[EvalStep]:
    """Town ``a``'s model (the first training seed) on town ``b``'s dataset, one per cross-town variant."""
    run = training_run(job, a, job.train_seeds[0])
    return [EvalStep(run, v, f"cross-{b}-{v.name}", job.ag_dir(b), False, job.grid)
            for v in job.cross_variants()]


def _run_entry(run: Run, trained: dict | None, found: dict[str, dict]) -> dict:
    """A run's line of the report: its state, training and evals, the CPU its evals ran on."""
    status = RunStatus(trained, {n: EvalResult(m["cells"], m["seconds"], m["report"])
                                 for n, m in found.items()})
    state = ("evaluated" if found else "trained") if trained else \
        "interrupted (resumable)" if run.last_checkpoint() else "not run"
    t = trained or {}
    return {"train_seed": run.seed, "state": state, "folder": str(run.dir), "train_seconds": t.get("seconds"),
            "checkpoint": t.get("checkpoint"), "checkpoint_kind": t.get("checkpoint_kind"),
            "cpu": cpu_of(status),
            "evals": {n: m["seconds"] for n, m in found.items()}}


@dataclass
class Step:
    """One step of the plan: ``after`` names the steps it needs (not run when one did not finish)."""

    kind: str
    label: str
    done: Callable[[], object]
    work: Callable[[], object]
    after: tuple[str, ...] = ()
    pending: Callable[[], str] = lambda: "to run"


def _log(line: str) -> None:
    print(f"[towns] {line}", file=sys.stderr, flush=True)


class TownsRunner:
    """Runs a :class:`TownsJob`: train.py / eval.py through ``executor``, datasets_tools through ``tools``."""

    def __init__(self, job: TownsJob, executor: Executor, tools: DatasetTools,
                 log: Callable[[str], None] = _log) -> None:
        self.job, self.executor, self.tools, self.log = job, executor, tools, log
        self.failures: list[dict] = []
        self._skipped: dict[str, str] | None = None

    def skipped(self) -> dict[str, str]:
        """Selected variant -> why it is not run (an option it needs missing from ``eval.py --help``)."""
        if self._skipped is None:
            text = self.executor.help_text("eval.py")
            if "usage:" not in text:
                tail = " | ".join(text.strip().splitlines()[-3:])
                raise PlanError("eval.py --help printed no usage, so the variants' options cannot be "
                                f"checked: {tail}")
            self._skipped = {v.name: f"eval.py --help does not list {', '.join(miss)}"
                             for v in self.job.selected()
                             if (miss := missing_options(v, text))}
        return self._skipped

    def plan(self) -> list[Step]:
        """Every step in order: per town its town, dataset, trainings and evals; then the cross-town evals."""
        job, steps, skip = self.job, [], self.skipped()
        for seed in job.seeds:
            town, data, name = town_step(job, seed), dataset_step(job, seed), f"{job.preset}-{seed}"
            steps += [Step("town", f"town {name}", town.done, lambda s=town: s.run(self.tools)),
                      Step("dataset", f"dataset {name}", data.done, lambda s=data: s.run(self.tools),
                           (f"town {name}",))]
            for ts in job.train_seeds:
                run, label = training_run(job, seed, ts), f"train {name} seed {ts}"
                steps.append(Step("train", label, run.trained, lambda r=run: r.train(self.executor, self.log),
                                  (f"dataset {name}",),
                                  lambda r=run: "interrupted, resumes from its last.ckpt"
                                  if r.last_checkpoint() else "to run"))
                for ev in own_evals(job, seed, run):
                    if ev.variant.name not in skip:
                        steps.append(Step("eval", f"eval {name} seed {ts} {ev.variant.name}", ev.done,
                                          lambda e=ev: e.evaluate(self.executor), (label,)))
        for a, b in job.cross:
            ts = job.train_seeds[0]
            for ev in cross_evals(job, a, b):
                if ev.variant.name not in skip:
                    steps.append(Step("eval", (f"cross {job.preset}-{a} seed {ts} "
                                               f"on {job.preset}-{b} {ev.variant.name}"),
                                      ev.done, lambda e=ev: e.evaluate(self.executor),
                                      (f"train {job.preset}-{a} seed {ts}", f"dataset {job.preset}-{b}")))
        return steps

    # ------------------------------------------------------------------ report
    def header(self) -> dict:
        job = self.job
        towns = []
        for seed in job.seeds:
            meta = read_json(job.ag_dir(seed) / "meta.json") or {}
            towns.append({"seed": seed, "town": str(job.town_dir(seed)), "dataset": str(job.ag_dir(seed)),
                          "identity": town_identity(meta), "counts": meta.get("counts", {})})
        return {"generated": time.strftime("%Y-%m-%d %H:%M:%S %z"), "git": git_describe(job.repo),
                "machine": {"platform": platform.platform(),
                            "processor": platform.processor() or platform.machine()},
                "preset": job.preset, "tile_size": job.tile_size, "zoom": ZOOM, "grid_m": job.grid,
                "threshold_m": THRESHOLD, "configs": list(job.configs), "epochs": job.epochs,
                "town_args": list(job.town_args), **({"build_args": list(job.build_args)} if job.build_args else {}),
                "config_args": list(job.config_args), "train_args": list(job.train_args),
                "eval_args": list(job.eval_args), "train_seeds": list(job.train_seeds), "towns": towns,
                "reported_seeds": list(job.seeds),
                "tuning_seeds": {"seeds": list(job.tuning_seeds), "note": "the towns choices were made on"},
                "cross": [list(c) for c in job.cross]}

    def report(self) -> dict:
        """The report from what is on disk (every marker) and this invocation's failures."""
        job, skip = self.job, self.skipped()
        evals, cross, runs = {}, {}, []
        for seed in job.seeds:
            for ts in job.train_seeds:
                run = training_run(job, seed, ts)
                trained = run.trained()
                found = {ev.variant.name: m for ev in own_evals(job, seed, run)
                         if trained and (m := ev.done())}
                evals.update({(name, seed, ts): m for name, m in found.items()})
                runs.append({"town": seed, **_run_entry(run, trained, found)})
        for a, b in job.cross:
            for ev in cross_evals(job, a, b):
                if (m := ev.done()) is not None:
                    cross[(ev.variant.name, a, b, job.train_seeds[0])] = m
        variants = [{"name": v.name, "args": list(v.eval_args(job.grid)), "baseline": v.baseline,
                     "needs": list(v.needs),
                     "skipped": skip.get(v.name)} for v in job.selected()]
        return build_report(self.header(), variants, evals, cross, runs, self.failures)

    def write(self) -> dict:
        rep = self.report()
        write_report(rep, self.job.out_json, self.job.out_md)
        return rep

    # ------------------------------------------------------------------ work
    def run(self) -> dict:
        """Run every unfinished step (a failed one is listed and its dependants left out; the other towns go
        on); returns the final report."""
        check_job(self.job)
        for name, why in self.skipped().items():
            self.log(f"variant {name}: not run ({why})")
        steps = self.plan()
        self.write()
        finished: set[str] = set()
        for st in steps:
            blocked = [a for a in st.after if a not in finished]
            if blocked:
                self.log(f"{st.label}: not run ({', '.join(blocked)} did not finish)")
            elif self._do(st):
                finished.add(st.label)
        return self.write()

    def _do(self, st: Step) -> bool:
        if st.done():
            self.log(f"{st.label}: finished earlier, skipped")
            return True
        self.log(f"{st.label}: started")
        t0 = time.time()
        try:
            st.work()
        except (StepFailed, PlanError) as e:
            self.failures.append({"step": st.label, "kind": st.kind, "error": str(e)})
            self.log(f"{st.label}: FAILED after {time.time() - t0:.1f} s: {e}")
            ok = False
        else:
            self.log(f"{st.label}: finished in {time.time() - t0:.1f} s")
            ok = True
        self.write()
        return ok

    def dry_run(self) -> str:
        """Each step with its state, and the time the unfinished ones take at the demo preset's pace."""
        check_job(self.job)
        lines, minutes, todo, steps = [], 0.0, 0, self.plan()
        for st in steps:
            if st.done():
                lines.append(f"{st.label}: finished")
            else:
                todo, minutes = todo + 1, minutes + MINUTES[st.kind]
                lines.append(f"{st.label}: {st.pending()} (~{MINUTES[st.kind]:g} min)")
        lines += [f"variant {n}: not run ({why})" for n, why in self.skipped().items()]
        lines.append(f"{todo} of {len(steps)} steps to run: ~{minutes:.0f} min (~{minutes / 60:.1f} h) "
                     "at a demo town's pace on the 2-core reference machine (~1.6 min per town, 0.5 per "
                     "dataset, 5.5 per training, 1 "
                     "per eval); finished steps are reused")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- command line
def _cross_pair(text: str) -> tuple[int, int]:
    try:
        a, b = text.split(":")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError("expected TRAIN_TOWN:EVAL_TOWN (two town seeds, e.g. 11:12), "
                                         f"got {text!r}") \
            from None


def parser(description: str = "", epilog: str = "") -> argparse.ArgumentParser:
    p = OneLineParser(prog="towns.py", description=description, epilog=epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="town seeds (e.g. 11 12 13; required)")
    p.add_argument("--preset", default="demo",
                   help="synthtown preset (default: demo; `python -m datasets_tools synthtown --help` lists them: "
                        "an unknown one stops the first step with that command's error)")
    p.add_argument("--config", action="append", default=None,
                   help="training config, repeatable (default: configs/synthtown.yaml)")
    p.add_argument("--train-seeds", nargs="+", type=int, default=[0], help="training seeds (default: 0)")
    p.add_argument("--root", type=Path, default=Path("runs/towns"),
                   help="towns, datasets, runs (default: runs/towns)")
    p.add_argument("--towns-root", type=Path, default=None,
                   help="where the towns and their datasets are made and reused (default: ROOT/towns); "
                        "share it "
                        "between benchmarks of several recipes")
    p.add_argument("--tile-size", type=int, default=512, help="dataset tile side in pixels (default: 512)")
    p.add_argument("--grid", type=float, default=12.5, help="grid database stride in metres (default: 12.5)")
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default: the config's)")
    p.add_argument("--town-workers", type=int, default=None,
                   help="synthtown --workers (default: synthtown's)")
    p.add_argument("--town-args", default="", metavar="ARGS",
                   help="extra `datasets_tools synthtown` arguments, given with '=' (--town-args=--realism, "
                        "--town-args='--gnss-walk 1.5'): the nuisances of real data; give such towns their own "
                        "--root or --towns-root")
    p.add_argument("--build-args", default="", metavar="ARGS",
                   help="extra `datasets_tools build` arguments, given with '=' (--build-args='--position-offsets "
                        "offsets.csv': positions corrected by verify --alignment's offsets; {seed} stands for each "
                        "town's seed); give such datasets their own --towns-root")
    p.add_argument("--config-args", default="", metavar="ARGS",
                   help="--data.* / --model.* overrides for train.py and eval.py, one quoted string")
    p.add_argument("--train-args", default="", metavar="ARGS", help="extra train.py arguments (--trainer.*)")
    p.add_argument("--eval-args", default="", metavar="ARGS", help="extra eval.py arguments")
    p.add_argument("--variants", nargs="+", choices=VARIANT_NAMES, default=list(VARIANT_NAMES),
                   help=f"eval variants (default: all: {' '.join(VARIANT_NAMES)})")
    p.add_argument("--cross", type=_cross_pair, action="append", default=[], metavar="A:B",
                   help="also evaluate town A's model (first training seed) on town B (frames variants); "
                        "repeatable")
    p.add_argument("--tuning-seeds", nargs="*", type=int, default=[],
                   help="the towns choices were made on (recorded in the report)")
    p.add_argument("--out-json", type=Path, default=Path("benchmarks/results/towns.json"))
    p.add_argument("--out-md", type=Path, default=Path("benchmarks/results/towns.md"))
    p.add_argument("--report-only", action="store_true", help="render the Markdown from the JSON and exit")
    p.add_argument("--dry-run", action="store_true",
                   help="print the steps, their state and the estimated time")
    p.add_argument("--in-process", action="store_true",
                   help="train.py / eval.py in this process (not a child)")
    return p


def _config_path(c: str, repo: Path) -> str:
    """A config as the repository names it when it is there, else this directory's file, absolute."""
    return c if (repo / c).is_file() or not Path(c).is_file() else str(Path(c).resolve())


def job_of(args: argparse.Namespace, repo: Path = REPO) -> TownsJob:
    return TownsJob(seeds=tuple(args.seeds), repo=repo, preset=args.preset,
                    configs=tuple(_config_path(c, repo) for c in args.config or ["configs/synthtown.yaml"]),
                    train_seeds=tuple(args.train_seeds), root=args.root, towns_root=args.towns_root,
                    tile_size=args.tile_size,
                    grid=args.grid, epochs=args.epochs, town_workers=args.town_workers,
                    town_args=tuple(shlex.split(args.town_args)), build_args=tuple(shlex.split(args.build_args)),
                    config_args=tuple(shlex.split(args.config_args)),
                    train_args=tuple(shlex.split(args.train_args)),
                    eval_args=tuple(shlex.split(args.eval_args)), variants=tuple(args.variants),
                    cross=tuple(args.cross), tuning_seeds=tuple(args.tuning_seeds), out_json=args.out_json,
                    out_md=args.out_md)


def main(argv: list[str] | None = None, description: str = "", epilog: str = "",
         executor: Executor | None = None,
         tools: DatasetTools | None = None, repo: Path = REPO) -> int:
    """Run the command: 0 when every step finished, 1 when some failed (listed in the report), 2 (one
    ``error:`` line) for bad arguments."""
    args = parser(description, epilog).parse_args(argv)
    if args.report_only:
        try:
            atomic_write_text(args.out_md, render_markdown(load_report(args.out_json)))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out_md} from {args.out_json}")
        return 0
    try:
        if args.seeds is None:
            raise PlanError("--seeds: give the town seeds (e.g. --seeds 11 12 13)")
        job = job_of(args, repo)
        executor = executor or (InProcessExecutor if args.in_process else SubprocessExecutor)(repo)
        runner = TownsRunner(job, executor, tools or DatasetTools(repo))
        if args.dry_run:
            print(runner.dry_run())
            return 0
        runner.run()
    except PlanError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {job.out_json} and {job.out_md}")
    if runner.failures:
        print(f"{len(runner.failures)} step(s) failed (listed in the report)", file=sys.stderr)
        return 1
    return 0
