"""Classification and retrieval metrics of the paper's tables (§5: accuracy %, retrieval mAP).

Shape legend: N shapes (test set), d descriptor dimension (e.g. the penultimate layer), C classes,
Q queries in one block of the retrieval computation.

Inputs are numpy arrays (or anything ``np.asarray`` takes: lists, CPU tensors). Bad inputs raise
``GWCNNError`` (a ``ValueError``) naming the argument; a bad setting raises ``SettingError``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from gwcnn_repro.errors import GWCNNError, SettingError

# Distance entries per block of queries in retrieval_map: bounds its memory (~8 arrays of this
# many 8-byte values, ~270 MB) whatever N is.
MAP_BLOCK_ENTRIES = 4_000_000


def _labels(x: object, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise GWCNNError(f"{name} must be a 1-d array of class indices, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise GWCNNError(f"{name} has {a.shape[0]} entries, expected {n}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if (
            not np.issubdtype(a.dtype, np.floating)
            or not np.all(np.isfinite(a))
            or np.any(a != np.round(a))
        ):
            raise GWCNNError(f"{name} must hold integer class indices, got dtype {a.dtype}")
    return a.astype(np.int64)


def accuracy(pred: object, labels: object) -> float:
    """Fraction of correct predictions.

    Args:
        pred: (N,) predicted class indices.
        labels: (N,) true class indices.

    Returns:
        A float in [0, 1] (multiply by 100 for the paper's %).

    Raises:
        GWCNNError: not 1-d, different lengths, empty, or not integer-valued.
    """
    y = _labels(labels, "labels")
    p = _labels(pred, "pred", y.shape[0])
    if y.size == 0:
        raise GWCNNError("accuracy of an empty set is undefined")
    return float(np.mean(p == y))


def confusion_matrix(pred: object, labels: object, n_classes: int) -> np.ndarray:
    """Counts of (true, predicted) pairs.

    Args:
        pred: (N,) predicted class indices in [0, n_classes).
        labels: (N,) true class indices in [0, n_classes).
        n_classes: C.

    Returns:
        (C, C) int64: entry [i, j] counts shapes of true class i predicted as j (rows true,
        columns predicted; the diagonal holds the correct ones).

    Raises:
        SettingError: n_classes < 1.
        GWCNNError: bad shapes, or a label outside [0, n_classes).
    """
    if int(n_classes) != n_classes or n_classes < 1:
        raise SettingError(f"n_classes must be a positive integer, got {n_classes!r}")
    n_classes = int(n_classes)
    y = _labels(labels, "labels")
    p = _labels(pred, "pred", y.shape[0])
    for name, a in (("labels", y), ("pred", p)):
        if a.size and (a.min() < 0 or a.max() >= n_classes):
            raise GWCNNError(
                f"{name} must lie in [0, {n_classes}), got range [{a.min()}, {a.max()}]"
            )
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (y, p), 1)
    return cm


def retrieval_map(features: object, labels: object) -> float:
    """Mean average precision of shape retrieval by Euclidean distance (paper §5, Tables 1-4):
    the mean of :func:`retrieval_ap` over the queries that have one.

    Raises:
        GWCNNError: as :func:`retrieval_ap`.
    """
    return mean_ap(retrieval_ap(features, labels))


def mean_ap(ap: np.ndarray) -> float:
    """The mAP of :func:`retrieval_ap`'s per-query terms: their mean over the queries with an
    AP (not NaN)."""
    ap = np.asarray(ap, dtype=np.float64)
    keep = ~np.isnan(ap)
    if not keep.any():
        raise GWCNNError("no query has an AP: the mAP is undefined")
    return float(ap[keep].sum() / int(np.count_nonzero(keep)))


def retrieval_ap(features: object, labels: object) -> np.ndarray:
    """Average precision of each shape as a retrieval query by Euclidean distance (the terms of
    :func:`retrieval_map`; a report resamples them for an interval over the test shapes).

    Each shape queries all the *other* shapes, ranked by the Euclidean distance between their
    descriptors (the penultimate layer in the paper); a retrieved shape is relevant when it has
    the query's label. The average precision of one query is

        AP = (1/P) * sum over relevant retrieved shapes r of precision@(rank of r),

    with P the number of other shapes of the query's class. Shapes at exactly the same distance
    from the query form one tie group and all count as retrieved together: a relevant shape in a
    group gets the precision at the group's end. That is how scikit-learn's
    ``average_precision_score(same_label, -distances)`` treats tied scores (one threshold per
    distinct score), so the value matches it query by query and does not depend on the order in
    which tied shapes are stored.

    A query whose class has no other member (P = 0) has no defined AP: its entry is NaN, and
    :func:`retrieval_map`'s mean runs over the remaining queries.

    Args:
        features: (N, d) finite descriptors, N >= 2.
        labels: (N,) class indices (any integers).

    Returns:
        (N,) float64: each query's AP in [0, 1], NaN where P = 0.

    Raises:
        GWCNNError: bad shapes or non-finite features, or no class with two members (every
            query would be skipped).
    """
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2:
        raise GWCNNError(f"features must be (N, d), got shape {x.shape}")
    n = x.shape[0]
    y = _labels(labels, "labels", n)
    if n < 2:
        raise GWCNNError(f"retrieval needs at least 2 shapes, got {n}")
    if not np.all(np.isfinite(x)):
        raise GWCNNError("features contain NaN or inf")
    _, inverse, counts = np.unique(y, return_inverse=True, return_counts=True)
    n_pos = counts[inverse] - 1  # (N,) other shapes of each query's class
    if not np.any(n_pos > 0):
        raise GWCNNError("no class has two shapes: every retrieval query would be skipped")

    block = max(1, MAP_BLOCK_ENTRIES // n)
    ranks = np.arange(1, n, dtype=np.float64)  # (N-1,) number retrieved through each position
    out = np.full(n, np.nan)
    for start in range(0, n, block):
        q = np.arange(start, min(n, start + block))  # (Q,)
        # cdist sums (u - v)^2 per pair, so equal distances are bitwise equal, as the ties need.
        dist = cdist(x[q], x)  # (Q, N)
        dist[np.arange(q.size), q] = np.inf  # the query itself sorts last and is dropped
        order = np.argsort(dist, axis=1, kind="stable")[:, :-1]  # (Q, N-1)
        d_sorted = np.take_along_axis(dist, order, axis=1)
        rel = y[order] == y[q, None]  # (Q, N-1)
        cum_tp = np.cumsum(rel, axis=1, dtype=np.float64)
        # The last position of each tie group; every member of a group takes its group's end.
        is_end = np.ones_like(rel)
        is_end[:, :-1] = d_sorted[:, 1:] != d_sorted[:, :-1]
        end = np.where(is_end, np.arange(n - 1), n - 1)
        end = np.minimum.accumulate(end[:, ::-1], axis=1)[:, ::-1]  # (Q, N-1)
        precision = np.take_along_axis(cum_tp, end, axis=1) / ranks[end]
        p = n_pos[q]
        keep = p > 0
        out[q[keep]] = (rel * precision).sum(axis=1)[keep] / p[keep]
    return out
