"""Plain data types of the geometry pipeline.

Shape legend: V vertices, F faces, N sampled points, K descriptor channels, R stored eigenpairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh (or a point cloud when ``faces`` has zero rows).

    Attributes:
        vertices: (V, 3) float64.
        faces: (F, 3) int64, indices into ``vertices``.
        source: where it came from (a path or a label), used in error messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: str = "<memory>"

    @property
    def is_point_cloud(self) -> bool:
        return self.faces.shape[0] == 0


@dataclass(frozen=True)
class PreparedShape:
    """A shape ready for the metric alignment layer (paper §3.2 "Parameters").

    Attributes:
        points: (N, 3) float64 sample positions on the surface (a subset of a point cloud).
        mu: (N,) float64 measure, sums to 1: each sample's share of the surface area (meshes) or
            of the input points (point clouds).
        D: (N, N) float64 symmetric distance matrix, zero diagonal, max 1.
        features: (N, K) float64 raw (un-normalised) per-point descriptors.
        feature_names: K names, e.g. ("gc", "cf", "wks").
        meta: provenance (source, n_points, distance kind, seed, ...).
        eig_U: (N, R) float32 eigenvectors of D's R largest-|λ| eigenvalues, or None. The shape
            cache adds them to every entry (``data.cache.with_eigen_factors``); ``prepare_shape``
            leaves them None.
        eig_s: (N,) float64 whole spectrum of D, ordered by decreasing |λ| (so the error of any
            truncation follows from it), or None with ``eig_U``.
    """

    points: np.ndarray
    mu: np.ndarray
    D: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...]
    meta: dict = field(default_factory=dict)
    eig_U: np.ndarray | None = None
    eig_s: np.ndarray | None = None

    @property
    def has_factors(self) -> bool:
        return self.eig_U is not None and self.eig_s is not None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])
