"""Validation and light repair of raw vertex/face arrays into a :class:`Mesh`.

Shape legend: V vertices, F faces.

Every loader funnels through :func:`clean_mesh`, so the same rules hold whatever the file format:
bad input raises :class:`MeshError` naming the source; fixable defects (degenerate faces, duplicate
or unreferenced vertices) are repaired with a warning on the ``gwcnn_repro.geometry`` logger.
Non-manifold and multi-component meshes are valid and kept as they are.
"""

from __future__ import annotations

import logging

import numpy as np

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry.mesh_ops import bbox_diagonal, face_areas
from gwcnn_repro.geometry.types import Mesh

logger = logging.getLogger("gwcnn_repro.geometry")

# A face counts as zero-area below this fraction of the squared bounding-box diagonal: exactly
# collinear corners give areas of ~1e-17 * diag^2 from rounding, real slivers are far above 1e-12.
DEGENERATE_AREA_RTOL = 1e-12


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    source: object = "<memory>",
    *,
    allow_point_cloud: bool = True,
) -> Mesh:
    """Validate raw arrays and return a clean :class:`Mesh`.

    Checks, in order: shapes; finite coordinates; at least one vertex; integer face indices in
    range; at least one face (unless ``allow_point_cloud``); positive total area. Then repairs, each
    with a warning: merges exactly duplicated vertices, drops faces with a repeated index or zero
    area, and drops vertices no face uses (they would give zero rows in the mass matrix).

    Args:
        vertices: (V, 3) array-like of coordinates.
        faces: (F, 3) array-like of vertex indices; F = 0 means a point cloud.
        source: file name or label used in messages.
        allow_point_cloud: accept F = 0 (returned as a point cloud, no repairs).

    Returns:
        A :class:`Mesh` with float64 (V', 3) vertices and int64 (F', 3) faces.

    Raises:
        MeshError: the input is unusable.
    """
    src = str(source)
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshError(src, f"non-numeric vertex coordinates ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(src, f"vertices must have shape (V, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise MeshError(src, "no vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(src, f"non-finite coordinate (NaN or inf) at vertex {i}: {v[i].tolist()}")

    f = np.asarray(faces)
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(src, f"faces must have shape (F, 3), got {f.shape}")
    if f.dtype.kind == "f":
        if not np.array_equal(f, np.round(f)):
            raise MeshError(src, "non-integer face index")
    elif f.dtype.kind not in "iub":
        raise MeshError(src, f"face indices must be integers, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.shape[0] == 0:
        if not allow_point_cloud:
            raise MeshError(src, "no faces (pass allow_point_cloud=True to load a point cloud)")
        return Mesh(vertices=v, faces=f, source=src)
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= v.shape[0]:
        worst = lo if lo < 0 else hi
        raise MeshError(src, f"face index {worst} out of range for {v.shape[0]} vertices")

    areas = face_areas(v, f)
    area_tol = DEGENERATE_AREA_RTOL * bbox_diagonal(v) ** 2
    if not areas.sum() > area_tol:
        raise MeshError(src, f"zero total area ({f.shape[0]} faces, all degenerate)")

    v, f = _merge_duplicate_vertices(v, f, src)
    f = _drop_degenerate_faces(v, f, area_tol, src)
    v, f = _drop_unreferenced_vertices(v, f, src)
    return Mesh(vertices=v, faces=f, source=src)


def _merge_duplicate_vertices(
    v: np.ndarray, f: np.ndarray, src: str
) -> tuple[np.ndarray, np.ndarray]:
    # Exact duplicates only: CAD soups (ModelNet) repeat corners bit-for-bit, and a tolerance would
    # need a scale we cannot know in general.
    uniq, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    if uniq.shape[0] == v.shape[0]:
        return v, f
    # Keep the first occurrence's order so vertex ids stay stable for clean input parts.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    logger.warning(
        "%s: merged %d duplicate vertices (%d -> %d)",
        src,
        v.shape[0] - uniq.shape[0],
        v.shape[0],
        uniq.shape[0],
    )
    return uniq[order], rank[inverse.ravel()][f]


def _drop_degenerate_faces(v: np.ndarray, f: np.ndarray, area_tol: float, src: str) -> np.ndarray:
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | (face_areas(v, f) <= area_tol)
    if degenerate.any():
        logger.warning(
            "%s: dropped %d degenerate faces (zero area or repeated vertex) of %d",
            src,
            int(degenerate.sum()),
            f.shape[0],
        )
        f = f[~degenerate]
    return f


def _drop_unreferenced_vertices(
    v: np.ndarray, f: np.ndarray, src: str
) -> tuple[np.ndarray, np.ndarray]:
    used = np.zeros(v.shape[0], dtype=bool)
    used[f.ravel()] = True
    if used.all():
        return v, f
    logger.warning("%s: dropped %d vertices used by no face", src, int((~used).sum()))
    new_id = np.cumsum(used) - 1
    return v[used], new_id[f]
