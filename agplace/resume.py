"""Exact resumption: what a checkpoint holds beyond the weights, optimiser and loop counters.

A run resumed from a checkpoint saved at the end of an epoch continues as the uninterrupted run would:
the checkpoint carries the hard-negative miner's state (:meth:`agplace.mining.HardNegativeMiner.state_dict`),
the sensor-dropout generator and the global random states (torch, CUDA, numpy, Python), from which the
next epoch's sample order and the loader workers' seeds are drawn. Everything is stored as tensors,
ints and lists, so the checkpoint still loads weights-only (:mod:`agplace.checkpoint_io`).

A checkpoint saved in the middle of an epoch (``max_steps``, ``val_check_interval``) resumes that epoch
with a new sample order: Lightning restarts a non-resumable loader from its start and runs the epoch's
remaining number of batches, so such a resume is not the uninterrupted run (its next epochs are not
either). Resume from epoch-end checkpoints (``last.ckpt`` of a run stopped between epochs) for an exact
continuation.
"""

from __future__ import annotations

import random

import numpy as np
import torch

KEY = "agplace_training_state"


def collect_rng() -> dict:
    """The global random states, weights-only serialisable."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, py_gauss = random.getstate()
    out = {"torch": torch.get_rng_state(),
           "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                     "has_gauss": int(has_gauss), "gauss": float(gauss)},
           "python": {"version": version, "internal": list(internal), "gauss": py_gauss}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: dict) -> None:
    """Set the global random states saved by :func:`collect_rng`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def training_state(module) -> dict:
    """What :class:`agplace.module.AGPlaceModule` adds to a checkpoint (its ``on_save_checkpoint``)."""
    miner = getattr(module, "miner", None)
    gen = getattr(module, "_sensor_gen", None)
    return {"miner": miner.state_dict() if miner is not None else None,
            "sensor_generator": gen.get_state() if gen is not None else None, "rng": collect_rng()}


def apply_training_state(module, state: dict | None) -> None:
    """Restore :func:`training_state` into a module whose miner has just been built (``on_fit_start``)."""
    if not state:
        return
    if state.get("miner") is not None and getattr(module, "miner", None) is not None:
        module.miner.load_state_dict(state["miner"])
    if state.get("sensor_generator") is not None and getattr(module, "_sensor_gen", None) is not None:
        module._sensor_gen.set_state(state["sensor_generator"])
    if state.get("rng") is not None:
        restore_rng(state["rng"])
