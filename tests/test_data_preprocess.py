"""Parallel dataset preprocessing: bad meshes are skipped with their reason, the cache is used."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.data import PreparedDataset, ShapeRecord, index_shrec, preprocess_dataset
from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry.types import PreparedShape
from gwcnn_repro.settings import data_root

CODE = "test-code-v1"
GOOD = 6  # good meshes in the fake dataset (3 classes x 2)


def fake_prepare(path, n_points=8, distance="euclidean", features=("gc",), seed=0):
    """A stand-in for geometry.prepare_shape: samples OBJ vertices, Euclidean D."""
    try:
        v = np.array(
            [ln.split()[1:4] for ln in Path(path).read_text().splitlines() if ln.startswith("v ")],
            dtype=np.float64,
        )
    except ValueError as e:
        raise MeshError(path, f"unparsable vertex line ({e})") from None
    if v.shape[0] < 4:
        raise MeshError(path, f"only {v.shape[0]} vertices")
    idx = np.random.default_rng(seed).choice(len(v), size=min(n_points, len(v)), replace=False)
    x = v[idx]
    D = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return PreparedShape(
        points=x,
        mu=np.full(len(x), 1.0 / len(x)),
        D=D / D.max(),
        features=np.tile(x[:, :1], (1, len(features))),
        feature_names=tuple(features),
        meta={"source": str(path), "distance": distance},
    )


def crashing_prepare(path, **kwargs):
    raise RuntimeError("boom")


def _obj(rng: np.random.Generator, n: int = 20) -> str:
    return "".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in rng.normal(size=(n, 3)))


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """3 classes x 2 good meshes, plus two garbage files, in the MeshCNN layout."""
    rng = np.random.default_rng(0)
    k = 0
    for c in ("a", "b", "c"):
        for split in ("train", "test"):
            d = tmp_path / "ds" / c / split
            d.mkdir(parents=True)
            (d / f"T{k}.obj").write_text(_obj(rng))
            k += 1
    (tmp_path / "ds" / "a" / "train" / "T100.obj").write_text("v 1 2 banana\nf 1 2 3\n")
    (tmp_path / "ds" / "c" / "test" / "T101.obj").write_bytes(b"\x00\xff garbage \x13")
    return tmp_path / "ds"


def _run(records, cache_dir, **kw) -> PreparedDataset:
    kw = {"n_points": 8, "distance": "euclidean", "features": ("gc", "cf"), "n_jobs": 2,
          "cache_dir": str(cache_dir), "progress": False, "prepare_fn": fake_prepare,
          "cache_code": CODE, **kw}
    return preprocess_dataset(records, **kw)


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_bad_meshes_are_skipped_with_reason(dataset, tmp_path, caplog, n_jobs):
    records = index_shrec(dataset)
    out = _run(records, tmp_path / f"cache{n_jobs}", n_jobs=n_jobs)
    assert len(out) == GOOD and out.n_cache_hits == 0
    assert [r.shape_id for r in out.records] == [
        r.shape_id for r in records if r.shape_id not in ("T100", "T101")
    ]  # index order kept
    for r, s in zip(out.records, out.shapes, strict=True):
        assert s.meta["source"] == r.path  # each shape is its record's
        assert s.D.shape == (8, 8) and s.feature_names == ("gc", "cf")
    reasons = {Path(s.path).name: s.reason for s in out.skipped}
    assert set(reasons) == {"T100.obj", "T101.obj"}
    assert "unparsable vertex line" in reasons["T100.obj"]
    assert "T101.obj" in reasons["T101.obj"]
    assert "skipped" in caplog.text and "T100.obj" in caplog.text


def test_second_pass_hits_the_cache(dataset, tmp_path):
    records = index_shrec(dataset)
    first = _run(records, tmp_path / "cache")
    second = _run(records, tmp_path / "cache")
    assert (first.n_cache_hits, second.n_cache_hits) == (0, GOOD)
    assert (first.n_prepared, second.n_prepared) == (GOOD + 2, 0)
    for a, b in zip(first.shapes, second.shapes, strict=True):
        assert np.array_equal(a.D, b.D) and a.meta == b.meta
        assert np.array_equal(a.eig_U, b.eig_U) and np.array_equal(a.eig_s, b.eig_s)
    # failures are recorded in the cache: reported again, with their reason, not retried
    assert second.skipped == first.skipped and len(second.skipped) == 2
    other = _run(records, tmp_path / "cache", n_points=6)
    assert other.n_cache_hits == 0 and other.shapes[0].D.shape == (6, 6)


def test_the_lazy_pass_reports_each_shape_a_worker_settles(dataset, tmp_path):
    """on_prepared (a campaign's progress lines): one call a prepared or failed shape, counting
    the cache hits read before; a pass that only reads the cache makes none."""
    from gwcnn_repro.data import prepare_lazy_dataset

    records = index_shrec(dataset)
    kw = {"n_points": 8, "distance": "euclidean", "features": ("gc",), "n_jobs": 1,
          "cache_dir": str(tmp_path / "cache"), "progress": False, "prepare_fn": fake_prepare,
          "cache_code": CODE}
    part = prepare_lazy_dataset(records[:3], **kw)[0]
    assert part.n_prepared == 3
    calls = []
    ds, skipped = prepare_lazy_dataset(records, on_prepared=lambda k, n: calls.append((k, n)),
                                       **kw)
    n = len(records)
    assert ds.n_prepared == n - 3 and len(skipped) == 2
    # the 3 hits come first, then one call a settled shape (the two garbage files included)
    assert calls == [(k, n) for k in range(4, n + 1)]
    again = []
    prepare_lazy_dataset(records, on_prepared=lambda k, n: again.append(k), **kw)
    assert again == []


def test_without_cache_nothing_is_written(dataset, tmp_path):
    out = _run(index_shrec(dataset), tmp_path / "cache", use_cache=False)
    assert len(out) == GOOD and not (tmp_path / "cache").exists()


def test_unexpected_errors_are_recorded_or_raised(dataset, tmp_path):
    records = index_shrec(dataset)[:2]
    out = _run(records, tmp_path / "cache", prepare_fn=crashing_prepare, n_jobs=1)
    assert len(out) == 0
    assert [s.reason for s in out.skipped] == ["RuntimeError: boom"] * 2
    with pytest.raises(RuntimeError, match="boom"):
        _run(records, tmp_path / "cache", prepare_fn=crashing_prepare, n_jobs=1, strict=True)


def test_missing_file_is_skipped(tmp_path):
    rec = ShapeRecord(str(tmp_path / "gone.obj"), 0, "a", "T0", "train")
    out = _run([rec], tmp_path / "cache")
    assert len(out) == 0 and "cannot read file" in out.skipped[0].reason


def test_prepare_fn_by_dotted_path_and_split(dataset, tmp_path):
    with pytest.raises(ValueError, match="cannot import prepare_fn"):
        _run(index_shrec(dataset), tmp_path / "cache", prepare_fn="numpy.nonexistent_fn")
    out = _run(index_shrec(dataset), tmp_path / "cache", n_jobs=1)
    train = out.split("train")
    assert len(train) == 3 and all(r.split == "train" for r in train.records)
    assert train.labels.tolist() == [0, 1, 2]


# --- end to end with the real geometry pipeline -------------------------------------------------

E2E_POINTS = 64  # small N: these tests check plumbing, not descriptor quality
# Workers run BLAS on one thread, this process on two: the WKS eigensolve then rounds
# differently (measured 1e-13 on values of order 1).
THREADS_ATOL = 1e-10


def _shrec_subset(n_per_class: int = 1, n_classes: int = 3) -> list[ShapeRecord]:
    root = data_root() / "shrec_16"
    if not root.exists():
        pytest.skip(f"real data not found at {root} (set GWCNN_DATA)")
    recs = index_shrec(root)
    keep: dict[str, list[ShapeRecord]] = {}
    for r in recs:
        if r.split == "train" and len(keep.setdefault(r.class_name, [])) < n_per_class:
            keep[r.class_name].append(r)
    return [r for c in sorted(keep)[:n_classes] for r in keep[c]]


def test_real_geometry_end_to_end_with_cache(tmp_path):
    from gwcnn_repro.geometry import GEOMETRY_VERSION, prepare_shape

    records = _shrec_subset()
    kw = {"n_points": E2E_POINTS, "n_jobs": 2, "cache_dir": str(tmp_path), "progress": False}
    first = preprocess_dataset(records, **kw)
    assert len(first) == len(records) and not first.skipped and first.n_cache_hits == 0
    second = preprocess_dataset(records, **kw)
    assert second.n_cache_hits == len(records)
    direct = prepare_shape(records[0].path, n_points=E2E_POINTS)
    for s in (first.shapes[0], second.shapes[0]):
        assert s.D.dtype == np.float64 and s.D.shape == (E2E_POINTS, E2E_POINTS)
        assert np.array_equal(s.D, direct.D)
        np.testing.assert_allclose(s.features, direct.features, rtol=0, atol=THREADS_ATOL)
        assert s.feature_names == direct.feature_names == ("gc", "cf", "wks")
        assert s.meta["geometry_version"] == GEOMETRY_VERSION
    norm = second.fit_normalizer("train")
    f = norm.transform(np.concatenate([s.features for s in second.shapes]))
    np.testing.assert_allclose(f.mean(0), 0.0, atol=1e-9)  # fitted on exactly these shapes


def test_real_geometry_skips_garbage_meshes(tmp_path):
    good = _shrec_subset(n_per_class=1, n_classes=2)
    ds = tmp_path / "ds"
    for r in good:
        d = ds / r.class_name / "train"
        d.mkdir(parents=True)
        (d / Path(r.path).name).write_bytes(Path(r.path).read_bytes())
    (ds / good[0].class_name / "train" / "T900.obj").write_text("v 1 2 banana\nf 1 2 3\n")
    (ds / good[1].class_name / "train" / "T901.obj").write_bytes(b"\x00\xff garbage \x13")
    (ds / good[1].class_name / "train" / "T902.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    out = preprocess_dataset(
        index_shrec(ds), n_points=E2E_POINTS, n_jobs=2, cache_dir=str(tmp_path / "c"),
        progress=False,
    )
    assert sorted(r.shape_id for r in out.records) == sorted(r.shape_id for r in good)
    reasons = {Path(s.path).stem: s.reason for s in out.skipped}
    assert set(reasons) == {"T900", "T901", "T902"}
    assert all(reason.startswith(str(ds)) for reason in reasons.values())  # MeshError: names file



def _sphere_obj(path: Path, defects: bool) -> Path:
    """An icosphere's OBJ; with ``defects``, vertex 0 written twice (a face uses the copy) and
    one face with a repeated vertex: validate merges 1 duplicate vertex, drops 1 degenerate
    face."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = m.vertices, m.faces
    if defects:
        v = np.vstack([v, v[:1]])
        f = np.vstack([f[1:], [[len(v) - 1, *f[0][1:]]], [[1, 1, 2]]])
    path.write_text("".join(f"v {a:.9f} {b:.9f} {c:.9f}\n" for a, b, c in v)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    return path


def _loading_prepare(path, **kw):
    """fake_prepare after the real mesh loader (geometry.load_mesh), whose repairs warn."""
    from gwcnn_repro.geometry import load_mesh

    load_mesh(path)
    return fake_prepare(path, **kw)


def test_a_meshs_repairs_are_kept_in_its_entry_and_reported_from_the_cache(tmp_path):
    """The repairs geometry.validate warns of go into the entry's meta (in worker processes
    too), so a later run that only reads the cache reports them; a clean mesh records none,
    and an entry made before repairs were kept counts as unrecorded, not as clean."""
    import dataclasses

    from gwcnn_repro.data import prepare_lazy_dataset, shape_repairs

    bad = _sphere_obj(tmp_path / "bad.obj", defects=True)
    good = _sphere_obj(tmp_path / "good.obj", defects=False)
    records = [ShapeRecord(path=str(p), label=0, class_name="a", split="train", shape_id=p.stem)
               for p in (bad, good)]
    kw = {"n_points": 8, "features": ("gc",), "n_jobs": 2, "cache_dir": str(tmp_path / "c"),
          "progress": False, "cache_code": CODE, "prepare_fn": _loading_prepare}
    ds, skipped = prepare_lazy_dataset(records, **kw)
    assert not skipped and ds.n_prepared == 2
    repaired, unrecorded = shape_repairs(ds)
    assert unrecorded == 0 and [p for p, _ in repaired] == [str(bad)]
    msgs = repaired[0][1]
    assert len(msgs) == 2 and msgs[0].startswith("merged 1 duplicate vertices")
    assert msgs[1].startswith("dropped 1 degenerate faces") and str(bad) not in msgs[1]
    # a run that only reads the cache reports the same
    again, _ = prepare_lazy_dataset(records, **kw)
    assert again.n_prepared == 0 and shape_repairs(again) == (repaired, 0)
    # an entry written before repairs were recorded: unknown, not "none"
    key = again.keys[1]
    shape = again.cache.get(key)
    again.cache.entry_path(key).unlink()
    again.cache.put(key, dataclasses.replace(
        shape, meta={k: v for k, v in shape.meta.items() if k != "repairs"}))
    assert shape_repairs(again) == (repaired, 1)
