"""Training stages as plain functions of settings dataclasses (no globals, no config reading).

- :mod:`~gwcnn_repro.train.config`: the typed config of a cell, one dataclass per Hydra group.
- :mod:`~gwcnn_repro.train.experiment`: a cell's five stages (prepare_cell_data, fit_d0,
  map_shapes, classify, evaluate) and :func:`run_cell`, which chains them.
- :func:`learn_metric`: Siamese metric learning of D0 (§4), with the D0 selected on cold maps.
- :func:`map_images`: cold images at a fixed D0, cached, the same way for train and test shapes.

The names are imported on first use (:mod:`gwcnn_repro._lazy`).
"""

from gwcnn_repro._lazy import lazy_exports

_EXPORTS = {
    "CellConfig": "config",
    "MetricLearningConfig": "config",
    "TrainerConfig": "config",
    "EpochRecord": "metric_learning",
    "MetricLearningResult": "metric_learning",
    "contrastive_loss": "metric_learning",
    "learn_metric": "metric_learning",
    "map_images": "mapping",
    "run_cell": "experiment",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
