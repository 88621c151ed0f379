"""Any folder of meshes, one sub-folder per class: a user's own shapes (``data=folder``).

Layout: ``<root>/<class>/**/*.{obj,off,ply}``. The class is the name of the top-level sub-folder;
mesh files anywhere below it (``<class>/x.off``, ``<class>/train/x.off``, ...) are all taken, in
the order of their relative paths. Any train/test sub-folders are ignored: the split is drawn.

Split: each class draws ``round(train_fraction * n)`` train shapes (at least 1 and at most
``n - 1``), the rest is the test set, from a generator seeded by ``(seed, crc32(class name))``
over the class's files in sorted relative-path order, like SHREC'11's drawn splits
(:mod:`gwcnn_repro.data.shrec`). So a split depends on the seed and on which files exist, not on
the order the file system lists them in, nor on the other classes.

Hidden files and folders (a name starting with ".") are skipped. No mesh is read here: a bad
mesh is skipped (and recorded) by the preprocessing, like in every dataset.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np

from gwcnn_repro.data.records import ShapeRecord, class_index
from gwcnn_repro.errors import DatasetError, SettingError

FOLDER_SUFFIXES = (".obj", ".off", ".ply")


class FolderSplitError(DatasetError):
    """A class of a folder dataset has too few shapes for a train and a test shape."""


def index_folder(root: str | Path, train_fraction: float = 0.5, seed: int = 0) -> list[ShapeRecord]:
    """Index ``<root>/<class>/**/*.{obj,off,ply}`` with a seeded per-class train/test split.

    Args:
        root: the folder holding one sub-folder per class.
        train_fraction: share of each class drawn as training shapes, in (0, 1); the count is
            rounded half up and kept in [1, n - 1], so every class has both splits.
        seed: seed of the draw.

    Returns:
        The records sorted by label, then relative path. ``shape_id`` is the file's path
        relative to ``root`` (e.g. ``"chair/train/c1.off"``), unique within the dataset; labels
        index the sorted class names.

    Raises:
        SettingError: ``train_fraction`` is not in (0, 1).
        DatasetError: ``root`` is missing or holds no class folder.
        FolderSplitError: a class has fewer than 2 mesh files (names the class and the root).
    """
    root = Path(root)
    train_fraction = float(train_fraction)
    if not 0.0 < train_fraction < 1.0:
        raise SettingError(f"data.train_fraction must be in (0, 1), got {train_fraction}")
    if not root.is_dir():
        raise DatasetError(f"{root}: folder dataset root does not exist (data.root)")
    cdirs = sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not cdirs:
        raise DatasetError(
            f"{root}: no class folders (expected <class>/*{{{','.join(FOLDER_SUFFIXES)}}})"
        )
    files = {d.name: _mesh_files(root, d) for d in cdirs}
    for c, rel in files.items():
        if len(rel) < 2:
            raise FolderSplitError(
                f"{root}: class {c!r} has {len(rel)} mesh file(s) {FOLDER_SUFFIXES}; a train/test "
                "split needs at least 2"
            )
    labels = class_index(files)
    records = []
    for c in sorted(files, key=labels.__getitem__):
        rel = files[c]
        n_train = min(max(math.floor(train_fraction * len(rel) + 0.5), 1), len(rel) - 1)
        rng = np.random.default_rng([int(seed), zlib.crc32(c.encode())])
        train = set(rng.permutation(len(rel))[:n_train].tolist())
        records += [
            ShapeRecord(str(root / r), labels[c], c, r, "train" if j in train else "test")
            for j, r in enumerate(rel)
        ]
    return records


def _mesh_files(root: Path, cdir: Path) -> list[str]:
    """Relative POSIX paths of the mesh files below ``cdir``, sorted, hidden entries skipped."""
    out = []
    for p in cdir.rglob("*"):
        rel = p.relative_to(root)
        if p.suffix.lower() in FOLDER_SUFFIXES and p.is_file() and not any(
            part.startswith(".") for part in rel.parts
        ):
            out.append(rel.as_posix())
    return sorted(out)
