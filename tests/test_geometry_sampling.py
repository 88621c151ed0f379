"""Surface sampling (paper §3.2): points on the surface, even spread, mu, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import SphericalVoronoi, Voronoi, cKDTree

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry import Mesh, clean_mesh, load_mesh, sample_surface_points
from gwcnn_repro.geometry.sampling import (
    OVERSAMPLING,
    _kmeans,
    _random_surface_points,
)

# Samples are convex combinations of float64 corners: off-surface error is rounding only.
ON_SURFACE_ATOL = 1e-9
# mu of a part estimates its area share from 10n = 8000 samples: binomial std <= 0.006, so 4 std.
AREA_SHARE_ATOL = 0.025
# Coefficient of variation of nearest-neighbour spacing: i.i.d. uniform points give ~0.5, the
# k-means selection ~0.2; 0.3 separates them with margin.
EVEN_SPACING_MAX_CV = 0.3
# Mean relative error of mu per point against its Voronoi area share: 100 samples per point give
# ~10 % binomial noise before stratification; measured 2.6-5.5 % (exact references) and 7.5 %
# (against a dense estimate that has ~2 % noise of its own). The old k-means-count estimator
# measured 25-26 %, so 0.10 separates the two.
MU_MEAN_RTOL = 0.10
# Samples of the dense reference on a real mesh: 2000 per point, ~2 % relative noise.
MU_REFERENCE_SAMPLES = 2_000_000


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


def test_point_cloud_sampling_mu_is_the_share_of_input_points():
    cloud = np.random.default_rng(0).normal(size=(600, 3))
    pc = clean_mesh(cloud, np.zeros((0, 3), dtype=np.int64), "cloud")
    s = sample_surface_points(pc, 100, seed=0)
    # mu: the fraction of the 600 input points whose nearest sample each one is.
    nearest = cKDTree(s.points).query(cloud)[1]
    np.testing.assert_array_equal(s.mu, np.bincount(nearest, minlength=100) / 600)
    assert s.mu.sum() == pytest.approx(1.0, abs=1e-12)
    assert s.mu.min() >= 1.0 / 600  # each sample is its own nearest
    assert s.mu.std() > 0.1 / 100  # a Gaussian blob is not uniform: the mu differ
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
    np.testing.assert_array_equal(s.mu, np.full(50, 1.0 / 50))  # every point a sample: uniform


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


def _square(k: int = 20) -> Mesh:
    """The unit square [0, 1]^2 (z = 0) as a k x k grid of 2k^2 triangles."""
    g = np.linspace(0.0, 1.0, k + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(),
                  idx[:-1, 1:].ravel())  # fmt: skip
    f = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return clean_mesh(v, f, "square")


def _square_voronoi_areas(p: np.ndarray) -> np.ndarray:
    """Exact areas (N,) of the Voronoi cells of p (N, 2) clipped to the unit square.

    Mirroring the points across the four sides makes the square's sides Voronoi edges, so the
    cells of the original points are exactly the clipped cells (convex: shoelace formula).
    """
    x, y = p[:, 0], p[:, 1]
    mirrored = [p, np.column_stack([-x, y]), np.column_stack([2 - x, y]),
                np.column_stack([x, -y]), np.column_stack([x, 2 - y])]  # fmt: skip
    vor = Voronoi(np.vstack(mirrored))
    areas = np.empty(p.shape[0])
    for i in range(p.shape[0]):
        q = vor.vertices[vor.regions[vor.point_region[i]]]
        c = q.mean(axis=0)
        q = q[np.argsort(np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0]))]
        areas[i] = 0.5 * abs(q[:, 0] @ np.roll(q[:, 1], -1) - q[:, 1] @ np.roll(q[:, 0], -1))
    return areas


def _old_cluster_count_mu(mesh: Mesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The previous estimator (each k-means cluster's share of the 10n samples), replayed on the
    same random stream: returns (points, mu), the points being those of sample_surface_points."""
    from gwcnn_repro.geometry.sampling import _closest_member

    rng = np.random.default_rng(seed)
    dense, _, _ = _random_surface_points(mesh.vertices, mesh.faces, OVERSAMPLING * n, rng)
    labels, centers = _kmeans(dense, n, rng)
    counts = np.bincount(labels, minlength=n)
    return dense[_closest_member(dense, labels, centers)], counts / counts.sum()


def _mean_rel_err(mu: np.ndarray, ref: np.ndarray) -> float:
    return float(np.mean(np.abs(mu - ref) / ref))


def test_mu_is_voronoi_area_share_on_a_square():
    """Exact clipped Voronoi areas on the unit square, N = 300: mean relative error 5.5 % (was
    25.2 % with the k-means cluster counts; correlation 0.96, was 0.46)."""
    sq = _square()
    s = sample_surface_points(sq, 300, seed=0)
    ref = _square_voronoi_areas(s.points[:, :2])
    assert ref.sum() == pytest.approx(1.0, abs=1e-12)
    assert _mean_rel_err(s.mu, ref) < MU_MEAN_RTOL
    old_points, old_mu = _old_cluster_count_mu(sq, 300, seed=0)
    np.testing.assert_array_equal(old_points, s.points)  # same points, only mu changed
    assert _mean_rel_err(old_mu, ref) > MU_MEAN_RTOL


def test_mu_is_voronoi_area_share_on_a_sphere():
    """Spherical Voronoi areas of the points projected to the unit sphere (the icosphere's faces
    are within 0.03 % of it), N = 300: mean relative error 2.6 % (was 24.7 %; correlation 0.99,
    was 0.39)."""
    tm = trimesh.creation.icosphere(subdivisions=5)
    sphere = clean_mesh(tm.vertices, tm.faces, "sphere")
    s = sample_surface_points(sphere, 300, seed=0)
    u = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    ref = SphericalVoronoi(u).calculate_areas()
    ref /= ref.sum()
    assert _mean_rel_err(s.mu, ref) < MU_MEAN_RTOL
    _, old_mu = _old_cluster_count_mu(sphere, 300, seed=0)
    assert _mean_rel_err(old_mu, ref) > MU_MEAN_RTOL


def test_mu_matches_dense_estimate_on_real_mesh(shrec_dir):
    """A SHREC'11 mesh at N = 1000 against 2e6 area samples assigned to the nearest point: mean
    relative error 7.5 % (was 25.6 %; correlation 0.93, was 0.48). Four classes measured 7.3-7.5 %
    (was 24.7-25.6 %)."""
    mesh = load_mesh(sorted(shrec_dir.glob("*/train/*.obj"))[0])
    s = sample_surface_points(mesh, 1000, seed=0)
    x, _, _ = _random_surface_points(
        mesh.vertices, mesh.faces, MU_REFERENCE_SAMPLES, np.random.default_rng(12345)
    )
    _, nearest = cKDTree(s.points).query(x)
    ref = np.bincount(nearest, minlength=1000) / MU_REFERENCE_SAMPLES
    assert _mean_rel_err(s.mu, ref) < MU_MEAN_RTOL
    _, old_mu = _old_cluster_count_mu(mesh, 1000, seed=0)
    assert _mean_rel_err(old_mu, ref) > MU_MEAN_RTOL
