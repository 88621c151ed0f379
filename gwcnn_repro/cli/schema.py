"""Every conf group's keys, from its dataclass: ``<group>/_schema`` nodes in Hydra's config store.

Each group file starts with ``defaults: [_schema, _self_]``, so the composed group holds every
field of its dataclass at the dataclass's default (written once, in the dataclass) and the file
writes only what it sets. So ``gwcnn-run solver.d_rank=auto`` overrides a key that no YAML file
writes, with no ``+``, and an unknown key is still refused (Hydra: "not in struct").
"""

from __future__ import annotations

#: conf group -> (module, dataclass) whose fields the group holds.
GROUPS = {
    "data": ("gwcnn_repro.train.config", "DataConfig"),
    "features": ("gwcnn_repro.train.config", "FeaturesConfig"),
    "distance": ("gwcnn_repro.train.config", "DistanceConfig"),
    "grid": ("gwcnn_repro.train.config", "GridConfig"),
    "solver": ("gwcnn_repro.gw.settings", "GWSettings"),
    "metric_learning": ("gwcnn_repro.train.config", "MetricLearningConfig"),
    "model": ("gwcnn_repro.train.config", "ModelConfig"),
    "trainer": ("gwcnn_repro.train.config", "TrainerConfig"),
    "resources": ("gwcnn_repro.train.config", "ResourcesConfig"),
    "paths": ("gwcnn_repro.train.config", "PathsConfig"),
}
SCHEMA = "_schema"


def register_schemas() -> None:
    """Store ``<group>/_schema`` for every group (idempotent)."""
    import importlib

    from hydra.core.config_store import ConfigStore

    from gwcnn_repro.config import to_dict

    cs = ConfigStore.instance()
    for group, (module, name) in GROUPS.items():
        cls = getattr(importlib.import_module(module), name)
        cs.store(group=group, name=SCHEMA, node=to_dict(cls()), provider="gwcnn_repro")
