"""Datasets (SHREC'11, ModelNet, synthetic articulated shapes) and the prepared-shape cache.

Indexers read no mesh: they return ``ShapeRecord``s (path, label, class, id, split).
``preprocess_dataset`` turns records into ``PreparedShape``s in parallel through ``ShapeCache``.
Every entry point takes plain values (paths as ``str``), so configs can build them with
``_target_``.
"""

from gwcnn_repro.data.cache import ShapeCache, cache_key, file_sha256
from gwcnn_repro.data.modelnet import cv_folds, index_modelnet
from gwcnn_repro.data.preprocess import PreparedDataset, SkippedShape, preprocess_dataset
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
    "PreparedDataset",
    "ShapeCache",
    "ShapeRecord",
    "SkippedShape",
    "cache_key",
    "class_index",
    "class_names_of",
    "cv_folds",
    "file_sha256",
    "index_modelnet",
    "index_shrec",
    "make_synthetic_dataset",
    "make_synthetic_shape",
    "preprocess_dataset",
    "read_cla",
    "select",
]
