"""Lean shape-cache entries (``data.dense_d`` false): D's eigenpairs without the dense D, and D
rebuilt from them wherever it is needed, from any entry (gwcnn_repro/data/cache.py,
dataset.py, preprocess.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset
from gwcnn_repro.data.cache import ShapeCache, factored_D
from gwcnn_repro.diskspace import shape_entry_bytes
from gwcnn_repro.errors import SettingError

N = 60  # R = N: the stored eigenpairs rebuild D up to float32 rounding of U
KW = {"n_points": N, "n_jobs": 1, "progress": False}
# U is stored in float32: U·diag(s)·Uᵀ is off by float32 rounding, ~1e-7 of |D| per entry,
# summed over N terms
REBUILD_TOL = 1e-5


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    return make_synthetic_dataset(root, n_classes=2, n_per_class=2, n_train=1, n_vertices=300)


def _entries(cache_dir):
    return sorted(p for p in cache_dir.rglob("*.npz"))


def test_a_lean_pass_writes_entries_without_d_and_rebuilds_d_from_their_eigenpairs(
        records, tmp_path):
    full_dir, lean_dir = tmp_path / "full", tmp_path / "lean"
    full, _ = prepare_lazy_dataset(records, cache_dir=str(full_dir), dtype=torch.float64, **KW)
    lean, _ = prepare_lazy_dataset(records, cache_dir=str(lean_dir), dtype=torch.float64,
                                   dense_d=False, **KW)
    for p in _entries(lean_dir):
        z = np.load(p)
        assert "D" not in z.files and "eig_U" in z.files
    assert all("D" in np.load(p).files for p in _entries(full_dir))
    # the entries differ by the dense float64 D (and its .npy and zip headers, its manifest line)
    saved = [f.stat().st_size - g.stat().st_size
             for f, g in zip(_entries(full_dir), _entries(lean_dir), strict=True)]
    assert saved == pytest.approx([8 * N * N] * len(saved), abs=1000)  # + zip headers
    assert shape_entry_bytes(N) - shape_entry_bytes(N, dense_d=False) == 8 * N * N
    for i in range(len(records)):
        D, D_lean = full[i].D, lean[i].D
        rel = float(torch.linalg.norm(D - D_lean) / torch.linalg.norm(D))
        assert rel < REBUILD_TOL, (i, rel)
        assert torch.equal(D_lean, D_lean.T) and float(D_lean.diagonal().abs().max()) == 0
        assert torch.equal(full[i].mu, lean[i].mu)
        assert torch.equal(full[i].features, lean[i].features)
    # a factored view needs no D at all
    f = lean.with_factors("auto", keep_D=False)
    assert f[0].D is None and f[0].U is not None


def test_a_dense_reader_prepares_a_lean_entry_again_in_full_and_lean_readers_take_any(
        records, tmp_path):
    cache_dir = tmp_path / "c"
    lean, _ = prepare_lazy_dataset(records, cache_dir=str(cache_dir), dense_d=False, **KW)
    D_lean = lean[0].D
    cache = ShapeCache(cache_dir)
    key = lean.keys[0]
    assert cache.get(key, dense_d=True) is None  # a miss for a dense reader...
    assert cache.entry_path(key).exists()  # ...but not deleted as corrupt
    got = cache.get(key, dense_d=False)
    assert got is not None and got.D.shape == (N, N)
    # the preprocessing pass's check: the same answers, without building the shape
    assert cache.valid(key, dense_d=False) and not cache.valid(key, dense_d=True)
    assert cache.entry_path(key).exists()
    dense, _ = prepare_lazy_dataset(records, cache_dir=str(cache_dir), **KW)
    assert all("D" in np.load(p).files for p in _entries(cache_dir))  # rewritten in full
    # a lean reader of a full entry still rebuilds D from the eigenpairs: the same D either way
    again, _ = prepare_lazy_dataset(records, cache_dir=str(cache_dir), dense_d=False, **KW)
    assert torch.allclose(again[0].D, D_lean, rtol=0, atol=1e-6)
    assert dense[0].D.shape == (N, N)


def test_a_subset_keeps_the_lean_setting_and_a_dense_read_of_a_lean_entry_keeps_it(
        records, tmp_path):
    """The grid tSNE plot's subset (CellData.restrict) of a lean dataset reads lean entries;
    before, it dropped dense_d, asked a lean entry for its D, deleted it as corrupt and failed
    a ModelNet10 fold after its 200 classifier epochs. A dense read of a lean entry is now an
    error naming the shape, and the entry stays for every lean reader."""
    from gwcnn_repro.data.dataset import LeanEntryError, ShapeDataset
    from gwcnn_repro.train.experiment import CellData, ChannelSubset

    cache_dir = tmp_path / "c"
    lean, _ = prepare_lazy_dataset(records, cache_dir=str(cache_dir), dense_d=False, **KW)
    lean = lean.with_factors("auto", keep_D=False)
    data = CellData(data=ChannelSubset(lean, [0]), class_names=["a", "b"], skipped=[],
                    D0_init=torch.zeros(4, 4), preprocess_s=0.0)
    sub = data.restrict([2, 0]).data.ds
    assert (sub.dense_d, sub.keep_D, sub.factor_rank) == (False, False, "auto")
    assert [r.shape_id for r in sub.records] == [records[2].shape_id, records[0].shape_id]
    assert sub[0].U is not None and sub[0].D is None
    dense_reader = ShapeDataset(lean.records, lean.keys, cache_dir=str(cache_dir))
    with pytest.raises(LeanEntryError, match=f"shape {records[0].shape_id} .*lean"):
        dense_reader[0]
    assert ShapeCache(cache_dir).entry_path(lean.keys[0]).exists()
    assert lean[0].U is not None  # the lean readers still have it


def test_factored_d_is_u_s_ut_made_symmetric_with_a_zero_diagonal():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(7, 7))
    D = A + A.T
    np.fill_diagonal(D, 0)
    s, U = np.linalg.eigh(D)
    order = np.argsort(-np.abs(s))
    s, U = s[order], U[:, order]
    np.testing.assert_allclose(factored_D(U.astype(np.float32), s), D, atol=1e-5)
    D3 = factored_D(U[:, :3].astype(np.float32), s)  # a truncation: U's columns set the rank
    assert np.allclose(D3, D3.T) and not np.allclose(D3, D, atol=1e-3)


def test_the_setting_is_checked_and_hashed_only_when_false():
    from gwcnn_repro.tracking.hashing import config_hash
    from gwcnn_repro.train.config import CellConfig

    base = CellConfig()
    lean = CellConfig.from_dict({"data": {"dense_d": False}, "solver": {"d_rank": "auto"}})
    dense = CellConfig.from_dict({"solver": {"d_rank": "auto"}})
    assert "dense_d" not in base.result_dict()["data"]  # every earlier hash stays
    assert config_hash(lean) != config_hash(dense)
    with pytest.raises(SettingError, match="data.dense_d=False is not allowed"):
        CellConfig.from_dict({"data": {"dense_d": False}, "solver": {"d_rank": None}})
    with pytest.raises(SettingError, match="data.dense_d"):
        CellConfig.from_dict({"data": {"dense_d": "no"}})


@pytest.mark.parametrize("cell", ["modelnet10", "modelnet10_baseline"])
def test_a_cell_runs_on_lean_entries_and_leaves_only_lean_ones(cell, tmp_path, monkeypatch):
    """The smoke ModelNet10 stand-in with data.dense_d=false (as profile=paper sets for
    ModelNet): the GWCNN cell on the factored solve, the no-map baseline on the rebuilt D."""
    from gwcnn_repro.cli.prepare import cell_config
    from gwcnn_repro.train.experiment import run_cell

    torch.set_num_threads(1)
    # the tSNE plots on a sample of the shapes, as at paper size: the learned cell's grid plot
    # maps a subset (CellData.restrict) of the lean entries
    monkeypatch.setattr("gwcnn_repro.train.artifacts.TSNE_MAX_SHAPES", 6)
    _, cfg = cell_config([f"cell={cell}", "profile=smoke", "data.fold=0", "data.dense_d=false",
                          "solver.d_rank=auto", f"paths.cache_dir={tmp_path / 'cache'}"],
                         jobs=1, threads=1, progress=False)
    cfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths,
                                                             output_dir=str(tmp_path / "out")))
    assert cfg.data.dense_d is False
    res = run_cell(cfg)
    assert 0 <= res.metrics["test_accuracy"] <= 1 and res.metrics["n_skipped"] == 0
    assert (tmp_path / "out" / "metrics.json").exists()  # the artifacts too
    entries = _entries(tmp_path / "cache" / "shapes")
    assert entries and all("D" not in np.load(p).files for p in entries)
