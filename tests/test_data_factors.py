"""D in factored form (issue 16): eigenpairs stored in the cache, served by the dataset, padded.

Shape legend: N points, R eigenpairs stored per entry, r an item's rank, B batch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gwcnn_repro.data import (
    ShapeCache,
    collate_shapes,
    index_shrec,
    make_synthetic_dataset,
    prepare_lazy_dataset,
    preprocess_dataset,
)
from gwcnn_repro.data import cache as cache_mod
from gwcnn_repro.data import dataset as dataset_mod
from gwcnn_repro.data.cache import CACHE_FORMAT, EIG_MAX_RANK, cache_key, with_eigen_factors
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.geometry.types import PreparedShape
from gwcnn_repro.gw.lowrank import (
    LowRankMetric,
    eigen_factors,
    rank_for_tolerance,
    truncation_error,
)

N_POINTS = 60  # R = N here: every rank up to N is stored
KW = {"n_points": N_POINTS, "n_jobs": 2, "progress": False}
# U is stored in float32: a reconstruction from it is off by float32 rounding (~1e-7 of |D|)
# on top of the truncation error, which is measured in float64 from the spectrum.
F32_SLACK = 1e-5


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> list:
    root = tmp_path_factory.mktemp("syn")
    return make_synthetic_dataset(root, n_classes=2, n_per_class=3, n_train=2, n_vertices=300)


@pytest.fixture(scope="module")
def lazy(synthetic, tmp_path_factory):
    ds, skipped = prepare_lazy_dataset(synthetic, cache_dir=str(tmp_path_factory.mktemp("c")),
                                       **KW)
    assert not skipped
    return ds


def _rel_err(D: np.ndarray, U: np.ndarray, s: np.ndarray) -> float:
    """‖D − U·diag(s)·Uᵀ‖_F / ‖D‖_F in float64."""
    U, s = np.asarray(U, np.float64), np.asarray(s, np.float64)
    return float(np.linalg.norm(D - (U * s) @ U.T) / np.linalg.norm(D))


def _random_shape(n: int, seed: int = 0) -> PreparedShape:
    x = np.random.default_rng(seed).normal(size=(n, 3))
    D = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return PreparedShape(points=x, mu=np.full(n, 1.0 / n), D=D / D.max(),
                         features=x[:, :2].copy(), feature_names=("a", "b"), meta={"n": n})


def test_factors_round_trip_through_the_cache(tmp_path, monkeypatch):
    cache = ShapeCache(tmp_path, code="test-code")
    for n, R in ((200, EIG_MAX_RANK), (40, 40)):  # R = min(EIG_MAX_RANK, N)
        shape = _random_shape(n)
        assert not shape.has_factors
        key = f"{n:02d}" * 32
        cache.put(key, shape)  # put computes the factors the shape lacks
        got = cache.get(key)
        assert got.eig_U.shape == (n, R) and got.eig_U.dtype == np.float32
        assert got.eig_s.shape == (n,) and got.eig_s.dtype == np.float64  # the whole spectrum
        U, s = eigen_factors(shape.D, max_rank=EIG_MAX_RANK)
        assert np.array_equal(got.eig_U, U.astype(np.float32)) and np.array_equal(got.eig_s, s)
        assert np.all(np.diff(np.abs(got.eig_s)) <= 0)  # by decreasing |λ|
        assert np.array_equal(with_eigen_factors(got).eig_U, got.eig_U)  # kept, not recomputed
    bad = dataclasses.replace(_random_shape(10), eig_U=np.zeros((9, 3), np.float32),
                              eig_s=np.zeros(10))
    with pytest.raises(ValueError, match="do not fit D"):
        cache.put("ff" * 32, bad)
    # the layout and R are in every key: entries of the previous format are never read as new
    assert CACHE_FORMAT >= 3
    before = cache_key("0" * 64, {}, "c")
    monkeypatch.setattr(cache_mod, "EIG_MAX_RANK", EIG_MAX_RANK // 2)
    assert cache_key("0" * 64, {}, "c") != before


def test_preprocessed_shapes_carry_factors_a_hit_equals_the_miss(synthetic, tmp_path):
    kw = {**KW, "cache_dir": str(tmp_path)}
    miss = preprocess_dataset(synthetic[:2], **kw)
    hit = preprocess_dataset(synthetic[:2], **kw)
    assert (miss.n_cache_hits, hit.n_cache_hits, miss.n_prepared, hit.n_prepared) == (0, 2, 2, 0)
    for a, b in zip(miss.shapes, hit.shapes, strict=True):
        assert np.array_equal(a.eig_U, b.eig_U) and np.array_equal(a.eig_s, b.eig_s)
        assert a.eig_U.shape == (N_POINTS, N_POINTS)
    no_cache = preprocess_dataset(synthetic[:1], **kw, use_cache=False)
    assert np.array_equal(no_cache.shapes[0].eig_s, miss.shapes[0].eig_s)


@pytest.mark.parametrize("rank", [1, 5, 20, N_POINTS])
def test_items_reconstruct_D_to_the_truncation_error(lazy, rank):
    ds = lazy.with_factors(rank)
    cache = ShapeCache(lazy.cache.root)
    for i in range(len(ds)):
        item = ds[i]
        ref = cache.get(item.key)
        assert item.rank == rank and item.U.shape == (N_POINTS, rank) and item.s.shape == (rank,)
        assert item.U.dtype == item.s.dtype == torch.float32
        expect = truncation_error(ref.eig_s)[rank]  # from the spectrum alone
        got = _rel_err(ref.D, item.U.numpy(), item.s.numpy())
        assert abs(got - expect) <= F32_SLACK, (i, got, expect)
        assert torch.allclose(item.factors.dense(), LowRankMetric(item.U, item.s).dense())
        assert torch.equal(item.D, torch.from_numpy(ref.D).float())  # D kept by default


@pytest.mark.parametrize("tol", [0.2, 0.05, 1e-2])
def test_auto_rank_honours_the_tolerance(lazy, tol):
    ds = lazy.with_factors("auto", tol=tol)
    cache = ShapeCache(lazy.cache.root)
    ranks = []
    for i in range(len(ds)):
        item = ds[i]
        s_all = cache.get(item.key).eig_s
        err = truncation_error(s_all)
        r = item.rank
        assert r == rank_for_tolerance(s_all, tol, max_rank=N_POINTS)
        assert err[r] <= tol and (r == 1 or err[r - 1] > tol)  # the smallest rank within tol
        assert _rel_err(cache.get(item.key).D, item.U.numpy(), item.s.numpy()) <= tol + F32_SLACK
        ranks.append(r)
    assert max(ranks) < N_POINTS  # the tolerances above do truncate


def test_without_factors_nothing_changes_and_keep_D_false_skips_D(lazy, monkeypatch):
    names: list[tuple] = []
    real = dataset_mod.read_members
    monkeypatch.setattr(dataset_mod, "read_members",
                        lambda c, k, n: names.append(tuple(n)) or real(c, k, n))
    plain = lazy[0]
    assert plain.U is None and plain.s is None and plain.rank is None and plain.factors is None
    assert names == [("mu", "D", "features")]  # the factor members are not even read
    assert collate_shapes([plain, lazy[1]]).factors is None
    names.clear()
    lean = lazy.with_factors(8, keep_D=False)
    item = lean[0]
    assert item.D is None and item.rank == 8
    assert names == [("mu", "features", "eig_s", "eig_U")]  # no D read
    b = collate_shapes([item, lean[1]])
    assert b.D is None and b.factors.U.shape == (2, N_POINTS, 8) and b.ranks == [8, 8]
    moved = b.to("cpu")
    assert moved.D is None and torch.equal(moved.factors.U, b.factors.U)
    # settings survive split / with_normalizer; with_factors(None) reads D again
    tr = lean.split("train").with_normalizer(lean.fit_normalizer("train"))
    assert (tr.factor_rank, tr.keep_D) == (8, False) and tr[0].D is None
    back = lean.with_factors(None)
    assert back[0].D is not None and back[0].U is None
    with pytest.raises(ValueError, match="some items carry D"):
        collate_shapes([item, lazy[1]])


def test_bad_factor_settings_are_refused(lazy):
    for rank in (0, -1, 2.5, True, "best"):
        with pytest.raises(ValueError, match="factor rank must be"):
            lazy.with_factors(rank)
    for tol in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="factor tolerance"):
            lazy.with_factors("auto", tol=tol)
    with pytest.raises(ValueError, match="keep_D=False needs factors"):
        type(lazy)(lazy.records, lazy.keys, lazy.cache.root, keep_D=False)


def test_rank_above_the_stored_R_names_the_shape_and_the_ranks(lazy):
    ds = lazy.with_factors(N_POINTS + 1)  # R = N = 60 here
    r = ds.records[0]
    with pytest.raises(DatasetError, match=rf"shape {r.shape_id} .*rank 61 .*stores 60 "):
        ds[0]


def test_padded_batch_mixing_ranks(synthetic, tmp_path):
    items = []
    for n, rank in ((40, 12), (60, 3), (50, "auto")):  # three N and three ranks
        ds, _ = prepare_lazy_dataset(synthetic[:3], cache_dir=str(tmp_path),
                                     **{**KW, "n_points": n})
        items.append(ds.with_factors(rank, tol=0.05)[len(items)])
    ranks = [it.rank for it in items]
    assert len(set(ranks)) == 3, ranks
    b = collate_shapes(items)
    r_max, N = max(ranks), 60
    assert b.factors.U.shape == (3, N, r_max) and b.factors.s.shape == (3, r_max)
    assert b.ranks == ranks and b.D.shape == (3, N, N)
    dense = b.factors.dense()  # (B,N,N)
    for j, it in enumerate(items):
        n, r = it.mu.shape[0], it.rank
        U, s = b.factors.U[j], b.factors.s[j]
        assert torch.equal(U[:n, :r], it.U) and torch.equal(s[:r], it.s)
        assert not U[n:].any() and not U[:, r:].any() and not s[r:].any()  # zero padding
        assert torch.allclose(dense[j, :n, :n], it.factors.dense(), atol=1e-6)
        assert not dense[j, n:].any() and not dense[j, :, n:].any()
        err = torch.linalg.norm(dense[j, :n, :n].double() - it.D.double()) / torch.linalg.norm(
            it.D.double())
        own = truncation_error(ShapeCache(tmp_path).get(it.key).eig_s)[r]
        assert abs(err.item() - own) <= F32_SLACK  # each block is its own shape's D_r


def test_real_shrec_shape_at_n1000(shrec_dir, tmp_path):
    """One SHREC'11 mesh at the paper's N: R = 128 is within ~4e-3 of D, auto picks fewer."""
    rec = index_shrec(shrec_dir)[0]
    ds, skipped = prepare_lazy_dataset([rec], n_points=1000, n_jobs=1, progress=False,
                                       cache_dir=str(tmp_path))
    assert not skipped
    ref = ShapeCache(tmp_path).get(ds.keys[0])
    assert ref.eig_U.shape == (1000, EIG_MAX_RANK) and ref.eig_s.shape == (1000,)
    err = truncation_error(ref.eig_s)
    assert err[EIG_MAX_RANK] < 5e-3  # issue 16: 3.5e-3 to 4.1e-3; measured 2.8e-3 to 3.9e-3
    item = ds.with_factors("auto", keep_D=False)[0]  # FACTOR_TOL = 5e-3
    assert item.D is None and item.rank <= EIG_MAX_RANK
    assert _rel_err(ref.D, item.U.numpy(), item.s.numpy()) <= dataset_mod.FACTOR_TOL + F32_SLACK
    full = ds.with_factors(EIG_MAX_RANK)[0]
    assert abs(_rel_err(ref.D, full.U.numpy(), full.s.numpy()) - err[EIG_MAX_RANK]) <= F32_SLACK
