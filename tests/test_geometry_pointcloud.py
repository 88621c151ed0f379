"""Point-cloud input (issue 10): .npy loading, point-cloud D and mu, rigid features, clear errors.

Real data: a few shapes per class of ``$GWCNN_DATA/modelnet40_points`` (.npy clouds) and
``$GWCNN_DATA/modelnet10`` (.off meshes); each test that needs a folder skips when it is absent.
Synthetic data: ``make_synthetic_dataset(layout="modelnet_points")``.

Shape legend: P input points, N sampled points, K descriptor channels.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from gwcnn_repro.data.modelnet import index_modelnet
from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry import (
    FEATURES,
    clean_mesh,
    load_point_cloud,
    load_shape,
    point_shares,
    prepare_shape,
    sample_surface_points,
)
from gwcnn_repro.geometry.prepare import normalize_frame
from gwcnn_repro.settings import data_root

RIGID = ("dhist", "pca", "height")
RIGID_MESH = (*RIGID, "sdf", "abscurv")
CONF_FEATURES = Path(__file__).resolve().parents[1] / "conf" / "features"

# ModelNet40's clouds were rounded float32 -> float16, at most 2.4e-4 per coordinate (data README;
# half an ulp below 1), so a point on the unit sphere may sit up to sqrt(3) x that = 4.2e-4 outside.
FLOAT16_SPHERE_ATOL = 4.2e-4
# Dijkstra sums float64 edge lengths: a path of <= 1000 edges is off by <= 1000 ulp ~ 2e-13
# relative; 1e-12 of the largest distance is far below any real gap.
PATH_SUM_RTOL = 1e-12
# Eigenvalues of a 3x3 covariance of points rotated into a tilted plane or line: the zero ones come
# out at ~1e-17 of the largest (rounding of the rotated coordinates), real ones are > 1e-3.
PCA_FLAT_ATOL = 1e-10
# The mean of float16-rounded points is off zero by at most their rounding (<= 2.4e-4).
CLOUD_MEAN_ATOL = 2.5e-4


@pytest.fixture(scope="module")
def modelnet40_points(modelnet40_points_dir) -> Path:
    return modelnet40_points_dir


@pytest.fixture(scope="module")
def modelnet10(modelnet10_dir) -> Path:
    return modelnet10_dir


def _per_class(root: Path, suffix: str, per_split: int) -> list[Path]:
    """The first ``per_split`` files of each class's train/ and test/ folders."""
    out = []
    for cdir in sorted(d for d in root.iterdir() if d.is_dir()):
        for split in ("train", "test"):
            out += sorted((cdir / split).glob(f"*{suffix}"))[:per_split]
    return out


def _cloud_file(tmp_path: Path, points: np.ndarray, name: str = "cloud.npy") -> Path:
    path = tmp_path / name
    np.save(path, points, allow_pickle=False)
    return path


def _box_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    """(n, 3) random points on the surface of the box [-1, 2] x [0, 1] x [-0.5, 3]."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-1.0, 0.0, -0.5]), np.array([2.0, 1.0, 3.0])
    p = lo + rng.random((n, 3)) * (hi - lo)
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


# ------------------------------------------------------------------------ loaders, real data


def test_load_point_cloud_on_real_modelnet40(modelnet40_points):
    files = _per_class(modelnet40_points, ".npy", per_split=1)
    assert len(files) == 80  # 40 classes x (train, test)
    for path in files:
        cloud = load_point_cloud(path)
        raw = np.load(path, allow_pickle=False)
        assert raw.dtype == np.float16 and raw.shape == (1024, 3)
        assert cloud.is_point_cloud and cloud.source == str(path)
        assert cloud.vertices.dtype == np.float64
        np.testing.assert_array_equal(cloud.vertices, raw.astype(np.float64))  # exact cast
        assert np.linalg.norm(cloud.vertices, axis=1).max() <= 1.0 + FLOAT16_SPHERE_ATOL
        # The generic entry point picks the same reader.
        np.testing.assert_array_equal(load_shape(path).vertices, cloud.vertices)


def test_load_shape_on_real_modelnet10(modelnet10):
    files = _per_class(modelnet10, ".off", per_split=1)
    assert len(files) == 20  # 10 classes x (train, test)
    for path in files:
        mesh = load_shape(path)
        assert not mesh.is_point_cloud and mesh.source == str(path)
        assert 0 < mesh.faces.shape[0] <= 1000  # decimated to <= 1000 triangles


def test_index_modelnet_reads_the_real_npy_split(modelnet40_points):
    records = index_modelnet(modelnet40_points)
    assert len(records) == 12311
    assert sum(r.split == "train" for r in records) == 9843
    assert sum(r.split == "test" for r in records) == 2468
    assert len({r.class_name for r in records}) == 40
    assert all(r.path.endswith(".npy") for r in records)
    assert records[0].class_name == "airplane" and records[0].shape_id == "airplane_0001"
    folds = index_modelnet(modelnet40_points, fold=0, n_folds=5)
    n_val = sum(r.split == "val" for r in folds)
    assert n_val == pytest.approx(9843 / 5, abs=40)  # one stratified fifth of train


@pytest.mark.parametrize("distance", ["euclidean", "geodesic"])
def test_prepare_shape_on_real_modelnet40(modelnet40_points, distance):
    path = modelnet40_points / "chair" / "train" / "chair_0001.npy"
    shape = prepare_shape(path, n_points=256, distance=distance, features=RIGID)
    assert shape.points.shape == (256, 3) and shape.features.shape == (256, 9)
    assert shape.feature_names[:5] == ("dhist0", "dhist1", "dhist2", "dhist3", "dhist4")
    assert np.isfinite(shape.features).all() and np.isfinite(shape.D).all()
    assert shape.D.max() == 1.0 and (np.diag(shape.D) == 0).all()
    np.testing.assert_array_equal(shape.D, shape.D.T)
    assert shape.meta["n_faces"] == 0 and shape.meta["n_vertices"] == 1024
    # mu: at least one input point (itself) per sample, 1/1024 steps, summing to 1.
    counts = shape.mu * 1024
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert counts.min() >= 1 and counts.sum() == pytest.approx(1024)


def test_prepare_shape_on_real_modelnet10_with_the_rigid_mesh_set(modelnet10):
    for cls in ("chair", "monitor"):
        path = sorted((modelnet10 / cls / "train").glob("*.off"))[0]
        shape = prepare_shape(path, n_points=128, distance="geodesic", features=RIGID_MESH)
        assert shape.features.shape == (128, 11) and np.isfinite(shape.features).all()
        abscurv = shape.features[:, shape.feature_names.index("abscurv")]
        # log-scaled: a decimated CAD mesh's creases stay within a few units (raw: up to 1e4)
        assert abscurv.min() >= 0 and abscurv.max() < 15


# ------------------------------------------------------------------------ loaders, synthetic


@pytest.fixture(scope="module")
def synthetic_points(tmp_path_factory):
    from gwcnn_repro.data import make_synthetic_dataset

    root = tmp_path_factory.mktemp("synthetic_points")
    records = make_synthetic_dataset(
        root, n_classes=2, n_per_class=3, n_train=2, layout="modelnet_points", cloud_points=400
    )
    return root, records


def test_synthetic_modelnet_points_layout(synthetic_points):
    root, records = synthetic_points
    assert [Path(r.path).relative_to(root).as_posix() for r in records] == [
        "biped/train/biped_0001.npy", "biped/train/biped_0002.npy", "biped/test/biped_0003.npy",
        "quadruped/train/quadruped_0001.npy", "quadruped/train/quadruped_0002.npy",
        "quadruped/test/quadruped_0003.npy",
    ]  # fmt: skip
    assert records == index_modelnet(root)
    for r in records:
        raw = np.load(r.path, allow_pickle=False)
        assert raw.dtype == np.float16 and raw.shape == (400, 3)
        # In the unit sphere like ModelNet40: centred, largest norm 1 (up to float16 rounding).
        assert np.linalg.norm(raw.astype(np.float64), axis=1).max() == pytest.approx(
            1.0, abs=FLOAT16_SPHERE_ATOL
        )
        np.testing.assert_allclose(raw.astype(np.float64).mean(axis=0), 0.0, atol=CLOUD_MEAN_ATOL)
        shape = prepare_shape(r.path, n_points=64, distance="geodesic", features=RIGID)
        assert shape.features.shape == (64, 9) and np.isfinite(shape.features).all()
    # Different poses give different clouds; the same arguments give the same bytes.
    a, b = (Path(records[k].path).read_bytes() for k in (0, 1))
    assert a != b


def test_synthetic_points_are_deterministic(synthetic_points, tmp_path):
    from gwcnn_repro.data import make_synthetic_dataset

    _, records = synthetic_points
    again = make_synthetic_dataset(
        tmp_path, n_classes=2, n_per_class=3, n_train=2, layout="modelnet_points",
        cloud_points=400,
    )
    for r, s in zip(records, again, strict=True):
        assert Path(r.path).read_bytes() == Path(s.path).read_bytes()


def test_synthetic_clouds_lie_on_the_mesh_and_are_deterministic(icosphere):
    from gwcnn_repro.data.synthetic import sample_point_cloud

    sphere = icosphere(3, 5.0, center=(1.0, 2.0, 3.0))
    pts = sample_point_cloud(sphere, 2000, np.random.default_rng(0)).astype(np.float64)
    assert np.linalg.norm(pts, axis=1).max() == pytest.approx(1.0, abs=FLOAT16_SPHERE_ATOL)
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=CLOUD_MEAN_ATOL)
    # On the surface: a least-squares sphere |p|^2 = 2 c.p + (R^2 - |c|^2) through the points
    # has every point within 0.5 % of its radius (faces sag <= 0.4 % inside; measured 0.998-1.003,
    # and a box's surface gives 0.78-1.33).
    a = np.column_stack([2 * pts, np.ones(len(pts))])
    sol = np.linalg.lstsq(a, (pts**2).sum(axis=1), rcond=None)[0]
    c, radius = sol[:3], np.sqrt(sol[3] + sol[:3] @ sol[:3])
    r = np.linalg.norm(pts - c, axis=1) / radius
    assert 0.995 < r.min() and r.max() < 1.005
    again = sample_point_cloud(sphere, 2000, np.random.default_rng(0))
    np.testing.assert_array_equal(again, pts.astype(np.float16))


def test_synthetic_manifest_of_other_layouts_has_no_cloud_points(tmp_path):
    import json

    from gwcnn_repro.data import make_synthetic_dataset

    make_synthetic_dataset(tmp_path / "m", n_classes=1, n_per_class=2, n_train=1, layout="modelnet")
    assert "cloud_points" not in json.loads((tmp_path / "m" / "SYNTHETIC.json").read_text())
    make_synthetic_dataset(
        tmp_path / "p", n_classes=1, n_per_class=2, n_train=1, layout="modelnet_points",
        cloud_points=50,
    )
    assert json.loads((tmp_path / "p" / "SYNTHETIC.json").read_text())["cloud_points"] == 50
    assert [p.suffix for p in sorted((tmp_path / "m").rglob("*_000*"))] == [".off", ".off"]


def test_preprocess_dataset_on_npy_records_goes_through_the_cache(synthetic_points, tmp_path):
    from gwcnn_repro.data.preprocess import preprocess_dataset

    _, records = synthetic_points
    kwargs = dict(n_points=48, distance="euclidean", features=RIGID, n_jobs=1,
                  cache_dir=tmp_path / "cache", progress=False, strict=True)
    first = preprocess_dataset(records[:3], **kwargs)
    assert len(first) == 3 and first.n_cache_hits == 0 and not first.skipped
    again = preprocess_dataset(records[:3], **kwargs)
    assert again.n_cache_hits == 3 and again.keys == first.keys
    for s, t in zip(first.shapes, again.shapes, strict=True):
        np.testing.assert_array_equal(s.mu, t.mu)
        np.testing.assert_array_equal(s.features, t.features)


# ------------------------------------------------------------------------ D and mu


@pytest.fixture(scope="module")
def real_or_synthetic_cloud(synthetic_points) -> Path:
    """A real ModelNet40 cloud when the data is here, else a synthetic one."""
    real = data_root() / "modelnet40_points" / "airplane" / "test" / "airplane_0627.npy"
    return real if real.is_file() else Path(synthetic_points[1][0].path)


def test_point_cloud_euclidean_d_is_cdist_over_its_max(real_or_synthetic_cloud):
    shape = prepare_shape(real_or_synthetic_cloud, n_points=200, distance="euclidean", features=())
    ref = cdist(shape.points, shape.points)
    np.testing.assert_allclose(shape.D, ref / ref.max(), rtol=0, atol=1e-15)
    assert shape.meta["distance_scale"] == pytest.approx(ref.max(), rel=1e-15)
    np.testing.assert_array_equal(shape.D, shape.D.T)
    assert (np.diag(shape.D) == 0).all() and shape.D.max() == 1.0


def test_point_cloud_geodesic_is_never_shorter_than_the_straight_line(real_or_synthetic_cloud):
    kw = dict(n_points=200, features=(), seed=3)
    geo = prepare_shape(real_or_synthetic_cloud, distance="geodesic", **kw)
    euc = prepare_shape(real_or_synthetic_cloud, distance="euclidean", **kw)
    np.testing.assert_array_equal(geo.points, euc.points)  # the distance does not move samples
    # In the shape's frame (before the per-matrix max), every k-NN path is at least the chord.
    g = geo.D * geo.meta["distance_scale"]
    e = euc.D * euc.meta["distance_scale"]
    assert (g >= e * (1 - PATH_SUM_RTOL)).all()
    # Equal along each point's nearest-neighbour edge: no path is shorter than a direct edge.
    nn = cKDTree(geo.points).query(geo.points, k=2)[1][:, 1]
    rows = np.arange(len(nn))
    np.testing.assert_allclose(g[rows, nn], e[rows, nn], rtol=PATH_SUM_RTOL)
    # Each normalised by its own max, the order does not hold: the geodesic max is the longer,
    # so nearby pairs get smaller normalised geodesic than Euclidean values.
    assert geo.meta["distance_scale"] > euc.meta["distance_scale"]
    assert (geo.D[rows, nn] < euc.D[rows, nn]).all()


def test_point_cloud_mu_is_each_samples_share_of_the_input_points(real_or_synthetic_cloud):
    cloud = load_point_cloud(real_or_synthetic_cloud)
    frame = normalize_frame(cloud)[0].vertices  # (P, 3): prepare_shape samples in this frame
    shape = prepare_shape(real_or_synthetic_cloud, n_points=150, distance="euclidean", features=())
    nearest = cKDTree(shape.points).query(frame)[1]  # (P,) nearest sample of each input point
    np.testing.assert_allclose(shape.mu, np.bincount(nearest, minlength=150) / len(frame),
                               rtol=0, atol=1e-15)
    assert shape.mu.sum() == pytest.approx(1.0, abs=1e-12)
    assert shape.mu.std() > 0  # not uniform at N < P
    np.testing.assert_array_equal(point_shares(shape.points, frame), shape.mu)


def test_point_cloud_mu_is_uniform_when_every_point_is_a_sample(real_or_synthetic_cloud):
    cloud = load_point_cloud(real_or_synthetic_cloud)
    p = cloud.vertices.shape[0]
    s = sample_surface_points(cloud, p, seed=0)
    assert sorted(s.vertex_index.tolist()) == list(range(p))
    np.testing.assert_array_equal(s.mu, np.full(p, 1.0 / p))


def test_point_shares_of_a_known_configuration():
    cloud = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5, 0, 0], [5.1, 0, 0]])
    mu = point_shares(cloud[[0, 3]], cloud)  # samples at 0 and 5: 3 and 2 points nearest
    np.testing.assert_array_equal(mu, [3 / 5, 2 / 5])


# ------------------------------------------------------------------------ rigid features


def test_height_of_a_box_spans_0_1_and_is_linear_in_z(tmp_path):
    pts = _box_points()
    shape = prepare_shape(_cloud_file(tmp_path, pts), n_points=300, features=("height",))
    h = shape.features[:, 0]
    assert h.min() == 0.0 and h.max() == 1.0
    # The samples are input points: map them back out of the frame to find their z.
    back = shape.points / shape.meta["frame_scale"] + np.asarray(shape.meta["frame_center"])
    dist, idx = cKDTree(pts).query(back)
    assert dist.max() < 1e-12
    z = pts[idx, 2]
    # The samples include the box's top and bottom (k-means spreads them), and h is linear in z.
    assert z.min() == -0.5 and z.max() == 3.0
    np.testing.assert_allclose(h, (z + 0.5) / 3.5, rtol=0, atol=1e-12)


def _tilted(points: np.ndarray, seed: int = 0) -> np.ndarray:
    return Rotation.random(random_state=seed).apply(points) + [0.3, -2.0, 1.0]


def test_local_pca_of_a_plane_and_a_line_through_prepare_shape(tmp_path):
    rng = np.random.default_rng(0)
    plane = _tilted(np.column_stack([rng.random(2000), rng.random(2000), np.zeros(2000)]))
    line = _tilted(np.column_stack([rng.random(800), np.zeros(800), np.zeros(800)]))
    pp = prepare_shape(_cloud_file(tmp_path, plane, "plane.npy"), n_points=200,
                       distance="euclidean", features=("pca",)).features
    pl = prepare_shape(_cloud_file(tmp_path, line, "line.npy"), n_points=100,
                       distance="euclidean", features=("pca",)).features
    # Channels: linearity (l1 - l2) / l1, planarity (l2 - l3) / l1, scattering l3 / l1.
    np.testing.assert_allclose(pp[:, 2], 0.0, atol=PCA_FLAT_ATOL)  # l3 = 0 on a plane
    np.testing.assert_allclose(pp.sum(axis=1), 1.0, atol=1e-12)
    assert pp[:, 1].mean() > 0.3  # ... and it is a plane, not a line
    np.testing.assert_allclose(pl[:, 1:], 0.0, atol=PCA_FLAT_ATOL)  # l2 = l3 = 0 on a line
    np.testing.assert_allclose(pl[:, 0], 1.0, atol=PCA_FLAT_ATOL)


def test_rigid_features_of_a_cloud_are_invariant_to_a_shift_and_scale(tmp_path):
    pts = _box_points(1500, seed=1)
    a = prepare_shape(_cloud_file(tmp_path, pts, "a.npy"), n_points=120, features=RIGID)
    b = prepare_shape(_cloud_file(tmp_path, 7.0 * pts - 3.0, "b.npy"), n_points=120,
                      features=RIGID)
    np.testing.assert_allclose(a.features, b.features, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.mu, b.mu, rtol=0, atol=1e-15)


# ------------------------------------------------------------------------ conf/features


def test_conf_rigid_feature_sets():
    from omegaconf import OmegaConf

    ref = OmegaConf.to_container(OmegaConf.load(CONF_FEATURES / "gc_cf_wks.yaml"))
    rigid = OmegaConf.to_container(OmegaConf.load(CONF_FEATURES / "rigid.yaml"))
    mesh = OmegaConf.to_container(OmegaConf.load(CONF_FEATURES / "rigid_mesh.yaml"))
    for conf in (rigid, mesh):
        assert list(conf) == list(ref) and conf["normalize"] == ref["normalize"]
        assert conf["use"] == conf["prepare"]
    assert rigid["prepare"] == list(RIGID)
    assert mesh["prepare"] == list(RIGID_MESH)
    assert not any(FEATURES[f].needs_faces for f in rigid["prepare"])  # runs on points
    assert [f for f in mesh["prepare"] if FEATURES[f].needs_faces] == ["sdf", "abscurv"]


# ------------------------------------------------------------------------ clear errors


@pytest.mark.parametrize(
    ("array", "match"),
    [
        (np.zeros((1024, 2)), r"expected a \(P, 3\) array of points, got shape \(1024, 2\)"),
        (np.zeros(3), r"got shape \(3,\)"),
        (np.zeros((10, 3, 1)), r"got shape \(10, 3, 1\)"),
        (np.zeros((0, 3)), r"got shape \(0, 3\)"),
        (np.array([[0.0, 0, 0], [np.nan, 1, 2]]), r"non-finite coordinate \(NaN or inf\) at ver"),
        (np.array([[0.0, 0, 0], [1, np.inf, 2]], np.float16), "non-finite coordinate"),
        (np.array([["a", "b", "c"]]), "must be real numbers, got dtype <U1"),
        (np.ones((4, 3), dtype=complex), "must be real numbers, got dtype complex128"),
    ],
)
def test_bad_arrays_raise_mesh_error_naming_the_file(tmp_path, array, match):
    path = _cloud_file(tmp_path, array, "bad.npy")
    with pytest.raises(MeshError, match=match) as info:
        load_point_cloud(path)
    assert str(info.value).startswith(f"{path}: ")
    with pytest.raises(MeshError, match=match):  # prepare_shape reads through the same loader
        prepare_shape(path, n_points=2, features=())


def test_pickled_and_non_npy_files_are_refused(tmp_path):
    pickled = tmp_path / "obj.npy"
    np.save(pickled, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(MeshError, match=r"obj.npy: holds a pickled \(object\) array; refused"):
        load_point_cloud(pickled)

    text = tmp_path / "text.npy"
    text.write_text("0 0 0\n1 1 1\n")
    with pytest.raises(MeshError, match=r"text.npy: not an .npy file \(no \\x93NUMPY magic"):
        load_point_cloud(text)

    npz = tmp_path / "arch.npy"
    with open(npz, "wb") as fh:
        np.savez(fh, points=np.zeros((5, 3)))
    with pytest.raises(MeshError, match="arch.npy: not an .npy file .a zip archive"):
        load_point_cloud(npz)

    import pickle

    raw_pickle = tmp_path / "raw.npy"
    raw_pickle.write_bytes(pickle.dumps(np.zeros((5, 3))))
    with pytest.raises(MeshError, match="raw.npy: not an .npy file .a Python pickle"):
        load_point_cloud(raw_pickle)

    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    with pytest.raises(MeshError, match="empty.npy: not an .npy file .empty file"):
        load_point_cloud(empty)

    truncated = tmp_path / "cut.npy"
    np.save(truncated, np.zeros((100, 3)))
    truncated.write_bytes(truncated.read_bytes()[:300])
    with pytest.raises(MeshError, match=r"cut.npy: malformed .npy data"):
        load_point_cloud(truncated)

    with pytest.raises(MeshError, match="missing.npy: cannot read file"):
        load_point_cloud(tmp_path / "missing.npy")
    with pytest.raises(MeshError, match=r"cloud.txt: not an .npy point-cloud file"):
        load_point_cloud(tmp_path / "cloud.txt")
    with pytest.raises(MeshError, match=r"x.xyz: unknown shape extension '.xyz' .*\.npy"):
        load_shape(tmp_path / "x.xyz")


def test_face_features_are_refused_on_points_before_sampling(tmp_path, monkeypatch):
    import gwcnn_repro.geometry.prepare as prepare_mod

    path = _cloud_file(tmp_path, _box_points(500))

    def no_sampling(*args, **kwargs):  # pragma: no cover - reached only if the check is late
        raise AssertionError("sampled before refusing the features")

    monkeypatch.setattr(prepare_mod, "sample_surface_points", no_sampling)
    with pytest.raises(MeshError, match=re.escape(f"{path}: features ['gc'] need a triangle")):
        prepare_shape(path, n_points=50, features=("gc",))
    with pytest.raises(MeshError, match=r"features \['sdf', 'abscurv'\] need a triangle mesh"):
        prepare_shape(path, n_points=50, features=RIGID_MESH)
    cloud = clean_mesh(_box_points(500), np.zeros((0, 3), int), "in-memory")
    with pytest.raises(MeshError, match=r"in-memory: features \['cf'\] need a triangle mesh"):
        prepare_shape(cloud, n_points=50, features=("pca", "cf"))


def test_too_few_distinct_points(tmp_path):
    pts = np.repeat(np.eye(3) + 0.5, 40, axis=0)  # 120 points, 3 distinct
    path = _cloud_file(tmp_path, pts, "dupes.npy")
    with pytest.raises(MeshError, match=r"dupes.npy: only 3 distinct points \(of 120\)"):
        prepare_shape(path, n_points=10, features=RIGID)
    with pytest.raises(MeshError, match="only 3 distinct points"):
        load_point_cloud(path, min_points=4)
    assert load_point_cloud(path, min_points=3).vertices.shape == (120, 3)
    small = _cloud_file(tmp_path, _box_points(30), "small.npy")
    with pytest.raises(MeshError, match=r"small.npy: only 30 distinct points \(of 30\), fewer "
                                        r"than the 31 samples asked for"):
        prepare_shape(small, n_points=31, features=())
