"""prepare_shape end to end: real SHREC and ModelNet meshes, argument checks, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry import (
    GEOMETRY_VERSION,
    RIGID_FEATURES,
    PreparedShape,
    clean_mesh,
    euclidean_distances,
    feature_names,
    prepare_shape,
)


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
    np.testing.assert_allclose(shape.mu, 1.0 / 80)
    with pytest.raises(ValueError, match="needs a triangle mesh"):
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
    ],
)
def test_argument_validation(small_mesh, kwargs, match):
    with pytest.raises(ValueError, match=match):
        prepare_shape(small_mesh, **kwargs)


def test_bad_path_or_mesh(tmp_path):
    with pytest.raises(ValueError, match="path or a Mesh"):
        prepare_shape(123)
    with pytest.raises(MeshError, match="missing.obj"):
        prepare_shape(tmp_path / "missing.obj")


def test_too_many_points_for_a_small_cloud():
    cloud = clean_mesh(np.random.default_rng(0).random((30, 3)), np.zeros((0, 3), int), "tiny")
    with pytest.raises(MeshError, match="tiny: only 30 distinct"):
        prepare_shape(cloud, n_points=40, features=())
