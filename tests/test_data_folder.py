"""``data=folder``: any ``<class>/**/*.{obj,off,ply}`` tree, seeded per-class splits that do not
depend on the listing order, clear errors, and a cell that runs past a corrupt mesh."""

from __future__ import annotations

import dataclasses
import random
from collections import Counter
from pathlib import Path

import pytest

from gwcnn_repro.data import FolderSplitError, index_folder
from gwcnn_repro.errors import DatasetError, GWCNNError, SettingError

TETRA_OFF = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
# class -> files, relative to the class folder: flat, nested, every suffix, one upper-case
TREE = {
    "cup": ["a.off", "b.obj", "c.ply", "train/d.off", "test/e.off", "x/y/z.OFF"],
    "bowl": ["1.off", "2.off", "3.off", "4.off"],
    "pot": ["train/p.off", "test/p.off"],  # the same stem twice: ids are relative paths
}


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    root = tmp_path / "shapes"
    for c, files in TREE.items():
        for f in files:
            p = root / c / f
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(TETRA_OFF)  # not parsed by the indexer
    (root / "cup" / "notes.txt").write_text("not a mesh")
    (root / "cup" / ".hidden.off").write_text(TETRA_OFF)
    (root / ".git").mkdir()
    (root / ".git" / "x.off").write_text(TETRA_OFF)
    (root / "README.off").write_text(TETRA_OFF)  # not in a class folder
    return root


def _train_ids(records) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for r in records:
        out.setdefault(r.class_name, set())
        if r.split == "train":
            out[r.class_name].add(r.shape_id)
    return out


def test_indexes_every_mesh_below_each_class_folder(tree):
    recs = index_folder(tree, train_fraction=0.5, seed=0)
    assert {r.class_name: r.label for r in recs} == {"bowl": 0, "cup": 1, "pot": 2}
    ids = {c: sorted(r.shape_id for r in recs if r.class_name == c) for c in TREE}
    assert ids == {c: sorted(f"{c}/{f}" for f in fs) for c, fs in TREE.items()}
    assert all(Path(r.path) == tree / r.shape_id for r in recs)
    assert len({r.shape_id for r in recs}) == len(recs)  # pot's two p.off stay apart
    # sorted by label, then relative path
    assert recs == sorted(recs, key=lambda r: (r.label, r.shape_id))


@pytest.mark.parametrize("fraction,expected", [
    (0.5, {"cup": 3, "bowl": 2, "pot": 1}),
    (0.3, {"cup": 2, "bowl": 1, "pot": 1}),  # 1.8 -> 2, 1.2 -> 1, 0.6 -> 1
    (0.01, {"cup": 1, "bowl": 1, "pot": 1}),  # at least one train shape
    (0.99, {"cup": 5, "bowl": 3, "pot": 1}),  # and at least one test shape
])
def test_split_sizes_per_class(tree, fraction, expected):
    recs = index_folder(tree, train_fraction=fraction, seed=3)
    counts = Counter((r.class_name, r.split) for r in recs)
    for c, files in TREE.items():
        assert counts[c, "train"] == expected[c]
        assert counts[c, "test"] == len(files) - expected[c] >= 1


def test_same_seed_same_split_other_seeds_differ(tree):
    a = index_folder(tree, seed=0)
    assert a == index_folder(tree, seed=0)
    cup = {s: _train_ids(index_folder(tree, seed=s))["cup"] for s in range(8)}
    assert len(set(map(frozenset, cup.values()))) > 1  # C(6, 3) = 20 draws


def _shuffling(real, rng: random.Random):
    """A ``Path`` method that returns ``real``'s entries in a shuffled order."""

    def method(self, *args, **kwargs):
        items = list(real(self, *args, **kwargs))
        rng.shuffle(items)
        return iter(items)

    return method


def test_split_does_not_depend_on_listing_order(tree, monkeypatch):
    ref = index_folder(tree, seed=5)
    real_iterdir, real_rglob = Path.iterdir, Path.rglob
    for k in range(3):
        rng = random.Random(k)
        monkeypatch.setattr(Path, "iterdir", _shuffling(real_iterdir, rng))
        monkeypatch.setattr(Path, "rglob", _shuffling(real_rglob, rng))
        assert index_folder(tree, seed=5) == ref


def test_a_class_split_does_not_depend_on_the_other_classes(tree):
    before = _train_ids(index_folder(tree, seed=2))
    (tree / "aardvark").mkdir()  # sorts first: every label shifts
    for k in range(3):
        (tree / "aardvark" / f"{k}.off").write_text(TETRA_OFF)
    after = _train_ids(index_folder(tree, seed=2))
    assert {c: after[c] for c in TREE} == before


def test_errors_name_the_root_and_the_class(tree, tmp_path):
    with pytest.raises(DatasetError, match=r"nope: folder dataset root does not exist"):
        index_folder(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "loose.off").write_text(TETRA_OFF)
    with pytest.raises(DatasetError, match=r"empty: no class folders"):
        index_folder(empty)
    (tree / "lonely").mkdir()
    (tree / "lonely" / "only.off").write_text(TETRA_OFF)
    with pytest.raises(FolderSplitError, match=rf"{tree}: class 'lonely' has 1 mesh file"):
        index_folder(tree)
    (tree / "lonely" / "only.off").unlink()
    (tree / "lonely" / "readme.txt").write_text("")
    with pytest.raises(FolderSplitError, match=r"class 'lonely' has 0 mesh file"):
        index_folder(tree)
    assert issubclass(FolderSplitError, DatasetError) and issubclass(FolderSplitError, ValueError)
    for bad in (0.0, 1.0, -0.5, 2):
        with pytest.raises(SettingError, match="train_fraction"):
            index_folder(tree, train_fraction=bad)


def test_a_folder_cell_skips_and_records_a_corrupt_mesh(tmp_path, monkeypatch):
    """run_cell on a user folder (OBJ, OFF and PLY in nested folders): the corrupt file is
    skipped and recorded, a mesh with a degenerate face is repaired and recorded, the rest
    trains and is evaluated."""
    import trimesh

    from gwcnn_repro.data.synthetic import make_synthetic_shape, write_obj, write_off
    from gwcnn_repro.gw import GWSettings
    from gwcnn_repro.train import config as tc
    from gwcnn_repro.train.experiment import run_cell

    root = tmp_path / "mine"
    for c, name in enumerate(("biped", "snake", "star")):
        for j in range(5):
            m = make_synthetic_shape(name, seed=10 * c + j)
            p = root / name / ("train" if j < 2 else "more/deep") / f"s{j}"
            p.parent.mkdir(parents=True, exist_ok=True)
            if j % 3 == 0:
                write_obj(p.with_suffix(".obj"), m)
            elif j % 3 == 1:
                write_off(p.with_suffix(".off"), m, fused_header=j == 4)
            else:
                trimesh.Trimesh(m.vertices, m.faces, process=False).export(p.with_suffix(".ply"))
    bad = root / "snake" / "train" / "s1.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")  # truncated: the face line is missing
    fixed = root / "star" / "train" / "s0.obj"
    with fixed.open("a") as fh:
        fh.write("f 1 1 2\n")  # a face with a repeated vertex: dropped on loading, recorded
    cfg = tc.CellConfig(
        data=tc.DataConfig(name="mine", dataset="folder", root=str(root), train_fraction=0.6,
                           n_points=50),
        grid=tc.GridConfig(kind="distorted", size=8),
        solver=GWSettings(alpha=0.01, n_iter_cold=20),
        model=tc.ModelConfig(channels=(8, 16), hidden=32),
        trainer=tc.TrainerConfig(epochs=10, batch_size=8, lr=3e-3),
        paths=tc.PathsConfig(cache_dir=str(tmp_path / "cache")),
    )
    recs = index_folder(root, train_fraction=0.6, seed=0)
    bad_split = next(r.split for r in recs if r.path == str(bad))
    res = run_cell(cfg)
    assert res.class_names == ["biped", "snake", "star"]
    assert res.metrics["n_skipped"] == 1
    assert res.skipped[0][0] == str(bad) and "truncated" in res.skipped[0][1]
    assert res.metrics["n_repaired"] == 1 and res.metrics["n_repairs_unrecorded"] == 0
    assert res.data.repaired[0][0] == str(fixed)
    assert res.data.repaired[0][1][0].startswith("dropped 1 degenerate faces")
    n = {"train": 9, "test": 6}
    n[bad_split] -= 1
    assert (res.metrics["n_train"], res.metrics["n_test"]) == (n["train"], n["test"])
    assert 0 <= res.metrics["test_accuracy"] <= 1
    # the same cell without a root names the setting
    with pytest.raises(GWCNNError, match="data.root"):
        run_cell(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=None)))
