"""SHREC'11 indexing: the .cla parser, both layouts, the splits, and the error messages."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from gwcnn_repro.data import SHREC11_CLASS_ALIASES, index_shrec, read_cla
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.settings import data_root

TETRA_OFF = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"


def _real(*parts: str) -> Path:
    p = data_root().joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not found at {p} (set GWCNN_DATA)")
    return p


def _write_cla(path: Path, classes: dict[str, list[int]], n_models: int | None = None) -> Path:
    n = sum(map(len, classes.values())) if n_models is None else n_models
    lines = ["PSB 1", f"{len(classes)} {n}", ""]
    for name, ids in classes.items():
        lines += [f"{name} 0 {len(ids)}", *map(str, ids), ""]
    path.write_text("\r\n".join(lines))
    return path


def _flat(tmp_path: Path, classes: dict[str, list[int]]) -> Path:
    root = tmp_path / "flat"
    root.mkdir()
    for ids in classes.values():
        for i in ids:
            (root / f"T{i}.off").write_text(TETRA_OFF)
    _write_cla(root / "labels.cla", classes)
    return root


# Two classes of 20 with interleaved ids; "man_test" is renamed "man" by the default aliases.
FLAT_CLASSES = {"man_test": list(range(0, 40, 2)), "alien": list(range(1, 40, 2))}


def test_read_cla_real_categories():
    cla = read_cla(_real("shrec11_labels", "categories.txt"))
    assert cla.n_models == 600
    assert len(cla.classes) == 30
    assert all(len(ids) == 20 for ids in cla.classes.values())
    assert sorted(i for ids in cla.classes.values() for i in ids) == list(range(600))
    assert {"man_test", "snake_test"} <= set(cla.classes)


def test_cla_labels_match_meshcnn_folders():
    cla = read_cla(_real("shrec11_labels", "categories.txt"))
    records = index_shrec(_real("shrec_16"))
    by_id = cla.labels(SHREC11_CLASS_ALIASES)
    assert {r.shape_id: r.class_name for r in records} == {f"T{i}": c for i, c in by_id.items()}


def test_meshcnn_layout_split16_uses_shipped_folders():
    records = index_shrec(_real("shrec_16"), split="16")
    assert len(records) == 600
    names = sorted({r.class_name for r in records})
    assert len(names) == 30
    assert all(r.label == names.index(r.class_name) for r in records)
    counts = Counter((r.class_name, r.split) for r in records)
    assert set(counts.values()) == {16, 4}
    assert all(Path(r.path).parent.name == r.split for r in records)
    assert all(Path(r.path).parent.parent.name == r.class_name for r in records)


def test_meshcnn_layout_split10_is_seeded_and_deterministic():
    root = _real("shrec_16")
    a = index_shrec(root, split="10", seed=0)
    b = index_shrec(root, split=10, seed=0)
    c = index_shrec(root, split="10", seed=1)
    assert a == b
    assert [r.split for r in a] != [r.split for r in c]
    assert set(Counter((r.class_name, r.split) for r in a).values()) == {10}
    assert [r.label for r in a] == [r.label for r in index_shrec(root, split="16")]


def test_flat_layout(tmp_path):
    root = _flat(tmp_path, FLAT_CLASSES)
    recs = index_shrec(root, split="16", seed=3)
    assert len(recs) == 40
    assert [r.class_name for r in recs[:1]] == ["alien"] and recs[-1].class_name == "man"
    assert {r.class_name: r.label for r in recs} == {"alien": 0, "man": 1}
    assert Counter((r.class_name, r.split) for r in recs) == {
        ("alien", "train"): 16, ("alien", "test"): 4, ("man", "train"): 16, ("man", "test"): 4,
    }
    assert all(Path(r.path).name == f"{r.shape_id}.off" for r in recs)
    assert recs == index_shrec(root, split="16", seed=3, layout="flat")
    assert recs != index_shrec(root, split="16", seed=4)
    ten = index_shrec(root, split="10", seed=3)
    assert set(Counter((r.class_name, r.split) for r in ten).values()) == {10}


def test_flat_split_of_a_class_ignores_other_classes(tmp_path):
    """The draw of a class depends on its own ids only (seeded by seed and class name)."""
    both = index_shrec(_flat(tmp_path, FLAT_CLASSES), split="10", seed=0)
    (tmp_path / "b").mkdir()
    alone = index_shrec(_flat(tmp_path / "b", {"alien": FLAT_CLASSES["alien"]}), split="10")
    assert [r.split for r in both if r.class_name == "alien"] == [r.split for r in alone]


def test_flat_layout_explicit_cla_path_and_warning_for_unlabelled_files(tmp_path, caplog):
    root = _flat(tmp_path, FLAT_CLASSES)
    cla = (root / "labels.cla").rename(tmp_path / "elsewhere.cla")
    (root / "T999.off").write_text(TETRA_OFF)
    recs = index_shrec(root, cla_path=str(cla))
    assert len(recs) == 40
    assert "T999" in caplog.text


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("PSB 1\n1 3\nalien 0 3\n1\n2\n", "declares 3 models but lists 2"),
        ("PSB 1\n2 3\nalien 0 1\n1\n2\nants 0 1\n3\n", "lists more ids than its count"),
        ("PSB 1\n2 2\nalien 0 2\n1\n2\n", "declares 2 classes, file has 1"),
        ("PSB 1\n1 5\nalien 0 2\n1\n2\n", "declares 5 models, classes list 2"),
        ("PSB 1\n2 2\nalien 0 1\n1\nants 0 1\n1\n", "model 1 is in both"),
        ("PSB 1\n1 1\nalien 0 1\nx\n", "expected integers"),
        ("hello\n", "not a .cla file"),
    ],
)
def test_read_cla_errors(tmp_path, text, match):
    p = tmp_path / "bad.cla"
    p.write_text(text)
    with pytest.raises(DatasetError, match=match):
        read_cla(p)


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        index_shrec(tmp_path / "nope")
    with pytest.raises(DatasetError, match="cannot read label file"):
        read_cla(tmp_path / "nope.cla")
    with pytest.raises(DatasetError, match="neither a MeshCNN layout"):
        index_shrec(tmp_path)
    root = _flat(tmp_path, FLAT_CLASSES)
    with pytest.raises(DatasetError, match="unknown SHREC'11 split"):
        index_shrec(root, split="12")
    with pytest.raises(DatasetError, match="unknown SHREC'11 layout"):
        index_shrec(root, layout="mesh")
    (root / "T7.off").unlink()
    (root / "T9.off").unlink()
    with pytest.raises(DatasetError, match=r"2 model id\(s\) .* have no mesh file, e.g. T7, T9"):
        index_shrec(root)
    (root / "labels.cla").unlink()
    with pytest.raises(DatasetError, match="flat layout needs cla_path"):
        index_shrec(root)


def test_meshcnn_layout_errors(tmp_path):
    (tmp_path / "cat" / "train").mkdir(parents=True)
    (tmp_path / "cat" / "train" / "T1.obj").write_text("v 0 0 0\n")
    (tmp_path / "dog").mkdir()
    with pytest.raises(DatasetError, match="without train/ or test/"):
        index_shrec(tmp_path)
    (tmp_path / "dog" / "test").mkdir()
    with pytest.raises(DatasetError, match="holds no mesh file"):
        index_shrec(tmp_path)
    (tmp_path / "dog" / "test" / "T1.obj").write_text("v 0 0 0\n")
    with pytest.raises(DatasetError, match="shape id 'T1' also in"):
        index_shrec(tmp_path)
    (tmp_path / "dog" / "test" / "T1.obj").rename(tmp_path / "dog" / "test" / "T2.obj")
    with pytest.raises(DatasetError, match="a 10-train split needs more"):
        index_shrec(tmp_path, split="10")
    assert [r.split for r in index_shrec(tmp_path)] == ["train", "test"]
