"""Evaluation metrics against slow scikit-learn references, and smoke tests of the plots."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import average_precision_score
from sklearn.metrics import confusion_matrix as sk_confusion_matrix

from gwcnn_repro.errors import GWCNNError, SettingError
from gwcnn_repro.evaluation import (
    accuracy,
    confusion_matrix,
    plot_confusion,
    plot_image_grid,
    plot_tsne,
    retrieval_ap,
    retrieval_map,
    tsne_embedding,
)

# Both sides sum the same per-query terms in a different order: float64 rounding only.
MAP_ATOL = 1e-12


def ap_reference(features: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Slow reference: one sklearn ``average_precision_score`` per query, self excluded; NaN
    for a query without another shape of its class."""
    x = np.asarray(features, dtype=np.float64)
    aps = np.full(x.shape[0], np.nan)
    for q in range(x.shape[0]):
        others = np.delete(np.arange(x.shape[0]), q)
        rel = labels[others] == labels[q]
        if not rel.any():
            continue
        d = np.sqrt(((x[others] - x[q]) ** 2).sum(axis=1))
        aps[q] = average_precision_score(rel, -d)
    return aps


def map_reference(features: np.ndarray, labels: np.ndarray) -> float:
    return float(np.nanmean(ap_reference(features, labels)))


def test_accuracy_and_confusion_match_sklearn():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 5, 200)
    p = np.where(rng.random(200) < 0.7, y, rng.integers(0, 5, 200))
    assert accuracy(p, y) == pytest.approx(np.mean(p == y))
    cm = confusion_matrix(p, y, 6)
    assert cm.shape == (6, 6) and cm.dtype == np.int64
    np.testing.assert_array_equal(cm, sk_confusion_matrix(y, p, labels=range(6)))
    assert np.trace(cm) == np.sum(p == y) and cm.sum() == 200
    assert confusion_matrix([0, 0, 1], [0, 1, 1], 2).tolist() == [[1, 0], [1, 1]]  # rows: true


@pytest.mark.parametrize(
    "call",
    [
        lambda: accuracy([0, 1], [0, 1, 1]),
        lambda: accuracy([], []),
        lambda: accuracy([[0, 1]], [[0, 1]]),
        lambda: accuracy([0.5, 1], [0, 1]),
        lambda: confusion_matrix([0, 3], [0, 1], 3),
        lambda: confusion_matrix([0, -1], [0, 1], 3),
        lambda: retrieval_map(np.zeros((4, 2)), [0, 1, 2, 3]),  # no class with two members
        lambda: retrieval_map(np.zeros((1, 2)), [0]),
        lambda: retrieval_map(np.zeros(4), [0, 0, 1, 1]),
        lambda: retrieval_map(np.array([[0.0], [np.nan], [1], [2]]), [0, 0, 1, 1]),
        lambda: retrieval_map(np.zeros((4, 2)), [0, 0, 1]),
    ],
)
def test_bad_inputs_raise(call):
    with pytest.raises(GWCNNError):
        call()


def test_bad_n_classes_is_a_setting_error():
    with pytest.raises(SettingError):
        confusion_matrix([0], [0], 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_map_matches_sklearn_on_random_data(seed):
    rng = np.random.default_rng(seed)
    y = rng.integers(0, 6, 80)
    x = rng.normal(size=(80, 7)) + y[:, None] * 0.4
    assert retrieval_map(x, y) == pytest.approx(map_reference(x, y), abs=MAP_ATOL)


@pytest.mark.parametrize("ties", [False, True])
def test_per_query_ap_matches_sklearn_query_by_query(ties):
    rng = np.random.default_rng(7)
    y = rng.integers(0, 5, 50)
    y[0] = 9  # a class of one: its query has no AP
    x = (rng.integers(0, 3, size=(50, 2)).astype(float) if ties
         else rng.normal(size=(50, 4)) + y[:, None] * 0.3)
    ap, ref = retrieval_ap(x, y), ap_reference(x, y)
    assert ap.shape == (50,) and np.isnan(ap[0]) and np.isnan(ref[0])
    np.testing.assert_allclose(ap[1:], ref[1:], rtol=0, atol=MAP_ATOL)
    assert retrieval_map(x, y) == pytest.approx(float(np.nanmean(ap)), abs=MAP_ATOL)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_map_matches_sklearn_with_many_ties(seed):
    rng = np.random.default_rng(seed)
    y = rng.integers(0, 4, 60)
    x = rng.integers(0, 3, size=(60, 2)).astype(float)  # 9 distinct points: ties everywhere
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    assert len(np.unique(d)) < 10  # the case is really tie-heavy
    assert retrieval_map(x, y) == pytest.approx(map_reference(x, y), abs=MAP_ATOL)


def test_map_ties_are_order_independent():
    rng = np.random.default_rng(5)
    y = rng.integers(0, 3, 40)
    x = rng.integers(0, 2, size=(40, 3)).astype(float)
    perm = rng.permutation(40)
    assert retrieval_map(x[perm], y[perm]) == pytest.approx(retrieval_map(x, y), abs=MAP_ATOL)


def test_map_perfect_separation_is_one():
    y = np.repeat(np.arange(5), 4)
    x = y[:, None] * 10.0 + np.random.default_rng(0).normal(scale=0.1, size=(20, 3))
    assert retrieval_map(x, y) == pytest.approx(1.0, abs=MAP_ATOL)


def test_map_all_identical_features():
    # One tie group holding everything: every query's AP is its class's share of the others.
    y = np.array([0, 0, 0, 1, 1, 2])  # class 2 has no other member: skipped
    x = np.ones((6, 4))
    expected = np.mean([2 / 5] * 3 + [1 / 5] * 2)
    assert retrieval_map(x, y) == pytest.approx(expected, abs=MAP_ATOL)
    assert retrieval_map(x, y) == pytest.approx(map_reference(x, y), abs=MAP_ATOL)


def test_map_blocks_do_not_change_the_value(monkeypatch):
    import gwcnn_repro.evaluation.metrics as metrics

    rng = np.random.default_rng(3)
    y = rng.integers(0, 5, 50)
    x = rng.integers(0, 4, size=(50, 2)).astype(float)
    full = retrieval_map(x, y)
    monkeypatch.setattr(metrics, "MAP_BLOCK_ENTRIES", 7 * 50)  # blocks of 7 queries
    assert retrieval_map(x, y) == pytest.approx(full, abs=MAP_ATOL)


def _is_png(path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tsne_embedding_shape_and_small_n():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5))
    emb = tsne_embedding(x, seed=0)
    assert emb.shape == (40, 2) and np.all(np.isfinite(emb))
    np.testing.assert_array_equal(emb, tsne_embedding(x, seed=0))  # same seed, same embedding
    assert tsne_embedding(rng.normal(size=(3, 1)), seed=0).shape == (3, 2)  # perplexity clipped


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(0)
    names = [f"class_{c:02d}" for c in range(30)]
    y = np.repeat(np.arange(30), 4)
    feats = rng.normal(size=(120, 8)) + y[:, None] * 0.5
    p = plot_tsne(feats, y, names, tmp_path / "tsne.png", title="tSNE, 30 classes")
    assert _is_png(p)
    assert _is_png(plot_tsne(rng.normal(size=(120, 2)), y, names, tmp_path / "emb.png"))
    pred = np.where(rng.random(120) < 0.8, y, rng.integers(0, 30, 120))
    cm = confusion_matrix(pred, y, 30)
    assert _is_png(plot_confusion(cm, names, tmp_path / "sub" / "cm.png", title="confusion"))
    images = rng.normal(size=(4, 3, 32, 32)) * np.array([1.0, 10.0, 0.1])[None, :, None, None]
    out = plot_image_grid(images, names[:4], tmp_path / "grid.png", ("GC", "CF", "WKS"), "images")
    assert _is_png(out)


def test_plots_reject_bad_shapes(tmp_path):
    with pytest.raises(GWCNNError):
        plot_confusion(np.zeros((3, 2)), ["a", "b", "c"], tmp_path / "x.png")
    with pytest.raises(GWCNNError):
        plot_image_grid(np.zeros((2, 32, 32)), None, tmp_path / "x.png")
    with pytest.raises(GWCNNError):
        plot_tsne(np.zeros((4, 2)), [0, 1, 2, 5], ["a", "b", "c"], tmp_path / "x.png")
