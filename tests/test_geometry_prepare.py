"""prepare_shape end to end: real SHREC and ModelNet meshes, argument checks, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gwcnn_repro.errors import MeshError, SettingError
from gwcnn_repro.geometry import (
    GEOMETRY_VERSION,
    RIGID_FEATURES,
    PreparedShape,
    clean_mesh,
    euclidean_distances,
    feature_names,
    prepare_shape,
)
from gwcnn_repro.geometry.mesh_ops import face_areas
from gwcnn_repro.geometry.prepare import normalize_frame

# A moved copy (x10, rotated, translated) in the unit-area frame differs from the original only by
# float64 rounding: measured over 60 SHREC meshes at N = 1000, points 7e-16, mu 0 (identical
# samples), D 9e-16; descriptors relative to their std: GC 5e-14, WKS 4e-11 (the eigensolver).
MOTION_POINTS_ATOL = 1e-12
MOTION_MU_ATOL = 1e-12
MOTION_D_ATOL = 1e-12
MOTION_FEATURE_RTOL = 1e-8


def _check_prepared(shape: PreparedShape, n: int, k: int) -> None:
    assert shape.points.shape == (n, 3) and shape.mu.shape == (n,)
    assert shape.D.shape == (n, n) and shape.features.shape == (n, k)
    assert len(shape.feature_names) == k
    for arr in (shape.points, shape.mu, shape.D, shape.features):
        assert arr.dtype == np.float64 and np.isfinite(arr).all()
    assert shape.D.max() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_array_equal(shape.D, shape.D.T)
    np.testing.assert_array_equal(np.diag(shape.D), 0.0)
    assert (shape.mu > 0).all() and shape.mu.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.fixture
def small_mesh(icosphere):
    s = icosphere(2, 1.0)
    rng = np.random.default_rng(0)
    return clean_mesh(s.vertices * rng.uniform(0.9, 1.1, (len(s.vertices), 1)), s.faces, "bumpy")


def test_real_shrec_mesh(shrec_dir):
    path = sorted(shrec_dir.glob("*/train/*.obj"))[0]
    shape = prepare_shape(path, n_points=1000, distance="geodesic", features=("gc", "cf", "wks"))
    _check_prepared(shape, 1000, 3)
    assert shape.feature_names == ("gc", "cf", "wks")
    assert shape.meta["source"] == str(path)
    assert shape.meta["n_points"] == 1000 and shape.meta["distance"] == "geodesic"
    assert shape.meta["seed"] == 0 and shape.meta["features"] == ["gc", "cf", "wks"]
    assert shape.meta["geometry_version"] == GEOMETRY_VERSION
    assert shape.meta["scale_normalize"] is True and shape.meta["wks_energy_range"] == "aubry"
    assert shape.meta["frame_scale"] > 0 and len(shape.meta["frame_center"]) == 3
    assert shape.meta["distance_scale"] > 0
    assert shape.features.std(axis=0).min() > 0  # every descriptor varies over the shape


def test_real_modelnet_rigid_features(modelnet_dir):
    path = next(p for p in sorted(modelnet_dir.rglob("bathtub_0002.off")))
    shape = prepare_shape(path, n_points=300, distance="euclidean", features=RIGID_FEATURES)
    k = len(feature_names(RIGID_FEATURES))
    assert k == 11
    _check_prepared(shape, 300, k)
    assert shape.feature_names[:3] == ("pca0", "pca1", "pca2")


def test_euclidean_option_matches_points(small_mesh):
    shape = prepare_shape(small_mesh, n_points=100, distance="euclidean", features=("wks",))
    np.testing.assert_allclose(shape.D, euclidean_distances(shape.points), atol=1e-15)
    geo = prepare_shape(small_mesh, n_points=100, distance="geodesic", features=("wks",))
    np.testing.assert_array_equal(geo.points, shape.points)  # distance kind does not touch sampling
    assert (
        geo.D * geo.meta["distance_scale"] >= shape.D * shape.meta["distance_scale"] - 1e-12
    ).all()


def test_deterministic_under_seed(small_mesh):
    a = prepare_shape(small_mesh, n_points=120, seed=3)
    b = prepare_shape(small_mesh, n_points=120, seed=3)
    c = prepare_shape(small_mesh, n_points=120, seed=4)
    for name in ("points", "mu", "D", "features"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.points, c.points)


def test_point_cloud_mesh(small_mesh):
    cloud = clean_mesh(small_mesh.vertices, np.zeros((0, 3), dtype=np.int64), "cloud")
    shape = prepare_shape(cloud, n_points=80, features=("wks", "pca", "height", "dhist"))
    _check_prepared(shape, 80, 10)
    # mu: each sample's share of the V input points (their nearest sample), not uniform.
    nearest = cKDTree(shape.points).query(normalize_frame(cloud)[0].vertices)[1]
    np.testing.assert_allclose(shape.mu, np.bincount(nearest, minlength=80) / len(cloud.vertices))
    with pytest.raises(MeshError, match=r"cloud: features \['gc'\] need a triangle mesh"):
        prepare_shape(cloud, n_points=80, features=("gc",))


def test_empty_feature_set(small_mesh):
    shape = prepare_shape(small_mesh, n_points=50, features=())
    assert shape.features.shape == (50, 0) and shape.feature_names == ()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_points": 1}, "n_points"),
        ({"n_points": 2.5}, "n_points"),
        ({"n_points": True}, "n_points"),
        ({"distance": "manhattan"}, "distance"),
        ({"features": ("gc", "bogus")}, "unknown features"),
        ({"features": "gc"}, "sequence of names"),
        ({"features": ("gc", "gc")}, "duplicate"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"scale_normalize": "yes"}, "scale_normalize must be True or False"),
        ({"wks_energy_range": "solomon"}, "wks_energy_range must be one of"),
    ],
)
def test_argument_validation(small_mesh, kwargs, match):
    with pytest.raises(ValueError, match=match):
        prepare_shape(small_mesh, **kwargs)


def test_bad_settings_raise_setting_error(small_mesh):
    with pytest.raises(SettingError, match="scale_normalize"):
        prepare_shape(small_mesh, scale_normalize=1)
    with pytest.raises(SettingError, match=r"wks_energy_range must be one of \('aubry', 'full'\)"):
        prepare_shape(small_mesh, wks_energy_range="Aubry")


def test_wks_energy_range_reaches_the_wks_channel_only(small_mesh):
    a = prepare_shape(small_mesh, n_points=60)
    b = prepare_shape(small_mesh, n_points=60, wks_energy_range="full")
    assert (a.meta["wks_energy_range"], b.meta["wks_energy_range"]) == ("aubry", "full")
    np.testing.assert_array_equal(a.features[:, :2], b.features[:, :2])  # gc, cf untouched
    assert not np.allclose(a.features[:, 2], b.features[:, 2])


def test_bad_path_or_mesh(tmp_path):
    with pytest.raises(ValueError, match="path or a Mesh"):
        prepare_shape(123)
    with pytest.raises(MeshError, match="missing.obj"):
        prepare_shape(tmp_path / "missing.obj")


def test_too_many_points_for_a_small_cloud():
    cloud = clean_mesh(np.random.default_rng(0).random((30, 3)), np.zeros((0, 3), int), "tiny")
    with pytest.raises(MeshError, match="tiny: only 30 distinct"):
        prepare_shape(cloud, n_points=40, features=())


def _moved(mesh, rot: np.ndarray, scale: float, shift: np.ndarray):
    return clean_mesh(scale * mesh.vertices @ rot.T + shift, mesh.faces, "moved")


def test_scaled_rotated_translated_copy_gives_the_same_shape(shrec_dir):
    """x10, rotated and translated: the same points (moved by the rotation, in the unit-area
    frame), mu, D and GC/CF/WKS. Before scale normalisation GC and WKS had 0.01x the spread, and
    a rotation alone changed 2 of 1000 points (two-member k-means clusters: both members are
    equidistant from the centroid, and rounding chose), so D moved by up to 0.024."""
    from gwcnn_repro.geometry import load_mesh

    mesh = load_mesh(sorted(shrec_dir.glob("*/train/*.obj"))[0])
    rot = Rotation.from_euler("zyx", [0.7, -0.4, 1.1]).as_matrix()
    copy = _moved(mesh, rot, 10.0, np.array([1.0, -2.0, 3.0]))
    a, b = prepare_shape(mesh), prepare_shape(copy)
    np.testing.assert_allclose(b.points, a.points @ rot.T, rtol=0, atol=MOTION_POINTS_ATOL)
    np.testing.assert_allclose(b.mu, a.mu, rtol=0, atol=MOTION_MU_ATOL)
    np.testing.assert_allclose(b.D, a.D, rtol=0, atol=MOTION_D_ATOL)
    spread = a.features.std(axis=0)
    np.testing.assert_allclose(b.features / spread, a.features / spread, rtol=0,
                               atol=MOTION_FEATURE_RTOL)  # fmt: skip
    assert b.meta["frame_scale"] == pytest.approx(a.meta["frame_scale"] / 10.0, rel=1e-12)
    # Without the normalisation GC and WKS scale as 1 / size^2 (CF does not).
    a_raw = prepare_shape(mesh, scale_normalize=False)
    b_raw = prepare_shape(copy, scale_normalize=False)
    ratio = b_raw.features.std(axis=0) / a_raw.features.std(axis=0)
    np.testing.assert_allclose(ratio, [0.01, 1.0, 0.01], rtol=1e-6)


def test_points_are_in_the_documented_frame(shrec_dir):
    from gwcnn_repro.geometry import load_mesh

    mesh = load_mesh(sorted(shrec_dir.glob("*/train/*.obj"))[0])
    moved, center, scale = normalize_frame(mesh)
    assert face_areas(moved.vertices, moved.faces).sum() == pytest.approx(1.0, rel=1e-12)
    a = face_areas(moved.vertices, moved.faces)
    centroid = (a[:, None] * moved.vertices[moved.faces].mean(axis=1)).sum(axis=0)
    np.testing.assert_allclose(centroid, 0.0, atol=1e-14)
    shape = prepare_shape(mesh, n_points=300)
    np.testing.assert_allclose(shape.meta["frame_center"], center)
    assert shape.meta["frame_scale"] == scale
    # Sampling is scale-equivariant, so the original-frame run picks the same samples.
    raw = prepare_shape(mesh, n_points=300, scale_normalize=False)
    assert raw.meta["frame_scale"] == 1.0 and raw.meta["frame_center"] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(shape.points / scale + center, raw.points, rtol=0, atol=1e-12)
    np.testing.assert_allclose(shape.mu, raw.mu, rtol=0, atol=MOTION_MU_ATOL)


def test_point_cloud_frame_has_unit_rms_radius(small_mesh):
    cloud = clean_mesh(7.0 * small_mesh.vertices + 2.0, np.zeros((0, 3), dtype=np.int64), "c")
    moved, center, _ = normalize_frame(cloud)
    np.testing.assert_allclose(moved.vertices.mean(axis=0), 0.0, atol=1e-14)
    assert np.sqrt((moved.vertices**2).sum(axis=1).mean()) == pytest.approx(1.0, rel=1e-12)
    a = prepare_shape(cloud, n_points=80, features=("wks", "pca", "height", "dhist"))
    small = clean_mesh(small_mesh.vertices, np.zeros((0, 3), dtype=np.int64), "c0")
    b = prepare_shape(small, n_points=80, features=("wks", "pca", "height", "dhist"))
    np.testing.assert_allclose(a.features, b.features, rtol=0, atol=1e-9)
    with pytest.raises(MeshError, match="all points coincide"):
        normalize_frame(clean_mesh(np.ones((1, 3)), np.zeros((0, 3), dtype=np.int64), "one"))
