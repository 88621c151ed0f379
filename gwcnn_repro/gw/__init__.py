"""The metric alignment layer: entropic GW maps, their gradients, grids.

Public API: :func:`entropic_gw`, :func:`gw_solve`, :class:`GWSolution`, :class:`WarmStart`.
"""

from gwcnn_repro.gw._solver import GWSolution, WarmStart, entropic_gw, gw_solve

__all__ = ["GWSolution", "WarmStart", "entropic_gw", "gw_solve"]
