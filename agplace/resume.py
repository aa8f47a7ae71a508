"""Exact resumption: what a checkpoint holds beyond the weights, optimiser and loop counters.

A run resumed from a checkpoint saved at the end of an epoch continues as the uninterrupted run would:
the checkpoint carries the hard-negative miner's state (:meth:`agplace.mining.HardNegativeMiner.state_dict`),
the sensor-dropout generator and the global random states (torch, CUDA, numpy, Python). The global states
are set when the checkpoint is loaded (``on_load_checkpoint`` of a fit), not in ``on_fit_start``: Lightning
builds the resumed epoch's training iterator in between (``estimated_stepping_batches``, which the cosine
schedule reads in ``configure_optimizers``), and a loader without workers draws that epoch's order and its
items' augmentation from them, as the uninterrupted run did at the same point. Loader workers have random
states of their own, which persistent workers carry from one epoch into the next and a resumed run
starts afresh: with workers the order and each item's draws come instead from
:class:`agplace.data.shuffle.KeyedShuffle`, keyed on (seed, pass over the data), whose state the data
module keeps in the checkpoint, and every loader seeds its workers from a generator of its own, so that
starting them does not move the global states. Everything is stored as tensors, ints and lists, so the
checkpoint still loads weights-only (:mod:`agplace.checkpoint_io`).

A checkpoint saved in the middle of an epoch (``max_steps``, ``val_check_interval``) resumes that epoch
with a new sample order: Lightning restarts a non-resumable loader from its start and runs the epoch's
remaining number of batches, so such a resume is not the uninterrupted run (its next epochs are not
either). Resume from epoch-end checkpoints (every checkpoint ``configs/trainer/checkpoint.yaml`` writes)
for an exact continuation.

Multi-process (DDP) runs: every rank has its own miner and sensor-dropout streams (seeded per rank,
:func:`agplace.mining.rank_seed`) and its own global random states, so the checkpoint (written by rank 0)
holds every rank's under ``"ranks"``, gathered from all ranks when it is written; a resumed rank r takes
entry r. The top-level entries are rank 0's, as in a single-process checkpoint. A rank with no entry of
its own (a single-process checkpoint resumed on several processes, or on more processes than wrote it)
keeps its freshly seeded miner and generator and says so: its draws continue, but not from where they
stopped.
"""

from __future__ import annotations

import logging
import random

import numpy as np
import torch

KEY = "agplace_training_state"
logger = logging.getLogger(__name__)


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


def _own_state(module) -> dict:
    """This process's miner, sensor-dropout generator and global random states."""
    miner = getattr(module, "miner", None)
    gen = getattr(module, "_sensor_gen", None)
    return {"miner": miner.state_dict() if miner is not None else None,
            "sensor_generator": gen.get_state() if gen is not None else None, "rng": collect_rng()}


def _world_size(module) -> int:
    trainer = getattr(module, "_trainer", None)
    return int(getattr(trainer, "world_size", 1)) if trainer is not None else 1


def gather_states(own: dict, world_size: int) -> list[dict] | None:
    """Every rank's :func:`_own_state`, in rank order, on every rank (a collective: all ranks call it, as
    Lightning has each rank dump the checkpoint); None in a single-process run."""
    if world_size <= 1 or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return None
    states: list = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(states, own)
    return states


def training_state(module) -> dict:
    """What :class:`agplace.module.AGPlaceModule` adds to a checkpoint (its ``on_save_checkpoint``): this
    process's states and, in a multi-process run, every rank's under ``"ranks"``."""
    own = _own_state(module)
    ranks = gather_states(own, _world_size(module))
    return {**own, "ranks": ranks} if ranks is not None else own


def rank_state(module, state: dict | None) -> dict | None:
    """This process's entry of :func:`training_state`: entry r of ``"ranks"`` on rank r where the checkpoint
    has one, else the top-level entries on rank 0 and None on another rank (they are rank 0's)."""
    if not state:
        return None
    rank = int(getattr(module, "global_rank", 0) or 0)
    ranks = state.get("ranks")
    if ranks is not None and rank < len(ranks) and ranks[rank] is not None:
        return ranks[rank]
    return state if rank == 0 else None


def apply_rng_state(module, state: dict | None) -> None:
    """Set this process's global random states from :func:`training_state` (``on_load_checkpoint`` of a fit):
    Lightning builds the resumed epoch's training iterator before ``on_fit_start``, and a loader without
    workers draws its order and its items' augmentation from them when it does."""
    own = rank_state(module, state)
    if own is not None and own.get("rng") is not None:
        restore_rng(own["rng"])


def apply_training_state(module, state: dict | None) -> None:
    """Restore the miner and the sensor-dropout generator of :func:`training_state` into a module whose miner
    has just been built (``on_fit_start``; the global random states are set earlier, :func:`apply_rng_state`)."""
    if not state:
        return
    own = rank_state(module, state)
    if own is None:
        ranks = state.get("ranks")
        logger.warning("the checkpoint holds no training state of rank %d (it was written by %s): this rank keeps "
                       "its freshly seeded miner and sensor-dropout generator, so the resume is not exact on it",
                       int(getattr(module, "global_rank", 0) or 0),
                       f"{len(ranks)} processes" if ranks is not None else "a single process")
        return
    if own.get("miner") is not None and getattr(module, "miner", None) is not None:
        module.miner.load_state_dict(own["miner"])
    if own.get("sensor_generator") is not None and getattr(module, "_sensor_gen", None) is not None:
        module._sensor_gen.set_state(own["sensor_generator"])
