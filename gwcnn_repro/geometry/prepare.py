"""One call from a shape file to the inputs of the metric alignment layer (paper §3.2, Fig. 5).

Shape legend: N sampled points, K descriptor channels.

``prepare_shape`` = load -> normalise the frame -> sample N points and mu -> distance matrix D ->
raw descriptors f. Descriptors are left un-normalised per channel; fit a
:class:`FeatureNormalizer` on the training split.

Frame: by default (``scale_normalize=True``) each shape is moved to a frame where it has unit
size before anything is sampled or measured: x' = (x - c) * s, with c the area-weighted centroid
of the surface and s = 1 / sqrt(total area) for meshes (unit area), or c the mean and s = 1 / RMS
distance to it for point clouds (unit RMS radius). Points, D's ``distance_scale`` and every
descriptor are in that frame; ``meta["frame_center"]`` (c, original units) and
``meta["frame_scale"]`` (s) map points back: x = x' / s + c. Without it, GC and the WKS of a mesh
scaled by 10 have 0.01x the spread (both scale as 1 / size^2), which wrecks a normaliser fitted
on shapes of mixed sizes (issue 6). Sampling only compares distances and area ratios, so a
rotated, translated and scaled copy gives the same points moved by the rotation, the same mu, D
and descriptors, up to rounding (tests/test_geometry_prepare.py).

Point clouds (``.npy`` files, or a :class:`Mesh` without faces): the layer needs only D and mu
(paper §3), so a point cloud goes through the same steps with mu its samples' shares of the input
points (``sampling.point_shares``). Features that need faces (``Feature.needs_faces``: gc, cf,
sdf, abscurv) are refused before any sampling, naming the file and the features.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Sequence

import numpy as np

from gwcnn_repro.errors import MeshError, SettingError
from gwcnn_repro.geometry.descriptors import (
    FEATURES,
    NONRIGID_FEATURES,
    FeatureContext,
    compute_features,
    feature_names,
)
from gwcnn_repro.geometry.distances import euclidean_distances, geodesic_distances
from gwcnn_repro.geometry.intrinsic import WKS_ENERGY_RANGE, check_energy_range
from gwcnn_repro.geometry.mesh_io import load_shape
from gwcnn_repro.geometry.mesh_ops import face_areas
from gwcnn_repro.geometry.sampling import sample_surface_points
from gwcnn_repro.geometry.types import Mesh, PreparedShape
from gwcnn_repro.geometry.validate import clean_mesh

# Recorded in every shape's meta; bump whenever any output of prepare_shape changes (2: mu is the
# Voronoi area share; 3: mu of a point cloud is each sample's share of the input points instead
# of uniform, abscurv is log1p-scaled, and .npy point clouds are read). The cache key also covers
# a hash of the geometry sources (data/cache.py).
GEOMETRY_VERSION = "3"

DISTANCES = ("geodesic", "euclidean")


def prepare_shape(
    path_or_mesh: str | os.PathLike | Mesh,
    n_points: int = 1000,
    distance: str = "geodesic",
    features: Sequence[str] = NONRIGID_FEATURES,
    seed: int = 0,
    *,
    scale_normalize: bool = True,
    wks_energy_range: str = WKS_ENERGY_RANGE,
) -> PreparedShape:
    """Sample a shape and compute (points, mu, D, f) as in paper §3.2 "Parameters".

    Args:
        path_or_mesh: a mesh file (OBJ/OFF/PLY, faces required), a point-cloud file (``.npy``,
            a (P, 3) array) or an in-memory :class:`Mesh` (re-validated; a Mesh without faces is
            treated as a point cloud).
        n_points: N, number of evenly spread samples (about 1000 in the paper).
        distance: "geodesic" (5-NN graph Dijkstra) or "euclidean"; both normalised to max 1.
        features: names from ``FEATURES``, in channel order (default gc, cf, wks).
        seed: seeds the sampling; the same seed gives identical output.
        scale_normalize: work in the unit-size frame of the module docstring (default); False
            keeps the original coordinates (frame_center 0, frame_scale 1).
        wks_energy_range: energy range of the WKS, ``"aubry"`` (default) or ``"full"`` (see
            ``intrinsic.wave_kernel_signature``).

    Returns:
        A :class:`PreparedShape` with points (N, 3) in the (normalised) frame, mu (N,), D (N, N),
        features (N, K) raw, ``feature_names`` (K,) and ``meta`` (source, n_points, distance,
        seed, features, feature_names, geometry_version, scale_normalize, frame_center,
        frame_scale, wks_energy_range, n_vertices, n_faces, distance_scale = max of the raw D in
        the frame).

    Raises:
        ValueError: bad arguments (:class:`SettingError` for ``scale_normalize`` and
            ``wks_energy_range``).
        MeshError: unreadable or invalid mesh or point cloud, too few distinct samples (a point
            cloud with fewer than ``n_points`` distinct points), features that need faces on a
            point cloud (raised before sampling), or non-finite results.
    """
    if isinstance(n_points, bool) or not isinstance(n_points, numbers.Integral) or n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
    if distance not in DISTANCES:
        raise ValueError(f"distance must be one of {DISTANCES}, got {distance!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(scale_normalize, bool | np.bool_):
        raise SettingError(f"scale_normalize must be True or False, got {scale_normalize!r}")
    check_energy_range(wks_energy_range)
    features = tuple(features) if not isinstance(features, str) else features
    names = feature_names(features)  # validates the names

    if isinstance(path_or_mesh, Mesh):
        mesh = clean_mesh(path_or_mesh.vertices, path_or_mesh.faces, path_or_mesh.source)
    elif isinstance(path_or_mesh, str | os.PathLike):
        mesh = load_shape(path_or_mesh, min_points=int(n_points))
    else:
        raise ValueError(
            f"path_or_mesh must be a path or a Mesh, got {type(path_or_mesh).__name__}"
        )
    check_features_for(mesh, features)

    if scale_normalize:
        mesh, center, frame_scale = normalize_frame(mesh)
    else:
        center, frame_scale = np.zeros(3), 1.0
    sample = sample_surface_points(mesh, int(n_points), seed=int(seed))
    dist_fn = geodesic_distances if distance == "geodesic" else euclidean_distances
    raw = dist_fn(sample.points, normalize=False)
    scale = float(raw.max())
    if not np.isfinite(raw).all() or scale <= 0:
        raise MeshError(mesh.source, f"{distance} distances are not finite and positive")
    D = raw / scale

    ctx = FeatureContext(mesh, sample, wks_energy_range=wks_energy_range)
    if distance == "euclidean":
        ctx.euclidean = D  # reuse for the distance histogram
    f = compute_features(ctx, features)
    bad = ~np.isfinite(f).all(axis=0)
    if bad.any():
        raise MeshError(
            mesh.source, f"non-finite descriptor values in {np.array(names)[bad].tolist()}"
        )

    meta = {
        "source": mesh.source,
        "n_points": int(n_points),
        "distance": distance,
        "seed": int(seed),
        "features": list(features),
        "feature_names": list(names),
        "geometry_version": GEOMETRY_VERSION,
        "scale_normalize": bool(scale_normalize),
        "frame_center": [float(c) for c in center],
        "frame_scale": float(frame_scale),
        "wks_energy_range": wks_energy_range,
        "n_vertices": int(mesh.vertices.shape[0]),
        "n_faces": int(mesh.faces.shape[0]),
        "distance_scale": scale,
    }
    return PreparedShape(
        points=sample.points,
        mu=sample.mu,
        D=D,
        features=f,
        feature_names=names,
        meta=meta,
    )


def check_features_for(mesh: Mesh, features: Sequence[str]) -> None:
    """Refuse features that need faces on a point cloud, before any costly step.

    Args:
        mesh: the loaded shape.
        features: registry names (already validated).

    Raises:
        MeshError: ``mesh`` is a point cloud and some of ``features`` need faces; the message
            names the source and those features.
    """
    if not mesh.is_point_cloud:
        return
    bad = [name for name in features if FEATURES[name].needs_faces]
    if bad:
        ok = sorted(name for name, feat in FEATURES.items() if not feat.needs_faces)
        raise MeshError(
            mesh.source,
            f"features {bad} need a triangle mesh, and this is a point cloud (no faces); "
            f"features for points: {ok}",
        )


def normalize_frame(mesh: Mesh) -> tuple[Mesh, np.ndarray, float]:
    """Move a mesh to unit size: x' = (x - c) * s (see the module docstring).

    Args:
        mesh: a clean mesh (c: area-weighted surface centroid, s = 1 / sqrt(area)) or point
            cloud (c: mean, s = 1 / RMS distance to c).

    Returns:
        (the moved :class:`Mesh`, c (3,) in the original units, s).

    Raises:
        MeshError: a point cloud whose points all coincide.
    """
    v, f = mesh.vertices, mesh.faces
    if mesh.is_point_cloud:
        center = v.mean(axis=0)
        rms = float(np.sqrt(((v - center) ** 2).sum(axis=1).mean()))
        if not rms > 0:
            raise MeshError(mesh.source, "all points coincide: cannot normalise the scale")
        scale = 1.0 / rms
    else:
        area = face_areas(v, f)  # (F,)
        total = float(area.sum())  # > 0 for a clean mesh
        center = (area[:, None] * v[f].mean(axis=1)).sum(axis=0) / total
        scale = 1.0 / np.sqrt(total)
    return Mesh(vertices=(v - center) * scale, faces=f, source=mesh.source), center, scale
