"""The wheel, installed outside the repository, runs the whole pipeline through its console scripts.

The wheel is built from the working tree (``pip wheel --no-build-isolation``: the build backend comes from
the project's environment), installed without its dependencies into a fresh virtual environment that sees
the project environment's packages (torch, open3d ... through a path file, which does not pull in the
editable install of the repository), and run from a folder outside the repository: ``agplace-data
synthtown``, ``agplace-data build``, ``agplace-train fit --config synthtown`` (a shipped config, by name)
for a few steps, ``agplace-eval --ckpt_path`` with the run's saved config. Nothing may rely on the
repository's working directory or files.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL_TRAINING = ["--data.image_short_side", "32", "--data.tile_resize", "32", "--data.batch_size", "4",
                  "--data.num_workers", "0", "--model.miner.init_args.n_candidates", "20",
                  "--model.miner.init_args.n_negatives", "2", "--trainer.accelerator", "cpu",
                  "--trainer.max_steps", "3", "--trainer.limit_val_batches", "1", "--trainer.enable_progress_bar",
                  "false", "--trainer.logger.init_args.save_dir", "runs"]


def _run(cmd: list, cwd: Path, env: dict, timeout: int = 600) -> str:
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                          check=False)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout + proc.stderr


TOP_LEVEL_OUTPUTS = {".git", ".venv", "data", "runs", "reports", "build", "dist", "lightning_logs"}
"""What a clone holds beside its sources at the top (agplace/data/ is a package: only the top is skipped)."""


def _not_sources(folder: str, names: list[str]) -> set[str]:
    top = Path(folder).resolve() == ROOT
    return {n for n in names if (top and n in TOP_LEVEL_OUTPUTS) or n == "__pycache__" or n.endswith(".egg-info")
            or (n.startswith(".") and n.endswith("_cache"))}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict, Path]:
    """(the fresh environment's bin folder, the environment to run its commands in, the wheel)."""
    tmp = tmp_path_factory.mktemp("install")
    # built from a copy of the sources: setuptools writes its build/ folder beside them, not into the clone
    src = tmp / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=_not_sources)
    wheels = tmp / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(src)], check=True, capture_output=True, cwd=tmp)
    wheel = next(wheels.glob("agplace-*.whl"))
    env_dir = tmp / "env"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # the project environment's packages, read as a plain path: its .pth files (the editable agplace) are not run
    (site / "project_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True, cwd=tmp)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env_dir / "bin", env, wheel


def test_the_wheel_holds_the_commands_configs_and_type_marker(installed):
    _, _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"agplace/data/manifest.py", "agplace/commands/train.py", "agplace/commands/evaluate.py", "agplace/configs/synthtown.yaml",
            "agplace/configs/model/ground_agplace.yaml", "agplace/configs/trainer/checkpoint.yaml",
            "agplace/py.typed", "datasets_tools/py.typed"} <= names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    for script in ("agplace-train = agplace.commands.launch:train", "agplace-eval = agplace.commands.launch:evaluate",
                   "agplace-data = datasets_tools.cli:cli"):
        assert script in text


def test_the_installed_commands_run_the_pipeline_outside_the_repository(installed, tmp_path):
    bin_dir, env, _ = installed
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _run([bin_dir / "python", "-c", "import agplace, datasets_tools; print(agplace.__file__); "
                  "print(datasets_tools.__file__)"], work, env)
    assert str(ROOT) not in where and str(bin_dir.parent) in where  # the installed package, not the clone
    for cmd in ("agplace-train", "agplace-eval", "agplace-data"):
        assert _run([bin_dir / cmd, "--version"], work, env).strip().endswith("0.1.0")
    _run([bin_dir / "agplace-data", "synthtown", "--preset", "tiny", "--out", "town", "--quiet"], work, env)
    _run([bin_dir / "agplace-data", "build", "--dataset", "synthtown", "--root", "town", "--out", "ag", "--source",
          "local", "--tiles", "town/tiles", "--zoom", "20", "--size", "320", "--quiet"], work, env)
    _run([bin_dir / "agplace-train", "fit", "--config", "synthtown", "--data.root", "ag", *SMALL_TRAINING], work, env)
    ckpt = next((work / "runs").rglob("latest.ckpt"))
    out = _run([bin_dir / "agplace-eval", "--ckpt_path", ckpt, "--out", "report", "--quiet"], work, env)
    assert "R@1" in out and (work / "report" / "metrics.json").is_file()
    assert not (ROOT / "report").exists()
