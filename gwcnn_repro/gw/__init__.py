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

from gwcnn_repro._lazy import lazy_exports

# Imported on first use (gwcnn_repro._lazy): reading GWSettings costs no torch import.
_EXPORTS = {
    "GWSolution": "_solver", "WarmStart": "_solver", "entropic_gw": "_solver",
    "gw_solve": "_solver",
    "LearnableMetric": "grid", "apply_d4": "grid", "d4_orbit": "grid", "grid_metric": "grid",
    "grid_points": "grid", "make_grid_metric": "grid",
    "MetricAlignment": "layer",
    "LowRankMetric": "lowrank", "factor_grid_metric": "lowrank", "factor_metric": "lowrank",
    "gw_alg1_reference": "reference",
    "GWSettings": "settings",
    "DiskWarmStartStore": "warm_store", "WarmStartStore": "warm_store",
    "tensor_fingerprint": "warm_store",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
