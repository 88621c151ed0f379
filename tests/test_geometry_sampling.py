"""Surface sampling (paper §3.2): points on the surface, even spread, mu, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry import Mesh, clean_mesh, sample_surface_points

# Samples are convex combinations of float64 corners: off-surface error is rounding only.
ON_SURFACE_ATOL = 1e-9
# mu of a part estimates its area share from 10n = 8000 samples: binomial std <= 0.006, so 4 std.
AREA_SHARE_ATOL = 0.025
# Coefficient of variation of nearest-neighbour spacing: i.i.d. uniform points give ~0.5, the
# k-means selection ~0.2; 0.3 separates them with margin.
EVEN_SPACING_MAX_CV = 0.3


def _trimesh(mesh: Mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def _nn_spacing_cv(points: np.ndarray) -> float:
    d, _ = cKDTree(points).query(points, k=2)
    return float(d[:, 1].std() / d[:, 1].mean())


@pytest.fixture
def torus() -> Mesh:
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    return clean_mesh(tm.vertices, tm.faces, "torus")


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (P, 1, 3) to segments a-b (1, F, 3): (P, F)."""
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _distance_to_mesh(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Brute-force exact point-to-surface distance (P,): reference for trimesh.proximity.

    (trimesh.proximity needs the optional rtree package, which the project does not install.)
    """
    tri = mesh.vertices[mesh.faces][None]  # (1, F, 3, 3)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    p = points[:, None, :]  # (P, 1, 3)
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    h = ((p - a) * n).sum(-1)  # (P, F) signed plane distance
    q = p - h[..., None] * n  # projection onto each plane
    inside = np.ones(h.shape, dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):  # same side of all three edges as the normal
        inside &= (np.cross(v - u, q - u) * n).sum(-1) >= 0
    edge = np.minimum.reduce([_segment_distance(p, u, v) for u, v in ((a, b), (b, c), (c, a))])
    return np.where(inside, np.abs(h), edge).min(axis=1)


def test_points_lie_on_surface(torus):
    s = sample_surface_points(torus, 200, seed=0)
    assert _distance_to_mesh(s.points, torus).max() < ON_SURFACE_ATOL
    # The check itself is sharp: points pushed off along their face normal by 1e-3 are seen as off.
    tri = torus.vertices[torus.faces[s.face_index]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    off = s.points + 1e-3 * n / np.linalg.norm(n, axis=1, keepdims=True)
    assert _distance_to_mesh(off, torus).min() > 0.5e-3


def test_barycentric_coordinates_reproduce_points(torus):
    s = sample_surface_points(torus, 300, seed=1)
    assert (s.barycentric >= 0).all()
    np.testing.assert_allclose(s.barycentric.sum(axis=1), 1.0, atol=1e-12)
    tri = torus.vertices[torus.faces[s.face_index]]  # (N, 3, 3)
    np.testing.assert_allclose(np.einsum("nj,njk->nk", s.barycentric, tri), s.points, atol=1e-12)
    w = s.interpolation_matrix(torus.faces)
    np.testing.assert_allclose(w @ torus.vertices, s.points, atol=1e-12)


def test_output_shapes_and_mu(torus):
    s = sample_surface_points(torus, 250, seed=0)
    assert s.points.shape == (250, 3) and s.mu.shape == (250,)
    assert s.dense_points.shape == (2500, 3)
    assert (s.mu > 0).all()
    assert s.mu.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.unique(s.points, axis=0).shape[0] == 250


def test_mu_matches_area_shares(icosphere):
    # Two disjoint spheres of radius 1 and 2: areas 1 : 4, so the big one holds 0.8 of mu.
    a, b = icosphere(3, 1.0), icosphere(3, 2.0, center=(10.0, 0.0, 0.0))
    mesh = clean_mesh(
        np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + len(a.vertices)]), "two"
    )
    s = sample_surface_points(mesh, 800, seed=0)
    big = s.points[:, 0] > 5.0
    area = _trimesh(mesh).area
    assert s.mu[big].sum() == pytest.approx(_trimesh(b).area / area, abs=AREA_SHARE_ATOL)


def test_points_are_evenly_spread(icosphere):
    sphere = icosphere(3, 1.0)
    s = sample_surface_points(sphere, 500, seed=0)
    iid = trimesh.sample.sample_surface(_trimesh(sphere), 500, seed=0)[0]
    assert _nn_spacing_cv(s.points) < EVEN_SPACING_MAX_CV < _nn_spacing_cv(iid)


def test_same_seed_same_output_different_seed_different_sample(torus):
    a = sample_surface_points(torus, 200, seed=7)
    b = sample_surface_points(torus, 200, seed=7)
    c = sample_surface_points(torus, 200, seed=8)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.mu, b.mu)
    np.testing.assert_array_equal(a.face_index, b.face_index)
    assert not np.allclose(np.sort(a.points, axis=0), np.sort(c.points, axis=0))


def test_point_cloud_sampling_uniform_mu_subset():
    cloud = np.random.default_rng(0).normal(size=(600, 3))
    pc = clean_mesh(cloud, np.zeros((0, 3), dtype=np.int64), "cloud")
    s = sample_surface_points(pc, 100, seed=0)
    np.testing.assert_allclose(s.mu, 1.0 / 100)
    np.testing.assert_array_equal(s.points, cloud[s.vertex_index])
    assert np.unique(s.vertex_index).size == 100
    assert (s.face_index == -1).all()


def test_too_few_distinct_points_is_an_error():
    cloud = np.repeat(np.eye(3), 20, axis=0)  # 60 points, 3 distinct positions
    pc = clean_mesh(cloud, np.zeros((0, 3), dtype=np.int64), "dupes")
    with pytest.raises(MeshError, match="dupes: only 3 distinct sample positions"):
        sample_surface_points(pc, 10)


def test_all_points_of_a_small_cloud():
    cloud = np.random.default_rng(1).random((50, 3))
    pc = clean_mesh(cloud, np.zeros((0, 3), dtype=np.int64), "small")
    s = sample_surface_points(pc, 50, seed=0)
    assert sorted(s.vertex_index.tolist()) == list(range(50))


def test_bad_arguments(torus):
    with pytest.raises(ValueError, match="n_points"):
        sample_surface_points(torus, 0)


def test_farthest_point_init_matches_naive_reference():
    from gwcnn_repro.geometry.sampling import _farthest_point_init

    x = np.random.default_rng(5).random((300, 3))
    want = [7]
    d = np.linalg.norm(x - x[7], axis=1)
    for _ in range(39):
        want.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(x - x[want[-1]], axis=1))
    assert _farthest_point_init(x, 40, 7).tolist() == want


def test_closest_member_matches_naive_reference():
    from gwcnn_repro.geometry.sampling import _closest_member, _kmeans

    x = np.random.default_rng(6).random((500, 3))
    labels, centers = _kmeans(x, 30, np.random.default_rng(0))
    assert np.bincount(labels, minlength=30).min() > 0
    want = []
    for c in range(30):
        members = np.flatnonzero(labels == c)
        want.append(members[np.argmin(np.linalg.norm(x[members] - centers[c], axis=1))])
    assert _closest_member(x, labels, centers).tolist() == want
    # Lloyd's fixed point: every centroid is the mean of its members.
    for c in range(30):
        np.testing.assert_allclose(centers[c], x[labels == c].mean(axis=0))
