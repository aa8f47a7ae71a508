"""Writing an evaluation's results: the paper-style recall table (text), ``metrics.json`` and the per-query
CSV. Every file is written atomically, so an interrupted evaluation never leaves a half file."""

from __future__ import annotations

import csv
import io
import json
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agplace.common.conditions import method_suffix
from agplace.common.files import atomic_write_text
from agplace.contract import reads_sensors

SENSORS = {"none": "camera+LiDAR", "image": "camera failing", "lidar": "LiDAR failing"}  # --drop -> label


def sensors_note(inputs: Sequence[str], drops: Sequence[str]) -> str | None:
    """One line saying what the sensor rows mean for a ground model that reads one sensor only (``inputs``:
    :func:`agplace.contract.ground_inputs`), for the ``drops`` of the table; None for a model that reads
    both. A model that does not read a sensor is not changed by that sensor failing: those rows equal its
    full rows by construction, not by robustness."""
    sensors = reads_sensors(inputs)
    if sensors["camera"] and sensors["lidar"]:
        return None
    camera = sensors["camera"]
    read, unread, own, other = (("camera", "LiDAR", "image", "lidar") if camera else
                                ("LiDAR", "camera", "lidar", "image"))
    parts = [f"note: the ground model reads the {read} only: '{SENSORS['none']}' rows describe the {read} alone"]
    if other in drops:
        parts.append(f"its '{SENSORS[other]}' rows equal them (it never reads the {unread})")
    if own in drops:
        parts.append(f"'{SENSORS[own]}' gives it {'all-zero images' if camera else 'empty clouds'}")
    return "; ".join(parts)


def git_state(repo: Path) -> dict:
    """{"commit": sha or None, "dirty": bool or None} of the repository holding this code."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10,
                             check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                                    capture_output=True, text=True, timeout=10, check=False).stdout.strip())
        return {"commit": sha, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def environment() -> dict:
    """The machine and library builds an evaluation ran on. Seeded training is repeatable on the same CPU
    and builds, but float results of the convolution kernels differ between CPU types (e.g. AVX-512 and
    AVX2 code paths) and library versions, and training amplifies those last bits: a table is only
    expected to repeat where these fields agree. ``cpu_capability`` is the vector instruction set torch's
    kernels dispatch to on this CPU ("AVX512", "AVX2", "DEFAULT", ...), which the model name alone does not
    tell (two "AMD EPYC" machines differed in it)."""
    import importlib.metadata as md
    import os
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    versions = {}
    for name in ("torch", "torchvision", "torch-scatter", "numpy", "pillow", "opencv-python-headless", "open3d"):
        try:
            versions[name] = md.version(name)
        except md.PackageNotFoundError:
            versions[name] = None
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "packages": versions}


def _fmt(v: float) -> str:
    return "  -  " if v is None or not np.isfinite(v) else f"{v:5.1f}"


def recall_table_text(rows: Sequence[dict], ks: Sequence[int], threshold: float, title: str) -> str:
    """A paper-style table: one line per (map type, drop), R@K and R@1% in percent at ``threshold``.

    rows: {"maptype", "drop", "thresholds": {str(threshold): {"recall": {k: %}, "R@1%": %, "queries": n}}}.
    """
    key = f"{threshold:g}"
    head = f"{'map type':<10} {'sensors':<14}" + "".join(f" {'R@' + str(k):>5}" for k in ks) + f" {'R@1%':>5} {'n':>5}"
    lines = [f"{title} (positives within {threshold:g} m)", head, "-" * len(head)]
    for r in rows:
        t = r["thresholds"][key]
        sensors = SENSORS.get(r["drop"], r["drop"]) + method_suffix(r)
        lines.append(f"{r['maptype']:<10} {sensors:<14}"
                     + "".join(f" {_fmt(t['recall'][int(k)])}" for k in ks) + f" {_fmt(t['R@1%'])} {t['queries']:>5}")
    return "\n".join(lines)


def _finite(o):
    """NaN / inf -> None (JSON has no NaN), recursively; dict keys become strings."""
    if isinstance(o, dict):
        return {str(k): _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if np.isfinite(o) else None
    return o


def write_json(path: Path, obj: dict) -> None:
    """Strict JSON (undefined recalls are null), written atomically."""
    atomic_write_text(path, json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False) + "\n")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def write_per_query_csv(path: Path, columns: Sequence[str], rows: Sequence[Sequence]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())
