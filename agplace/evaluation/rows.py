"""The pieces of an evaluation report that every method shares: the queries and database it is scored on
(:class:`Protocol`), a recall table as a ``metrics.json`` row and as per-query CSV rows, chance, the
retrieval examples and the recall curves."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agplace.retrieval.metrics import RecallTable, chance_recall

CURVE_K = 25
"""recall_curve.png shows K = 1..25 (or up to the database size)."""


@dataclass
class Protocol:
    """Queries [Nq] and database items [Nd] (frames or grid tiles, each with ``xy`` and ``tiles``), the
    thresholds (metres, ascending; the last is the main one) and the K reported (``ks``) or computed for
    the curves (``table_ks``)."""

    queries: list
    db_items: list
    thresholds: list[float]
    ks: list[int]
    database: str

    def __post_init__(self) -> None:
        self.thresholds = sorted({float(t) for t in self.thresholds})
        self.ks = sorted({int(k) for k in self.ks})
        self.q_xy = np.array([f.xy for f in self.queries], np.float64)  # [Nq, 2]
        self.d_xy = np.array([f.xy for f in self.db_items], np.float64)  # [Nd, 2]
        self.q_seq = np.array([f.seq for f in self.queries])  # [Nq]
        self.curve_k = min(CURVE_K, len(self.db_items))
        self.table_ks = sorted(set(self.ks) | set(range(1, self.curve_k + 1)))

    @property
    def main_threshold(self) -> float:
        return self.thresholds[-1]

    @property
    def own_tiles(self) -> bool:
        """Whether query i's own tile is database entry i (the frames database)."""
        return self.database == "frames"

    def csv_columns(self) -> list[str]:
        return ["maptype", "drop", "seq", "frame", "utm_e", "utm_n",
                *(f"first_match_rank_{t:g}m" for t in self.thresholds), "top1_db_index", "top1_distance_m",
                "nearest_db_distance_m"]

    def recall_fields(self, tab: RecallTable) -> dict:
        """{threshold: {"recall": {k: %}, "R@1%", "queries", "without_positive"}} of a table."""
        return {f"{t:g}": {"recall": {k: r.recall[k] for k in self.ks}, "R@1%": r.recall_at_1_percent,
                           "queries": r.queries, "without_positive": r.without_positive}
                for t, r in tab.results.items()}

    def csv_rows(self, tab: RecallTable, label: str, drop: str) -> list[list]:
        """One per-query CSV row per query (columns: :meth:`csv_columns`)."""
        return [[label, drop, f.seq, f.frame, f"{f.xy[0]:.3f}", f"{f.xy[1]:.3f}",
                 *(int(tab.results[t].first_match_rank[i]) for t in self.thresholds),
                 int(tab.top1[i]), f"{tab.top1_distance[i]:.2f}", f"{tab.nearest_distance[i]:.2f}"]
                for i, f in enumerate(self.queries)]

    def curve(self, tab: RecallTable) -> np.ndarray:
        """Recall [curve_k] at K = 1..curve_k at the main threshold."""
        return np.array([tab.results[self.main_threshold].recall[k] for k in range(1, self.curve_k + 1)])

    def chance(self, first: RecallTable) -> tuple[dict, dict]:
        """(chance per threshold {t: {k: %, and the K of R@1%}}, its table row): what a random ranking gets
        on this database (high on consecutive frames), beside the first table's query counts."""
        k1 = first.k_one_percent
        chance = {f"{t:g}": chance_recall(self.q_xy, self.d_xy, sorted(set(self.table_ks) | {k1}), t)
                  for t in self.thresholds}
        row = {"maptype": "chance", "drop": "random ranking", "thresholds": {
            f"{t:g}": {"recall": {k: chance[f"{t:g}"][k] for k in self.ks}, "R@1%": chance[f"{t:g}"][k1],
                       "queries": first.results[t].queries} for t in self.thresholds}}
        return chance, row

    def chance_metrics(self, chance: dict, first: RecallTable) -> dict:
        """The chance block of metrics.json."""
        k1 = first.k_one_percent
        return {t: {"recall": {k: c[k] for k in self.ks}, "R@1%": c[k1]} for t, c in chance.items()}

    def chance_curve(self, chance: dict) -> np.ndarray:
        return np.array([chance[f"{self.main_threshold:g}"][k] for k in range(1, self.curve_k + 1)])

    def examples(self, tab: RecallTable, maptype: str, n: int) -> list[dict]:
        """Evenly spaced queries with their top-5 tiles (path, metres from the query) for the examples
        figure."""
        picks = np.unique(np.linspace(0, len(self.queries) - 1, max(1, min(n, len(self.queries)))).round().astype(int))
        out = []
        for i in picks:
            f = self.queries[i]
            rank = int(tab.results[self.main_threshold].first_match_rank[i])
            top = [(self.db_items[j].tiles[maptype], float(np.linalg.norm(self.q_xy[i] - self.d_xy[j])))
                   for j in tab.topk[i, :5] if j >= 0]
            out.append({"image": f.image, "lidar": f.lidar, "image_format": f.image_format,
                        "lidar_format": f.lidar_format, "top": top,
                        "label": f"{f.seq} #{f.frame} (rank {rank or '>' + str(tab.depth)})"})
        return out

    def counts(self, first: RecallTable) -> dict:
        """The counts block of metrics.json."""
        return {"queries": len(self.queries), "database": len(self.db_items), "drives": len(np.unique(self.q_seq)),
                "queries_with_positive": {f"{t:g}": int(first.results[t].queries) for t in self.thresholds}}
