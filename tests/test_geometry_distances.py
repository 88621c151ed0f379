"""Distance matrices (paper §3.2): metric properties, geodesic >= Euclidean, connectivity."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from gwcnn_repro.geometry import (
    clean_mesh,
    connect_components,
    euclidean_distances,
    geodesic_distances,
    knn_graph,
    sample_surface_points,
)

# Dijkstra sums a few dozen edge lengths: rounding stays far below 1e-12 of the diameter.
METRIC_ATOL = 1e-12
# The 5-NN graph path between antipodes of a unit sphere is a zig-zag of chords: measured ~3%
# longer than pi at 600 points; 10% bounds it while still ruling out Euclidean (2 < pi / 1.1).
SPHERE_DIAMETER_RTOL = 0.10


@pytest.fixture(scope="module")
def sphere_points():
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(tm.vertices, tm.faces, "sphere")
    return sample_surface_points(mesh, 600, seed=0).points


def _check_distance_matrix(D: np.ndarray, n: int) -> None:
    assert D.shape == (n, n)
    assert np.isfinite(D).all()
    assert D.max() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_array_equal(np.diag(D), 0.0)
    np.testing.assert_array_equal(D, D.T)
    assert (D[~np.eye(n, dtype=bool)] > 0).all()


def test_euclidean_matrix_properties(sphere_points):
    D = euclidean_distances(sphere_points)
    _check_distance_matrix(D, len(sphere_points))
    raw = euclidean_distances(sphere_points, normalize=False)
    i, j = 3, 77
    assert raw[i, j] == pytest.approx(np.linalg.norm(sphere_points[i] - sphere_points[j]))


def test_geodesic_matrix_properties(sphere_points):
    _check_distance_matrix(geodesic_distances(sphere_points), len(sphere_points))


def test_geodesic_never_shorter_than_euclidean(sphere_points):
    geo = geodesic_distances(sphere_points, normalize=False)
    euc = euclidean_distances(sphere_points, normalize=False)
    assert (geo >= euc - METRIC_ATOL).all()
    # Normalised matrices compare the same way once rescaled by their maxima.
    scale_g, scale_e = geo.max(), euc.max()
    assert (
        geodesic_distances(sphere_points) * scale_g
        >= euclidean_distances(sphere_points) * scale_e - METRIC_ATOL
    ).all()


def test_geodesic_triangle_inequality(sphere_points):
    D = geodesic_distances(sphere_points[:200])
    for j in range(D.shape[0]):
        assert (D <= D[:, j, None] + D[None, j, :] + METRIC_ATOL).all()


def test_geodesic_sphere_diameter_is_about_pi(sphere_points):
    top = geodesic_distances(sphere_points, normalize=False).max()
    assert np.pi <= top * (1 + SPHERE_DIAMETER_RTOL) and top <= np.pi * (1 + SPHERE_DIAMETER_RTOL)


def test_knn_graph_is_symmetric_with_euclidean_weights(sphere_points):
    g = knn_graph(sphere_points, 5)
    assert (abs(g - g.T) > 0).nnz == 0
    rows, cols = g.nonzero()
    np.testing.assert_allclose(
        np.asarray(g[rows, cols]).ravel(),
        np.linalg.norm(sphere_points[rows] - sphere_points[cols], axis=1),
    )
    assert (np.diff(g.indptr) >= 5).all()  # every point keeps its own 5 neighbours


def test_two_separated_spheres_give_connected_finite_geodesics(sphere_points):
    gap = 5.0
    far = sphere_points + np.array([2.0 + gap, 0.0, 0.0])
    pts = np.vstack([sphere_points, far])
    n_comp, _ = connected_components(knn_graph(pts), directed=False)
    assert n_comp == 2
    raw = geodesic_distances(pts, normalize=False)
    assert np.isfinite(raw).all()
    n = len(sphere_points)
    # Crossing needs the bridge (at least the gap) plus the walks to and from it.
    assert raw[:n, n:].min() >= gap - METRIC_ATOL
    _check_distance_matrix(geodesic_distances(pts), 2 * n)


def test_many_components_are_all_joined():
    rng = np.random.default_rng(0)
    blobs = [rng.normal(size=(30, 3)) * 0.1 + 3.0 * c for c in np.eye(3)]
    pts = np.vstack(blobs + [rng.normal(size=(30, 3)) * 0.1 - 3.0])
    g = connect_components(pts, knn_graph(pts))
    assert connected_components(g, directed=False)[0] == 1
    assert np.isfinite(geodesic_distances(pts)).all()


def test_geodesic_matches_networkx_reference():
    import networkx as nx  # a torch dependency, so always installed

    pts = np.random.default_rng(2).random((60, 3))
    g = connect_components(pts, knn_graph(pts))
    ref = nx.Graph()
    rows, cols = g.nonzero()
    ref.add_weighted_edges_from(
        (int(i), int(j), float(g[i, j])) for i, j in zip(rows, cols, strict=True)
    )
    want = np.zeros((60, 60))
    for i, lengths in nx.all_pairs_dijkstra_path_length(ref):
        for j, d in lengths.items():
            want[i, j] = d
    np.testing.assert_allclose(geodesic_distances(pts, normalize=False), want, atol=METRIC_ATOL)


def test_components_are_bridged_by_their_closest_pair():
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(4)
    a = rng.random((40, 3))
    b = rng.random((40, 3)) + np.array([4.0, 1.0, 0.0])
    pts = np.vstack([a, b])
    g = connect_components(pts, knn_graph(pts))
    bridge = g[:40, 40:]
    assert bridge.nnz == 1  # one round, both components picked the same pair
    i, j = (int(x[0]) for x in bridge.nonzero())
    closest = cdist(a, b)
    assert closest[i, j] == pytest.approx(closest.min())
