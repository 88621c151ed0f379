"""The metric alignment layer: entropic GW maps, their gradients, grids.

Public API:

- :class:`GWSettings`: the solver's settings and every default, in one place.
- :func:`entropic_gw` / :func:`gw_solve`: Γ(D0, D) by Solomon et al. 2016, Alg. 1, with the
  implicit backward (or the unrolled reference); :class:`GWSolution`, :class:`WarmStart`.
- :class:`LowRankMetric` (D ≈ U·diag(s)·Uᵀ), :func:`factor_metric`, :func:`factor_grid_metric`:
  factored metrics, which both take in place of a dense D or a fixed D0 (products O(M·N·r)).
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
from gwcnn_repro.gw.lowrank import LowRankMetric, factor_grid_metric, factor_metric
from gwcnn_repro.gw.reference import gw_alg1_reference
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.gw.warm_store import DiskWarmStartStore, WarmStartStore, tensor_fingerprint

__all__ = [
    "DiskWarmStartStore",
    "GWSettings",
    "GWSolution",
    "LearnableMetric",
    "LowRankMetric",
    "MetricAlignment",
    "WarmStart",
    "WarmStartStore",
    "apply_d4",
    "d4_orbit",
    "entropic_gw",
    "factor_grid_metric",
    "factor_metric",
    "grid_metric",
    "grid_points",
    "gw_alg1_reference",
    "gw_solve",
    "make_grid_metric",
    "tensor_fingerprint",
]
