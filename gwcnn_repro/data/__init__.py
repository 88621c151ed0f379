"""Datasets (SHREC'11, ModelNet, any class-per-folder tree, synthetic articulated shapes) and the
prepared-shape cache.

Indexers read no mesh: they return ``ShapeRecord``s (path, label, class, id, split).
``preprocess_dataset`` turns records into ``PreparedShape``s in parallel through ``ShapeCache``;
``prepare_lazy_dataset`` fills the cache and returns a ``ShapeDataset`` that loads one float32
shape per item (``ShapeDataset.with_factors``: also D ≈ U·diag(s)·Uᵀ from the eigenpairs every
entry stores), and ``collate_shapes`` pads items into a masked ``ShapeBatch``. Parallel jobs fill
the cache once: each entry is prepared under a per-entry file lock, failures are recorded. Those
names (``gwcnn_repro.data.dataset``) import torch, so they load on first use: the mesh readers do
not pay for torch (a preprocessing worker does, once, for the eigenpairs: ``gw.lowrank`` imports
it).
Every entry point takes plain values (paths as ``str``), so configs can build them with
``_target_``.
"""

from typing import TYPE_CHECKING

from gwcnn_repro.data.cache import ShapeCache, cache_key, file_sha256
from gwcnn_repro.data.folder import FolderSplitError, index_folder
from gwcnn_repro.data.modelnet import cv_folds, index_modelnet
from gwcnn_repro.data.preprocess import (
    PreparedDataset,
    SkippedShape,
    prepare_lazy_dataset,
    preprocess_dataset,
    shape_repairs,
    shapes_to_prepare,
)
from gwcnn_repro.data.records import ShapeRecord, class_index, class_names_of, select
from gwcnn_repro.data.shrec import SHREC11_CLASS_ALIASES, ClaFile, index_shrec, read_cla
from gwcnn_repro.data.synthetic import (
    SYNTHETIC_CLASSES,
    make_synthetic_dataset,
    make_synthetic_shape,
)

__all__ = [
    "SHREC11_CLASS_ALIASES",
    "SYNTHETIC_CLASSES",
    "ClaFile",
    "FolderSplitError",
    "PreparedDataset",
    "ShapeBatch",
    "ShapeCache",
    "ShapeDataset",
    "ShapeItem",
    "ShapeRecord",
    "SkippedShape",
    "cache_key",
    "class_index",
    "class_names_of",
    "collate_shapes",
    "cv_folds",
    "file_sha256",
    "index_folder",
    "index_modelnet",
    "index_shrec",
    "make_synthetic_dataset",
    "make_synthetic_shape",
    "prepare_lazy_dataset",
    "shape_repairs",
    "shapes_to_prepare",
    "preprocess_dataset",
    "read_members",
    "read_cla",
    "select",
]

if TYPE_CHECKING:
    from gwcnn_repro.data.dataset import (
        ShapeBatch,
        ShapeDataset,
        ShapeItem,
        collate_shapes,
        read_members,
    )

_LAZY = {
    name: "gwcnn_repro.data.dataset"
    for name in ("ShapeBatch", "ShapeDataset", "ShapeItem", "collate_shapes", "read_members")
}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
