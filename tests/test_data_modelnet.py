"""ModelNet indexing: official split, stratified seeded cross-validation folds, real samples."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.data import cv_folds, index_modelnet
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.settings import data_root

TETRA_OFF = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
FAKE = {"chair": (10, 3), "bed": (15, 2), "sofa": (5, 4)}  # class: (n train, n test)


@pytest.fixture
def fake_root(tmp_path: Path) -> Path:
    for c, (n_train, n_test) in FAKE.items():
        for split, n in (("train", n_train), ("test", n_test)):
            d = tmp_path / c / split
            d.mkdir(parents=True)
            for k in range(n):
                (d / f"{c}_{k + (0 if split == 'train' else 100):04d}.off").write_text(TETRA_OFF)
    (tmp_path / "README.txt").write_text("not a class")
    return tmp_path


def test_official_split(fake_root):
    recs = index_modelnet(str(fake_root))
    assert len(recs) == sum(a + b for a, b in FAKE.values())
    assert {r.class_name: r.label for r in recs} == {"bed": 0, "chair": 1, "sofa": 2}
    assert Counter((r.class_name, r.split) for r in recs) == {
        (c, s): n for c, (a, b) in FAKE.items() for s, n in (("train", a), ("test", b))
    }
    assert all(r.shape_id == Path(r.path).stem for r in recs)


def test_cv_folds_partition_the_train_split_stratified(fake_root):
    n_folds = 5
    folds = [index_modelnet(fake_root, fold=k, n_folds=n_folds, seed=0) for k in range(n_folds)]
    official = index_modelnet(fake_root)
    val_count = Counter()
    for recs in folds:
        assert [(r.path, r.label) for r in recs] == [(r.path, r.label) for r in official]
        for r, o in zip(recs, official, strict=True):
            assert (r.split == "test") == (o.split == "test")
            val_count[r.path] += r.split == "val"
        per_class = Counter(r.class_name for r in recs if r.split == "val")
        assert per_class == {c: a // n_folds for c, (a, _) in FAKE.items()}  # stratified
    assert all(val_count[r.path] == (r.split == "train") for r in official)


def test_cv_folds_are_seeded(fake_root):
    a = index_modelnet(fake_root, fold=1, seed=0)
    assert a == index_modelnet(fake_root, fold=1, seed=0)
    assert a != index_modelnet(fake_root, fold=1, seed=1)
    train = [r for r in index_modelnet(fake_root) if r.split == "train"]
    folds = cv_folds(train, n_folds=5, seed=0)
    assert np.array_equal(np.sort(np.concatenate([v for _, v in folds])), np.arange(len(train)))


def test_class_subset_relabels(fake_root):
    recs = index_modelnet(fake_root, classes=["sofa", "chair"])
    assert {r.class_name: r.label for r in recs} == {"chair": 0, "sofa": 1}


def test_errors(fake_root, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        index_modelnet(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no folder for class"):
        index_modelnet(fake_root, classes=["lamp"])
    with pytest.raises(DatasetError, match="fewer train shapes than n_folds=6"):
        index_modelnet(fake_root, fold=0, n_folds=6)
    with pytest.raises(DatasetError, match="fold must be in"):
        index_modelnet(fake_root, fold=5)
    (fake_root / "lamp").mkdir()
    with pytest.raises(DatasetError, match="without train/ or test/"):
        index_modelnet(fake_root)
    (fake_root / "lamp" / "test").mkdir()
    with pytest.raises(DatasetError, match="holds no .off file"):
        index_modelnet(fake_root)


def _samples() -> Path:
    p = data_root() / "modelnet_samples"
    if not p.exists():
        pytest.skip(f"real data not found at {p} (set GWCNN_DATA)")
    return p


def test_real_samples_index():
    recs = index_modelnet(_samples() / "from_ModelNet_OFF2MAT" / "ModelNet10")
    assert [(r.class_name, r.split) for r in recs] == [("bathtub", "train")] * 5
    assert [r.shape_id for r in recs] == [f"bathtub_000{k}" for k in range(1, 6)]


def test_real_samples_load_with_geometry():
    geometry = pytest.importorskip("gwcnn_repro.geometry")
    if not hasattr(geometry, "load_mesh"):
        pytest.skip("gwcnn_repro.geometry.load_mesh not available yet")
    files = sorted(_samples().rglob("*.off"))
    assert len(files) == 12
    for f in files:
        mesh = geometry.load_mesh(f)
        assert mesh.vertices.ndim == 2 and mesh.vertices.shape[1] == 3
        assert mesh.faces.shape[0] > 0
        assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.vertices.shape[0]
