"""A baseline with no map (issue 7): histograms of descriptors and distances, logistic regression.

Shape legend: N points of one shape, K descriptor channels, b bins per histogram,
F = (K + 1) * b histogram features per shape, S shapes.

What the metric alignment layer adds is judged against this: each shape becomes a fixed-length
vector without any correspondence to a grid,

- one histogram per descriptor channel of the *normalised* descriptors (z-scored with the
  training split's statistics, e.g. ``ShapeDataset.with_normalizer(ds.fit_normalizer("train"))``)
  on [-f_range, f_range], values outside clipped into the end bins, each point weighted by its
  area μ_i (so the histogram estimates the descriptor's distribution over the surface, not over
  the sample, which over-represents finely meshed parts);
- one histogram of D's upper-triangle entries D_ij, i < j, on [0, 1] (D has max 1), unweighted
  (a histogram of pairwise distances: the D2 shape distribution of Osada et al. 2002 on the
  sampled points);

each normalised to sum 1 and concatenated, then standardised (per feature, on the training
split) and classified by multinomial logistic regression (scikit-learn).

Shapes are consumed one at a time, so a pass holds one D, whatever the dataset's size.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from gwcnn_repro.errors import GWCNNError, SettingError
from gwcnn_repro.evaluation import accuracy, mean_ap, retrieval_ap

# L-BFGS on ~100-dimensional standardised inputs and 30 classes converges in a few hundred
# steps; the cap only guards against a silent ConvergenceWarning cut-off.
LOGREG_MAX_ITER = 10_000


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def histogram_features(D: Any, mu: Any, f: Any, bins: int = 32, f_range: float = 3.0) -> np.ndarray:
    """The histogram vector of one shape.

    Args:
        D: (N, N) distance matrix with entries in [0, 1] (max-normalised, as prepared).
        mu: (N,) non-negative area weights with a positive sum.
        f: (N, K) descriptors, already z-scored with the training split's statistics.
        bins: b, bins per histogram.
        f_range: descriptor histograms span [-f_range, f_range] (in training stds); values
            beyond fall into the end bins.

    Returns:
        (F,) = ((K + 1) * b,) float64: K μ-weighted descriptor histograms (channel order), then
        the histogram of D's upper triangle; each block of b sums to 1.

    Raises:
        SettingError: bins < 1 or f_range <= 0.
        GWCNNError: wrong shapes, N < 2, non-finite values, negative μ or μ summing to 0.
    """
    if int(bins) != bins or bins < 1:
        raise SettingError(f"bins must be a positive integer, got {bins!r}")
    if not np.isfinite(f_range) or f_range <= 0:
        raise SettingError(f"f_range must be a positive number, got {f_range!r}")
    bins = int(bins)
    D, mu, f = _numpy(D), _numpy(mu), _numpy(f)
    if mu.ndim != 1 or mu.shape[0] < 2:
        raise GWCNNError(f"mu must be (N,) with N >= 2, got shape {mu.shape}")
    n = mu.shape[0]
    if D.shape != (n, n):
        raise GWCNNError(f"D must be ({n}, {n}) for {n} points, got shape {D.shape}")
    if f.ndim != 2 or f.shape[0] != n or f.shape[1] < 1:
        raise GWCNNError(f"f must be ({n}, K) with K >= 1, got shape {f.shape}")
    for name, a in (("D", D), ("mu", mu), ("f", f)):
        if not np.all(np.isfinite(a)):
            raise GWCNNError(f"{name} contains NaN or inf")
    if np.any(mu < 0) or mu.sum() <= 0:
        raise GWCNNError("mu must be non-negative with a positive sum")

    edges_f = np.linspace(-f_range, f_range, bins + 1)
    fc = np.clip(f, -f_range, f_range)  # the right edge is inside np.histogram's last bin
    blocks = [np.histogram(fc[:, c], bins=edges_f, weights=mu)[0] for c in range(f.shape[1])]
    iu = np.triu_indices(n, k=1)
    blocks.append(np.histogram(np.clip(D[iu], 0.0, 1.0), bins=bins, range=(0.0, 1.0))[0])
    return np.concatenate([b / b.sum() for b in blocks])


def _unpack(item: Any) -> tuple[Any, Any, Any, int]:
    if hasattr(item, "D") and hasattr(item, "mu") and hasattr(item, "features"):
        return item.D, item.mu, item.features, int(item.label)
    try:
        D, mu, f, label = item
    except (TypeError, ValueError) as e:
        raise GWCNNError(
            "each item must have .D, .mu, .features, .label (a ShapeItem) or be a "
            f"(D, mu, features, label) tuple, got {type(item).__name__}"
        ) from e
    return D, mu, f, int(label)


def histogram_matrix(
    items: Iterable[Any],
    bins: int = 32,
    f_range: float = 3.0,
    progress: bool = False,
    desc: str = "histograms",
) -> tuple[np.ndarray, np.ndarray]:
    """Histogram vectors of a stream of shapes, read one at a time.

    Args:
        items: ``ShapeItem``s (a ``ShapeDataset``, whose features must be normalised) or
            ``(D, mu, features, label)`` tuples of numpy arrays or tensors.
        bins, f_range: as in :func:`histogram_features`.
        progress: show a tqdm bar.
        desc: the bar's label.

    Returns:
        ``(X, y)``: (S, F) float64 histogram vectors and (S,) int64 labels.

    Raises:
        SettingError: a ``ShapeDataset`` without a normaliser (its raw descriptors do not fit
            the [-f_range, f_range] bins).
        GWCNNError: an empty stream, a malformed item, or channel counts that differ.
    """
    if getattr(items, "normalizer", "absent") is None:
        raise SettingError(
            "normalizer: the dataset's features are raw; use "
            "ds.with_normalizer(ds.fit_normalizer('train')) so histograms see z-scores"
        )
    rows: list[np.ndarray] = []
    labels: list[int] = []
    total = len(items) if hasattr(items, "__len__") else None
    for item in tqdm(items, total=total, desc=desc, unit="shape", disable=not progress):
        D, mu, f, label = _unpack(item)
        h = histogram_features(D, mu, f, bins=bins, f_range=f_range)
        if rows and h.shape != rows[0].shape:
            raise GWCNNError(
                f"shape {len(rows)} has {h.shape[0] // bins - 1} descriptor channels, the "
                f"first had {rows[0].shape[0] // bins - 1}"
            )
        rows.append(h)
        labels.append(label)
    if not rows:
        raise GWCNNError("no shapes to build histograms from")
    return np.stack(rows), np.asarray(labels, dtype=np.int64)


@dataclass(frozen=True)
class HistogramBaseline:
    """A fitted histogram baseline.

    Attributes:
        scaler: the ``StandardScaler`` fitted on the training histograms.
        classifier: the fitted ``LogisticRegression``.
        n_features: F, the histogram vector's length.
    """

    scaler: Any
    classifier: Any
    n_features: int

    def transform(self, X: Any) -> np.ndarray:
        """(S, F) histograms -> (S, F) standardised vectors (the descriptors used for retrieval)."""
        x = _check_X(X, self.n_features)
        return self.scaler.transform(x)

    def predict(self, X: Any) -> np.ndarray:
        """(S, F) histograms -> (S,) int64 predicted labels."""
        return self.classifier.predict(self.transform(X)).astype(np.int64)


def _check_X(X: Any, n_features: int | None = None) -> np.ndarray:
    x = _numpy(X)
    if x.ndim != 2 or x.shape[0] < 1:
        raise GWCNNError(f"X must be (S, F) with S >= 1, got shape {x.shape}")
    if n_features is not None and x.shape[1] != n_features:
        raise GWCNNError(f"X has {x.shape[1]} features, the baseline was fitted on {n_features}")
    if not np.all(np.isfinite(x)):
        raise GWCNNError("X contains NaN or inf")
    return x


def fit_histogram_baseline(
    train_X: Any, train_y: Any, C: float = 1.0, seed: int = 0
) -> HistogramBaseline:
    """Standardise the training histograms and fit a multinomial logistic regression.

    Args:
        train_X: (S, F) histogram vectors (:func:`histogram_matrix`).
        train_y: (S,) class labels, at least two classes.
        C: inverse L2 regularisation strength of ``LogisticRegression``.
        seed: its ``random_state`` (L-BFGS is deterministic; kept for solvers that are not).

    Raises:
        SettingError: C <= 0.
        GWCNNError: bad shapes, non-finite values, or a single class.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    if not np.isfinite(C) or C <= 0:
        raise SettingError(f"C must be a positive number, got {C!r}")
    x = _check_X(train_X)
    y = np.asarray(train_y)
    if y.shape != (x.shape[0],):
        raise GWCNNError(f"train_y must be ({x.shape[0]},), got shape {y.shape}")
    if np.unique(y).size < 2:
        raise GWCNNError("the training set needs at least two classes")
    scaler = StandardScaler().fit(x)
    clf = LogisticRegression(C=float(C), max_iter=LOGREG_MAX_ITER, random_state=int(seed))
    clf.fit(scaler.transform(x), y.astype(np.int64))
    return HistogramBaseline(scaler=scaler, classifier=clf, n_features=x.shape[1])


@dataclass(frozen=True)
class BaselineResult:
    """The baseline measured on a test set.

    Attributes:
        accuracy: test accuracy in [0, 1].
        retrieval_map: test-set retrieval mAP on ``test_features`` (NaN when no test class has
            two shapes).
        predictions: (S_test,) predicted labels.
        query_ap: (S_test,) each test shape's AP as a retrieval query (NaN where its class has
            no other test shape); ``retrieval_map`` is their mean.
        labels: (S_test,) true labels.
        test_features: (S_test, F) standardised histogram vectors (the stand-in for the CNN's
            penultimate layer).
        model: the fitted :class:`HistogramBaseline`.
    """

    accuracy: float
    retrieval_map: float
    predictions: np.ndarray
    labels: np.ndarray
    test_features: np.ndarray
    model: HistogramBaseline
    query_ap: np.ndarray | None = None


def run_histogram_baseline(
    train: Iterable[Any],
    test: Iterable[Any],
    bins: int = 32,
    f_range: float = 3.0,
    C: float = 1.0,
    seed: int = 0,
    progress: bool = False,
) -> BaselineResult:
    """Fit on ``train``, measure on ``test``: accuracy and retrieval mAP.

    Args:
        train, test: shape streams as :func:`histogram_matrix` takes (e.g.
            ``ds.split("train")`` and ``ds.split("test")`` of a normalised ``ShapeDataset``);
            each is read once, one shape at a time.
        bins, f_range: as in :func:`histogram_features`.
        C, seed: as in :func:`fit_histogram_baseline`.
        progress: tqdm bars over the shapes.

    Returns:
        A :class:`BaselineResult`.
    """
    x_tr, y_tr = histogram_matrix(train, bins, f_range, progress, desc="train histograms")
    x_te, y_te = histogram_matrix(test, bins, f_range, progress, desc="test histograms")
    model = fit_histogram_baseline(x_tr, y_tr, C=C, seed=seed)
    feats = model.transform(x_te)
    pred = model.classifier.predict(feats).astype(np.int64)
    _, counts = np.unique(y_te, return_counts=True)
    ap = retrieval_ap(feats, y_te) if np.any(counts > 1) else np.full(len(y_te), np.nan)
    return BaselineResult(
        accuracy=accuracy(pred, y_te),
        retrieval_map=mean_ap(ap) if np.any(counts > 1) else float("nan"),
        predictions=pred,
        labels=y_te,
        test_features=feats,
        model=model,
        query_ap=ap,
    )
