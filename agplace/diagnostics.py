"""Training diagnostics: is the triplet loss still working, and have the descriptors collapsed?

A run whose loss goes down can still be learning nothing: every tile mapped to nearly the same point makes
the hinge small for a while, and retrieval then ranks by noise. :class:`TrainingDiagnostics` logs the
numbers that tell these apart, under ``diag/``, and says in words (once per kind of failure) when the
descriptors collapse. The pure functions it uses (:func:`descriptor_spread`, :func:`triplet_stats`,
:func:`top1_indices`, :func:`distinct_top1`) take numpy arrays or torch tensors and need no Trainer.

The contract with the LightningModule:

- ``training_step`` returns ``{"loss": total (with grad), "terms": {name: 0-d tensor} (detached),
  "ground": [B, C], "positive": [B, C], "negatives": [B, K, C]}`` (descriptors detached); Lightning passes
  that dict as ``outputs`` to ``on_train_batch_end``. The triplet margin is read from
  ``pl_module.triplet_margin`` (else ``pl_module.loss.triplet.margin``, else 0.1).
- after each validation epoch the module sets ``pl_module.last_eval = {"queries": [Nq, C],
  "database": [Nd, C], "query_xy": [Nq, 2], "db_xy": [Nd, 2], "threshold": float, "ks": tuple,
  "recall": {k: float}}`` (numpy), or ``None`` when there was nothing to evaluate.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch

from .retrieval import chance_recall

logger = logging.getLogger(__name__)

DEFAULT_MARGIN = 0.1
_EPS = np.finfo(np.float64).eps


def _as_float64(x, name: str, ndim: int) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    elif not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x))
    x = x.detach().to("cpu", torch.float64)
    if x.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {list(x.shape)}")
    return x


# ------------------------------------------------------------------------------------------- pure functions
def descriptor_spread(x) -> dict[str, float]:
    """How spread out the rows of ``x`` [N, C] (numpy or torch) are.

    Returns ``{"spread", "erank", "rows", "dim"}``:

    - ``spread``: mean Euclidean distance of the rows to their centroid (0 for identical rows; about 1 for
      unit descriptors pointing in unrelated directions of a high-dimensional space).
    - ``erank``: the effective rank of the centred matrix ``X - mean(X)`` (Roy & Vetterli, 2007): with its
      singular values s_i, ``p_i = s_i / sum_j s_j`` and ``erank = exp(-sum_i p_i log p_i)``. It is k when
      the centred rows span k directions equally, 1 for rows on one line, and at most
      ``min(N - 1, C)`` (centring removes one dimension: N one-hot rows give N - 1). Rows with no spread at
      all (centred matrix numerically zero) give 0. The effective rank measures the shape of the cloud,
      not its size: rows collapsed to one point plus isotropic noise have a *high* effective rank, so
      collapse is judged on ``spread``; ``erank`` tells how many directions the spread that remains uses.

    No rows give NaN for both.
    """
    x = _as_float64(x, "x", 2)
    n, c = x.shape
    out = {"spread": float("nan"), "erank": float("nan"), "rows": int(n), "dim": int(c)}
    if n == 0:
        return out
    centred = x - x.mean(0, keepdim=True)
    out["spread"] = float(centred.norm(dim=1).mean())
    # singular values from the eigenvalues of the smaller Gram matrix ([C, C] or [N, N], float64): much
    # cheaper than an SVD of a tall [N, C] matrix; values below sqrt(eps) of the largest are rounding noise
    gram = centred.T @ centred if n > c else centred @ centred.T
    s = torch.linalg.eigvalsh(gram).clamp(min=0.0).sqrt()
    scale = max(1.0, float(x.abs().max())) if x.numel() else 1.0
    if s.numel() == 0 or float(s.max()) <= max(n, c) * _EPS * scale * math.sqrt(n):
        out["erank"] = 0.0
        return out
    s = s[s > float(s.max()) * max(n, c) * math.sqrt(_EPS)]
    p = s / s.sum()
    out["erank"] = float(torch.exp(-(p * p.log()).sum()))
    return out


def triplet_stats(ground, positive, negatives, margin: float = DEFAULT_MARGIN) -> dict[str, float]:
    """The state of the triplet hinge ``relu(|g - p| - |g - n_k| + margin)`` (Euclidean, as the loss).

    ``ground`` [B, C], ``positive`` [B, C], ``negatives`` [B, K, C]. Returns ``{"active_triplets"``: the
    fraction of the B*K triplets whose hinge is non-zero (they still give a gradient), ``"d_pos"``: the mean
    ground-to-positive distance, ``"d_hardest_neg"``: the mean over queries of the distance to the nearest
    of its negatives in descriptor space, ``"triplets"``: B*K}. With no negatives (K = 0) the first and third
    are NaN.
    """
    g = _as_float64(ground, "ground", 2)
    p = _as_float64(positive, "positive", 2)
    n = _as_float64(negatives, "negatives", 3)
    b, c = g.shape
    if p.shape != g.shape:
        raise ValueError(f"positive must have shape {list(g.shape)} like ground, got {list(p.shape)}")
    if n.shape[0] != b or n.shape[2] != c:
        raise ValueError(f"negatives must have shape [{b}, K, {c}], got {list(n.shape)}")
    d_pos = (g - p).norm(dim=1)  # [B]
    d_neg = (g.unsqueeze(1) - n).norm(dim=2)  # [B, K]
    out = {"d_pos": float(d_pos.mean()) if b else float("nan"), "triplets": int(d_neg.numel()),
           "active_triplets": float("nan"), "d_hardest_neg": float("nan")}
    if d_neg.numel():
        hinge = d_pos.unsqueeze(1) - d_neg + float(margin)
        out["active_triplets"] = float((hinge > 0).double().mean())
        out["d_hardest_neg"] = float(d_neg.min(1).values.mean())
    return out


def top1_indices(queries, database, chunk: int | None = None) -> np.ndarray:
    """[Nq] index of each query's nearest database row (Euclidean, exact search; ties go to the lowest
    index). ``queries`` [Nq, C], ``database`` [Nd, C] (Nd >= 1); ``chunk`` queries at a time (default: at
    most 1024, and at most 2**24 distances, 128 MiB, per chunk)."""
    q = _as_float64(queries, "queries", 2)
    d = _as_float64(database, "database", 2)
    if len(d) == 0:
        raise ValueError("database is empty: no nearest neighbour")
    if q.shape[1] != d.shape[1]:
        raise ValueError(f"queries have {q.shape[1]} dims, database {d.shape[1]}")
    d_sq = (d * d).sum(1)
    chunk = chunk or max(1, min(1024, 2**24 // len(d)))
    out = [torch.argmin(d_sq.unsqueeze(0) - 2.0 * (q[i:i + chunk] @ d.T), dim=1)
           for i in range(0, len(q), chunk)]
    return torch.cat(out).numpy() if out else np.zeros(0, np.int64)


def distinct_top1(queries, database) -> dict[str, float]:
    """How many distinct database rows are some query's top-1.

    Returns ``{"distinct"``: that number, ``"fraction"``: it divided by ``min(Nq, Nd)`` (the most there can
    be), ``"max_share"``: the fraction of queries whose top-1 is the most frequent one, ``"queries"``,
    ``"database"}``. A collapsed model sends every query to the same few tiles (fraction near 0); a
    uniformly random ranking gives about 1 - 1/e = 0.63 when Nq = Nd.
    """
    top1 = top1_indices(queries, database)
    nq, nd = len(top1), len(database)
    if nq == 0:
        return {"distinct": 0, "fraction": float("nan"), "max_share": float("nan"), "queries": 0,
                "database": int(nd)}
    counts = np.bincount(top1, minlength=nd)
    distinct = int((counts > 0).sum())
    return {"distinct": distinct, "fraction": distinct / min(nq, nd), "max_share": float(counts.max() / nq),
            "queries": int(nq), "database": int(nd)}


# ------------------------------------------------------------------------------------------- the callback
_WHAT = {"ground": "query", "aerial": "tile"}


class TrainingDiagnostics(pl.Callback):
    """Logs training and validation diagnostics under ``diag/`` and warns once per kind of collapse.

    Training, on the steps Lightning writes logs (``trainer.log_every_n_steps``; nothing is computed on
    the other steps), from the ``training_step`` output dict (see the module docstring), through
    ``pl_module.log``:
    ``diag/active_triplets`` (fraction of triplets with a non-zero hinge), ``diag/d_pos``,
    ``diag/d_hardest_neg`` (mean distance ground-to-positive and ground-to-nearest-negative),
    ``diag/term_<name>`` (each loss term), ``diag/ground_spread`` / ``diag/ground_erank`` (the batch's ground
    descriptors) and ``diag/aerial_spread`` / ``diag/aerial_erank`` (its aerial descriptors: the positives and
    negatives together, B * (K + 1) rows; a negative mined for several queries counts each time, which
    barely moves the spread, while removing repeats would hide a model whose tiles are all identical).
    See :func:`descriptor_spread` for spread and effective rank.

    Validation, from ``pl_module.last_eval``: ``diag/val_distinct_top1`` / ``diag/val_distinct_top1_frac``
    / ``diag/val_top1_max_share`` (:func:`distinct_top1`), ``diag/val_chance_R@K`` (the expected recall of a
    random ranking, :func:`agplace.retrieval.chance_recall`, to read next to ``val/R@K``), and
    ``diag/val_ground_spread`` / ``_erank``, ``diag/val_aerial_spread`` / ``_erank`` (all validation
    queries / database tiles, in eval mode). These are computed in ``on_validation_end``, not
    ``on_validation_epoch_end``: in pytorch_lightning 2.x (checked in 2.6,
    ``loops/evaluation_loop.py::_on_evaluation_epoch_end``) the callbacks' ``on_validation_epoch_end`` runs
    BEFORE the LightningModule's, so there it would read the previous epoch's ``last_eval``. Lightning
    forbids ``self.log`` in ``on_validation_end``, so these values go straight to ``trainer.loggers``
    (at the step Lightning uses for ``val/R@K``) and into ``trainer.callback_metrics``; without a logger
    they are only kept in :attr:`history`. Sanity-check validation is recorded in the history
    (``stage="sanity"``) but neither logged nor warned about.

    Collapse warnings go to the ``agplace.diagnostics`` logger at WARNING, on global rank zero, once per
    kind (``ground``, ``aerial``, ``top1``; also ``nonfinite`` for NaN/inf loss terms or descriptors and
    ``contract`` for a ``training_step`` output that is not the dict above), and are kept in
    :attr:`warnings`. Every computed set of numbers is appended to :attr:`history` (a list of dicts with
    ``stage`` ("train", "val" or "sanity"), ``step`` (``trainer.global_step``), ``epoch`` and the values
    under the names above without ``diag/`` or ``val_``; validation entries also carry ``queries``,
    ``database`` (counts) and the module's ``R@K``).

    Args:
        spread_threshold: descriptors whose mean distance to their centroid is below this have collapsed
            (0.05). The models L2-normalise, so a healthy set is spread over the unit sphere (centroid
            distance of order 0.5 to 1); below 0.05 the typical distance between two descriptors (about
            0.07) is smaller than the triplet margin (0.1), i.e. all places sit inside one margin and the
            ranking is decided by differences the loss does not resolve. For descriptors that are not
            unit-norm, scale it.
        top1_threshold: a distinct-top-1 fraction below this is a collapse of retrieval onto a few hub tiles
            (0.1: each top-1 tile shared by 10 queries on average, while a random ranking reaches about 0.63
            and a working model close to 1).
        min_rows: sets with fewer rows are not checked for collapse (4: the spread of 1 row is 0 and of 2
            or 3 rows says little).
        warn_after_step: no collapse warnings before this global step (0), e.g. to let a randomly
            initialised head spread out before judging it.
    """

    def __init__(self, spread_threshold: float = 0.05, top1_threshold: float = 0.1, min_rows: int = 4,
                 warn_after_step: int = 0) -> None:
        if not spread_threshold >= 0 or not top1_threshold >= 0:
            raise ValueError(f"thresholds must be >= 0, got spread {spread_threshold}, top1 {top1_threshold}")
        self.spread_threshold = float(spread_threshold)
        self.top1_threshold = float(top1_threshold)
        self.min_rows = int(min_rows)
        self.warn_after_step = int(warn_after_step)
        self.history: list[dict[str, Any]] = []
        self.warnings: list[str] = []
        self._warned: set[str] = set()
        self._last_eval_seen: int | None = None

    # ---------------------------------------------------------------------------------------- helpers
    @staticmethod
    def _should_log_step(trainer) -> bool:
        """True on the training batches whose step-logged values Lightning writes to the loggers."""
        conn = getattr(trainer, "_logger_connector", None)
        if conn is not None and hasattr(conn, "should_update_logs"):
            return bool(conn.should_update_logs)
        n = int(getattr(trainer, "log_every_n_steps", 50))
        return n > 0 and int(getattr(trainer, "global_step", 0)) % n == 0

    @staticmethod
    def _margin(pl_module) -> float:
        m = getattr(pl_module, "triplet_margin", None)
        if m is None:
            m = getattr(getattr(getattr(pl_module, "loss", None), "triplet", None), "margin", None)
        return float(m) if m is not None else DEFAULT_MARGIN

    def _warn(self, trainer, kind: str, message: str) -> None:
        if kind in self._warned:
            return
        self._warned.add(kind)
        if getattr(trainer, "is_global_zero", True):
            logger.warning(message)
            self.warnings.append(message)

    def _check_spread(self, trainer, kind: str, s: dict, step: int, where: str) -> None:
        if step < self.warn_after_step or s["rows"] < self.min_rows:
            return
        if not s["spread"] < self.spread_threshold:
            return
        max_rank = min(s["rows"] - 1, s["dim"])
        self._warn(trainer, kind,
                   f"{kind} descriptors have collapsed: mean distance to their centroid {s['spread']:.4g} "
                   f"(threshold {self.spread_threshold:g}), effective rank {s['erank']:.3g} of at most "
                   f"{max_rank} ({s['rows']} descriptors of {s['dim']} dims), at step {step} ({where}); "
                   f"the model maps every {_WHAT[kind]} to nearly the same point, so retrieval ranks by "
                   "noise")

    # ---------------------------------------------------------------------------------------- training
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if not self._should_log_step(trainer):
            return
        if not isinstance(outputs, Mapping) or not any(k in outputs for k in ("terms", "ground", "positive")):
            self._warn(trainer, "contract",
                       f"TrainingDiagnostics: training_step returned {type(outputs).__name__}, not the dict "
                       "{'loss', 'terms', 'ground', 'positive', 'negatives'}; training diagnostics are off")
            return
        step = int(getattr(trainer, "global_step", 0))
        values: dict[str, float] = {}
        for name, v in (outputs.get("terms") or {}).items():
            if isinstance(v, torch.Tensor) and v.numel() == 1:
                values[f"term_{name}"] = float(v.detach().float().cpu())
            elif isinstance(v, (int, float)):
                values[f"term_{name}"] = float(v)
        # one copy to the CPU (float64) per logged step; the statistics are then computed there
        ground, positive, negatives = (None if outputs.get(k) is None else _as_float64(outputs[k], k, nd)
                                       for k, nd in (("ground", 2), ("positive", 2), ("negatives", 3)))
        if ground is not None and positive is not None and negatives is not None:
            ts = triplet_stats(ground, positive, negatives, self._margin(pl_module))
            values.update({k: v for k, v in ts.items() if k != "triplets"})
        if ground is not None:
            gs = descriptor_spread(ground)
            values["ground_spread"], values["ground_erank"] = gs["spread"], gs["erank"]
        aerial = [a for a in (positive, negatives) if a is not None]
        if aerial:
            a = torch.cat([t.reshape(-1, t.shape[-1]) for t in aerial])
            as_ = descriptor_spread(a)
            values["aerial_spread"], values["aerial_erank"] = as_["spread"], as_["erank"]
        bad = sorted(k for k, v in values.items() if not math.isfinite(v)
                     and (k.startswith("term_") or k in ("d_pos", "ground_spread", "aerial_spread")))
        if bad:
            listed = ", ".join(f"{k}={values[k]}" for k in bad)
            self._warn(trainer, "nonfinite", f"non-finite training values at step {step}: {listed}; the loss "
                       "or the descriptors hold NaN/inf")
        b = int(ground.shape[0]) if ground is not None else None
        for k, v in values.items():
            pl_module.log(f"diag/{k}", v, on_step=True, on_epoch=False, batch_size=b)
        epoch = int(getattr(trainer, "current_epoch", 0))
        self.history.append({"stage": "train", "step": step, "epoch": epoch, **values})
        if ground is not None:
            self._check_spread(trainer, "ground", gs, step, "training batch")
        if aerial:
            self._check_spread(trainer, "aerial", as_, step, "training batch")

    # ---------------------------------------------------------------------------------------- validation
    def on_validation_end(self, trainer, pl_module) -> None:
        ev = getattr(pl_module, "last_eval", None)
        if ev is None or id(ev) == self._last_eval_seen:
            return  # nothing evaluated, or a dict already seen (the module did not set a new one)
        self._last_eval_seen = id(ev)
        q, d = ev["queries"], ev["database"]
        if len(q) == 0 or len(d) == 0:
            return
        sanity = bool(getattr(trainer, "sanity_checking", False))
        step = int(getattr(trainer, "global_step", 0))
        ks = tuple(int(k) for k in ev.get("ks", (1, 5, 10)))
        top = distinct_top1(q, d)
        values: dict[str, float] = {"distinct_top1": float(top["distinct"]),
                                    "distinct_top1_frac": top["fraction"], "top1_max_share": top["max_share"]}
        chance = chance_recall(ev["query_xy"], ev["db_xy"], ks, float(ev["threshold"]))
        values.update({f"chance_R@{k}": float(v) for k, v in chance.items()})
        gs, as_ = descriptor_spread(q), descriptor_spread(d)
        values.update({"ground_spread": gs["spread"], "ground_erank": gs["erank"],
                       "aerial_spread": as_["spread"], "aerial_erank": as_["erank"]})
        recall = {f"R@{int(k)}": float(v) for k, v in (ev.get("recall") or {}).items()}
        self.history.append({"stage": "sanity" if sanity else "val", "step": step,
                             "epoch": int(getattr(trainer, "current_epoch", 0)), "queries": top["queries"],
                             "database": top["database"], **values, **recall})
        if sanity:
            return
        self._log_direct(trainer, {f"diag/val_{k}": v for k, v in values.items()})
        self._check_spread(trainer, "ground", gs, step, "validation queries")
        self._check_spread(trainer, "aerial", as_, step, "validation database")
        if step >= self.warn_after_step and top["fraction"] < self.top1_threshold:
            r1, c1 = recall.get("R@1"), chance.get(1, float("nan"))
            rec = f", val R@1 {r1:.3g}% against chance {c1:.3g}%" if r1 is not None else ""
            tiles = "tile" if top["distinct"] == 1 else "tiles"
            self._warn(trainer, "top1",
                       f"retrieval has collapsed onto a few database tiles: only {top['distinct']} distinct "
                       f"top-1 {tiles} for {top['queries']} queries among {top['database']} (fraction "
                       f"{top['fraction']:.3g} of the possible, threshold {self.top1_threshold:g}), one tile "
                       f"is the top-1 of {100 * top['max_share']:.3g}% of the queries, at step {step} "
                       f"(validation){rec}; the model sends every query to the same few tiles")

    @staticmethod
    def _log_direct(trainer, metrics: dict[str, float]) -> None:
        """Write ``metrics`` to every logger at the step Lightning gives ``val/R@K``, and into
        ``trainer.callback_metrics`` (as Lightning's own logging does)."""
        loop = getattr(getattr(trainer, "fit_loop", None), "epoch_loop", None)
        step = int(getattr(loop, "_batches_that_stepped", getattr(trainer, "global_step", 0)))
        cb = getattr(trainer, "callback_metrics", None)
        if isinstance(cb, dict):
            cb.update({k: torch.tensor(v) for k, v in metrics.items()})
        if not getattr(trainer, "is_global_zero", True):
            return
        for lg in getattr(trainer, "loggers", None) or []:
            lg.log_metrics(metrics, step=step)
            lg.save()
