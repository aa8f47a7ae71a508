"""Learned whitening of descriptors from matching pairs (a linear discriminant projection), as in the
learned whitening of Radenovic, Tolias and Chum ("Fine-tuning CNN Image Retrieval with No Human
Annotation", TPAMI 2019) that "Evaluation of Long-term LiDAR Place Recognition" applies to LiDAR place
recognition.

For cross-view retrieval a matching pair is (ground descriptor g_i of a frame, aerial descriptor a_i of
its own tile), both [D]. :func:`fit_whitening` learns, from N pairs:

- the mean m: of the 2N descriptors of both sides pooled (= the mean of the place centres
  c_i = (g_i + a_i) / 2); one mean, because one projection is applied to the queries and the database
  alike;
- the within-place covariance C_w = mean_i (g_i - a_i)(g_i - a_i)^T, not centred: a constant offset
  between the ground and the aerial descriptors is variation within a place like any other, and is
  whitened away with it;
- P_w = (C_w + s I)^(-1/2) by ``eigh``, with s = ``shrinkage`` x the mean eigenvalue of C_w (trace / D):
  with fewer pairs than dimensions (or a descriptor confined to a subspace) C_w is singular, and s
  bounds how much a direction without any within-place variation is amplified. ``shrinkage=0`` is the
  exact C_w^(-1/2) and refuses a singular C_w;
- the between-place covariance C_b of the whitened place centres P_w (c_i - m) and its eigenvectors R
  (PCA, largest variance first). In the whitened space the covariance of all 2N descriptors is
  C_b + I / 4, so this is the same rotation as the PCA of all whitened descriptors.

The projection is P = R^T P_w, optionally its first ``dims`` rows, and a descriptor x becomes
normalise(P (x - m)). On the fitted pairs P C_w P^T is the identity (exactly with ``shrinkage=0``) and
P C_b P^T is diagonal with decreasing entries (:attr:`Whitening.variances`).

Descriptors joined from n test-time symmetries ([N, n D], :mod:`agplace.evaluation.extract`) are whitened
block by block (``blocks=n``): each D-wide block is projected and normalised, and the blocks are joined
again and divided by sqrt(n), so a pair's score stays the mean of its per-symmetry scores.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agplace.common.files import atomic_write_bytes

DEFAULT_SHRINKAGE = 1e-2
"""Added to every eigenvalue of C_w, as a fraction of their mean (see the module docstring)."""

FORMAT = 1
"""Version of the saved npz layout."""

_KEYS = ("format", "mean", "projection", "variances", "within_rank", "shrinkage", "pairs")


@dataclass(frozen=True)
class Whitening:
    """A fitted whitening: x [D] -> normalise(projection @ (x - mean)) [d].

    mean [D] and projection [d, D] float64; variances [d]: the between-place variance of each output
    dimension on the fitted pairs (whitened units, descending); within_rank: the rank of C_w (< D: the
    shrinkage decided the rest); shrinkage: the fraction used; pairs: N.
    """

    mean: np.ndarray
    projection: np.ndarray
    variances: np.ndarray
    within_rank: int
    shrinkage: float
    pairs: int

    @property
    def dim_in(self) -> int:
        return int(self.projection.shape[1])

    @property
    def dim_out(self) -> int:
        return int(self.projection.shape[0])

    def project(self, x: np.ndarray) -> np.ndarray:
        """x [N, D] -> P (x - m) [N, d] float64, not normalised."""
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim_in:
            raise ValueError(f"descriptors of shape {x.shape} do not fit a whitening of {self.dim_in}-wide ones")
        return (x - self.mean) @ self.projection.T

    def transform(self, x: np.ndarray, blocks: int = 1) -> np.ndarray:
        """Whitened unit descriptors [N, blocks x d] float32 of x [N, blocks x D]: each D-wide block
        projected and L2-normalised, the blocks joined and divided by sqrt(blocks) (one block: unit rows)."""
        x = np.asarray(x)
        if blocks < 1 or x.ndim != 2 or x.shape[1] != blocks * self.dim_in:
            raise ValueError(f"descriptors of shape {x.shape} are not {blocks} block(s) of the whitening's "
                             f"{self.dim_in}-wide descriptors")
        y = self.project(x.reshape(-1, self.dim_in))
        norms = np.linalg.norm(y, axis=1, keepdims=True)
        y /= np.maximum(norms, np.finfo(np.float64).tiny)  # a descriptor equal to the mean stays zero
        return (y.reshape(len(x), blocks * self.dim_out) / np.sqrt(blocks)).astype(np.float32)

    def save(self, path: Path | str) -> None:
        """Write the parameters to an .npz file, atomically."""
        buf = io.BytesIO()
        np.savez(buf, format=np.int64(FORMAT), mean=self.mean, projection=self.projection,
                 variances=self.variances, within_rank=np.int64(self.within_rank),
                 shrinkage=np.float64(self.shrinkage), pairs=np.int64(self.pairs))
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path | str) -> Whitening:
        """The whitening :meth:`save` wrote; ValueError naming the file when it is not one."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: not a readable whitening file ({e})") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not a saved whitening (a single array, not an npz archive)")
        with z:
            missing = [k for k in _KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not a saved whitening (missing {', '.join(missing)})")
            try:
                arrays = {k: z[k] for k in _KEYS}
            except (OSError, ValueError, zipfile.BadZipFile) as e:
                raise ValueError(f"{path}: not a readable whitening file ({e})") from None
        if int(arrays["format"]) != FORMAT:
            raise ValueError(f"{path}: whitening format {int(arrays['format'])}, this code reads {FORMAT}")
        w = cls(mean=arrays["mean"].astype(np.float64), projection=arrays["projection"].astype(np.float64),
                variances=arrays["variances"].astype(np.float64), within_rank=int(arrays["within_rank"]),
                shrinkage=float(arrays["shrinkage"]), pairs=int(arrays["pairs"]))
        d, dim = w.projection.shape if w.projection.ndim == 2 else (0, 0)
        if w.mean.shape != (dim,) or w.variances.shape != (d,) or d == 0:
            raise ValueError(f"{path}: inconsistent whitening shapes (mean {w.mean.shape}, projection "
                             f"{w.projection.shape}, variances {w.variances.shape})")
        return w


def fit_whitening(ground: np.ndarray, aerial: np.ndarray, dims: int | None = None,
                  shrinkage: float = DEFAULT_SHRINKAGE) -> Whitening:
    """Fit the whitening of the module docstring on matching pairs: row i of ground [N, D] and row i of
    aerial [N, D]. dims: keep the first (largest between-place variance) output dimensions, None = all D.

    Raises ValueError for mismatched or non-finite input, fewer than 2 pairs, identical pairs (C_w = 0),
    a bad ``dims`` or ``shrinkage``, or a singular C_w with ``shrinkage=0``."""
    g, a = np.asarray(ground, np.float64), np.asarray(aerial, np.float64)
    if g.ndim != 2 or g.shape != a.shape:
        raise ValueError(f"matching pairs need ground and aerial descriptors of one shape [N, D], got {g.shape} "
                         f"and {a.shape}")
    n, dim = g.shape
    if n < 2:
        raise ValueError(f"a whitening needs at least 2 matching pairs, got {n}")
    if not (np.isfinite(g).all() and np.isfinite(a).all()):
        raise ValueError("matching pairs contain non-finite descriptors")
    if dims is not None and not 1 <= dims <= dim:
        raise ValueError(f"dims must lie in [1, {dim}] (the descriptor width), got {dims}")
    if not (np.isfinite(shrinkage) and shrinkage >= 0):
        raise ValueError(f"shrinkage must be a finite number >= 0, got {shrinkage}")
    diff = g - a
    lam, vec = np.linalg.eigh(diff.T @ diff / n)  # C_w, ascending eigenvalues
    lam = np.clip(lam, 0.0, None)
    if lam[-1] <= 0:
        raise ValueError("every matching pair is identical: the within-place covariance is zero")
    rank = int((lam > lam[-1] * dim * np.finfo(np.float64).eps).sum())
    if shrinkage == 0 and rank < dim:
        raise ValueError(f"the within-place covariance of {n} pairs has rank {rank} < {dim}: it has no inverse "
                         "square root (use shrinkage > 0)")
    lam = lam + shrinkage * lam.mean()
    p_w = (vec / np.sqrt(lam)) @ vec.T  # symmetric (C_w + s I)^(-1/2)
    centres = (g + a) / 2
    mean = centres.mean(axis=0)
    z = (centres - mean) @ p_w  # p_w is symmetric
    var, rot = np.linalg.eigh(z.T @ z / n)  # C_b in the whitened space
    order = np.argsort(var)[::-1][:dims]
    projection = rot[:, order].T @ p_w
    return Whitening(mean=mean, projection=projection, variances=np.clip(var[order], 0.0, None), within_rank=rank,
                     shrinkage=float(shrinkage), pairs=n)
