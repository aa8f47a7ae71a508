"""One training run of the paper-tables benchmark and its evaluations, resumable.

A run is a training (:class:`agplace.experiments.plan.Training`) with one seed, in its own folder
``<results root>/<training id>/seed<k>/``:

- ``spec.json``: what the run is (config files with their SHA-256, overrides, seed, budget) and its hash;
  written when the training starts. A folder whose spec has another hash is moved aside to
  ``seed<k>.stale-<hash>`` (kept, not deleted) and the run starts over;
- ``train/``: Lightning's folder (``logs/version_N/checkpoints/``), ``train.log``: train.py's output;
- ``trained.json``: written when train.py has finished (the checkpoint chosen, seconds). Without it, a
  ``last.ckpt`` under ``train/`` is resumed (``train.py fit ... --ckpt_path <last.ckpt>``);
- ``eval-<variant>/``: eval.py's report, ``eval-<variant>.log``; ``eval-<variant>.json``: the recall cells
  read from its metrics.json, written when eval.py has finished. An eval without it is rerun; one whose
  hash (the run's, the checkpoint's, the eval options') differs is rerun too.

The checkpoint evaluated is the best on the validation split (``val/R@1``): among the ``best-*.ckpt`` files
of every ``version_N/`` (a resumed training writes a new one), the one whose saved score is highest; a run
without validation falls back to its last checkpoint (recorded as such).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agplace.common.conditions import method_suffix
from agplace.common.files import atomic_write_text

from .executor import Executor
from .plan import EVAL_VARIANTS, PlanError, Training

MONITOR = "val/R@1"


@dataclass(frozen=True)
class Budget:
    """What every row is trained and evaluated with: the dataset, the epochs (None: the dataset config's),
    an optional step limit, the test-time symmetries and threshold, and extra CLI arguments (``config_args``
    to both scripts, ``train_args`` to train.py, ``eval_args`` to eval.py)."""

    data_root: str
    dataset_config: str = "configs/synthtown.yaml"
    epochs: int | None = None
    max_steps: int | None = None
    tta: str = "dihedral"
    threshold: float = 25.0
    config_args: tuple[str, ...] = ()
    train_args: tuple[str, ...] = ()
    eval_args: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def spec_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _file_sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def config_files(training: Training, budget: Budget) -> list[str]:
    """The --config files of a training: the dataset config, then the method's."""
    return [budget.dataset_config, *training.method.configs]


def missing_configs(training: Training, budget: Budget, repo: Path) -> list[str]:
    """The config files (and the map-type set's aerial model file) of a training that do not exist."""
    files = config_files(training, budget)
    over = training.overrides()
    files += [over[i + 1] for i, a in enumerate(over[:-1]) if a == "--model.aerial"]
    return [f for f in files if not (repo / f).is_file()]


@dataclass
class EvalResult:
    """The cells of one eval: ``cells["<maptype>|<drop>"] = {"R@1": %, "R@5": %, "R@10": %}``."""

    cells: dict[str, dict[str, float]]
    seconds: float
    report: str


@dataclass
class RunStatus:
    """Where a run stands: ``trained`` (the marker, or None), the finished evals by variant, errors."""

    trained: dict | None = None
    evals: dict[str, EvalResult] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)


class Run:
    """One (training, seed) in its folder (module docstring)."""

    def __init__(self, training: Training, seed: int, budget: Budget, repo: Path, root: Path,
                 folder: Path | None = None) -> None:
        self.training, self.seed, self.budget, self.repo = training, seed, budget, Path(repo)
        self.dir = Path(folder) if folder is not None else Path(root) / training.id / f"seed{seed}"
        self.train_dir = self.dir / "train"
        self.data_root = str(Path(budget.data_root).resolve())

    # ------------------------------------------------------------------ identity
    def spec(self) -> dict:
        """What this run is; PlanError naming the file when a config file is missing."""
        missing = missing_configs(self.training, self.budget, self.repo)
        if missing:
            raise PlanError(f"{self.training.id}: config file {', '.join(missing)} does not exist")
        b = self.budget
        return {"training": self.training.id, "seed": self.seed, "maptypes": self.training.maptypes,
                "configs": [[c, _file_sha(self.repo / c)] for c in config_files(self.training, b)],
                "overrides": self.training.overrides(), "data_root": self.data_root,
                "epochs": b.epochs, "max_steps": b.max_steps, "config_args": list(b.config_args),
                "train_args": list(b.train_args)}

    def hash(self) -> str:
        return spec_hash(self.spec())

    def _stale_aside(self, why: str, log) -> None:
        old = read_json(self.dir / "spec.json") or {}
        dest = self.dir.with_name(f"{self.dir.name}.stale-{old.get('hash', 'unknown')}")
        n = 1
        while dest.exists():
            dest, n = self.dir.with_name(f"{self.dir.name}.stale-{old.get('hash', 'unknown')}-{n}"), n + 1
        shutil.move(str(self.dir), str(dest))
        log(f"{self.training.id} seed {self.seed}: {why}; the old run is kept in {dest}")

    # ------------------------------------------------------------------ training
    def trained(self) -> dict | None:
        """The trained.json marker when it matches this run's spec and its checkpoint exists."""
        marker = read_json(self.dir / "trained.json")
        if marker and marker.get("hash") == self.hash() and Path(marker.get("checkpoint", "")).is_file():
            return marker
        return None

    def last_checkpoint(self) -> Path | None:
        """The newest last*.ckpt under train/ (resolved: last.ckpt links to latest.ckpt)."""
        found = [p for p in self.train_dir.rglob("last*.ckpt") if p.exists()] if self.train_dir.is_dir() else []
        return max(found, key=lambda p: p.stat().st_mtime_ns).resolve() if found else None

    def config_file_args(self) -> list[str]:
        """--config files and the training's overrides, with the repository's files as absolute paths."""
        over = self.training.overrides()
        over = [str(self.repo / a) if i and over[i - 1] == "--model.aerial" else a for i, a in enumerate(over)]
        return [*[a for c in config_files(self.training, self.budget) for a in ("--config", str(self.repo / c))],
                *over]

    def train_args(self, resume: Path | None) -> list[str]:
        b, d = self.budget, str(self.train_dir)
        args = ["fit", *self.config_file_args(), "--data.root", self.data_root, "--seed_everything", str(self.seed),
                "--trainer.default_root_dir", d, "--trainer.logger.init_args.save_dir", d,
                "--trainer.enable_progress_bar", "false"]
        if b.epochs is not None:
            args += ["--trainer.max_epochs", str(b.epochs)]
        if b.max_steps is not None:
            args += ["--trainer.max_steps", str(b.max_steps)]
        args += [*b.config_args, *b.train_args]
        return args + (["--ckpt_path", str(resume)] if resume else [])

    def train(self, executor: Executor, log) -> dict:
        """Train (or resume, or reuse) this run; returns the trained.json marker. Raises StepFailed."""
        done = self.trained()
        if done:
            return done
        h = self.hash()
        spec = read_json(self.dir / "spec.json")
        if self.dir.exists() and (spec is None or spec.get("hash") != h) and any(self.dir.iterdir()):
            self._stale_aside("its spec changed (config files, overrides or budget)" if spec else
                              "its folder has no spec.json", log)
        self.dir.mkdir(parents=True, exist_ok=True)
        write_json(self.dir / "spec.json", {"hash": h, **self.spec()})
        resume = self.last_checkpoint()
        log(f"{self.training.id} seed {self.seed}: " + (f"resuming training from {resume}" if resume else
                                                          "training"))
        t0 = time.time()
        executor.run("train.py", self.train_args(resume), self.dir / "train.log")
        ckpt, kind, score = self.choose_checkpoint()
        marker = {"hash": h, "checkpoint": str(ckpt), "checkpoint_kind": kind, "val_score": score,
                  "seconds": round(time.time() - t0, 1), "resumed_from": str(resume) if resume else None,
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        write_json(self.dir / "trained.json", marker)
        return marker

    def choose_checkpoint(self) -> tuple[Path, str, float | None]:
        """(checkpoint, how it was chosen, its validation score): the best-*.ckpt with the highest saved
        val/R@1 over every version folder, else the last checkpoint."""
        from agplace.checkpoint_io import (
            load_checkpoint,  # torch: only a run that chooses a checkpoint needs it
        )

        best: tuple[float, int, Path] | None = None
        for p in self.train_dir.rglob("best-*.ckpt"):
            ck = load_checkpoint(p)
            for state in (ck.get("callbacks") or {}).values():
                scored = isinstance(state, dict) and state.get("current_score") is not None
                if scored and state.get("monitor") == MONITOR:
                    cand = (float(state["current_score"]), int(ck.get("global_step", 0)), p)
                    best = cand if best is None or cand[:2] > best[:2] else best
        if best:
            return best[2].resolve(), f"best {MONITOR}", best[0]
        last = self.last_checkpoint()
        if last is None:
            raise PlanError(f"{self.train_dir}: train.py finished but wrote no checkpoint")
        return last, "last (no validation-selected checkpoint)", None

    # ------------------------------------------------------------------ evaluation
    def eval_hash(self, variant: str, trained: dict) -> str:
        b = self.budget
        return spec_hash({"run": trained["hash"], "checkpoint": trained["checkpoint"], "variant": variant,
                     "variant_args": list(EVAL_VARIANTS[variant]), "tta": b.tta, "threshold": b.threshold,
                     "config_args": list(b.config_args), "eval_args": list(b.eval_args)})

    def eval_marker(self, variant: str) -> dict | None:
        """The eval-<variant>.json marker when it matches the current checkpoint and eval options."""
        trained = self.trained()
        marker = read_json(self.dir / f"eval-{variant}.json")
        if not trained or not marker or marker.get("hash") != self.eval_hash(variant, trained):
            return None
        return marker

    def evaluated(self, variant: str, maptypes: set[str], drops: set[str]) -> EvalResult | None:
        """The finished eval of ``variant`` when it matches (:meth:`eval_marker`) and covers the map types and
        drops asked for."""
        marker = self.eval_marker(variant)
        if not marker or not (maptypes <= set(marker.get("maptypes", [])) and drops <= set(marker.get("drops", []))):
            return None
        return EvalResult(marker["cells"], marker["seconds"], marker["report"])

    def eval_args(self, variant: str, ckpt: str, maptypes: list[str], drops: list[str]) -> list[str]:
        b = self.budget
        return [*self.config_file_args(), "--ckpt", ckpt, "--data.root", self.data_root, "--split", "test",
                "--maptype", *maptypes,
                "--drop", *drops, "--thresholds", f"{b.threshold:g}", "--tta", b.tta,
                "--out", str(self.dir / f"eval-{variant}"), "--quiet", *EVAL_VARIANTS[variant],
                *b.config_args, *b.eval_args]

    def evaluate(self, variant: str, maptypes: set[str], drops: set[str], executor: Executor, log) -> EvalResult:
        """Evaluate (or reuse) ``variant`` on the trained checkpoint for these map types and drops (and those
        a previous eval of the same checkpoint covered). Raises StepFailed."""
        done = self.evaluated(variant, maptypes, drops)
        if done:
            return done
        trained = self.trained()
        if trained is None:
            raise PlanError(f"{self.dir}: not trained")
        h = self.eval_hash(variant, trained)
        old = read_json(self.dir / f"eval-{variant}.json")
        if old and old.get("hash") == h:  # the same checkpoint and options: keep what it covered
            maptypes, drops = maptypes | set(old.get("maptypes", [])), drops | set(old.get("drops", []))
        maps, drop_list = sorted(maptypes), sorted(drops, key=["none", "image", "lidar"].index)
        log(f"{self.training.id} seed {self.seed}: evaluating ({variant}; {', '.join(maps)}; drop "
            f"{', '.join(drop_list)})")
        t0 = time.time()
        (self.dir / f"eval-{variant}.json").unlink(missing_ok=True)
        executor.run("eval.py", self.eval_args(variant, trained["checkpoint"], maps, drop_list),
                     self.dir / f"eval-{variant}.log")
        report = self.dir / f"eval-{variant}" / "metrics.json"
        cells = read_cells(report, self.budget.threshold)
        result = EvalResult(cells, round(time.time() - t0, 1), str(report))
        write_json(self.dir / f"eval-{variant}.json", {"hash": h, "maptypes": maps, "drops": drop_list,
                                                        "cells": cells, "seconds": result.seconds,
                                                        "report": result.report, "checkpoint": trained["checkpoint"]})
        return result

    def status(self, variants: set[str]) -> RunStatus:
        """What is finished for this run (no work done); a missing config file is an error entry."""
        st = RunStatus()
        missing = missing_configs(self.training, self.budget, self.repo)
        if missing:
            st.errors["config"] = f"config file {', '.join(missing)} does not exist"
            return st
        st.trained = self.trained()
        for variant in variants:
            marker = self.eval_marker(variant) if st.trained else None
            if marker:
                st.evals[variant] = EvalResult(marker["cells"], marker["seconds"], marker["report"])
        return st


def cell_key(row: dict) -> str:
    """``<maptype>|<drop>`` of a metrics.json row, ``+rr`` appended for a re-ranked row (eval.py --rerank),
    ``+geo`` for one fused with the geometric floor (eval.py --fuse-floor)."""
    return f"{row['maptype']}|{row['drop']}" + method_suffix(row)


def read_cells(metrics_json: Path, threshold: float) -> dict[str, dict[str, float]]:
    """``{"<maptype>|<drop>": {"R@1": %, ...}}`` at ``threshold`` from an eval.py metrics.json."""
    metrics = read_json(metrics_json)
    if metrics is None:
        raise PlanError(f"{metrics_json}: eval.py finished but this report is missing or not JSON")
    cells = {}
    for row in metrics.get("results", []):
        block = (row.get("thresholds") or {}).get(f"{threshold:g}")
        if block is None:
            raise PlanError(f"{metrics_json}: no results at {threshold:g} m")
        cells[cell_key(row)] = {f"R@{k}": v for k, v in block["recall"].items()}
    if not cells:
        raise PlanError(f"{metrics_json}: no result rows")
    return cells
