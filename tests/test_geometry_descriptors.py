"""Descriptors with known answers: curvature of spheres and planes, conformal factor, WKS
invariance under rigid motion and bending, extrinsic features, the registry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gwcnn_repro.geometry import (
    FEATURES,
    NONRIGID_FEATURES,
    RIGID_FEATURES,
    FeatureContext,
    Mesh,
    absolute_curvature,
    clean_mesh,
    compute_features,
    conformal_factor,
    distance_histogram,
    euclidean_distances,
    feature_names,
    gaussian_curvature,
    height,
    local_pca_features,
    sample_surface_points,
    shape_diameter,
    wave_kernel_signature,
)

# Median of angle defect / area on an icosphere (642 vertices) is within 0.3% of 1/r^2; only
# the 12 valence-5 vertices are off by up to 15% (barycentric areas), so test the median at 1%.
GC_MEDIAN_RTOL = 0.01
# Interior vertices of a flat sheet have angle sums of exactly 2 pi up to rounding.
FLAT_ATOL = 1e-9
# Conformal factor std: ~1e-4 on the icosphere vs ~0.3 on a (2, 1, 0.6) ellipsoid; 1% leaves margin.
CF_STD_RATIO = 0.01
# Descriptors of a rigidly moved copy: only float64 rounding of the Laplacian differs.
RIGID_ATOL = 1e-8
# Bending the tube by 90 degrees stretches edges by up to 5% (chord vs arc on the outer side).
# Channel 0 of the WKS moves by 2.5% of its range with the "full" energy range and by 8.8% with
# Aubry's (its lowest energy then weighs higher eigenfunctions, which feel the coarse tube's
# discretisation more); stretching half the tube by 1.5x (non-isometric) moves it by 19.6% / 32.7%.
BEND_RTOL = {"full": 0.06, "aubry": 0.15}
# Median correlation of WKS channel 0 with phi_1^2 over 30 SHREC'11 meshes (every 20th file):
# measured 0.97 with the "full" energy range (channel 0 is nearly phi_1^2) and 0.42 with Aubry's.
WKS_FULL_MIN_MEDIAN_CORR = 0.9
WKS_AUBRY_MAX_MEDIAN_CORR = 0.6
# Our absolute curvature vs MeshLab's on a manifold ellipsoid: the same Meyer et al. operators
# with different vertex areas; median relative difference measured at 0.3%, correlation 0.988.
ABS_CURV_MEDIAN_RTOL = 0.02
ABS_CURV_MIN_CORR = 0.98
# pymeshlab's SDF is not exactly scale-covariant (its ray offsets): 0.2% measured between r = 1, 10.
SDF_SCALE_RTOL = 0.01


def _tube(n_theta: int = 12, n_z: int = 30, radius: float = 0.5, length: float = 6.0):
    """A capped cylinder along z (a simple limb): (V, 3) vertices and (F, 3) faces."""
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    z = np.linspace(0, length, n_z)
    T, Z = np.meshgrid(th, z)
    v = np.column_stack([radius * np.cos(T).ravel(), radius * np.sin(T).ravel(), Z.ravel()])
    idx = np.arange(n_z * n_theta).reshape(n_z, n_theta)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    c0, c1 = len(v), len(v) + 1
    v = np.vstack([v, [0.0, 0.0, 0.0], [0.0, 0.0, length]])
    caps = [
        np.column_stack([np.full(n_theta, c0), np.roll(idx[0], -1), idx[0]]),
        np.column_stack([np.full(n_theta, c1), idx[-1], np.roll(idx[-1], -1)]),
    ]
    return v, np.vstack([f, *caps])


def _bend(v: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Bend the z axis into a circular arc of the given total angle; the centre line keeps its
    length, the sides stretch or shrink by the radius / bend-radius ratio."""
    r = length / angle
    t = v[:, 2] / r
    out = v.copy()
    out[:, 0] = r - (r - v[:, 0]) * np.cos(t)
    out[:, 2] = (r - v[:, 0]) * np.sin(t)
    return out


def _flat_sheet(n: int = 12) -> Mesh:
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    jitter = rng.uniform(-0.2, 0.2, size=(n * n, 2))
    v = np.column_stack([x.ravel() + jitter[:, 0], y.ravel() + jitter[:, 1], np.zeros(n * n)])
    # Rotate the plane out of z = 0 so nothing relies on a zero coordinate.
    v = v @ Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix().T
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    return clean_mesh(v, f, "sheet")


@pytest.fixture
def ellipsoid(icosphere) -> Mesh:
    s = icosphere(3, 1.0)
    return clean_mesh(s.vertices * np.array([2.0, 1.0, 0.6]), s.faces, "ellipsoid")


def _bumpy(icosphere) -> Mesh:
    """An asymmetric closed surface (no repeated Laplace eigenvalues)."""
    s = icosphere(2, 1.0)
    rng = np.random.default_rng(3)
    return clean_mesh(s.vertices * rng.uniform(0.85, 1.15, (len(s.vertices), 1)), s.faces, "bumpy")


# ------------------------------------------------------------------------ intrinsic


def test_gaussian_curvature_of_sphere(icosphere):
    r = 2.0
    gc = gaussian_curvature(icosphere(3, r))
    assert np.median(gc) == pytest.approx(1.0 / r**2, rel=GC_MEDIAN_RTOL)
    # Discrete Gauss-Bonnet: the integrated curvature is exactly 4 pi.
    from gwcnn_repro.geometry.mesh_ops import vertex_areas

    s = icosphere(3, r)
    assert (gc * vertex_areas(s.vertices, s.faces)).sum() == pytest.approx(4 * np.pi, rel=1e-12)


def test_gaussian_curvature_of_plane_is_zero_inside():
    from gwcnn_repro.geometry.intrinsic import angle_defects
    from gwcnn_repro.geometry.mesh_ops import boundary_vertex_mask

    sheet = _flat_sheet()
    gc = gaussian_curvature(sheet)
    rim = boundary_vertex_mask(len(sheet.vertices), sheet.faces)
    assert rim.sum() == 44 and np.abs(gc[~rim]).max() < FLAT_ATOL
    # Rim vertices hold the boundary's turning (pi - angle sum): Gauss-Bonnet for a disk, 2 pi.
    assert angle_defects(sheet).sum() == pytest.approx(2 * np.pi, rel=1e-12)


def test_conformal_factor_constant_on_sphere(icosphere, ellipsoid):
    from gwcnn_repro.geometry.mesh_ops import vertex_areas

    cf_sphere = conformal_factor(icosphere(3, 1.5))
    cf_ellipsoid = conformal_factor(ellipsoid)
    area = vertex_areas(ellipsoid.vertices, ellipsoid.faces)
    assert abs(area @ cf_ellipsoid) < 1e-9 * area.sum()  # returned with zero area-weighted mean
    assert cf_sphere.std() < CF_STD_RATIO * cf_ellipsoid.std()
    # Ben-Chen & Gotsman: the pointed ends (x = +-2) must shrink most to become a sphere.
    tips = np.abs(ellipsoid.vertices[:, 0]) > 1.9
    assert cf_ellipsoid[tips].max() < np.median(cf_ellipsoid)


def test_conformal_factor_is_scale_and_rigid_invariant(ellipsoid):
    cf = conformal_factor(ellipsoid)
    rot = Rotation.from_euler("zyx", [0.4, 1.0, -0.3]).as_matrix()
    moved = clean_mesh(ellipsoid.vertices @ rot.T + 5.0, ellipsoid.faces, "moved")
    np.testing.assert_allclose(conformal_factor(moved), cf, atol=RIGID_ATOL)


def test_wks_invariant_under_rigid_motion(icosphere):
    mesh = _bumpy(icosphere)
    rot = Rotation.random(random_state=1).as_matrix()
    moved = clean_mesh(mesh.vertices @ rot.T + np.array([3.0, -2.0, 5.0]), mesh.faces, "moved")
    w, w_moved = wave_kernel_signature(mesh), wave_kernel_signature(moved)
    assert w.shape == (len(mesh.vertices), 100)
    np.testing.assert_allclose(w_moved[:, 0], w[:, 0], rtol=0, atol=RIGID_ATOL)
    np.testing.assert_allclose(w_moved, w, rtol=0, atol=RIGID_ATOL)


@pytest.mark.parametrize("energy_range", ["aubry", "full"])
def test_wks_nearly_invariant_under_bending(energy_range):
    def wks0(v: np.ndarray, name: str) -> np.ndarray:
        return wave_kernel_signature(clean_mesh(v, f, name), energy_range=energy_range)[:, 0]

    v, f = _tube()
    w0 = wks0(v, "straight")
    w_bent = wks0(_bend(v, 6.0, np.pi / 2), "bent")
    stretched = v.copy()
    stretched[:, 2] = np.where(v[:, 2] > 3.0, 3.0 + 1.5 * (v[:, 2] - 3.0), v[:, 2])
    w_str = wks0(stretched, "stretched")
    bend_err = np.abs(w_bent - w0).max() / np.ptp(w0)
    stretch_err = np.abs(w_str - w0).max() / np.ptp(w0)
    assert bend_err < BEND_RTOL[energy_range] < stretch_err


def test_wks_aubry_energy_range_decorrelates_channel0_from_phi1(shrec_dir):
    """With energies from log lambda_1, channel 0 is nearly phi_1^2 (the issue measured 0.93-0.98);
    Aubry's 2 sigma margins mix the first few eigenfunctions into it."""
    from gwcnn_repro.geometry import laplace_spectrum, laplacian, load_mesh

    corr = {"full": [], "aubry": []}
    for path in sorted(shrec_dir.glob("*/*/*.obj"))[::20]:
        mesh = load_mesh(path)
        spec = laplace_spectrum(*laplacian(mesh))
        phi1_sq = spec.eigenvectors[:, 1] ** 2  # column 0 is the constant eigenpair
        for name, values in corr.items():
            w0 = wave_kernel_signature(mesh, spectrum=spec, energy_range=name)[:, 0]
            values.append(np.corrcoef(w0, phi1_sq)[0, 1])
    assert len(corr["full"]) == 30
    assert np.median(corr["full"]) > WKS_FULL_MIN_MEDIAN_CORR
    assert np.median(corr["aubry"]) < WKS_AUBRY_MAX_MEDIAN_CORR


def test_wks_energy_ranges(icosphere):
    from gwcnn_repro.errors import SettingError
    from gwcnn_repro.geometry.intrinsic import WKS_ENERGY_RANGE

    mesh = _bumpy(icosphere)
    assert WKS_ENERGY_RANGE == "aubry"  # the tables' convention
    np.testing.assert_array_equal(
        wave_kernel_signature(mesh), wave_kernel_signature(mesh, energy_range="aubry")
    )
    assert not np.allclose(
        wave_kernel_signature(mesh)[:, 0], wave_kernel_signature(mesh, energy_range="full")[:, 0]
    )
    with pytest.raises(SettingError, match=r"wks_energy_range must be one of \('aubry', 'full'\)"):
        wave_kernel_signature(mesh, energy_range="solomon")
    with pytest.raises(SettingError, match="wks_energy_range"):
        FeatureContext(mesh, sample_surface_points(mesh, 50), wks_energy_range="log")


@pytest.mark.parametrize("energy_range", ["aubry", "full"])
def test_wks_rows_are_normalised_energy_densities(icosphere, energy_range):
    mesh = _bumpy(icosphere)
    w = wave_kernel_signature(mesh, n_energies=10, energy_range=energy_range)
    assert w.shape == (len(mesh.vertices), 10) and (w > 0).all()
    # Each energy's WKS is a convex combination of M-normalised phi_k^2, so sum_x m_x WKS(x) = 1.
    from gwcnn_repro.geometry import laplacian

    m = laplacian(mesh)[1].diagonal()
    np.testing.assert_allclose(m @ w, 1.0, rtol=1e-8)


def test_intrinsic_features_need_faces():
    cloud = clean_mesh(np.random.default_rng(0).random((50, 3)), np.zeros((0, 3), int), "cloud")
    with pytest.raises(ValueError, match="cloud: gaussian_curvature needs a triangle mesh"):
        gaussian_curvature(cloud)
    with pytest.raises(ValueError, match="needs a triangle mesh"):
        conformal_factor(cloud)


# ------------------------------------------------------------------------ extrinsic


def test_absolute_curvature_of_sphere_and_vs_meshlab(icosphere, ellipsoid):
    import pymeshlab

    r = 2.0
    s = icosphere(3, r)
    diag = np.linalg.norm(np.ptp(s.vertices, axis=0))
    logged = absolute_curvature(s)  # log1p of the scale-free |k1| + |k2|
    assert np.median(np.expm1(logged)) == pytest.approx(2.0 / r * diag, rel=GC_MEDIAN_RTOL)
    # d log1p(x) = dx / (1 + x) <= dx / x: the raw relative tolerance bounds the log's error.
    assert np.median(logged) == pytest.approx(np.log1p(2.0 / r * diag), abs=GC_MEDIAN_RTOL)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=ellipsoid.vertices, face_matrix=ellipsoid.faces))
    ms.compute_scalar_by_discrete_curvature_per_vertex(curvaturetype="ABS Curvature")
    ref = ms.current_mesh().vertex_scalar_array()
    # MeshLab gives the raw |k1| + |k2|: undo our log and diagonal scaling to compare.
    ours = np.expm1(absolute_curvature(ellipsoid)) / np.linalg.norm(
        np.ptp(ellipsoid.vertices, axis=0)
    )
    assert np.median(np.abs(ours / ref - 1.0)) < ABS_CURV_MEDIAN_RTOL
    assert np.corrcoef(ours, ref)[0, 1] > ABS_CURV_MIN_CORR


# Raw crease curvature is ~ dihedral angle / edge length: one midpoint subdivision halves the
# edges, so it doubles (measured 19.6 -> 39.2 on the cube's edges, 2.000x), and its log1p grows by
# about log 2 (measured 0.669). 5 % / 0.05 leave room for the corners' slightly uneven rings.
CREASE_REFINE_RTOL = 0.05


def _subdivided_cube(levels: int):
    import trimesh

    tm = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    for _ in range(levels):
        tm = tm.subdivide()
    mesh = clean_mesh(tm.vertices, tm.faces, f"cube{levels}")
    on_sides = np.isclose(np.abs(mesh.vertices), 0.5).sum(axis=1)  # 1 face, 2 edge, 3 corner
    return mesh, on_sides


def test_absolute_curvature_is_log_scaled_and_ordered_on_a_cube():
    coarse, fine = {}, {}
    for levels, out in ((3, coarse), (4, fine)):
        mesh, on_sides = _subdivided_cube(levels)
        a = absolute_curvature(mesh)
        kinds = ((1, "face"), (2, "edge"), (3, "corner"))
        out.update({kind: a[on_sides == c] for c, kind in kinds})
        np.testing.assert_allclose(out["face"], 0.0, atol=1e-9)  # flat: log1p(0) = 0
        # faces < crease edges < corners, with no overlap
        assert out["face"].max() < out["edge"].min() <= out["edge"].max() < out["corner"].min()
    # The raw value doubles under refinement, the logged one only moves by log 2.
    ratio = np.expm1(fine["edge"]).mean() / np.expm1(coarse["edge"]).mean()
    assert ratio == pytest.approx(2.0, rel=CREASE_REFINE_RTOL)
    step = fine["edge"].mean() - coarse["edge"].mean()
    assert step == pytest.approx(np.log(2.0), abs=CREASE_REFINE_RTOL * 2)
    # So the crease values stay within a few units of the flat ones at both resolutions.
    assert fine["corner"].max() < 5.0


def test_shape_diameter_is_scale_free_and_bounded(icosphere):
    small, big = shape_diameter(icosphere(2, 1.0)), shape_diameter(icosphere(2, 10.0))
    np.testing.assert_allclose(small, big, rtol=SDF_SCALE_RTOL)
    assert ((small > 0) & (small <= 1)).all()
    assert small.std() < 0.05 * small.mean()  # a sphere has one diameter everywhere


def test_local_pca_on_a_line_and_a_plane():
    rng = np.random.default_rng(0)
    line = np.column_stack([rng.random(500), np.zeros(500), np.zeros(500)])
    plane = np.column_stack([rng.random(500), rng.random(500), np.zeros(500)])
    blob = rng.normal(size=(500, 3))
    pl = local_pca_features(line[:20], line)
    pp = local_pca_features(plane[:20], plane)
    pb = local_pca_features(blob[:20], blob)
    np.testing.assert_allclose(pl[:, 0], 1.0, atol=1e-12)  # pure linearity
    assert (pp[:, 2] < 1e-12).all() and pp[:, 1].mean() > 0.3  # no scattering off a plane
    assert pb[:, 2].mean() > 0.2  # a 3-D blob scatters
    np.testing.assert_allclose(pp.sum(axis=1), 1.0)


def test_height_and_distance_histogram(icosphere):
    pts = icosphere(2, 1.0).vertices
    h = height(pts)
    assert h.min() == 0.0 and h.max() == 1.0
    np.testing.assert_allclose(h, (pts[:, 2] + 1.0) / 2.0, atol=1e-12)  # z is up
    mu = np.full(len(pts), 1.0 / len(pts))
    hist = distance_histogram(euclidean_distances(pts), mu, n_bins=4)
    assert hist.shape == (len(pts), 4)
    np.testing.assert_allclose(hist.sum(axis=1), 1.0)
    # On a sphere every point sees the same distance distribution.
    # On a sphere every point sees about the same distance distribution (icosphere vertices are
    # not exactly uniform, hence the loose tolerance).
    np.testing.assert_allclose(hist, np.broadcast_to(hist.mean(axis=0), hist.shape), atol=0.05)


# ------------------------------------------------------------------------ registry


def test_registry_names_and_channel_expansion():
    assert set(NONRIGID_FEATURES) | set(RIGID_FEATURES) <= set(FEATURES)
    assert feature_names(("gc", "cf", "wks")) == ("gc", "cf", "wks")
    names = feature_names(RIGID_FEATURES)
    assert names[:5] == ("pca0", "pca1", "pca2", "height", "sdf")
    assert names[5:] == ("abscurv", "dhist0", "dhist1", "dhist2", "dhist3", "dhist4")
    with pytest.raises(ValueError, match="unknown features"):
        feature_names(("gc", "nope"))
    with pytest.raises(ValueError, match="duplicate"):
        feature_names(("gc", "gc"))
    with pytest.raises(ValueError, match="sequence of names"):
        feature_names("gc")


def test_compute_features_on_mesh_and_point_cloud(icosphere):
    mesh = _bumpy(icosphere)
    ctx = FeatureContext(mesh, sample_surface_points(mesh, 100, seed=0))
    f = compute_features(ctx, NONRIGID_FEATURES + RIGID_FEATURES)
    assert f.shape == (100, len(feature_names(NONRIGID_FEATURES + RIGID_FEATURES)))
    assert np.isfinite(f).all()
    # Per-vertex descriptors are interpolated with the barycentric weights.
    np.testing.assert_allclose(f[:, 0], ctx.interpolation @ gaussian_curvature(mesh))

    cloud = clean_mesh(mesh.vertices, np.zeros((0, 3), int), "cloud")
    cctx = FeatureContext(cloud, sample_surface_points(cloud, 60, seed=0))
    fc = compute_features(cctx, ("wks", "pca", "height", "dhist"))
    assert fc.shape == (60, 10) and np.isfinite(fc).all()
    with pytest.raises(ValueError, match="'sdf' needs a triangle mesh"):
        compute_features(cctx, ("sdf",))


# Poses of a synthetic class are near-isometric (edge lengths change by a few %), so the WKS
# moves by a few % (measured 1.6-4.9% relative L2 over biped/quadruped/snake); a vertex shuffle,
# i.e. a descriptor carrying no correspondence, moves it by 78-96%.
SYNTHETIC_BEND_RTOL = 0.1


@pytest.mark.parametrize("name", ["biped", "quadruped", "snake"])
def test_wks_nearly_invariant_across_synthetic_poses(name):
    from gwcnn_repro.data import make_synthetic_shape

    w0 = wave_kernel_signature(make_synthetic_shape(name, seed=0))[:, 0]
    w1 = wave_kernel_signature(make_synthetic_shape(name, seed=1))[:, 0]  # same vertex order
    shuffled = w0[np.random.default_rng(0).permutation(len(w0))]

    def rel(x):
        return np.linalg.norm(x - w0) / np.linalg.norm(w0)

    assert rel(w1) < SYNTHETIC_BEND_RTOL < rel(shuffled)
