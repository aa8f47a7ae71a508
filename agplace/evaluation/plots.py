"""Evaluation figures: the recall@K curve, retrieval examples (query image, LiDAR bird's-eye view, top-5
tiles framed green / red) and a 2-D embedding of one drive's descriptors (the paper's Figure 6).

Figures are rendered off-screen (matplotlib's Agg backend) and saved atomically as PNG.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from agplace.common.files import atomic_write_bytes
from agplace.data.io import load_points, load_rgb

GREEN, RED = "#1a9850", "#d73027"


def _save(fig, path: Path, dpi: int = 110) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def recall_curve(path: Path, curves: dict[str, np.ndarray], threshold: float, title: str,
                 chance: np.ndarray | None = None, xlabel: str = "K (top-K retrieved tiles)") -> None:
    """curves: label -> recall in percent at K = 1..len(curve); chance: a random ranking's, dashed."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label, r in curves.items():
        ks = np.arange(1, len(r) + 1)
        ax.plot(ks, r, marker="o", ms=3, lw=1.5, label=label)
    if chance is not None:
        ax.plot(np.arange(1, len(chance) + 1), chance, "k--", lw=1.2, label="chance (random ranking)")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"recall@K (%), positives within {threshold:g} m")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    _save(fig, path)


def offset_curve_plot(path: Path, curve: dict, title: str) -> None:
    """R@1 against the query-to-tile offset (:mod:`agplace.evaluation.offsets`): how translation-tolerant a
    model is."""
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for label, rec in curve["R@1"].items():
        ax.plot(curve["offsets_m"], rec, marker="o", lw=1.5, label=label)
    ax.legend(fontsize=8)
    ax.set_xlabel("offset of the tile's centre from the query (m)")
    ax.set_ylabel(f"R@1 (%), positives within {curve['threshold_m']:g} m")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    _save(fig, path)


def _bev(ax, cloud: Path | None, extent: float = 40.0, lidar_format: str = "") -> None:
    """LiDAR bird's-eye view in the sensor frame (x forward = up), coloured by height."""
    ax.set_facecolor("black")
    if cloud is not None and cloud.is_file():
        pts = load_points(cloud, lidar_format)
        keep = (np.abs(pts[:, 0]) < extent) & (np.abs(pts[:, 1]) < extent)
        pts = pts[keep]
        if len(pts) > 30000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 30000, replace=False)]
        ax.scatter(-pts[:, 1], pts[:, 0], c=np.clip(pts[:, 2], -3, 8), s=0.3, cmap="viridis", linewidths=0)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")


def _crop(img: np.ndarray, crop: int) -> np.ndarray:
    h, w = img.shape[:2]
    c = min(crop, h, w)
    y0, x0 = (h - c) // 2, (w - c) // 2
    return img[y0:y0 + c, x0:x0 + c]


def retrieval_examples(path: Path, queries: Sequence[dict], tile_crop: int, threshold: float, title: str) -> None:
    """One row per query: camera image, LiDAR BEV, then the top-K tiles framed green (within
    ``threshold`` metres of the query) or red, each titled with its rank and distance.

    queries: {"image": Path, "lidar": Path | None, "label": str, "top": [(tile Path, distance m), ...]}, and
    optionally "image_format" / "lidar_format" (how the two files are stored, as in the manifest).
    """
    k = max(len(q["top"]) for q in queries)
    fig, axes = plt.subplots(len(queries), 2 + k, figsize=(2.1 * (2 + k) + 1.6, 2.2 * len(queries)),
                             gridspec_kw={"width_ratios": [2.4, 1] + [1] * k}, squeeze=False)
    for row, q in zip(axes, queries):
        row[0].imshow(load_rgb(q["image"], q.get("image_format", "")))
        row[0].set_title(q["label"], fontsize=8)
        _bev(row[1], q["lidar"], lidar_format=q.get("lidar_format", ""))
        row[1].set_title("LiDAR BEV", fontsize=8)
        for j, ax in enumerate(row[2:]):
            if j >= len(q["top"]):
                ax.axis("off")
                continue
            tile, dist = q["top"][j]
            ax.imshow(_crop(load_rgb(tile), tile_crop))
            colour = GREEN if dist <= threshold else RED
            for s in ax.spines.values():
                s.set_edgecolor(colour)
                s.set_linewidth(4)
            ax.set_title(f"#{j + 1}  {dist:.1f} m", fontsize=8, color=colour)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    _save(fig, path, dpi=90)


def embed_2d(desc: np.ndarray, method: str = "tsne", seed: int = 0) -> np.ndarray:
    """[N, D] -> [N, 2]: t-SNE (scikit-learn) or PCA (the two leading principal components)."""
    if method == "pca" or len(desc) < 5:
        x = desc - desc.mean(axis=0, keepdims=True)
        _, _, vt = np.linalg.svd(x, full_matrices=False)
        out = x @ vt[:2].T
        return np.pad(out, ((0, 0), (0, 2 - out.shape[1])))
    if method != "tsne":
        raise ValueError(f"unknown embedding method {method!r}: 'tsne' or 'pca'")
    from sklearn.manifold import TSNE

    perplexity = float(min(30.0, max(2.0, (len(desc) - 1) / 3.0)))
    return TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(desc)


def embedding_plot(path: Path, xy: np.ndarray, frame_index: np.ndarray, title: str, method: str) -> None:
    """The 2-D embedding of one drive's descriptors, coloured by frame index: a drive that the model
    describes consistently traces a continuous path."""
    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    ax.plot(xy[:, 0], xy[:, 1], color="0.8", lw=0.6, zorder=1)
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=frame_index, cmap="viridis", s=12, zorder=2)
    fig.colorbar(sc, ax=ax, label="frame index")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(f"{method} 1")
    ax.set_ylabel(f"{method} 2")
    _save(fig, path)
