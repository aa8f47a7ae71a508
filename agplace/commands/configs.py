"""Configs by path or by name: the package ships its configs (``agplace/configs/``, the repository's
``configs/`` folder), so an installed ``agplace-train fit --config synthtown`` needs no clone. A value of
``--config`` that names an existing file is used as it is; otherwise it is looked up among the shipped
configs, with or without ``.yaml`` and with or without a leading ``configs/`` (``synthtown``,
``ablations/no_mvmm.yaml``, ``configs/synthtown.yaml`` from any folder)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..config_migration import migrated_config_text

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


class ConfigNotFound(ValueError):
    """A ``--config`` value that is neither a file nor a shipped config; the message lists the names."""


def shipped_configs() -> list[str]:
    """The shipped configs' names (paths under :data:`CONFIG_DIR`, without ``.yaml``), sorted."""
    return sorted(str(p.relative_to(CONFIG_DIR).with_suffix("")) for p in CONFIG_DIR.rglob("*.yaml"))


def resolve_config(value: str) -> str:
    """The file a ``--config`` value means (see the module docstring); ConfigNotFound otherwise."""
    if Path(value).is_file():
        return value
    name = value.removeprefix("configs/")
    for candidate in (CONFIG_DIR / name, CONFIG_DIR / f"{name}.yaml"):
        if candidate.is_file() and candidate.resolve().is_relative_to(CONFIG_DIR):
            return str(candidate)
    names = shipped_configs()
    folders = sorted({n.split("/")[0] + "/" for n in names if "/" in n})
    raise ConfigNotFound(f"--config {value}: no such file, and no shipped config of that name (shipped: "
                         f"{', '.join(n for n in names if '/' not in n)}, and those in {', '.join(folders)})")


def _config_value(value: str) -> str:
    """The file :func:`resolve_config` finds, or, for a config of an earlier version (a saved run's), its
    text rewritten to today's keys (:mod:`agplace.config_migration`), each change said on stderr."""
    path = resolve_config(value)
    text, changes = migrated_config_text(path)
    for change in changes:
        print(f"{path} (a config of an earlier version): {change}", file=sys.stderr)
    return path if text is None else text


def expand_config_args(argv: list[str]) -> list[str]:
    """``argv`` with every ``--config VALUE`` / ``--config=VALUE`` resolved by :func:`resolve_config` (and
    migrated, :func:`_config_value`)."""
    out, it = [], iter(argv)
    for a in it:
        if a == "--config":
            out.append(a)
            nxt = next(it, None)
            if nxt is not None:
                out.append(_config_value(nxt))
        elif a.startswith("--config="):
            out.append("--config=" + _config_value(a.split("=", 1)[1]))
        else:
            out.append(a)
    return out
