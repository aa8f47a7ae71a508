"""Configs written by earlier versions, read by today's: the keys that moved, rewritten where they stand.

A run's saved ``config.yaml`` records every key of the version that trained it. Two changes left keys that
today's parser refuses:

- the optimiser and the schedule became components (``model.optimizer``, ``model.lr_scheduler``:
  :mod:`agplace.optim`), replacing ``model.weight_decay``, ``model.warmup_steps`` and
  ``model.cosine_schedule``;
- the ground model builds its fusion manifold and stage 2 from its backbones' widths
  (:class:`agplace.models.GroundModel`), so a config no longer states ``channels_2d``, ``channels_3d``,
  ``dim`` (stage 1) or ``channels_2d``, ``channels_3d``, ``fusion_dim``, ``out_dim`` (stage 2). Those a saved
  config holds are the derived values (the ground model refused any other), so they are dropped.

:func:`migrate_config` rewrites such a config; evaluation and ``train.py`` (resuming from a saved config)
apply it and say what they changed.
"""

from __future__ import annotations

from pathlib import Path

DERIVED_WIDTHS = {"fusion": ("channels_2d", "channels_3d", "dim"),
                  "stage2": ("channels_2d", "channels_3d", "fusion_dim", "out_dim")}
"""Per part of a :class:`~agplace.models.GroundModel`, the widths it is now given by the ground model."""


def _schedule(model: dict, changes: list[str]) -> None:
    if not any(k in model for k in ("weight_decay", "warmup_steps", "cosine_schedule")):
        return
    decay = float(model.pop("weight_decay", 0.0) or 0.0)
    warmup = int(model.pop("warmup_steps", 0) or 0)
    cosine = bool(model.pop("cosine_schedule", False))
    if decay:
        model["optimizer"] = {"class_path": "agplace.optim.Adam", "init_args": {"weight_decay": decay}}
    if warmup or cosine:
        model["lr_scheduler"] = {"class_path": "agplace.optim.WarmupCosine",
                                 "init_args": {"warmup_steps": warmup, "cosine": cosine}}
    changes.append("model.weight_decay / warmup_steps / cosine_schedule -> model.optimizer / lr_scheduler")


def _widths(model: dict, changes: list[str]) -> None:
    ground = model.get("ground")
    args = ground.get("init_args") if isinstance(ground, dict) else None
    if not isinstance(args, dict):
        return
    for part, keys in DERIVED_WIDTHS.items():
        sub = args.get(part)
        init = sub.get("init_args") if isinstance(sub, dict) else None
        if not isinstance(init, dict):
            continue
        gone = [k for k in keys if k in init]
        for k in gone:
            del init[k]
        if gone:
            changes.append(f"model.ground.init_args.{part}: {', '.join(gone)} dropped (derived from the backbones)")


def migrate_config(data: dict) -> list[str]:
    """Rewrite ``data`` (a parsed train.py config) in place to today's keys; the changes made, one line each
    (none for a config of today's version)."""
    changes: list[str] = []
    for model in [data.get("model")] + [sub.get("model") for sub in data.values() if isinstance(sub, dict)]:
        if isinstance(model, dict):
            _schedule(model, changes)
            _widths(model, changes)
    return changes


def read_migrated(path: str | Path) -> tuple[dict | None, list[str]]:
    """(the YAML mapping in ``path`` rewritten by :func:`migrate_config`, the changes), or (None, []) for a
    file that cannot be read or is not a YAML mapping (the parser then reads it itself and reports it)."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None, []
    if not isinstance(data, dict):
        return None, []
    changes = migrate_config(data)
    if changes:  # the rewritten text is parsed from no folder: its includes must not depend on one
        _absolute_includes(data, Path(path).resolve().parent)
    return data, changes


def _absolute_includes(node, folder: Path) -> None:
    """Every relative ``*.yaml`` / ``*.yml`` value of ``node`` naming a file beside ``folder`` (a config's
    includes, e.g. ``model: model/ground.yaml``) made absolute, in place: the parser resolves an include
    against the including file's folder, and a config given as text has none."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in list(items):
        if isinstance(value, str) and value.endswith((".yaml", ".yml")) and not Path(value).is_absolute():
            if (folder / value).is_file():
                node[key] = str((folder / value).resolve())
        else:
            _absolute_includes(value, folder)


def migrated_config_text(path: str | Path) -> tuple[str | None, list[str]]:
    """(the YAML text of ``path`` rewritten by :func:`migrate_config`, the changes), or (None, []) when the
    file needs no change (or is not a readable YAML mapping)."""
    import yaml

    data, changes = read_migrated(path)
    return (yaml.safe_dump(data, sort_keys=False), changes) if changes else (None, [])
