"""Geometry pipeline: mesh or point cloud -> sampled points, measure mu, distances D, descriptors f.

Paper §3.2 "Parameters". Shape legend used throughout: V vertices, F faces, N sampled points,
K descriptor channels.

Typical use::

    from gwcnn_repro.geometry import prepare_shape, FeatureNormalizer
    shape = prepare_shape("T12.obj", n_points=1000, distance="geodesic")
    norm = FeatureNormalizer().fit([s.features for s in train_shapes])
    f = norm.transform(shape.features)
"""

from gwcnn_repro.geometry.descriptors import (
    FEATURES,
    NONRIGID_FEATURES,
    RIGID_FEATURES,
    Feature,
    FeatureContext,
    compute_features,
    feature_names,
)
from gwcnn_repro.geometry.distances import (
    connect_components,
    euclidean_distances,
    geodesic_distances,
    knn_graph,
)
from gwcnn_repro.geometry.extrinsic import (
    absolute_curvature,
    distance_histogram,
    height,
    local_pca_features,
    shape_diameter,
)
from gwcnn_repro.geometry.intrinsic import (
    conformal_factor,
    gaussian_curvature,
    laplace_spectrum,
    laplacian,
    wave_kernel_signature,
)
from gwcnn_repro.geometry.mesh_io import load_mesh, load_point_cloud, load_shape
from gwcnn_repro.geometry.normalize import FeatureNormalizer
from gwcnn_repro.geometry.prepare import GEOMETRY_VERSION, prepare_shape
from gwcnn_repro.geometry.sampling import SurfaceSample, point_shares, sample_surface_points
from gwcnn_repro.geometry.types import Mesh, PreparedShape
from gwcnn_repro.geometry.validate import clean_mesh

__all__ = [
    "FEATURES",
    "GEOMETRY_VERSION",
    "NONRIGID_FEATURES",
    "RIGID_FEATURES",
    "Feature",
    "FeatureContext",
    "FeatureNormalizer",
    "Mesh",
    "PreparedShape",
    "SurfaceSample",
    "absolute_curvature",
    "clean_mesh",
    "compute_features",
    "conformal_factor",
    "connect_components",
    "distance_histogram",
    "euclidean_distances",
    "feature_names",
    "gaussian_curvature",
    "geodesic_distances",
    "height",
    "knn_graph",
    "laplace_spectrum",
    "laplacian",
    "load_mesh",
    "load_point_cloud",
    "load_shape",
    "local_pca_features",
    "point_shares",
    "prepare_shape",
    "sample_surface_points",
    "shape_diameter",
    "wave_kernel_signature",
]
