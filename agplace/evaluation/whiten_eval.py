"""Learned whitening inside an evaluation (``eval.py --whiten``): one :class:`~.whitening.Whitening` per
map-type label, fitted on the training split's matching pairs, saved in the report folder, applied to the
queries of every sensor failure and to the database.

The aerial descriptor depends on the label (one map type, or 'both': the fused one), so each label has
its own whitening, fitted on (full-sensor ground descriptor of a training frame, that label's aerial
descriptor of its own tile). The sensor-failure rows use the full-sensor whitening: it describes the
place, and a failed sensor is what it has to be robust to. Under test-time symmetries the training
descriptors are extracted with the same symmetries and each symmetry's (query, tile) pair, both turned
alike, is one matching pair of the model's D-wide descriptors: n symmetries give n N pairs, and the
whitening is applied block by block (:meth:`Whitening.transform`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agplace.module import AGPlaceModule
from agplace.retrieval.whitening import Whitening, fit_whitening

from .extract import fuse_aerial
from .request import EvalError


def fit_per_maptype(module: AGPlaceModule, ground: np.ndarray, aerial: dict[str, np.ndarray],
                    sets: dict[str, tuple[str, ...]], blocks: int, dims: int | None,
                    shrinkage: float) -> dict[str, Whitening]:
    """{label: whitening} from the training frames' full-sensor ground descriptors [N, blocks x D] and
    their own tiles' per-map-type descriptors {maptype: [N, blocks x D]}, fused per label as ``sets`` says."""
    width = ground.shape[1] // blocks
    out = {}
    for label, types in sets.items():
        db = fuse_aerial(module, aerial, types)
        try:
            out[label] = fit_whitening(ground.reshape(-1, width), db.reshape(-1, width), dims, shrinkage)
        except ValueError as e:
            flag = "--whiten-dims" if dims is not None and "dims" in str(e) else "--whiten"
            raise EvalError(f"{flag} ({label}): {e}") from None
    return out


def file_name(label: str) -> str:
    """The report file of a label's whitening."""
    return f"whitening_{label}.npz"


def save_all(out: Path, whitenings: dict[str, Whitening]) -> list[str]:
    """Save each label's whitening into the report folder; returns the file names."""
    for label, w in whitenings.items():
        w.save(out / file_name(label))
    return [file_name(label) for label in whitenings]


def describe(whitenings: dict[str, Whitening], frames: int, tta: str, dims: int | None) -> dict:
    """The ``whitening`` block of metrics.json."""
    first = next(iter(whitenings.values()))
    return {
        "method": "learned whitening (within-place C_w^-1/2, then PCA of the between-place covariance)",
        "fitted_on": "train", "frames": frames, "pairs": first.pairs, "test_time_symmetries": tta,
        "dims": dims, "shrinkage": first.shrinkage, "sensors": "camera + LiDAR (applied to every sensor row)",
        "per_maptype": {label: {"file": file_name(label), "dim_in": w.dim_in, "dim_out": w.dim_out,
                                "within_rank": w.within_rank,
                                "between_variance_top": [float(v) for v in w.variances[:5]]}
                        for label, w in whitenings.items()},
    }


def title_note(whitenings: dict[str, Whitening], frames: int) -> str:
    """What the table's header line says of the whitening."""
    first = next(iter(whitenings.values()))
    return (f", whitened descriptors (learned whitening fitted on {frames} train frames, {first.dim_out} of "
            f"{first.dim_in} dims)")


def rank_notes(whitenings: dict[str, Whitening]) -> list[str]:
    """One line per label whose within-place covariance was singular (the shrinkage decided the rest)."""
    return [f"note: whitening {label}: the within-place covariance of {w.pairs} pairs has rank {w.within_rank} "
            f"< {w.dim_in}; shrinkage {w.shrinkage:g} x its mean eigenvalue regularises the rest"
            for label, w in whitenings.items() if w.within_rank < w.dim_in]
