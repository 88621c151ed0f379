"""Parallel dataset preprocessing: bad meshes are skipped with their reason, the cache is used."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.data import PreparedDataset, ShapeRecord, index_shrec, preprocess_dataset
from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry.types import PreparedShape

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
    for a, b in zip(first.shapes, second.shapes, strict=True):
        assert np.array_equal(a.D, b.D) and a.meta == b.meta
    assert len(second.skipped) == 2  # failures are not cached: retried and reported again
    other = _run(records, tmp_path / "cache", n_points=6)
    assert other.n_cache_hits == 0 and other.shapes[0].D.shape == (6, 6)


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
