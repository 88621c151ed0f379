"""Synthetic articulated shapes: layout, determinism, mesh validity, near-isometric poses."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import dijkstra

from gwcnn_repro.data import (
    SYNTHETIC_CLASSES,
    index_modelnet,
    index_shrec,
    make_synthetic_dataset,
    preprocess_dataset,
)
from gwcnn_repro.data.synthetic import make_synthetic_shape
from gwcnn_repro.errors import DatasetError, SettingError
from gwcnn_repro.geometry import load_mesh

N_CLASSES, N_PER_CLASS, N_TRAIN = 5, 4, 2
# Pose invariance: graph geodesics between corresponding vertices move by about 3-6% between
# poses (linear blend skinning stretches the joints a little); straight-line distances by 6-20%.
GEO_CHANGE_MAX = 0.08
EUC_OVER_GEO_MIN = 1.5
# Class separation: geodesic D-histograms must cut the within/between ratio by a clear margin.
SEPARATION_GAIN = 0.75
# The same through geometry's 200 sampled points: sampling noise blurs both signatures.
PREPARED_SEPARATION_GAIN = 0.85


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    make_synthetic_dataset(root, n_classes=N_CLASSES, n_per_class=N_PER_CLASS, n_train=N_TRAIN)
    return root


def _graph_geodesics(vertices: np.ndarray, faces: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(len(idx), len(idx)) shortest paths along mesh edges: an upper bound of the geodesics."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    A = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(A.maximum(A.T), indices=idx)[:, idx]


def _euclidean(vertices: np.ndarray, idx: np.ndarray) -> np.ndarray:
    x = vertices[idx]
    return np.linalg.norm(x[:, None] - x[None], axis=-1)


def test_writes_meshcnn_layout_that_the_shrec_loader_reads(synth_root):
    recs = index_shrec(synth_root)
    assert len(recs) == N_CLASSES * N_PER_CLASS
    names = sorted(list(SYNTHETIC_CLASSES)[:N_CLASSES])
    assert {r.class_name: r.label for r in recs} == {c: i for i, c in enumerate(names)}
    assert set(Counter((r.class_name, r.split) for r in recs).values()) == {N_TRAIN}
    for r in recs:
        assert Path(r.path) == synth_root / r.class_name / r.split / f"{r.shape_id}.obj"
    assert sorted(int(r.shape_id[1:]) for r in recs) == list(range(len(recs)))
    with pytest.raises(DatasetError, match="a 10-train split needs more"):
        index_shrec(synth_root, split="10")
    # the same arguments reuse the folder without rewriting it
    mtimes = {r.path: Path(r.path).stat().st_mtime_ns for r in recs}
    again = make_synthetic_dataset(
        synth_root, n_classes=N_CLASSES, n_per_class=N_PER_CLASS, n_train=N_TRAIN
    )
    assert again == recs
    assert {r.path: Path(r.path).stat().st_mtime_ns for r in again} == mtimes


def test_writes_modelnet_layout_that_the_modelnet_loader_reads(synth_root, tmp_path):
    root = tmp_path / "mn"
    n_per_class, n_train = 6, 5
    recs = make_synthetic_dataset(root, n_classes=2, n_per_class=n_per_class, n_train=n_train,
                                  layout="modelnet")
    assert recs == index_modelnet(root)
    names = list(SYNTHETIC_CLASSES)[:2]
    assert Counter((r.class_name, r.split) for r in recs) == {
        **{(c, "train"): n_train for c in names}, **{(c, "test"): 1 for c in names}}
    ref = {r.shape_id: r for r in index_shrec(synth_root)}
    fused = 0
    for r in recs:
        c, j = names.index(r.class_name), int(r.shape_id.rsplit("_", 1)[1]) - 1
        # ModelNet's naming: <class>/<split>/<class>_<NNNN>.off, numbered through train, test
        assert Path(r.path) == root / r.class_name / r.split / f"{r.class_name}_{j + 1:04d}.off"
        assert r.split == ("train" if j < n_train else "test")
        head = Path(r.path).read_text().split("\n", 1)[0]
        m = load_mesh(r.path)  # both header forms go through the OFF reader
        assert head == (f"OFF{len(m.vertices)} {len(m.faces)} 0" if (j + 1) % 2 == 0 else "OFF")
        fused += head != "OFF"
        if j < N_PER_CLASS:  # the same pose as the SHREC layout's T<c * n + j>.obj
            twin = load_mesh(ref[f"T{c * N_PER_CLASS + j}"].path)
            assert np.array_equal(m.vertices, twin.vertices)
            assert np.array_equal(m.faces, twin.faces)
    assert fused == 2 * (n_per_class // 2)
    # ModelNet's 5-fold cross-validation runs on it: each train shape is held out once
    folds = [index_modelnet(root, fold=k, n_folds=5) for k in range(5)]
    held = Counter(r.shape_id for recs_k in folds for r in recs_k if r.split == "val")
    assert held == {r.shape_id: 1 for r in recs if r.split == "train"}
    # the manifest records the layout: same arguments reuse, another layout rewrites
    mtimes = {r.path: Path(r.path).stat().st_mtime_ns for r in recs}
    again = make_synthetic_dataset(root, n_classes=2, n_per_class=n_per_class,
                                   n_train=n_train, layout="modelnet")
    assert {r.path: Path(r.path).stat().st_mtime_ns for r in again} == mtimes
    shrec = make_synthetic_dataset(root, n_classes=2, n_per_class=n_per_class, n_train=n_train)
    assert shrec == index_shrec(root) and not list(root.rglob("*.off"))


def test_deterministic_under_seed(synth_root, tmp_path):
    kw = {"n_classes": 2, "n_per_class": 3, "n_train": 2}
    same = make_synthetic_dataset(tmp_path / "a", **kw)
    other = make_synthetic_dataset(tmp_path / "b", seed=1, **kw)
    ref = {r.shape_id: r for r in index_shrec(synth_root)}
    for r in same:  # shape T<c*n+j> is pose j of class c, whatever n_per_class is
        c, j = divmod(int(r.shape_id[1:]), 3)
        twin = ref[f"T{c * N_PER_CLASS + j}"]
        assert Path(r.path).read_bytes() == Path(twin.path).read_bytes()
    assert all(
        Path(a.path).read_bytes() != Path(b.path).read_bytes()
        for a, b in zip(same, other, strict=True)
    )


_HASH_SNIPPET = """
import hashlib
from gwcnn_repro.data.synthetic import make_synthetic_shape, SYNTHETIC_CLASSES
h = hashlib.sha256()
for name in SYNTHETIC_CLASSES:
    m = make_synthetic_shape(name, seed=3)
    h.update(m.vertices.tobytes()); h.update(m.faces.tobytes())
print(h.hexdigest())
"""


def test_deterministic_across_processes():
    """A fresh process builds the same meshes (in-process pymeshlab remeshing once broke this)."""
    here = subprocess.run(
        [sys.executable, "-c", _HASH_SNIPPET], capture_output=True, text=True, check=True
    ).stdout.strip()
    h = hashlib.sha256()
    for name in SYNTHETIC_CLASSES:
        m = make_synthetic_shape(name, seed=3)
        h.update(m.vertices.tobytes())
        h.update(m.faces.tobytes())
    assert here == h.hexdigest()


def test_meshes_are_watertight_connected_and_small(synth_root):
    by_class: dict[str, list[trimesh.Trimesh]] = {}
    for r in index_shrec(synth_root):
        m = trimesh.load(r.path, process=False)
        by_class.setdefault(r.class_name, []).append(m)
        assert 300 <= len(m.vertices) <= 800, (r.path, len(m.vertices))
        assert m.is_watertight and m.is_winding_consistent, r.path
        assert m.volume > 0, r.path  # faces oriented outward
        assert len(m.split(only_watertight=False)) == 1, r.path
    for ms in by_class.values():  # one template per class: shared connectivity
        assert all(np.array_equal(m.faces, ms[0].faces) for m in ms)


@pytest.mark.parametrize("name", list(SYNTHETIC_CLASSES))
def test_poses_are_near_isometric_not_rigid(name):
    meshes = [make_synthetic_shape(name, seed=s) for s in range(4)]
    idx = np.random.default_rng(0).choice(len(meshes[0].vertices), 120, replace=False)
    G = [_graph_geodesics(m.vertices, m.faces, idx) for m in meshes]
    E = [_euclidean(m.vertices, idx) for m in meshes]
    geo = np.mean([np.abs(g - G[0]).mean() / G[0].mean() for g in G[1:]])
    euc = np.mean([np.abs(e - E[0]).mean() / E[0].mean() for e in E[1:]])
    rest = make_synthetic_shape(name, rest=True)
    digest = hashlib.sha256(rest.vertices.tobytes()).hexdigest()[:8]
    info = f"template V={len(rest.vertices)} sha256={digest}"  # to tell a changed template
    assert geo < GEO_CHANGE_MAX, info
    assert euc > EUC_OVER_GEO_MIN * geo, info


def _separation(D_list: list[np.ndarray], labels: np.ndarray) -> tuple[float, float]:
    """(within/between mean distance ratio, leave-one-out 1-NN accuracy) of D-histograms.

    The signature of a shape is the histogram of its max-normalised distance entries: it needs
    no correspondence and is invariant to isometries of the distance used.
    """
    sig = np.array([
        np.histogram(D[np.triu_indices(len(D), 1)] / D.max(), 32, (0, 1), density=True)[0]
        for D in D_list
    ])
    d = np.abs(sig[:, None] - sig[None]).sum(-1)
    same = labels[:, None] == labels[None]
    off = ~np.eye(len(labels), dtype=bool)
    ratio = d[same & off].mean() / d[~same].mean()
    np.fill_diagonal(d, np.inf)
    return float(ratio), float((labels[d.argmin(1)] == labels).mean())


def test_geodesics_separate_classes_better_than_euclidean(synth_root):
    """Self-contained check of the generator: all-vertex mesh-graph geodesics vs straight lines.

    Measured at seed 0: within/between ratio 0.13 vs 0.41, 1-NN accuracy 1.0 vs 0.85.
    """
    recs = index_shrec(synth_root)
    geo, euc = [], []
    for r in recs:
        m = trimesh.load(r.path, process=False)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        idx = np.arange(len(v))
        geo.append(_graph_geodesics(v, f, idx))
        euc.append(_euclidean(v, idx))
    labels = np.array([r.label for r in recs])
    (ratio_g, acc_g), (ratio_e, acc_e) = _separation(geo, labels), _separation(euc, labels)
    assert ratio_g < SEPARATION_GAIN * ratio_e
    assert acc_g >= acc_e


def test_prepared_geodesics_separate_classes_better_than_euclidean(synth_root, tmp_path):
    """Through the real pipeline (loader -> preprocess -> geometry, 200 k-means samples, 5-NN
    graph geodesics), as the paper's Table 3 expects: geodesic D is the pose-invariant one.

    Measured at seed 0: within/between ratio 0.29 vs 0.43, 1-NN accuracy 0.95 vs 0.85.
    """
    recs = index_shrec(synth_root)
    kw = {"n_points": 200, "features": ("gc",), "n_jobs": 2, "progress": False,
          "cache_dir": str(tmp_path)}
    geo = preprocess_dataset(recs, distance="geodesic", **kw)
    euc = preprocess_dataset(recs, distance="euclidean", **kw)
    assert len(geo) == len(euc) == len(recs) and not geo.skipped and not euc.skipped
    (ratio_g, acc_g) = _separation([s.D for s in geo.shapes], geo.labels)
    (ratio_e, acc_e) = _separation([s.D for s in euc.shapes], euc.labels)
    assert ratio_g < PREPARED_SEPARATION_GAIN * ratio_e
    assert acc_g >= acc_e


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match="n_classes must be in"):
        make_synthetic_dataset(tmp_path / "x", n_classes=9)
    with pytest.raises(DatasetError, match="n_train < n_per_class"):
        make_synthetic_dataset(tmp_path / "x", n_per_class=3, n_train=3)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty and not a synthetic dataset"):
        make_synthetic_dataset(tmp_path / "busy", n_classes=1, n_per_class=2, n_train=1)
    with pytest.raises(DatasetError, match="unknown synthetic class"):
        make_synthetic_shape("dragon")
    with pytest.raises(SettingError, match="layout must be one of"):
        make_synthetic_dataset(tmp_path / "y", layout="psb")


def test_a_template_in_any_order_becomes_one_mesh():
    """Two installs of one pymeshlab return a remeshed template's faces in different orders (and
    the surface sampler draws by face): canonical_mesh maps every vertex order, face order and
    face rotation of one mesh to the same arrays, keeping each face's orientation."""
    from gwcnn_repro.data.synthetic import canonical_mesh

    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    ref_v, ref_f = canonical_mesh(v, f)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(v))  # new index of each old vertex
    v2 = np.empty_like(v)
    v2[perm] = v
    f2 = perm[f][rng.permutation(len(f))]
    f2 = np.stack([np.roll(row, k) for row, k in zip(f2, rng.integers(0, 3, len(f2)), strict=True)])
    got_v, got_f = canonical_mesh(v2, f2)
    assert np.array_equal(got_v, ref_v) and np.array_equal(got_f, ref_f)
    assert not np.array_equal(f2, got_f)  # the shuffle did change the input
    assert trimesh.Trimesh(got_v, got_f, process=False).volume == pytest.approx(m.volume)
    assert (got_f[:, 0] < got_f[:, 1:].min(1)).all()  # each face starts at its smallest index
