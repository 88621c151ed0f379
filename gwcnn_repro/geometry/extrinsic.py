"""Extrinsic descriptors for rigid shapes and polygon soups (paper §3.2, ModelNet in §5).

Shape legend: V vertices, N sampled points, S dense samples, B histogram bins.

The paper takes these from Kalogerakis et al. 2010 [KHS10] and Kim et al. 2014 [KCGF14]: PCA of
local neighbourhoods, height, shape diameter function, absolute curvature and distance
histograms. Point-based ones (pca, height, dhist) are computed on the samples directly; surface
ones per vertex (sdf by pymeshlab; abscurv by our own discrete operators, see
:func:`absolute_curvature`). All are made scale-free, since ModelNet's units vary by
two orders of magnitude between models.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gwcnn_repro.geometry.mesh_ops import bbox_diagonal
from gwcnn_repro.geometry.types import Mesh

# Dense samples in each local PCA neighbourhood: with 10 dense samples per point this spans about
# three inter-point spacings, enough for a stable 3x3 covariance.
PCA_NEIGHBORS = 30
# Height axis: z. ModelNet's OFF files are z-up (their beds, bathtubs and airplanes have their
# smallest extent along z), so "height" is the z coordinate, rescaled to [0, 1] per shape.
HEIGHT_AXIS = 2
# Bins of the distance histogram over [0, 1] (distances normalised by the shape's maximum).
DHIST_BINS = 5


def local_pca_features(
    points: np.ndarray, neighborhood: np.ndarray, n_neighbors: int = PCA_NEIGHBORS
) -> np.ndarray:
    """Shape of each point's neighbourhood from its covariance eigenvalues l1 >= l2 >= l3 [KHS10].

    Args:
        points: (N, 3) query points.
        neighborhood: (S, 3) points the neighbourhoods are drawn from (the dense samples).
        n_neighbors: neighbourhood size, clipped to S.

    Returns:
        (N, 3) float64: linearity (l1 - l2) / l1, planarity (l2 - l3) / l1 and scattering l3 / l1;
        each in [0, 1] and they sum to 1. Zero rows where the neighbourhood is a single point.
    """
    k = int(min(n_neighbors, neighborhood.shape[0]))
    _, idx = cKDTree(neighborhood).query(points, k=k)
    nb = neighborhood[idx.reshape(points.shape[0], k)]  # (N, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb) / k  # (N, 3, 3)
    lam = np.clip(np.linalg.eigvalsh(cov)[:, ::-1], 0.0, None)  # (N, 3) descending
    l1 = lam[:, 0]
    safe = np.where(l1 > 0, l1, 1.0)
    out = np.column_stack([lam[:, 0] - lam[:, 1], lam[:, 1] - lam[:, 2], lam[:, 2]]) / safe[:, None]
    out[l1 <= 0] = 0.0
    return out


def height(points: np.ndarray, axis: int = HEIGHT_AXIS) -> np.ndarray:
    """Coordinate along the up axis, rescaled to [0, 1] over the points.

    Args:
        points: (N, 3).
        axis: 0, 1 or 2 (default ``HEIGHT_AXIS``, z).

    Returns:
        (N,) float64; all zeros for a shape flat along ``axis``.
    """
    h = points[:, axis] - points[:, axis].min()
    top = h.max()
    return h / top if top > 0 else h


def distance_histogram(D: np.ndarray, mu: np.ndarray, n_bins: int = DHIST_BINS) -> np.ndarray:
    """Per point, the mu-weighted histogram of its distances to all points [KHS10].

    Args:
        D: (N, N) distances normalised to max 1.
        mu: (N,) measure summing to 1, so each row is the share of surface in each distance band.
        n_bins: B equal bins over [0, 1].

    Returns:
        (N, B) float64, rows sum to 1.
    """
    b = np.minimum((D * n_bins).astype(np.int64), n_bins - 1)  # (N, N) bin of each pair
    n = D.shape[0]
    flat = (np.arange(n)[:, None] * n_bins + b).ravel()
    w = np.broadcast_to(mu[None, :], D.shape).ravel()
    return np.bincount(flat, weights=w, minlength=n * n_bins).reshape(n, n_bins)


def shape_diameter(mesh: Mesh) -> np.ndarray:
    """Shape diameter function per vertex (Shapira et al. 2008), via pymeshlab.

    Divided by the bounding-box diagonal so the values do not depend on the model's units. Where no
    ray hits the surface again (open CAD soups: pymeshlab returns NaN) the diameter is taken as the
    largest possible one, the diagonal itself (value 1).

    Returns:
        (V,) float64 in [0, 1].
    """
    import pymeshlab

    if mesh.is_point_cloud:
        raise ValueError(f"{mesh.source}: shape_diameter needs a triangle mesh, got a point cloud")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32))
    )
    ms.compute_scalar_by_shape_diameter_function_per_vertex()
    values = np.asarray(ms.current_mesh().vertex_scalar_array(), dtype=np.float64)
    if values.shape[0] != mesh.vertices.shape[0]:  # the filter must not reorder or drop vertices
        raise RuntimeError(
            f"{mesh.source}: pymeshlab returned {values.shape[0]} values for "
            f"{mesh.vertices.shape[0]} vertices"
        )
    sdf = values / bbox_diagonal(mesh.vertices)
    return np.clip(np.nan_to_num(sdf, nan=1.0, posinf=1.0), 0.0, 1.0)


def absolute_curvature(mesh: Mesh, L=None, M=None) -> np.ndarray:
    """Log-scaled absolute curvature log(1 + (|k1| + |k2|) x diagonal) per vertex (Meyer et al.).

    The mean curvature comes from the mean-curvature normal |M^-1 L X| = 2 |H| with
    robust-laplacian's L and M, the Gaussian curvature K from angle defects; then
    |k1| + |k2| = 2 |H| where K >= 0 and 2 sqrt(H^2 - K) where K < 0. This is the quantity of
    MeshLab's "ABS Curvature", but pymeshlab's ``compute_scalar_by_discrete_curvature_per_vertex``
    refuses non-2-manifold meshes, which 8 of the 9 distinct ModelNet samples are, and its repair
    filters drop faces or blow up (std::bad_alloc on airplane_0003); robust-laplacian's tufted cover
    handles them. Multiplied by the bounding-box diagonal so values do not depend on the units.

    Log scale: at a crease (a CAD edge, ModelNet's common case) the discrete |k1| + |k2| is about
    the dihedral angle over the local edge length, so it grows without bound as the mesh gets
    finer. On the ten ModelNet10 meshes ``<class>_0001`` (train) the raw maximum is 5-500x the
    median and 2-19 standard deviations above the mean: z-scored raw, a few crease vertices set
    the spread and squash every other vertex near the mean. After ``log1p`` the maximum is 1-6
    standard deviations above the mean. ``log1p`` keeps the order of the values and zero on flat
    parts, is close to linear below 1, and turns a crease's resolution dependence into an
    additive log(resolution). (The diagonal scaling leaves no unit, so the log needs no further
    constant.)

    Args:
        mesh: a clean triangle mesh.
        L: (V, V) optional precomputed robust-laplacian stiffness.
        M: (V, V) optional precomputed lumped mass.

    Returns:
        (V,) float64, non-negative: log1p(2 / r x diagonal) on a sphere of radius r, 0 on flat
        parts.
    """
    from gwcnn_repro.geometry.intrinsic import angle_defects, laplacian

    if mesh.is_point_cloud:
        raise ValueError(f"{mesh.source}: absolute_curvature needs a triangle mesh")
    if L is None or M is None:
        L, M = laplacian(mesh)
    area = np.asarray(M.diagonal())
    h = 0.5 * np.linalg.norm(L @ mesh.vertices, axis=1) / area  # (V,) |H|
    k = angle_defects(mesh) / area
    absk = np.where(k >= 0, 2.0 * h, 2.0 * np.sqrt(np.maximum(h * h - k, 0.0)))
    return np.log1p(absk * bbox_diagonal(mesh.vertices))
