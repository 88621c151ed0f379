"""ModelNet10/40 (Wu et al. 2015), the paper's §5.2 benchmark.

Layout: ``<root>/<class>/{train,test}/*.off`` (meshes, ModelNet10) or ``*.npy`` (point clouds:
ModelNet40 as (1024, 3) float16 arrays, ``$GWCNN_DATA/modelnet40_points``). Both suffixes are
indexed; ``prepare_shape`` reads either.

The official test split is kept as is. Model selection uses stratified k-fold cross-validation
over the official train split (``fold`` turns one fold's share of it into ``"val"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gwcnn_repro.data.records import ShapeRecord, class_index
from gwcnn_repro.errors import DatasetError

#: Shape files indexed: OFF meshes and NumPy point clouds (``geometry.load_shape`` reads both).
MODELNET_SUFFIXES = (".off", ".npy")


def index_modelnet(
    root: str | Path,
    fold: int | None = None,
    n_folds: int = 5,
    seed: int = 0,
    classes: Sequence[str] | None = None,
) -> list[ShapeRecord]:
    """Index a ModelNet folder (no mesh is read).

    Args:
        root: the folder holding one subfolder per class.
        fold: ``None`` for the official train/test split; ``k`` in ``[0, n_folds)`` marks the
            k-th cross-validation fold of the train split as ``"val"``.
        n_folds: number of cross-validation folds.
        seed: seed of the fold shuffle.
        classes: keep only these classes (labels index their sorted names); default: all.

    Returns:
        The records sorted by label, then split folder, then file name.

    Raises:
        DatasetError: missing root or class, a class folder without train/test, too few shapes
            of a class for ``n_folds``, or a bad ``fold``.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: ModelNet root folder does not exist")
    cdirs = {d.name: d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")}
    if classes is not None:
        unknown = sorted(set(classes) - set(cdirs))
        if unknown:
            raise DatasetError(f"{root}: no folder for class(es) {unknown}")
        cdirs = {c: cdirs[c] for c in classes}
    if not cdirs:
        raise DatasetError(f"{root}: no class folders")
    labels = class_index(cdirs)

    records: list[ShapeRecord] = []
    seen: dict[str, Path] = {}
    for c in sorted(cdirs, key=labels.__getitem__):
        splits = [s for s in ("train", "test") if (cdirs[c] / s).is_dir()]
        if not splits:
            raise DatasetError(f"{cdirs[c]}: class folder without train/ or test/ subfolder")
        n_before = len(records)
        for s in splits:
            for p in sorted((cdirs[c] / s).iterdir()):
                if p.suffix.lower() not in MODELNET_SUFFIXES:
                    continue
                if p.stem in seen:
                    raise DatasetError(f"{p}: shape id {p.stem!r} also in {seen[p.stem]}")
                seen[p.stem] = p
                records.append(ShapeRecord(str(p), labels[c], c, p.stem, s))
        if len(records) == n_before:
            raise DatasetError(
                f"{cdirs[c]}: class folder holds no .off file or .npy point cloud"
            )

    if fold is None:
        return records
    return mark_fold(records, fold, n_folds, seed)


def mark_fold(records: Sequence[ShapeRecord], fold: int, n_folds: int = 5, seed: int = 0
              ) -> list[ShapeRecord]:
    """The ``fold``-th of ``n_folds`` stratified folds of the train records becomes "val".

    Raises:
        DatasetError: a bad ``fold``, or a class with fewer than ``n_folds`` train records.
    """
    if not 0 <= fold < n_folds:
        raise DatasetError(f"data.fold must be in [0, {n_folds}), got {fold}")
    train_pos = [i for i, r in enumerate(records) if r.split == "train"]
    _, val = cv_folds([records[i] for i in train_pos], n_folds=n_folds, seed=seed)[fold]
    val_pos = {train_pos[i] for i in val.tolist()}
    return [
        ShapeRecord(r.path, r.label, r.class_name, r.shape_id, "val") if i in val_pos else r
        for i, r in enumerate(records)
    ]


def cv_folds(
    records: Sequence[ShapeRecord], n_folds: int = 5, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stratified, shuffled k-fold splits of ``records`` (usually the official train split).

    Returns:
        ``n_folds`` pairs ``(train_idx, val_idx)`` of positions into ``records``; each position
        is in exactly one ``val_idx``, and each class is spread evenly over the folds.

    Raises:
        DatasetError: a class has fewer than ``n_folds`` records.
    """
    if n_folds < 2:
        raise DatasetError(f"n_folds must be at least 2, got {n_folds}")
    y = np.array([r.label for r in records], dtype=np.int64)
    counts = {r.class_name: 0 for r in records}
    for r in records:
        counts[r.class_name] += 1
    small = sorted(c for c, n in counts.items() if n < n_folds)
    if small:
        raise DatasetError(f"class(es) {small} have fewer train shapes than n_folds={n_folds}")
    from sklearn.model_selection import StratifiedKFold  # lazy: sklearn takes ~1 s to import

    skf = StratifiedKFold(n_splits=n_folds, shuffle=True, random_state=seed)
    return list(skf.split(np.zeros((len(y), 1)), y))
