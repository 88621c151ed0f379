"""Training stages as plain functions of settings dataclasses (no globals, no config reading).

- :mod:`~gwcnn_repro.train.config`: the typed config of a cell, one dataclass per Hydra group.
- :mod:`~gwcnn_repro.train.experiment`: a cell's five stages (prepare_cell_data, fit_d0,
  map_shapes, classify, evaluate) and :func:`run_cell`, which chains them.
- :func:`learn_metric`: Siamese metric learning of D0 (§4), with the D0 selected on cold maps.
- :func:`map_images`: cold images at a fixed D0, cached, the same way for train and test shapes.
"""

from gwcnn_repro.train.config import CellConfig, MetricLearningConfig, TrainerConfig
from gwcnn_repro.train.mapping import map_images
from gwcnn_repro.train.metric_learning import (
    EpochRecord,
    MetricLearningResult,
    contrastive_loss,
    learn_metric,
)

__all__ = [
    "CellConfig",
    "EpochRecord",
    "MetricLearningConfig",
    "MetricLearningResult",
    "TrainerConfig",
    "contrastive_loss",
    "learn_metric",
    "map_images",
]
