"""Pairwise distance matrices D of the sampled points (paper §3.2 "Parameters").

Shape legend: N sampled points.

Geodesic distances follow the paper: Dijkstra on the graph joining every point to its 5 nearest
neighbours (symmetrised, edge weight = Euclidean length), with disconnected components joined
iteratively by their closest point pairs. Both kinds are normalised by their maximum, as the paper
does for every distance matrix (§3.2, "GW minimization").
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

# Neighbours per point in the geodesic graph (paper §3.2).
GEODESIC_NEIGHBORS = 5


def euclidean_distances(points: np.ndarray, *, normalize: bool = True) -> np.ndarray:
    """Straight-line distances.

    Args:
        points: (N, 3) float64.
        normalize: divide by the maximum so that max(D) = 1 (paper §3.2).

    Returns:
        (N, N) float64, symmetric, zero diagonal.
    """
    d = cdist(points, points)
    return _finish(d, normalize)


def knn_graph(points: np.ndarray, n_neighbors: int = GEODESIC_NEIGHBORS) -> sp.csr_matrix:
    """Symmetrised k-nearest-neighbour graph with Euclidean edge lengths.

    Args:
        points: (N, 3) float64, distinct rows.
        n_neighbors: k; an edge (i, j) exists if j is among i's k nearest or i among j's.

    Returns:
        (N, N) sparse symmetric matrix of edge lengths.
    """
    n = points.shape[0]
    k = min(n_neighbors, n - 1)
    if k < 1:
        return sp.csr_matrix((n, n))
    dist, idx = cKDTree(points).query(points, k=k + 1)  # column 0 is the point itself
    rows = np.repeat(np.arange(n), k)
    g = sp.csr_matrix((dist[:, 1:].ravel(), (rows, idx[:, 1:].ravel())), shape=(n, n))
    return g.maximum(g.T).tocsr()


def connect_components(points: np.ndarray, graph: sp.csr_matrix) -> sp.csr_matrix:
    """Join the graph's components by their closest point pairs until it is connected.

    Each round links every component to its nearest other component (Boruvka's rule), so the
    number of rounds is at most log2 of the number of components.

    Args:
        points: (N, 3) float64.
        graph: (N, N) sparse symmetric edge lengths.

    Returns:
        (N, N) sparse symmetric edge lengths of a connected graph (a superset of ``graph``).
    """
    g = graph.tocsr()
    while True:
        n_comp, labels = connected_components(g, directed=False)
        if n_comp <= 1:
            return g
        rows, cols, vals = [], [], []
        for c in range(n_comp):
            inside = np.flatnonzero(labels == c)
            outside = np.flatnonzero(labels != c)
            dist, j = cKDTree(points[outside]).query(points[inside])
            best = int(np.argmin(dist))
            rows.append(inside[best])
            cols.append(outside[j[best]])
            vals.append(dist[best])
        # Coincident points across components would give a zero (absent) edge: keep it positive.
        vals = np.maximum(np.asarray(vals), np.finfo(np.float64).tiny)
        bridge = sp.csr_matrix((vals, (rows, cols)), shape=g.shape)
        g = g.maximum(bridge).maximum(bridge.T).tocsr()


def geodesic_distances(
    points: np.ndarray, *, n_neighbors: int = GEODESIC_NEIGHBORS, normalize: bool = True
) -> np.ndarray:
    """Graph geodesic distances on the (connected) k-NN graph of the points (paper §3.2).

    Args:
        points: (N, 3) float64, distinct rows.
        n_neighbors: k of the k-NN graph (5 in the paper).
        normalize: divide by the maximum so that max(D) = 1.

    Returns:
        (N, N) float64, symmetric, zero diagonal, finite; never below the Euclidean distance.
    """
    g = connect_components(points, knn_graph(points, n_neighbors))
    d = dijkstra(g, directed=True)  # g is symmetric: skips scipy's own symmetrisation
    return _finish(d, normalize)


def _finish(d: np.ndarray, normalize: bool) -> np.ndarray:
    # Dijkstra's two directions can differ in the last bit; average so D is exactly symmetric.
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    if normalize:
        top = d.max()
        if top > 0:
            d /= top
    return d
