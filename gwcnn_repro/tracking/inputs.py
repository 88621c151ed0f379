"""A cell run's inputs: its training, validation and test sets as MLflow datasets.

Only metadata is logged (an :class:`mlflow.data.meta_dataset.MetaDataset`'s fields and a
profile), never a shape. Each set that has shapes is logged with ``client.log_inputs``:

    name     ``<data>[-split<s> | -fold<k>]-<split>``, <data> from :func:`data_label`:
             ``shrec11-split10-train``, ``modelnet40-fold2-val``, ``folder:mymeshes-test``,
             ``synthetic-shrec_c3_n6_t4-train``
    digest   16 hex digits of sha256 over the sorted (cache key, class name) of its shapes
             (:func:`shape_digest`). A cache key covers the mesh file's bytes and every
             preprocessing setting (points, distance, descriptors, the geometry code), so the
             digest changes when any shape or any such setting changes, and not with the
             seed: two seeds that hold the same shapes log the same dataset. A seeded draw
             (SHREC's split 10, a folder's split, a ModelNet fold) holds other shapes for
             another seed, and so has another digest.
    source   the dataset's root folder, ``$GWCNN_DATA/...`` under the data root (type local)
    profile  the number of shapes and classes, points per shape, distance, descriptors
    context  the input tag ``mlflow.data.context``: "training", "validation" or "test"

The store keeps one dataset per (name, digest) and links a run to it once, so logging a
resumed run's inputs again adds nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

#: The MLflow context of each split.
CONTEXTS = {"train": "training", "val": "validation", "test": "test"}


def data_label(data: Mapping) -> str:
    """The name of the data a run reads, from its ``data`` settings (a ``DataConfig`` as a
    dict, or the ``data.*`` params of a run folded back into one): ``shrec11``,
    ``modelnet10`` / ``modelnet40`` (``data.name``), ``synthetic-<set folder>``, and
    ``folder:<root folder's name>`` (or ``folder:<data.name>`` when the name was set)."""
    kind, name = str(data.get("dataset", "shrec")), str(data.get("name", ""))
    root = data.get("root")
    root = None if root in (None, "", "None", "null") else str(root)
    if kind == "shrec":
        return "shrec11"
    if kind == "modelnet":
        return name or "modelnet"
    if kind == "folder":
        if not name or name.startswith("folder:"):
            return f"folder:{Path(root).name if root else name.removeprefix('folder:')}"
        return f"folder:{name}"
    s = data.get("synthetic") or {}
    folder = Path(root).name if root else (
        f"{s.get('layout', 'shrec')}_c{s.get('classes', 3)}_n{s.get('per_class', 6)}"
        f"_t{s.get('train', 4)}")
    return f"synthetic-{folder}"


def data_from_params(params: Mapping[str, str]) -> dict:
    """A run's ``data.*`` params as the nested dict :func:`data_label` reads."""
    out: dict = {"synthetic": {}}
    for k, v in params.items():
        if k.startswith("data.synthetic."):
            out["synthetic"][k.removeprefix("data.synthetic.")] = v
        elif k.startswith("data."):
            out[k.removeprefix("data.")] = v
    return out


def set_name(data: Mapping, split: str) -> str:
    """The dataset name of one split: :func:`data_label`, SHREC's split or the fold, split."""
    part = ""
    if data.get("dataset") == "shrec":
        part = f"-split{data.get('split')}"
    elif data.get("fold") not in (None, "None", "null"):
        part = f"-fold{data.get('fold')}"
    return f"{data_label(data)}{part}-{split}"


def shape_digest(keys: Sequence[str], class_names: Sequence[str]) -> str:
    """16 hex digits of sha256 over the sorted (cache key, class name) pairs of a set."""
    lines = sorted(f"{k} {c}" for k, c in zip(keys, class_names, strict=True))
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


def source_path(root: str | os.PathLike, data_dir: str | os.PathLike | None) -> str:
    """``root`` as ``$GWCNN_DATA/<rel>`` when it lies under ``data_dir`` (the data root the
    run was given), relative to the repository inside it, else absolute (a key of the input
    set, so never ``../`` beside the checkout: :func:`~gwcnn_repro.provenance.portable_path`)."""
    from gwcnn_repro.provenance import portable_path

    return portable_path(root, data_dir, beside=False)


@dataclass(frozen=True)
class InputSet:
    """One split of a run's data, as it is logged.

    Attributes:
        name, digest, source, context: see the module doc.
        profile: what the dataset's profile shows (JSON-able).
    """

    name: str
    digest: str
    source: str
    context: str
    profile: dict


def input_sets(data: Mapping, records: Sequence, keys: Sequence[str], source: str,
               prepared: Mapping | None = None) -> list[InputSet]:
    """The sets of one run, in the order train, val, test (the splits without shapes left out).

    Args:
        data: the run's ``data`` settings (a ``DataConfig`` as a dict).
        records: the ``ShapeRecord`` of every shape the run read (bad meshes skipped).
        keys: ``keys[i]``: the cache key of ``records[i]``.
        prepared: preprocessing facts for the profile (points, distance, descriptors).
    """
    if len(records) != len(keys):
        raise ValueError(f"{len(records)} records but {len(keys)} keys")
    out = []
    for split, context in CONTEXTS.items():
        pos = [i for i, r in enumerate(records) if r.split == split]
        if not pos:
            continue
        names = [records[i].class_name for i in pos]
        out.append(InputSet(
            name=set_name(data, split), digest=shape_digest([keys[i] for i in pos], names),
            source=source, context=context,
            profile={"shapes": len(pos), "classes": len(set(names)), **(prepared or {})}))
    return out


def _dataset_input(s: InputSet):
    """The store's entity of a set: a MetaDataset's fields plus the profile (which a
    MetaDataset does not carry), tagged with its context."""
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.data.sources import LocalArtifactDatasetSource
    from mlflow.entities import Dataset, DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    d = MetaDataset(LocalArtifactDatasetSource(s.source), name=s.name, digest=s.digest).to_dict()
    entity = Dataset(name=d["name"], digest=d["digest"], source_type=d["source_type"],
                     source=d["source"], profile=json.dumps(s.profile))
    return DatasetInput(entity, tags=[InputTag(MLFLOW_DATASET_CONTEXT, s.context)])


def log_cell_inputs(client, run_id: str, cfg, data) -> list[InputSet]:
    """Log the sets of a cell's :class:`~gwcnn_repro.train.experiment.CellData` as the run's
    inputs (``client.log_inputs``); returns what was logged."""
    from dataclasses import asdict

    from gwcnn_repro.train.experiment import data_root

    ds = data.data.ds  # the ShapeDataset under the channel subset: records and cache keys
    prepared = {"points_per_shape": cfg.data.n_points, "distance": cfg.distance.kind,
                "descriptors": ",".join(cfg.features.prepare)}
    sets = input_sets(asdict(cfg.data), ds.records, ds.keys,
                      source_path(data_root(cfg), cfg.paths.data_dir), prepared)
    client.log_inputs(run_id, datasets=[_dataset_input(s) for s in sets])
    return sets
