"""The metric alignment layer: entropic GW maps, their gradients, grids.

Public API:

- :func:`entropic_gw` / :func:`gw_solve`: Γ(D0, D) by Solomon et al. 2016, Alg. 1, with the
  implicit backward (or the unrolled reference); :class:`GWSolution`, :class:`WarmStart`.
- :mod:`gwcnn_repro.gw.grid`: grid metrics (regular, distorted), D4, :class:`LearnableMetric`.
- :class:`MetricAlignment`: the nn.Module of paper Fig. 5; :class:`WarmStartStore`, its
  per-shape warm starts keyed by a fingerprint of the problem (:class:`DiskWarmStartStore`
  keeps them in files).
- :func:`gw_alg1_reference`: a slow numpy transcription of Alg. 1, the test oracle for η < 1.
"""

from gwcnn_repro.gw._solver import GWSolution, WarmStart, entropic_gw, gw_solve
from gwcnn_repro.gw.grid import (
    LearnableMetric,
    apply_d4,
    d4_orbit,
    grid_metric,
    grid_points,
    make_grid_metric,
)
from gwcnn_repro.gw.layer import MetricAlignment
from gwcnn_repro.gw.reference import gw_alg1_reference
from gwcnn_repro.gw.warm_store import DiskWarmStartStore, WarmStartStore, tensor_fingerprint

__all__ = [
    "DiskWarmStartStore",
    "GWSolution",
    "LearnableMetric",
    "MetricAlignment",
    "WarmStart",
    "WarmStartStore",
    "apply_d4",
    "d4_orbit",
    "entropic_gw",
    "grid_metric",
    "grid_points",
    "gw_alg1_reference",
    "gw_solve",
    "make_grid_metric",
    "tensor_fingerprint",
]
