"""The lazy dataset over the cache: float32 items equal the entries, nothing held, inert padding."""

from __future__ import annotations

import dataclasses
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from gwcnn_repro.data import (
    ShapeBatch,
    ShapeCache,
    ShapeDataset,
    ShapeItem,
    collate_shapes,
    index_shrec,
    make_synthetic_dataset,
    prepare_lazy_dataset,
    preprocess_dataset,
    read_members,
)
from gwcnn_repro.data import dataset as dataset_mod
from gwcnn_repro.data.preprocess import _prepare_one, _resolve
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.geometry import FeatureNormalizer
from gwcnn_repro.gw import GWSettings, MetricAlignment

N_POINTS = 60  # small N: these tests check plumbing, not descriptor quality
KW = {"n_points": N_POINTS, "n_jobs": 2, "progress": False}
# A batch's Sinkhorn projections stop when its worst shape converges, so a shape in a padded batch
# runs a few more scaling steps than alone: images differ by O(sinkhorn_tol), not by padding.
PAD_TOL_F64 = 1e-10  # sinkhorn_tol of the float64 comparison ...
PAD_ATOL_F64 = 1e-8  # ... and its image tolerance (measured 6e-10 on images of size ~2)
PAD_ATOL_F32 = 1e-4  # float32 at the default sinkhorn_tol 1e-6 (measured 5e-6)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> list:
    """2 classes x 3 poses (2 train, 1 test) of the synthetic articulated shapes."""
    root = tmp_path_factory.mktemp("syn")
    return make_synthetic_dataset(root, n_classes=2, n_per_class=3, n_train=2, n_vertices=300)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def lazy(synthetic, cache_dir) -> ShapeDataset:
    ds, skipped = prepare_lazy_dataset(synthetic, cache_dir=str(cache_dir), **KW)
    assert not skipped and len(ds) == len(synthetic)
    return ds


def _arrays_in(x: object, seen: set | None = None) -> list[str]:
    """Types of every ndarray / Tensor reachable from x's attributes, lists and dicts."""
    seen = set() if seen is None else seen
    if id(x) in seen or isinstance(x, str | bytes | int | float | bool | type(None) | Path):
        return []
    seen.add(id(x))
    if isinstance(x, np.ndarray | torch.Tensor):
        return [type(x).__name__]
    if isinstance(x, dict):
        children = list(x.values())
    elif isinstance(x, list | tuple | set):
        children = list(x)
    elif dataclasses.is_dataclass(x):
        children = [getattr(x, f.name) for f in dataclasses.fields(x)]
    elif hasattr(x, "__dict__"):
        children = list(vars(x).values())
    else:
        return []
    return [t for c in children for t in _arrays_in(c, seen)]


def test_items_are_float32_and_equal_the_cache(lazy, synthetic, cache_dir):
    cache = ShapeCache(cache_dir)
    for i in range(len(lazy)):
        item = lazy[i]
        assert isinstance(item, ShapeItem)
        ref = cache.get(item.key)
        assert ref is not None and ref.D.dtype == np.float64
        for name in ("D", "mu", "features"):
            t = getattr(item, name)
            assert t.dtype == torch.float32, name
            # exactly the cached float64 rounded once to float32
            assert np.array_equal(t.numpy(), getattr(ref, name).astype(np.float32)), name
        assert item.D.shape == (N_POINTS, N_POINTS) and item.features.shape == (N_POINTS, 3)
        r = synthetic[i]
        assert (item.label, item.shape_id, item.key) == (r.label, r.shape_id, lazy.keys[i])
    # preprocess_dataset with the same settings shares the keys and the entries
    mem = preprocess_dataset(synthetic, cache_dir=str(cache_dir), **KW)
    assert mem.n_cache_hits == len(synthetic) and mem.keys == lazy.keys
    assert len(set(lazy.keys)) == len(lazy)  # one key per prepared problem


def test_key_covers_settings_and_code(synthetic, cache_dir):
    ds_eu, _ = prepare_lazy_dataset(
        synthetic[:2], distance="euclidean", cache_dir=str(cache_dir), **KW
    )
    ds_geo, _ = prepare_lazy_dataset(synthetic[:2], cache_dir=str(cache_dir), **KW)
    ds_code, _ = prepare_lazy_dataset(
        synthetic[:2], cache_dir=str(cache_dir), cache_code="other-code", **KW
    )
    assert len({*ds_eu.keys, *ds_geo.keys, *ds_code.keys}) == 6


def test_dataset_holds_no_arrays_and_reads_one_entry_per_item(lazy, monkeypatch):
    norm = lazy.fit_normalizer("train")
    ds = lazy.with_normalizer(norm)
    assert _arrays_in(ds.records) == [] and _arrays_in(ds.keys) == []
    held = {k: v for k, v in vars(ds).items() if k != "normalizer"}  # (K,) mean/scale only
    assert _arrays_in(held) == []
    assert len(pickle.dumps(ds)) < 2000 * len(ds)  # what a DataLoader worker receives

    calls: list[tuple[str, tuple]] = []
    real = dataset_mod.read_members

    def counting(cache, key, names):
        calls.append((key, tuple(names)))
        return real(cache, key, names)

    monkeypatch.setattr(dataset_mod, "read_members", counting)
    seen = []
    for batch in DataLoader(ds, batch_size=4, collate_fn=collate_shapes):
        seen += batch.keys
    assert seen == ds.keys
    assert [k for k, _ in calls] == ds.keys  # one read per item, on demand
    assert all(names == ("mu", "D", "features") for _, names in calls)


def test_split_labels_and_normaliser(lazy, synthetic):
    train, test = lazy.split("train"), lazy.split("test")
    assert [r.split for r in train.records] == ["train"] * 4
    assert len(test) == 2 and test.labels.tolist() == [0, 1]
    assert lazy.labels.dtype == np.int64 and lazy.records == synthetic
    with pytest.raises(ValueError, match="split must be one of"):
        lazy.split("nope")
    with pytest.raises(DatasetError, match="no 'val' shapes"):
        lazy.fit_normalizer("val")
    norm = lazy.fit_normalizer("train")
    tr = train.with_normalizer(norm)
    f = torch.cat([tr[i].features for i in range(len(tr))]).double()
    np.testing.assert_allclose(f.mean(0), 0.0, atol=1e-6)  # float32 items, fitted on exactly them
    assert tr.split("train").normalizer is norm
    with pytest.raises(ValueError, match="must be fitted"):
        ShapeDataset(lazy.records, lazy.keys, lazy.cache.root, normalizer=FeatureNormalizer())


def test_streaming_normaliser_equals_the_in_memory_one(lazy, synthetic, cache_dir, monkeypatch):
    mem = preprocess_dataset(synthetic, cache_dir=str(cache_dir), **KW).fit_normalizer("train")
    names: list[tuple] = []
    real = dataset_mod.read_members
    monkeypatch.setattr(
        dataset_mod, "read_members", lambda c, k, n: names.append(tuple(n)) or real(c, k, n)
    )
    streamed = lazy.fit_normalizer("train")
    assert np.array_equal(streamed.mean, mem.mean) and np.array_equal(streamed.scale, mem.scale)
    assert streamed.feature_names == mem.feature_names == ("gc", "cf", "wks")
    assert names and all("D" not in n for n in names)  # the fit never reads a D
    mine = FeatureNormalizer(("gc", "cf", "wks"))
    assert lazy.fit_normalizer("train", normalizer=mine) is mine and mine.is_fitted


def _item(n: int, k: int, label: int, seed: int) -> ShapeItem:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g)
    D = torch.cdist(x, x)
    return ShapeItem(D / D.max(), torch.full((n,), 1.0 / n), torch.randn(n, k, generator=g),
                     label, f"T{seed}", f"key{seed}")


def test_collate_pads_with_zeros_and_masks():
    items = [_item(5, 2, 1, 0), _item(8, 2, 0, 1), _item(3, 2, 4, 2)]
    b = collate_shapes(items)
    assert isinstance(b, ShapeBatch) and len(b) == 3
    assert b.D.shape == (3, 8, 8) and b.mu.shape == (3, 8) and b.features.shape == (3, 8, 2)
    assert b.mask.dtype == torch.bool and b.mask.sum(1).tolist() == [5, 8, 3]
    assert b.labels.dtype == torch.long and b.labels.tolist() == [1, 0, 4]
    assert b.shape_ids == ["T0", "T1", "T2"] and b.keys == ["key0", "key1", "key2"]
    for j, it in enumerate(items):
        n = it.mu.shape[0]
        assert torch.equal(b.D[j, :n, :n], it.D) and torch.equal(b.features[j, :n], it.features)
        assert torch.equal(b.mu[j, :n], it.mu)
        assert b.mask[j, :n].all() and not b.mask[j, n:].any()
        assert not b.D[j, n:].any() and not b.D[j, :, n:].any()
        assert not b.mu[j, n:].any() and not b.features[j, n:].any()
    assert torch.allclose(b.mu.sum(1), torch.ones(3))
    same = collate_shapes([_item(4, 2, 0, 5), _item(4, 2, 1, 6)])  # no padding needed
    assert same.mask.all() and same.D.shape == (2, 4, 4) and same.labels.tolist() == [0, 1]
    assert torch.equal(same.features[1], _item(4, 2, 1, 6).features)
    moved = b.to("cpu")
    assert torch.equal(moved.D, b.D) and moved.keys == b.keys
    with pytest.raises(ValueError, match="different descriptor counts"):
        collate_shapes([_item(4, 2, 0, 0), _item(4, 3, 0, 1)])
    with pytest.raises(ValueError, match="at least one"):
        collate_shapes([])


@pytest.mark.parametrize(
    ("dtype", "sinkhorn_tol", "atol"),
    [(torch.float64, PAD_TOL_F64, PAD_ATOL_F64), (torch.float32, 1e-6, PAD_ATOL_F32)],
)
def test_padded_batch_maps_like_each_shape_alone(synthetic, cache_dir, dtype, sinkhorn_tol, atol):
    items = []
    for j, n in enumerate((40, 60, 50)):  # three point counts: two shapes are padded
        ds, _ = prepare_lazy_dataset(
            synthetic[:3], cache_dir=str(cache_dir), dtype=dtype, **{**KW, "n_points": n}
        )
        items.append(ds.with_normalizer(ds.fit_normalizer("train"))[j])
    b = collate_shapes(items)
    layer = MetricAlignment(GWSettings(n_iter_cold=10, sinkhorn_tol=sinkhorn_tol), grid_size=4,
                            learn_metric=False, warm_start=False)
    with torch.no_grad():
        batched = layer(b.D, b.mu, b.features, mask=b.mask)  # (B,K,4,4)
        assert batched.dtype == dtype and batched.shape == (3, 3, 4, 4)
        for j, it in enumerate(items):
            alone = layer(it.D[None], it.mu[None], it.features[None])[0]
            err = (batched[j] - alone).abs().max().item()
            assert err <= atol, f"shape {j} (N={it.mu.shape[0]}): max image difference {err:.3g}"


def test_bad_meshes_are_skipped_and_the_lazy_dataset_still_builds(synthetic, tmp_path):
    ds_root = tmp_path / "ds"
    for r in synthetic[:3]:
        d = ds_root / r.class_name / r.split
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(r.path, d / Path(r.path).name)
    bad = synthetic[0]
    (ds_root / bad.class_name / bad.split / "T900.obj").write_text("v 1 2 banana\nf 1 2 3\n")
    (ds_root / bad.class_name / bad.split / "T901.obj").write_bytes(b"\x00\xff garbage \x13")
    ds, skipped = prepare_lazy_dataset(index_shrec(ds_root, split="16"),
                                       cache_dir=str(tmp_path / "c"), **KW)
    assert sorted(r.shape_id for r in ds.records) == sorted(r.shape_id for r in synthetic[:3])
    reasons = {Path(s.path).stem: s.reason for s in skipped}
    assert set(reasons) == {"T900", "T901"}
    assert all(reason.startswith(str(ds_root)) for reason in reasons.values())  # names the file
    assert [ds[i].D.shape for i in range(len(ds))] == [(N_POINTS, N_POINTS)] * 3


def test_lazy_workers_send_no_arrays_back(synthetic, tmp_path):
    cache = ShapeCache(tmp_path, code="test-code")
    settings = {"n_points": N_POINTS, "distance": "geodesic", "features": ["gc"], "seed": 0}
    key = cache.key(synthetic[0].path, settings)
    out = _prepare_one(0, synthetic[0].path, _resolve(None), settings, key, str(tmp_path),
                       "test-code", False, False)
    assert out == (0, None, None)  # success, and only the index comes back
    assert cache.get(key).D.shape == (N_POINTS, N_POINTS)  # the shape went to the cache


def test_missing_or_corrupt_entry_raises_dataset_error_naming_the_shape(synthetic, tmp_path):
    recs = synthetic[:2]
    ds, _ = prepare_lazy_dataset(recs, cache_dir=str(tmp_path), **KW)
    # corrupt: flip one byte inside D's data (the entry is detected, logged and deleted)
    p = ds.cache.entry_path(ds.keys[0])
    raw = bytearray(p.read_bytes())
    start = raw.index(b"D.npy") + 200  # well inside the D member
    raw[start] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=f"shape {recs[0].shape_id} .*missing or corrupt"):
        ds[0]
    assert not p.exists()
    # missing: deleted by hand
    ds.cache.entry_path(ds.keys[1]).unlink()
    with pytest.raises(DatasetError, match=f"shape {recs[1].shape_id} "):
        ds.read_features(1)
    # the same call refills the cache, under the same keys
    again, _ = prepare_lazy_dataset(recs, cache_dir=str(tmp_path), **KW)
    assert again.keys == ds.keys and ds[0].D.shape == (N_POINTS, N_POINTS)


def test_read_members_reads_only_what_is_asked(lazy):
    z = read_members(lazy.cache, lazy.keys[0], ("features", "feature_names"))
    assert set(z) == {"features", "feature_names"} and z["features"].dtype == np.float64
    assert read_members(lazy.cache, "0" * 64, ("mu",)) is None
    with pytest.raises(ValueError, match="unknown cache members"):
        read_members(lazy.cache, lazy.keys[0], ("manifest",))


def test_memory_bench_script_writes_a_report(synthetic, tmp_path):
    """Smoke test of ``gwcnn-bench dataset-memory`` (the full SHREC run is a manual step)."""
    from gwcnn_repro.bench import dataset_memory as bench

    report = tmp_path / "mem.md"
    root = str(Path(synthetic[0].path).parents[2])
    argv = ["--root", root, "--n-points", str(N_POINTS), "--num-workers", "0,1",
            "--cache-dir", str(tmp_path / "c"), "--report", str(report)]
    assert bench.main(argv) == 0
    text = report.read_text()
    assert "| (b) num_workers=0: shapes / largest N / dtype | 6 / 60 / float32 |" in text
    assert "(b) num_workers=1: peak RSS, largest loader worker" in text
    assert "per-shape load" in text and "git commit" in text and "nproc" in text
