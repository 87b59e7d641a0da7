"""Place-recognition scores: ground truth by distance, Recall@N, precision-recall curves.

Everything here is pure numpy on plain arrays: positions in metres (UTM easting,
northing), ranked database indices per query, similarities of the best match.

Ground truth
    A database place is a *positive* of a query when it lies within ``radius_m``
    metres of the query (Euclidean distance of the UTM coordinates). The default
    radius is 70 m (Brisbane-Event-VPR / DDD17 evaluations with NetVLAD); 25 m is the
    common choice elsewhere in VPR. Queries without any positive cannot be right or
    wrong at retrieval: Recall@N leaves them out of its denominator and counts them
    (:attr:`RecallAtN.n_without_positive`).

Precision-recall, two conventions (both consider only each query's best match,
accepted when its similarity is at least a threshold ``tau``, swept over every
distinct best-match similarity from high to low):

``threshold-sweep`` (:func:`pr_curve_threshold`)
    The counting of the Brisbane-Event-VPR authors' evaluation: an accepted correct
    best match is a true positive, an accepted wrong one a false positive, a rejected
    correct one a false negative (a rejected wrong one a true negative). Recall is
    ``TP / (TP + FN)``, so it is relative to the queries whose best match is correct
    and reaches 1 when every match is accepted, where precision equals Recall@1 over
    all queries.
``single-best-match`` (:func:`pr_curve_single_best`)
    The convention of the VPR tutorial of Schubert et al. (2023): recall is
    ``TP / (queries that have a positive)``, so it ends at Recall@1; a query without a
    positive can only add false positives.

Each curve starts at the point (recall 0, precision 1); its AUC is the trapezoidal
area under precision over recall, and ``recall_at_100_precision`` is the largest
recall reached with no false positive.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_NS",
    "DEFAULT_RADIUS_M",
    "RecallAtN",
    "PRCurve",
    "distances_m",
    "ground_truth",
    "recall_at_n",
    "best_match_correct",
    "pr_curve_threshold",
    "pr_curve_single_best",
]

#: The N of Recall@N reported by default.
DEFAULT_NS: tuple[int, ...] = (1, 5, 10, 20)
#: Default ground-truth radius, metres.
DEFAULT_RADIUS_M = 70.0


def _xy(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2) easting, northing in metres, found shape {a.shape}")
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise ValueError(f"{name} row {bad} is not finite ({a[bad].tolist()})")
    return a


def distances_m(query_xy: np.ndarray, db_xy: np.ndarray) -> np.ndarray:
    """Euclidean distances, metres, float64 (Q, N), between (Q, 2) and (N, 2) positions."""
    q, d = _xy(query_xy, "query_xy"), _xy(db_xy, "db_xy")
    return np.sqrt(((q[:, None, :] - d[None, :, :]) ** 2).sum(-1))


def ground_truth(query_xy: np.ndarray, db_xy: np.ndarray, *, radius_m: float = DEFAULT_RADIUS_M,
                 block: int = 4096) -> list[np.ndarray]:
    """Database indices within ``radius_m`` of each query.

    Parameters
    ----------
    query_xy, db_xy
        Positions, metres, (Q, 2) and (N, 2) (UTM easting, northing).
    radius_m
        Ground-truth radius, metres (a place at exactly ``radius_m`` counts).
    block
        Queries per block of the distance computation (memory is ``block * N`` floats).

    Returns
    -------
    list of numpy.ndarray
        Q arrays of int64 indices into the database, increasing.
    """
    if not radius_m > 0:
        raise ValueError(f"radius_m must be positive, found {radius_m}")
    q, d = _xy(query_xy, "query_xy"), _xy(db_xy, "db_xy")
    out: list[np.ndarray] = []
    r2 = float(radius_m) ** 2
    for start in range(0, len(q), block):
        part = q[start:start + block]
        d2 = ((part[:, None, :] - d[None, :, :]) ** 2).sum(-1)
        out.extend(np.flatnonzero(row <= r2).astype(np.int64) for row in d2)
    return out


def _as_gt(gt: list[np.ndarray] | np.ndarray, n_queries: int) -> list[np.ndarray]:
    if isinstance(gt, np.ndarray) and gt.dtype == bool:
        if gt.ndim != 2 or gt.shape[0] != n_queries:
            raise ValueError(f"a boolean ground truth must be (Q, N) with Q = {n_queries}, found {gt.shape}")
        return [np.flatnonzero(row) for row in gt]
    gt = list(gt)
    if len(gt) != n_queries:
        raise ValueError(f"ground truth has {len(gt)} entries for {n_queries} queries")
    return [np.asarray(g, dtype=np.int64).ravel() for g in gt]


@dataclass(frozen=True)
class RecallAtN:
    """Recall@N of one query set.

    Attributes
    ----------
    ns
        The N values.
    recall
        float64 (len(ns),): fraction of the queries that have a positive whose top N
        matches hold at least one positive (NaN when no query has a positive).
    n_queries
        All queries.
    n_with_positive, n_without_positive
        Queries with and without any database place within the radius; only the
        first are in the denominator.
    """

    ns: tuple[int, ...]
    recall: np.ndarray
    n_queries: int
    n_with_positive: int
    n_without_positive: int

    def __getitem__(self, n: int) -> float:
        """Recall@``n``."""
        try:
            return float(self.recall[self.ns.index(n)])
        except ValueError:
            raise KeyError(f"Recall@{n} was not computed; available: {list(self.ns)}") from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "recall": {str(n): float(r) for n, r in zip(self.ns, self.recall)},
            "n_queries": self.n_queries,
            "n_with_positive": self.n_with_positive,
            "n_without_positive": self.n_without_positive,
        }


def recall_at_n(ranked: np.ndarray, gt: list[np.ndarray] | np.ndarray, *, ns: tuple[int, ...] = DEFAULT_NS
                ) -> RecallAtN:
    """Recall@N from ranked retrievals.

    Parameters
    ----------
    ranked
        int (Q, K): database indices per query, best first (K >= max(ns) is not
        required: with fewer columns, Recall@N for N > K uses all K). Entries of -1
        (no result) never match.
    gt
        Ground truth: a list of Q index arrays (:func:`ground_truth`) or a boolean
        (Q, N) matrix.
    ns
        The N values, positive.

    Returns
    -------
    RecallAtN
    """
    ranked = np.asarray(ranked)
    if ranked.ndim != 2 or not np.issubdtype(ranked.dtype, np.integer):
        raise ValueError(f"ranked must be an integer (Q, K) array, found {ranked.dtype} {ranked.shape}")
    ns = tuple(int(n) for n in ns)
    if not ns or min(ns) < 1:
        raise ValueError(f"ns must be positive integers, found {ns}")
    gt = _as_gt(gt, ranked.shape[0])
    has = np.array([len(g) > 0 for g in gt], dtype=bool)
    # rank (0-based) of the first positive among the results; never found: no N reaches it
    first = np.full(len(gt), np.iinfo(np.int64).max, dtype=np.int64)
    for i, g in enumerate(gt):
        if len(g):
            hit = np.flatnonzero(np.isin(ranked[i], g) & (ranked[i] >= 0))
            if len(hit):
                first[i] = hit[0]
    n_pos = int(has.sum())
    recall = np.array([np.count_nonzero(first[has] < n) / n_pos if n_pos else np.nan for n in ns])
    return RecallAtN(ns, recall, len(gt), n_pos, len(gt) - n_pos)


def best_match_correct(best: np.ndarray, gt: list[np.ndarray] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(correct, has_positive)``, bool (Q,) each: whether each query's best match
    (int (Q,), database index) is one of its positives, and whether it has any."""
    best = np.asarray(best).ravel()
    gt = _as_gt(gt, len(best))
    correct = np.array([bool(np.isin(b, g)) for b, g in zip(best.tolist(), gt)], dtype=bool)
    has = np.array([len(g) > 0 for g in gt], dtype=bool)
    return correct, has


@dataclass(frozen=True)
class PRCurve:
    """A precision-recall curve of best matches.

    Attributes
    ----------
    convention
        ``"threshold-sweep"`` or ``"single-best-match"`` (see the module notes).
    precision, recall
        float64 (M + 1,): the point (recall 0, precision 1) and then one point per
        distinct threshold, from the highest similarity to the lowest.
    thresholds
        float64 (M + 1,): the similarity ``tau`` of each point (``+inf`` for the first).
    auc
        Trapezoidal area under precision over recall.
    recall_at_100_precision
        Largest recall of a point with precision 1.
    """

    convention: str
    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray
    auc: float
    recall_at_100_precision: float

    def to_dict(self, *, points: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "convention": self.convention,
            "auc": self.auc,
            "recall_at_100_precision": self.recall_at_100_precision,
        }
        if points:
            out["precision"] = self.precision.tolist()
            out["recall"] = self.recall.tolist()
            out["thresholds"] = [None if not np.isfinite(t) else float(t) for t in self.thresholds]
        return out


def _sweep(similarity: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thresholds (distinct similarities, decreasing) and the TP, FP counts at each."""
    s = np.asarray(similarity, dtype=np.float64).ravel()
    c = np.asarray(correct, dtype=bool).ravel()
    if len(s) != len(c):
        raise ValueError(f"similarity has {len(s)} entries, correct has {len(c)}")
    if len(s) == 0:
        raise ValueError("a precision-recall curve needs at least one query")
    if np.isnan(s).any():
        raise ValueError(f"similarity {int(np.flatnonzero(np.isnan(s))[0])} is NaN")
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # last query of each tie group
    tp = np.cumsum(c)[last]
    fp = (last + 1) - tp
    return s[last], tp.astype(np.float64), fp.astype(np.float64)


def _curve(convention: str, thresholds: np.ndarray, precision: np.ndarray, recall: np.ndarray) -> PRCurve:
    precision = np.r_[1.0, precision]
    recall = np.r_[0.0, recall]
    thresholds = np.r_[np.inf, thresholds]
    auc = float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2.0))
    perfect = precision >= 1.0
    r100 = float(recall[perfect].max())
    return PRCurve(convention, precision, recall, thresholds, auc, r100)


def pr_curve_threshold(similarity: np.ndarray, correct: np.ndarray) -> PRCurve:
    """Precision-recall of thresholded best matches, ``threshold-sweep`` counting.

    Parameters
    ----------
    similarity
        float (Q,): similarity of each query's best match (higher is more similar).
    correct
        bool (Q,): whether the best match is a positive (:func:`best_match_correct`).

    Returns
    -------
    PRCurve
        Recall relative to the correctly matched queries (see the module notes). With
        no correct match at all, recall is 0 everywhere.
    """
    thresholds, tp, fp = _sweep(similarity, correct)
    n_correct = float(np.count_nonzero(correct))
    precision = tp / (tp + fp)
    recall = tp / n_correct if n_correct else np.zeros_like(tp)
    return _curve("threshold-sweep", thresholds, precision, recall)


def pr_curve_single_best(similarity: np.ndarray, correct: np.ndarray, has_positive: np.ndarray) -> PRCurve:
    """Precision-recall of the single best match per query (Schubert et al., 2023).

    Parameters
    ----------
    similarity, correct
        As for :func:`pr_curve_threshold`.
    has_positive
        bool (Q,): whether each query has any positive in the database.

    Returns
    -------
    PRCurve
        Recall relative to the queries that have a positive; it ends at Recall@1.
    """
    has = np.asarray(has_positive, dtype=bool).ravel()
    c = np.asarray(correct, dtype=bool).ravel()
    if len(has) != len(c):
        raise ValueError(f"has_positive has {len(has)} entries, correct has {len(c)}")
    if np.any(c & ~has):
        raise ValueError("a query without positives cannot have a correct best match")
    thresholds, tp, fp = _sweep(similarity, c)
    n_pos = float(np.count_nonzero(has))
    precision = tp / (tp + fp)
    recall = tp / n_pos if n_pos else np.zeros_like(tp)
    return _curve("single-best-match", thresholds, precision, recall)
