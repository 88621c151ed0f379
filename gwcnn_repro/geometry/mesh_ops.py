"""Elementary per-face and per-vertex quantities of a triangle mesh.

Shape legend: V vertices, F faces, N sampled points, C channels.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas.

    Args:
        vertices: (V, 3) float64.
        faces: (F, 3) int64.

    Returns:
        (F,) float64, non-negative.
    """
    tri = vertices[faces]  # (F, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Barycentric vertex areas: one third of the adjacent face areas (paper §3.2).

    Args:
        vertices: (V, 3) float64.
        faces: (F, 3) int64.

    Returns:
        (V,) float64; sums to the total surface area.
    """
    third = np.repeat(face_areas(vertices, faces) / 3.0, 3)  # (3F,)
    return np.bincount(faces.ravel(), weights=third, minlength=vertices.shape[0])


def corner_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Interior angle of each triangle at each of its corners.

    Uses atan2(|a x b|, a . b), which stays accurate for needle triangles where acos does not.

    Args:
        vertices: (V, 3) float64.
        faces: (F, 3) int64.

    Returns:
        (F, 3) float64 angles in [0, pi]; column j is the angle at ``faces[:, j]``.
    """
    tri = vertices[faces]  # (F, 3, 3)
    angles = np.empty(faces.shape, dtype=np.float64)
    for j in range(3):
        a = tri[:, (j + 1) % 3] - tri[:, j]
        b = tri[:, (j + 2) % 3] - tri[:, j]
        angles[:, j] = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(axis=1))
    return angles


def boundary_vertex_mask(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Vertices on a boundary edge (an edge used by exactly one face).

    Args:
        n_vertices: V.
        faces: (F, 3) int64.

    Returns:
        (V,) bool.
    """
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    mask = np.zeros(n_vertices, dtype=bool)
    mask[uniq[counts == 1].ravel()] = True
    return mask


def vertex_components(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the mesh's vertex-edge graph.

    Args:
        n_vertices: V.
        faces: (F, 3) int64.

    Returns:
        (number of components, (V,) int64 component label per vertex).
    """
    from scipy.sparse.csgraph import connected_components

    rows = faces[:, [0, 1, 2]].ravel()
    cols = faces[:, [1, 2, 0]].ravel()
    adj = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, n_vertices))
    n_comp, labels = connected_components(adj, directed=False)
    return int(n_comp), labels.astype(np.int64)


def bbox_diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding-box diagonal of (P, 3) points: the shape's scale."""
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
