"""The paper-tables run loop: check the selected rows, then for each seed train and evaluate every training
they need (reusing what is finished, resuming what was cut off) and rewrite the JSON and Markdown report
after each finished run."""

from __future__ import annotations

import contextlib
import json
import platform
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml
from tqdm import tqdm

from .carry import Carried, CarriedRun, CarryError, load_carried
from .executor import Executor, StepFailed
from .plan import EVAL_VARIANTS, TABLES, PlanError, Row, Training, evals_of, select_rows, trainings_of
from .report import build_report, write_report
from .runs import Budget, Run, RunStatus, missing_configs

MINUTES_PER_RUN = 5.7
"""Training + evaluation of one demo run on the 2-core reference machine (make demo: 301 s + ~40 s)."""
WHITEN_OPTION = "--whiten"


@dataclass
class TablesJob:
    """What to run and where the results go."""

    repo: Path
    budget: Budget
    seeds: tuple[int, ...] = (0, 1, 2)
    tables: tuple[str, ...] | None = None
    rows: tuple[str, ...] | None = None
    results_root: Path = Path("runs/paper_tables")
    out_json: Path = Path("benchmarks/results/paper_tables.json")
    out_md: Path = Path("benchmarks/results/paper_tables.md")
    carry_from: Path | None = None
    """An earlier report whose evaluated runs stand in for runs not finished here (:mod:`.carry`)."""

    def selected(self) -> list[Row]:
        return select_rows(list(self.tables) if self.tables else None, list(self.rows) if self.rows else None)


def check_configs(rows: list[Row], budget: Budget, repo: Path) -> None:
    """PlanError naming every missing config file and the rows that need it (before anything trains)."""
    need: dict[str, list[str]] = {}
    for r in rows:
        for t in r.trainings():
            for f in missing_configs(t, budget, repo):
                need.setdefault(f, [])
                if r.key not in need[f]:
                    need[f].append(r.key)
    if need:
        raise PlanError("; ".join(f"config file {repo / f} does not exist (rows {', '.join(keys)})"
                                  for f, keys in need.items()) + ": nothing was trained (leave those rows out "
                                                                 "with --rows / --tables)")


def git_describe(repo: Path) -> str:
    try:
        out = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what the platform module knows: benchmarks record it."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def town_identity(meta: dict) -> dict | None:
    """What makes the synthtown a dataset was built from (its ``source_root``'s ``synthtown.json``): seed,
    anchor, the nuisances it has and the preset's parameters, sensors included, without the preset's name (the
    demo preset's sensors changed under its name); None for a dataset of another source or an unreadable town."""
    try:
        town = json.loads((Path(meta["source_root"]) / "synthtown.json").read_text())
        params, preset = town["params"], dict(town["preset"])
    except (KeyError, TypeError, OSError, ValueError):
        return None
    preset.pop("name", None)
    identity = {"seed": params.get("seed"), "lat": params.get("lat"), "lon": params.get("lon"),
                "gnss_noise_m": params.get("gnss_noise_m"), **preset}
    if params.get("nuisances"):  # a town with the nuisances of real data (datasets_tools.synthtown.nuisances)
        identity["nuisances"] = params["nuisances"]
    return identity


def header(job: TablesJob) -> dict:
    """Budget, dataset (from its meta.json), the dataset config's epochs, the machine, the git state."""
    b = job.budget
    meta = {}
    meta_path = Path(b.data_root) / "meta.json"
    with contextlib.suppress(OSError, ValueError):
        meta = json.loads(meta_path.read_text())
    try:
        cfg = yaml.safe_load((job.repo / b.dataset_config).read_text()) or {}
        config_epochs = (cfg.get("trainer") or {}).get("max_epochs")
    except (OSError, yaml.YAMLError):
        config_epochs = None
    return {"generated": time.strftime("%Y-%m-%d %H:%M:%S %z"), "git": git_describe(job.repo),
            "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine()},
            "budget": b.as_dict(), "config_epochs": config_epochs,
            "dataset": {"root": str(Path(b.data_root).resolve()), "name": meta.get("dataset"),
                        "maptypes": meta.get("maptypes", []), "counts": meta.get("counts", {}),
                        "town": town_identity(meta)},
            "estimate": {"minutes_per_run": MINUTES_PER_RUN}}


def dataset_block(job: TablesJob) -> dict:
    return header(job)["dataset"]


def cpu_of(status: RunStatus) -> str | None:
    """The CPU an eval of the run ran on (its metrics.json's ``environment``), with the instruction set
    torch dispatched to where the report records it ("AMD EPYC (AVX2)"): seeded training repeats only on
    the same CPU type and releases, and one model name covers machines with and without AVX-512."""
    for ev in status.evals.values():
        try:
            env = json.loads(Path(ev.report).read_text())["environment"]
            cap = env.get("cpu_capability")
            return f"{env['cpu']} ({cap})" if cap else env["cpu"]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
    return None


def _all_rows() -> list[Row]:
    return [r for t in TABLES for r in t.rows]


class TablesRunner:
    """Runs a :class:`TablesJob` with an executor (train.py / eval.py in child processes or in-process)."""

    def __init__(self, job: TablesJob, executor: Executor, log: Callable[[str], None] = print,
                 progress: bool = True) -> None:
        self.job, self.executor, self.log, self.progress = job, executor, log, progress
        self.failures: list[dict] = []
        self._whiten: bool | None = None
        self._carried: Carried | None = None

    # ------------------------------------------------------------------ carried runs
    def carried(self) -> Carried | None:
        """The job's carried report (loaded once); PlanError naming it when it cannot be carried."""
        if self.job.carry_from is None:
            return None
        if self._carried is None:
            try:
                self._carried = load_carried(self.job.carry_from, self.job.budget, dataset_block(self.job))
            except CarryError as e:
                raise PlanError(f"--carry-from {e}") from None
        return self._carried

    def carried_run(self, run: Run) -> CarriedRun | None:
        """The carried stand-in for ``run`` (None when there is none, or its recorded hash is another)."""
        carried = self.carried()
        c = carried.runs.get((run.training.id, run.seed)) if carried else None
        if c is not None and c.hash is not None and c.hash != run.hash():
            return None
        return c

    def run_of(self, training: Training, seed: int) -> Run:
        return Run(training, seed, self.job.budget, self.job.repo, self.job.results_root)

    # ------------------------------------------------------------------ report
    def statuses(self) -> tuple[dict[tuple[str, int], RunStatus], list[dict]]:
        """Every run of the whole plan (all tables) as found on disk, and its JSON summary."""
        rows = _all_rows()
        variants = set(EVAL_VARIANTS)
        statuses, runs = {}, []
        for seed in self.job.seeds:
            for t in trainings_of(rows):
                run = self.run_of(t, seed)
                st = run.status(variants)
                carried = None if st.errors or st.trained else self.carried_run(run)
                if carried is not None:
                    st = carried.status
                statuses[(t.id, seed)] = st
                if st.errors:
                    state = "config missing"
                elif carried is not None:
                    state = "carried"
                elif st.trained and st.evals:
                    state = "evaluated"
                elif st.trained:
                    state = "trained"
                elif run.last_checkpoint():
                    state = "interrupted (resumable)"
                else:
                    state = "not run"
                runs.append({"training": t.id, "seed": seed, "state": state,
                             "hash": None if st.errors else run.hash(),
                             "folder": carried.entry.get("folder") if carried else str(run.dir),
                             "train_seconds": (st.trained or {}).get("seconds"),
                             "checkpoint": (st.trained or {}).get("checkpoint"),
                             "checkpoint_kind": (st.trained or {}).get("checkpoint_kind"),
                             "cpu": carried.entry.get("cpu") if carried else cpu_of(st),
                             "evals": {v: {"seconds": e.seconds, "report": e.report} for v, e in st.evals.items()}})
        return statuses, runs

    def report(self) -> dict:
        statuses, runs = self.statuses()
        head = header(self.job)
        carried = self.carried()
        if carried is not None:
            head["carried_from"] = {**carried.source(), "runs": sum(r["state"] == "carried" for r in runs)}
        return build_report(statuses, self.job.seeds, head, runs, self.failures)

    def write(self) -> dict:
        rep = self.report()
        write_report(rep, self.job.out_json, self.job.out_md)
        return rep

    # ------------------------------------------------------------------ work
    def whiten_supported(self) -> bool:
        if self._whiten is None:
            self._whiten = WHITEN_OPTION in self.executor.help_text("eval.py")
        return self._whiten

    def _fail(self, training: Training, seed: int, step: str, error: str) -> None:
        self.failures.append({"training": training.id, "seed": seed, "step": step, "error": error})
        self.log(f"FAILED {training.id} seed {seed} ({step}): {error}")

    def plan_summary(self) -> dict:
        """The selected rows, trainings, evals, run count and the time estimate."""
        rows = self.job.selected()
        trainings, evals = trainings_of(rows), evals_of(rows)
        n = len(trainings) * len(self.job.seeds)
        return {"rows": [r.key for r in rows], "trainings": [t.id for t in trainings],
                "evals": [f"{t}:{v}" for t, v in evals], "runs": n,
                "estimated_hours": round(n * MINUTES_PER_RUN / 60, 1)}

    def run(self) -> dict:
        """Train and evaluate the selected rows; returns the final report (failures listed in it)."""
        rows = self.job.selected()
        check_configs(rows, self.job.budget, self.job.repo)
        self.carried()
        trainings, evals = trainings_of(rows), evals_of(rows)
        steps = len(self.job.seeds) * (len(trainings) + len(evals))
        self.log(f"{len(rows)} rows, {len(trainings)} trainings x {len(self.job.seeds)} seeds, "
                 f"{len(evals)} evals per seed; results under {self.job.results_root}")
        self.write()
        bar = tqdm(total=steps, desc="paper tables", unit="step", disable=not self.progress, dynamic_ncols=True)
        log = self.log
        if self.progress:
            self.log = lambda line: tqdm.write(line)
        try:
            for seed in self.job.seeds:
                for t in trainings:
                    self._one(t, seed, evals, bar)
                    self.write()
        finally:
            bar.close()
            self.log = log
        return self.write()

    def _one(self, training: Training, seed: int, evals, bar) -> None:
        run = self.run_of(training, seed)
        mine = {v: md for (tid, v), md in evals.items() if tid == training.id}
        bar.set_postfix_str(f"{training.id} seed {seed}")
        carried = None if run.trained() else self.carried_run(run)
        if carried is not None and all(carried.covers(v, maps, drops) for v, (maps, drops) in mine.items()):
            self.log(f"{training.id} seed {seed}: carried from {self.job.carry_from}")
            bar.update(1 + len(mine))
            return
        try:
            run.train(self.executor, self.log)
        except (StepFailed, PlanError) as e:
            self._fail(training, seed, "train", str(e))
            bar.update(1 + len(mine))
            return
        bar.update(1)
        for variant, (maps, drops) in mine.items():
            if variant == "whiten" and not self.whiten_supported():
                self._fail(training, seed, "eval whiten", f"eval.py has no {WHITEN_OPTION} option (`eval.py --help` "
                                                          "does not list it): the whitening rows are left out")
            else:
                try:
                    run.evaluate(variant, maps, drops, self.executor, self.log)
                except (StepFailed, PlanError) as e:
                    self._fail(training, seed, f"eval {variant}", str(e))
            bar.update(1)
