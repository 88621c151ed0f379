"""Even surface sampling and the area measure mu (paper §3.2 "Parameters").

Shape legend: V vertices, F faces, S dense samples (S = 10 N), N sampled points, C channels,
Q measure samples (Q = 100 N).

The paper draws 10n area-weighted random surface points, clusters them into n clusters with
k-means, and keeps the sample closest to each centroid. mu is each point's share of the surface
(the paper's "one third of the area of neighboring faces" is the same idea for mesh vertices): the
area of its Voronoi cell on the surface (nearest chosen point in R^3), estimated by assigning
``MU_SAMPLES_PER_POINT`` x n further area-weighted samples to their nearest chosen point (one
cKDTree query). The faces of these samples are drawn by systematic sampling of the cumulative
area (one uniform offset, evenly spaced quantiles), which removes the multinomial noise of the
face counts. Measured against exact Voronoi areas (N = 300, tests/test_geometry_sampling.py), the
mean relative error per point is 5.5 % on a flat square and 2.6 % on a sphere, and 7.3-7.5 %
against a 2e6-sample estimate on SHREC meshes at N = 1000 (part of that is the reference's own
noise). The previous estimator, each k-means cluster's count among the 10n clustered samples, was
25-26 % off (correlation 0.32-0.48): a cluster's 10 samples give 30 % binomial noise, and a
k-means cell is not the chosen point's Voronoi cell. Sampling a SHREC mesh at N = 1000 takes
0.08 s (0.04 s before the measure samples).

Point clouds (P input points, e.g. ModelNet40's 1024): the N samples are a subset of the input
points, chosen by the same k-means, and mu is the point-cloud analogue of the Voronoi area share:
each sample's share of the input points, i.e. the fraction of the P points whose nearest sample
it is (one cKDTree query). Every sample is its own nearest sample, so each share is at least 1/P;
the shares sum to 1, and mu is exactly uniform (1/N) when every input point is a sample (N = P).
The paper says "unit for point clouds" (§3.2), which is this measure when the cloud itself is
the sample (N = P, ModelNet40 at N = 1024); at N < P the unit mass of each input point goes to
its nearest sample, as a mesh's area goes to its Voronoi cell (issue 10). Until GEOMETRY_VERSION
3 mu was uniform for every N, giving a sample that stands for a dense patch of the cloud the
same mass as one that stands for a sparse patch.

k-means choice (speed budget: one SHREC mesh in <= 0.35 s on one core, all steps included, and
the all-pairs Dijkstra alone takes ~0.14 s of it). sklearn ``KMeans`` (greedy k-means++, one init)
takes ~0.8 s CPU on 10000 x 3 -> 1000 clusters, mostly in its initialisation; Lloyd from a random
subset is fast but ends in a clumpy local optimum (energy +11%, smallest spacing a third of
k-means++'s). We start from a farthest-point ordering (the deterministic limit of k-means++
seeding) of a random pool of ``KMEANS_INIT_POOL`` x n dense samples, then run at most
``KMEANS_MAX_ITER`` vectorised Lloyd steps with a cKDTree. Measured on SHREC T133, 5 seeds, one
core: 0.09 s CPU vs 0.80 s for sklearn; k-means energy 3% above sklearn's converged run; and the
selected points are as even (coefficient of variation of nearest-neighbour spacing 0.186 vs 0.184).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry.mesh_ops import face_areas
from gwcnn_repro.geometry.types import Mesh

# Dense samples per output point (paper §3.2: "randomly sample 10n triangles").
OVERSAMPLING = 10
# Lloyd iterations after the farthest-point init: more lower the energy by < 2% and do not make the
# selected points more even (see module docstring).
KMEANS_MAX_ITER = 5
# The farthest-point init runs on this many dense samples per output point (a random pool): its
# cost is linear in the pool size, and a 3n pool seeds as well as the full 10n one.
KMEANS_INIT_POOL = 3
# Squared distances to a centroid closer than this (relative to their mean) are a tie: the two
# members of a two-member cluster are exactly equidistant from its centroid, so without this the
# rounding of the coordinates (a rotated copy) picks one. Rounding is ~1e-16, real gaps >> 1e-9.
CLOSEST_TIE_RTOL = 1e-9
# Area samples per output point for mu: relative noise ~ 1/sqrt(100) before stratification (3-7 %
# mean error measured); the extra cost is ~0.04 s for a SHREC mesh at N = 1000.
MU_SAMPLES_PER_POINT = 100


@dataclass(frozen=True)
class SurfaceSample:
    """N evenly spread points on a mesh (or a subset of a point cloud) and their measure.

    Attributes:
        points: (N, 3) float64 positions.
        mu: (N,) float64 positive shares summing to 1: of the surface area (meshes) or of the
            input points (point clouds), nearest-sample (Voronoi) cells in both cases.
        face_index: (N,) int64 face containing each point; -1 for point clouds.
        barycentric: (N, 3) float64 barycentric coordinates in that face; zeros for point clouds.
        vertex_index: (N,) int64 index of the chosen point in a point cloud; -1 for meshes.
        dense_points: (S, 3) float64 the clustered samples (the cloud itself for point clouds),
            kept for neighbourhood descriptors.
        n_vertices: V of the sampled mesh, for :meth:`interpolation_matrix`.
    """

    points: np.ndarray
    mu: np.ndarray
    face_index: np.ndarray
    barycentric: np.ndarray
    vertex_index: np.ndarray
    dense_points: np.ndarray
    n_vertices: int

    def interpolation_matrix(self, faces: np.ndarray) -> sp.csr_matrix:
        """Sparse (N, V) matrix W with W @ f = f at the samples, for per-vertex values f (V, C).

        Rows hold the three barycentric weights of a mesh sample, or a single 1 for a point cloud.

        Args:
            faces: (F, 3) int64 faces of the mesh that was sampled.
        """
        n = self.points.shape[0]
        if (self.face_index < 0).all():
            cols = self.vertex_index
            data = np.ones(n)
            rows = np.arange(n)
        else:
            cols = faces[self.face_index].ravel()  # (3N,)
            data = self.barycentric.ravel()
            rows = np.repeat(np.arange(n), 3)
        return sp.csr_matrix((data, (rows, cols)), shape=(n, self.n_vertices))


def sample_surface_points(
    mesh: Mesh,
    n_points: int,
    seed: int = 0,
    *,
    oversampling: int = OVERSAMPLING,
    mu_samples_per_point: int = MU_SAMPLES_PER_POINT,
) -> SurfaceSample:
    """Sample ``n_points`` evenly spread surface points and their area measure (paper §3.2).

    Meshes: ``oversampling * n_points`` area-weighted random surface points, k-means into
    ``n_points`` clusters, and per cluster the member closest to the centroid; mu is each point's
    Voronoi area share, from ``mu_samples_per_point * n_points`` fresh area samples assigned to
    their nearest point (see the module docstring). Point clouds: k-means on the points themselves
    (unit weights), and mu is each sample's share of the input points: the fraction of them whose
    nearest sample it is (uniform when ``n_points`` equals the number of input points).

    Random choices depend on areas only through their ratios, and on positions only through
    nearest-point and farthest-point comparisons, so a rotated, translated or uniformly scaled
    copy of a mesh gets the same samples moved by that motion (up to rounding).

    Args:
        mesh: a clean :class:`Mesh` (see ``clean_mesh``).
        n_points: N >= 1.
        seed: seeds every random choice; the same seed gives the same output.
        oversampling: dense samples per output point (10 in the paper).
        mu_samples_per_point: area samples per output point for mu (meshes only).

    Returns:
        A :class:`SurfaceSample`.

    Raises:
        MeshError: the mesh yields fewer than ``n_points`` distinct samples.
        ValueError: bad ``n_points`` or ``oversampling``.
    """
    if n_points < 1 or oversampling < 1 or mu_samples_per_point < 1:
        raise ValueError(
            "need n_points >= 1, oversampling >= 1 and mu_samples_per_point >= 1, got "
            f"{n_points}, {oversampling}, {mu_samples_per_point}"
        )
    rng = np.random.default_rng(seed)
    v = mesh.vertices
    if mesh.is_point_cloud:
        dense = v
        face_index = bary = None
    else:
        dense, face_index, bary = _random_surface_points(
            v, mesh.faces, oversampling * n_points, rng
        )
    # Random points on positive-area faces are distinct almost surely, so for meshes we only check
    # the N chosen points (cheap) and count the dense ones when that check fails.
    if mesh.is_point_cloud:
        _check_distinct(dense, n_points, mesh.source)
    labels, centers = _kmeans(dense, n_points, rng)
    chosen = _closest_member(dense, labels, centers)  # (N,) indices into dense
    if np.unique(dense[chosen], axis=0).shape[0] < n_points:
        _check_distinct(dense, n_points, mesh.source)
        raise MeshError(mesh.source, f"sampling gave repeated points for n_points={n_points}")
    n = n_points
    if mesh.is_point_cloud:
        points = dense[chosen].copy()
        return SurfaceSample(
            points=points,
            mu=point_shares(points, dense),
            face_index=np.full(n, -1, dtype=np.int64),
            barycentric=np.zeros((n, 3)),
            vertex_index=chosen.astype(np.int64),
            dense_points=dense,
            n_vertices=v.shape[0],
        )
    points = dense[chosen]
    return SurfaceSample(
        points=points,
        mu=_voronoi_area_shares(v, mesh.faces, points, mu_samples_per_point * n, rng),
        face_index=face_index[chosen],
        barycentric=bary[chosen],
        vertex_index=np.full(n, -1, dtype=np.int64),
        dense_points=dense,
        n_vertices=v.shape[0],
    )


def _check_distinct(x: np.ndarray, n_points: int, source: str) -> None:
    n_distinct = np.unique(x, axis=0).shape[0]
    if n_distinct < n_points:
        raise MeshError(
            source, f"only {n_distinct} distinct sample positions, fewer than n_points={n_points}"
        )


def point_shares(samples: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """(N,) share of the cloud's points nearer to each sample than to the others.

    The point-cloud analogue of the Voronoi area share of a mesh sample: ``counts / P``, where
    ``counts[i]`` is how many of the P cloud points have sample i as their nearest (ties go to
    cKDTree's pick). Sums to 1; equal to 1/N for every sample when the samples are the cloud.

    Args:
        samples: (N, 3) distinct sample positions, each one a point of ``cloud``.
        cloud: (P, 3) the input points.
    """
    _, nearest = cKDTree(samples).query(cloud)  # (P,)
    counts = np.bincount(nearest, minlength=samples.shape[0]).astype(np.float64)
    return counts / cloud.shape[0]


def _voronoi_area_shares(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    count: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N,) share of the surface nearer to each of ``points`` (N, 3) than to the others.

    ``count`` stratified area samples (Q,) are assigned to their nearest point. A point that no
    sample reached (only possible for a cell far below 1/Q of the area) gets one count, so that mu
    stays positive.
    """
    x, _, _ = _random_surface_points(vertices, faces, count, rng, stratified=True)  # (Q, 3)
    _, nearest = cKDTree(points).query(x)
    counts = np.bincount(nearest, minlength=points.shape[0]).astype(np.float64)
    np.maximum(counts, 1.0, out=counts)
    return counts / counts.sum()


def _random_surface_points(
    vertices: np.ndarray,
    faces: np.ndarray,
    count: int,
    rng: np.random.Generator,
    *,
    stratified: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted uniform surface points: (S, 3) positions, (S,) faces, (S, 3) barycentrics.

    ``stratified``: faces at the evenly spaced area quantiles (j + u) / S with one uniform offset
    u (systematic sampling), so each face gets its expected count up to one; else i.i.d. faces.
    Only ratios of areas matter, so a uniform rescaling changes nothing but rounding.
    """
    cum = np.cumsum(face_areas(vertices, faces))
    u = (np.arange(count) + rng.random()) / count if stratified else rng.random(count)
    face_index = np.searchsorted(cum, u * cum[-1], side="right")
    np.minimum(face_index, faces.shape[0] - 1, out=face_index)  # guard u * total == total
    uv = rng.random((count, 2))
    flip = uv.sum(axis=1) > 1.0  # reflect into the triangle: uniform on it
    uv[flip] = 1.0 - uv[flip]
    bary = np.column_stack([1.0 - uv.sum(axis=1), uv])  # (S, 3)
    tri = vertices[faces[face_index]]  # (S, 3, 3)
    points = np.einsum("sj,sjk->sk", bary, tri)
    return points, face_index.astype(np.int64), bary


def _farthest_point_init(x: np.ndarray, k: int, start: int) -> np.ndarray:
    """Indices (k,) of a farthest-point ordering of x (S, 3) from ``start``.

    Coordinates are kept as three contiguous vectors and updated in place: 10x faster than
    row-wise norms for S = 10^4 (the loop runs k times).
    """
    cols = [np.ascontiguousarray(x[:, d]) for d in range(3)]
    d2 = np.full(x.shape[0], np.inf)
    tmp = np.empty_like(d2)
    acc = np.empty_like(d2)
    idx = np.empty(k, dtype=np.int64)
    j = start
    for i in range(k):
        idx[i] = j
        np.subtract(cols[0], cols[0][j], out=tmp)
        np.multiply(tmp, tmp, out=acc)
        for c in cols[1:]:
            np.subtract(c, c[j], out=tmp)
            tmp *= tmp
            acc += tmp
        np.minimum(d2, acc, out=d2)
        j = int(d2.argmax())
    return idx


def _kmeans(
    x: np.ndarray, k: int, rng: np.random.Generator, max_iter: int = KMEANS_MAX_ITER
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means from a farthest-point start; every cluster is non-empty on return.

    Args:
        x: (S, 3) points with at least k distinct rows.
        k: number of clusters.
        rng: seeds the init pool.
        max_iter: Lloyd iterations (stops early once labels are stable).

    Returns:
        (S,) int64 labels in [0, k) and (k, 3) centroids.
    """
    pool_size = min(x.shape[0], KMEANS_INIT_POOL * k)
    pool = rng.choice(x.shape[0], size=pool_size, replace=False)
    centers = x[pool[_farthest_point_init(x[pool], k, 0)]].copy()
    labels = None
    for it in range(max_iter + 1):
        _, new = cKDTree(centers).query(x)
        new = _fill_empty(x, new, centers)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        if it == max_iter:
            break
        centers = _centroids(x, labels, k)
    return labels.astype(np.int64), _centroids(x, labels, k)


def _centroids(x: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, x[:, d], minlength=k) for d in range(3)], axis=1)
    return sums / counts[:, None]


def _fill_empty(x: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Give each empty cluster the point farthest from its own centroid (as sklearn does)."""
    k = centers.shape[0]
    counts = np.bincount(labels, minlength=k)
    empty = np.flatnonzero(counts == 0)
    if empty.size == 0:
        return labels
    labels = labels.copy()
    dist = np.linalg.norm(x - centers[labels], axis=1)
    for c in empty:
        # Only take points whose own cluster keeps at least one member.
        order = np.argsort(-dist)
        for i in order:
            if counts[labels[i]] > 1:
                counts[labels[i]] -= 1
                labels[i] = c
                counts[c] = 1
                centers[c] = x[i]
                dist[i] = 0.0
                break
    return labels


def _closest_member(x: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Per cluster, the index of its member closest to the centroid: (k,), all distinct.

    Distances equal up to ``CLOSEST_TIE_RTOL`` count as a tie, won by the lower index.
    """
    d2 = ((x - centers[labels]) ** 2).sum(axis=1)
    scale = CLOSEST_TIE_RTOL * float(d2.mean())
    key = np.floor(d2 / scale) if scale > 0 else d2
    order = np.lexsort((key, labels))  # by cluster, then by distance, then by index (stable)
    first = np.ones(order.size, dtype=bool)
    first[1:] = labels[order[1:]] != labels[order[:-1]]
    return order[first]
