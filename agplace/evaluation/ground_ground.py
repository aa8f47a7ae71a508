"""The ground-ground protocol (the paper's Table 3, the Oxford RobotCar benchmark of PointNetVLAD and
MinkLoc++): query drives searched against database drives, both described by the ground model; no
aerial tile is involved.

For every pair (query drive a, database drive b) with a != b, a's queries are searched among b's frames
only. A query is correct at K when one of its top-K database frames lies within the threshold (25 m in
the paper) of it; queries without any frame of b that close are left out of that pair. Per pair this
gives R@K and R@1% (K = max(1, round(1 % of b's frames)), halves rounded up); AR@K and AR@1% are their
means over the pairs with at least one counted query. By default every drive of the split is a query
drive and a database drive (the benchmark's all-against-all); ``query_drives`` / ``db_drives`` restrict
either side.

The database is described with both sensors (a map made beforehand); a ``drop`` (camera or LiDAR
failing) applies to the queries.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agplace.retrieval.metrics import RecallTable, _one_percent_k, chance_recall, recall_table


def drive_pairs(available: Sequence[str], query_drives: Sequence[str] | None,
                db_drives: Sequence[str] | None, split: str = "") -> list[tuple[str, str]]:
    """The (query drive, database drive) pairs, a != b, in the order given (default: every drive of the
    split, sorted, on both sides). ValueError for a drive the split lacks or no pair at all."""
    avail = sorted(set(available))
    where = f"the {split} split" if split else "the queries"
    for name, drives in (("--query-drives", query_drives), ("--db-drives", db_drives)):
        missing = [d for d in (drives or []) if d not in avail]
        if missing:
            raise ValueError(f"{name} {', '.join(missing)}: not a drive of {where} (drives: {', '.join(avail)})")
    q = list(dict.fromkeys(query_drives)) if query_drives else avail
    d = list(dict.fromkeys(db_drives)) if db_drives else avail
    pairs = [(a, b) for a in q for b in d if a != b]
    if not pairs:
        raise ValueError(f"no (query drive, database drive) pair of different drives: query drives {', '.join(q)}, "
                         f"database drives {', '.join(d)}")
    return pairs


@dataclass
class PairResult:
    """One (query drive, database drive) pair: ``query_index`` [n] and ``db_index`` [m] into the frames
    described, and the pair's :class:`~agplace.retrieval.metrics.RecallTable` (its database indices are
    local: ``db_index[table.top1]`` is the frame)."""

    query_seq: str
    db_seq: str
    query_index: np.ndarray = field(repr=False)
    db_index: np.ndarray = field(repr=False)
    table: RecallTable = field(repr=False)


@dataclass
class GroundGroundResult:
    """Every pair of one sensor condition, and their averages per threshold."""

    ks: tuple[int, ...]
    thresholds: tuple[float, ...]
    pairs: list[PairResult]

    def average(self, threshold: float) -> dict:
        """{"AR@K": {k: %}, "AR@1%": %, "pairs_counted", "queries"} at ``threshold``: means over the pairs
        with at least one counted query (NaN when none)."""
        counted = [p for p in self.pairs if p.table.results[threshold].queries > 0]

        def mean(values):
            return float(np.mean(values)) if counted else float("nan")

        return {"AR@K": {k: mean([p.table.results[threshold].recall[k] for p in counted]) for k in self.ks},
                "AR@1%": mean([p.table.results[threshold].recall_at_1_percent for p in counted]),
                "pairs_counted": len(counted),
                "queries": int(sum(p.table.results[threshold].queries for p in self.pairs))}

    def curve(self, threshold: float, depth: int) -> np.ndarray:
        """AR@K for K = 1..depth (needs ``depth`` in ``ks``' range of the tables)."""
        counted = [p for p in self.pairs if p.table.results[threshold].queries > 0]
        if not counted:
            return np.full(depth, np.nan)
        return np.array([np.mean([p.table.results[threshold].recall[k] for p in counted])
                         for k in range(1, depth + 1)])


def ground_ground_recall(query_desc, db_desc, query_xy, db_xy, query_seq, db_seq,
                         pairs: Sequence[tuple[str, str]], ks: Sequence[int] = (1,),
                         thresholds: Sequence[float] = (25.0,), backend: str = "auto") -> GroundGroundResult:
    """Per pair (a, b): the queries of drive a (``query_seq == a``) searched among the database entries of
    drive b (``db_seq == b``), exact search; recall at every K of ``ks`` and R@1% at every threshold.

    query_desc [Nq, C], db_desc [Nd, C], query_xy [Nq, 2], db_xy [Nd, 2] metres, query_seq [Nq], db_seq [Nd]
    drive labels. The same frame may be a query and a database entry (its own drive is never searched)."""
    qs, ds = np.asarray(query_seq).astype(str), np.asarray(db_seq).astype(str)
    q, d = np.asarray(query_desc, np.float32), np.asarray(db_desc, np.float32)
    q_xy, d_xy = np.asarray(query_xy, np.float64), np.asarray(db_xy, np.float64)
    out = []
    for a, b in pairs:
        qi, di = np.flatnonzero(qs == a), np.flatnonzero(ds == b)
        if len(qi) == 0 or len(di) == 0:
            raise ValueError(f"pair {a} -> {b}: {len(qi)} queries, {len(di)} database frames")
        tab = recall_table(q[qi], d[di], q_xy[qi], d_xy[di], ks=ks, thresholds=thresholds, backend=backend)
        out.append(PairResult(a, b, qi, di, tab))
    return GroundGroundResult(tuple(sorted({int(k) for k in ks})), tuple(float(t) for t in thresholds), out)


def chance_average(query_xy, db_xy, query_seq, db_seq, pairs, ks, thresholds) -> dict:
    """What a random ranking gets, averaged over the pairs as AR is: {threshold: {"AR@K": {k: %},
    "AR@1%": %}} (hypergeometric expectation per pair, :func:`~agplace.retrieval.metrics.chance_recall`)."""
    qs, ds = np.asarray(query_seq).astype(str), np.asarray(db_seq).astype(str)
    out = {}
    for t in thresholds:
        per_k: dict[int, list[float]] = {k: [] for k in ks}
        one = []
        for a, b in pairs:
            qi, di = np.flatnonzero(qs == a), np.flatnonzero(ds == b)
            k1 = _one_percent_k(len(di))
            c = chance_recall(np.asarray(query_xy)[qi], np.asarray(db_xy)[di], sorted(set(ks) | {k1}), t)
            if np.isnan(c[k1]):
                continue
            for k in ks:
                per_k[k].append(c[k])
            one.append(c[k1])
        out[f"{t:g}"] = {"AR@K": {k: float(np.mean(v)) if v else float("nan") for k, v in per_k.items()},
                         "AR@1%": float(np.mean(one)) if one else float("nan")}
    return out


def result_fields(res: GroundGroundResult, report_ks: Sequence[int]) -> dict:
    """metrics.json's block of one sensor condition: per threshold the averages and every pair."""
    out = {}
    for t in res.thresholds:
        avg = res.average(t)
        out[f"{t:g}"] = {
            "AR@K": {k: avg["AR@K"][k] for k in report_ks}, "AR@1%": avg["AR@1%"],
            "pairs_counted": avg["pairs_counted"], "queries": avg["queries"],
            "pairs": [{"query_seq": p.query_seq, "db_seq": p.db_seq, "queries": int(p.table.results[t].queries),
                       "without_positive": int(p.table.results[t].without_positive), "database": int(p.table.database),
                       "k_one_percent": int(p.table.k_one_percent),
                       "R@K": {k: p.table.results[t].recall[k] for k in report_ks},
                       "R@1%": p.table.results[t].recall_at_1_percent} for p in res.pairs]}
    return out


def _fmt(v) -> str:
    return "  -  " if v is None or not np.isfinite(v) else f"{v:5.1f}"


def table_text(rows: Sequence[dict], ks: Sequence[int], threshold: float, title: str) -> str:
    """The ground-ground table: one line per sensor condition (AR@K, AR@1%, pairs, queries), then each
    pair's R@1 and R@1% per condition.

    rows: {"label": str, "thresholds": {str(t): result_fields(...)[str(t)]}}."""
    key = f"{threshold:g}"
    head = (f"{'sensors':<16}" + "".join(f" {'AR@' + str(k):>6}" for k in ks) + f" {'AR@1%':>6} {'pairs':>5} "
            f"{'n':>5}")
    lines = [f"{title} (positives within {threshold:g} m; n: queries counted, summed over the pairs)", head,
             "-" * len(head)]
    for r in rows:
        t = r["thresholds"][key]
        n = t.get("queries")
        lines.append(f"{r['label']:<16}" + "".join(f"  {_fmt(t['AR@K'][k])}" for k in ks) + f"  {_fmt(t['AR@1%'])}"
                     f" {t.get('pairs_counted', '-'):>5} {'-' if n is None else n:>5}")
    pair_rows = [r for r in rows if r["thresholds"][key].get("pairs")]
    if pair_rows:
        k0 = min(ks)
        lines += ["", f"per pair (query drive -> database drive): R@{k0} / R@1% (queries counted)"]
        for i, p in enumerate(pair_rows[0]["thresholds"][key]["pairs"]):
            cells = []
            for r in pair_rows:
                q = r["thresholds"][key]["pairs"][i]
                cells.append(f"{r['label']}: {_fmt(q['R@K'][k0])} / {_fmt(q['R@1%'])} ({q['queries']})")
            lines.append(f"  {p['query_seq']} -> {p['db_seq']}: " + "; ".join(cells))
    return "\n".join(lines)


CSV_COLUMNS_HEAD = ("drop", "seq", "frame", "utm_e", "utm_n", "db_seq")


def csv_columns(thresholds: Sequence[float]) -> list[str]:
    return [*CSV_COLUMNS_HEAD, *(f"first_match_rank_{t:g}m" for t in thresholds), "top1_db_frame",
            "top1_distance_m", "nearest_db_distance_m"]


def csv_rows(res: GroundGroundResult, drop: str, queries: Sequence, database: Sequence) -> list[list]:
    """One row per (query, pair): the 1-based rank of the first database frame within each threshold
    (0: none within the searched depth, or no positive), the top-1 frame and its distance."""
    rows = []
    for p in res.pairs:
        tab = p.table
        for j, qi in enumerate(p.query_index.tolist()):
            f = queries[qi]
            top = int(tab.top1[j])
            top_frame = database[int(p.db_index[top])].frame if top >= 0 else ""
            rows.append([drop, f.seq, f.frame, f"{f.xy[0]:.3f}", f"{f.xy[1]:.3f}", p.db_seq,
                         *(int(tab.results[t].first_match_rank[j]) for t in res.thresholds), top_frame,
                         f"{tab.top1_distance[j]:.2f}", f"{tab.nearest_distance[j]:.2f}"])
    return rows
