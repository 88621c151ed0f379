"""Synthetic articulated shapes: a small, near-isometric stand-in for SHREC'11, built here.

Each class is a skeleton of capsule bones (biped, quadruped, tripod, snake, star). Its rest
surface is the zero level set of a smoothly blended union of the capsules, extracted by marching
tetrahedra and remeshed isotropically (pymeshlab, in a fresh subprocess: see ``_remesh_worker``),
so it is one watertight, connected surface. A pose bends
every joint by a random angle (forward kinematics) and moves the rest mesh by linear blend
skinning with smooth weights, so the poses of a class are near-isometric (geodesics change little,
straight-line distances a lot) and share vertex order.

``make_synthetic_dataset`` writes the poses in one of three layouts, read like the real data:

- ``"shrec"``: MeshCNN's SHREC'11 layout, ``<class>/{train,test}/T<id>.obj`` (``index_shrec``);
- ``"modelnet"``: ModelNet's, ``<class>/{train,test}/<class>_<NNNN>.off`` (``index_modelnet``),
  numbered from 0001 through train then test as in ModelNet. Every even-numbered file carries
  ModelNet's header quirk, the counts fused with the keyword (``OFF490 976 0``), so both header
  forms go through the OFF reader.
- ``"modelnet_points"``: the same names with ``.npy``, each a (P, 3) float16 point cloud of P
  area-uniform random points on the pose, centred on their mean and scaled into the unit sphere
  (largest norm 1), like ``$GWCNN_DATA/modelnet40_points``: the ModelNet40 code path on
  synthetic data.

All layouts hold the same poses (pose ``j`` of class ``c`` has the seed ``(seed, c, j)``).

Shape legend: J joints, B bones, V vertices, F faces, P points of a cloud.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gwcnn_repro.data.modelnet import index_modelnet
from gwcnn_repro.data.records import ShapeRecord
from gwcnn_repro.data.shrec import index_shrec
from gwcnn_repro.errors import DatasetError, SettingError
from gwcnn_repro.geometry.types import Mesh

#: Bump when the generated meshes change; it is written to the dataset manifest.
SYNTHETIC_VERSION = 1
#: The folder layouts ``make_synthetic_dataset`` writes.
LAYOUTS = ("shrec", "modelnet", "modelnet_points")
_MANIFEST = "SYNTHETIC.json"


@dataclass(frozen=True)
class Skeleton:
    """A tree of capsule bones in its rest pose.

    Attributes:
        joints: (J, 3) rest positions.
        bones: B tuples ``(start joint, end joint, radius, max bend in degrees)``. A bone hangs
            from the bone that ends at its start joint, or from the fixed body frame if none
            does; parents come before children.
    """

    joints: np.ndarray
    bones: tuple[tuple[int, int, float, float], ...]

    def parents(self) -> list[int]:
        """Parent bone of each bone (-1: the fixed body frame)."""
        end_of = {e: b for b, (_, e, _, _) in enumerate(self.bones)}
        out = [end_of.get(s, -1) for s, _, _, _ in self.bones]
        if any(p >= b for b, p in enumerate(out)):
            raise ValueError("bones must list parents before children")
        return out


class _Builder:
    def __init__(self) -> None:
        self.joints: list[np.ndarray] = []
        self.bones: list[tuple[int, int, float, float]] = []

    def joint(self, p) -> int:
        self.joints.append(np.asarray(p, dtype=np.float64))
        return len(self.joints) - 1

    def bone(self, start: int, end, radius: float, bend: float) -> int:
        """Bone from joint ``start`` to a new joint at ``end`` (absolute position)."""
        e = self.joint(end)
        self.bones.append((start, e, radius, bend))
        return e

    def limb(self, start: int, direction, lengths, radii, bends) -> int:
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        j = start
        for length, r, bend in zip(lengths, radii, bends, strict=True):
            j = self.bone(j, self.joints[j] + length * d, r, bend)
        return j

    def build(self) -> Skeleton:
        return Skeleton(np.array(self.joints), tuple(self.bones))


def _biped() -> Skeleton:
    s = _Builder()
    pelvis = s.joint([0, 0, 0])
    chest = s.bone(pelvis, [0, 0, 0.7], 0.17, 20)
    s.bone(chest, [0, 0, 1.05], 0.12, 30)  # head
    for side in (1, -1):
        shoulder = s.bone(chest, [0.27 * side, 0, 0.62], 0.09, 0)
        s.limb(shoulder, [0.5 * side, 0, -0.87], [0.33, 0.3], [0.07, 0.06], [100, 100])
        hip = s.bone(pelvis, [0.13 * side, 0, -0.06], 0.1, 0)
        s.limb(hip, [0.1 * side, 0, -1], [0.42, 0.42], [0.09, 0.08], [70, 90])
    return s.build()


def _quadruped() -> Skeleton:
    s = _Builder()
    # Long body, short legs and a long tail: unlike the biped in intrinsic terms, not only in
    # how it stands.
    back = s.joint([-0.7, 0, 0])
    front = s.bone(back, [0.7, 0, 0], 0.17, 10)
    s.limb(front, [0.6, 0, 0.8], [0.3, 0.22], [0.1, 0.09], [40, 45])  # neck, head
    s.limb(back, [-1, 0, 0.2], [0.3, 0.3, 0.3], [0.06, 0.055, 0.05], [60, 60, 60])  # tail
    for end in (front, back):
        for side in (1, -1):
            p = s.joints[end]
            hip = s.bone(end, [p[0], 0.15 * side, -0.07], 0.1, 0)
            s.limb(hip, [0, 0, -1], [0.25, 0.25], [0.08, 0.07], [60, 80])
    return s.build()


def _tripod() -> Skeleton:
    s = _Builder()
    base = s.joint([0, 0, 0])
    s.bone(base, [0, 0, 0.3], 0.2, 0)  # hub
    for k in range(3):
        a = 2 * np.pi * k / 3
        c, si = np.cos(a), np.sin(a)
        hip = s.bone(base, [0.16 * c, 0.16 * si, -0.05], 0.11, 0)
        knee = s.limb(hip, [c, si, -0.5], [0.45], [0.09], [70])
        s.limb(knee, [0.3 * c, 0.3 * si, -1], [0.45], [0.08], [80])
    return s.build()


def _snake() -> Skeleton:
    s = _Builder()
    j = s.joint([0, 0, 0])
    n = 8
    for k in range(n):
        r = 0.1 - 0.04 * k / (n - 1)
        j = s.bone(j, s.joints[j] + [0.3, 0, 0], r, 0 if k == 0 else 45)
    return s.build()


def _star() -> Skeleton:
    s = _Builder()
    bottom = s.joint([0, 0, -0.04])
    s.bone(bottom, [0, 0, 0.04], 0.22, 0)  # disc-like hub
    for k in range(5):
        a = 2 * np.pi * k / 5
        d = [np.cos(a), np.sin(a), 0]
        root = s.bone(bottom, 0.18 * np.array(d), 0.1, 0)
        s.limb(root, d, [0.35, 0.35], [0.08, 0.06], [65, 75])
    return s.build()


#: Class name -> skeleton builder, in the order ``n_classes`` takes them.
SYNTHETIC_CLASSES = {
    "biped": _biped,
    "quadruped": _quadruped,
    "tripod": _tripod,
    "snake": _snake,
    "star": _star,
}

# Surface construction constants (units: the biped's torso is 0.7 long).
_BLEND = 0.04  # smooth-union width: fillets the joints so the surface has no creases
_CELL = 0.04  # marching-tetrahedra cell: 1.25 cells across the thinnest radius (0.05) still
# resolves every bone, and the remeshing below sets the final resolution anyway
_SKIN_TAU = 0.05  # skinning softness: weights blend over about one bone radius around a joint
_CLEARANCE = 1.15  # rejected pose: two bones closer than 1.15 x (sum of radii) away from joints


def _capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    return _segment_distance(p, a, b) - r


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _skeleton_sdf(sk: Skeleton, p: np.ndarray) -> np.ndarray:
    """(M,) signed distance-like field of the blended capsule union (negative inside)."""
    d = None
    for s, e, r, _ in sk.bones:
        di = _capsule_sdf(p, sk.joints[s], sk.joints[e], r)
        if d is None:
            d = di
        else:  # polynomial smooth minimum (Quilez)
            h = np.clip(0.5 + 0.5 * (di - d) / _BLEND, 0.0, 1.0)
            d = di + (d - di) * h - _BLEND * h * (1.0 - h)
    return d


# Kuhn decomposition of a cube into 6 tetrahedra around its main diagonal (corner 0 to 6); all
# cubes share it, so neighbouring tetrahedra meet face to face and the surface is watertight.
_CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                  [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
_TETS = np.array([[0, 5, 1, 6], [0, 1, 2, 6], [0, 2, 3, 6],
                  [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6]])


def marching_tetrahedra(values: np.ndarray, origin: np.ndarray, cell: float):
    """Zero level set of a grid function as a closed triangle mesh, faces oriented outward.

    Args:
        values: (nx, ny, nz) field, negative inside; must be positive on the grid's border.
        origin: (3,) position of ``values[0, 0, 0]``.
        cell: grid spacing.

    Returns:
        ``(vertices (V, 3), faces (F, 3))``.
    """
    shape = values.shape
    f = np.where(values == 0.0, 1e-12, values).ravel()  # no vertex exactly on the surface
    inside = f < 0
    ijk = np.stack(np.meshgrid(*[np.arange(n - 1) for n in shape], indexing="ij"), -1)
    ijk = ijk.reshape(-1, 3)
    corner = np.ravel_multi_index(
        tuple((ijk[:, None, :] + _CUBE[None]).transpose(2, 0, 1)), shape
    )  # (C, 8)
    n_in = inside[corner].sum(1)
    corner = corner[(n_in > 0) & (n_in < 8)]
    tv = corner[:, _TETS].reshape(-1, 4)  # (T, 4) grid ids
    tin = inside[tv]
    k = tin.sum(1)
    tv, tin, k = tv[(k > 0) & (k < 4)], tin[(k > 0) & (k < 4)], k[(k > 0) & (k < 4)]
    # Order each tet's corners: inside first (cases 1 and 2), or the lone outside one first (3).
    order = np.argsort(np.where(k[:, None] == 3, tin, ~tin), axis=1, kind="stable")
    tv = np.take_along_axis(tv, order, 1)
    edges, out_dir_src = [], []
    one = k != 2  # one triangle: lone corner 0 against corners 1, 2, 3
    e1 = np.stack([tv[one][:, [0, 0, 0]], tv[one][:, [1, 2, 3]]], -1)  # (T1, 3, 2)
    two = k == 2  # a quad: corners 0, 1 inside; 2, 3 outside
    q = tv[two]
    quad = np.stack([q[:, [0, 0, 1, 1]], q[:, [2, 3, 3, 2]]], -1)  # (T2, 4, 2) cyclic
    e2 = np.concatenate([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]])
    edges = np.concatenate([e1, e2])  # (Tri, 3, 2) grid-id pairs
    sign_in = np.concatenate([np.where(k[one] == 1, 1.0, -1.0), np.ones(2 * len(q))])
    out_dir_src = np.concatenate([tv[one], q, q])

    lo, hi = np.minimum(edges[..., 0], edges[..., 1]), np.maximum(edges[..., 0], edges[..., 1])
    ekey = lo.astype(np.int64) * f.size + hi
    uniq, inv = np.unique(ekey.ravel(), return_inverse=True)
    a, b = uniq // f.size, uniq % f.size
    pa = origin + cell * np.stack(np.unravel_index(a, shape), 1)
    pb = origin + cell * np.stack(np.unravel_index(b, shape), 1)
    t = (f[a] / (f[a] - f[b]))[:, None]
    verts = pa + t * (pb - pa)
    faces = inv.reshape(-1, 3)

    # Orient outward: the normal must point from the tet's inside corners to its outside ones.
    grid = origin + cell * np.stack(np.unravel_index(out_dir_src, shape), -1)  # (Tri, 4, 3)
    centre = grid.mean(1)
    lone = grid[:, 0]
    n_tri = len(e1)
    outward = np.empty_like(centre)
    outward[:n_tri] = (centre[:n_tri] - lone[:n_tri]) * sign_in[:n_tri, None]
    outward[n_tri:] = grid[n_tri:, 2:].mean(1) - grid[n_tri:, :2].mean(1)
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(v1 - v0, v2 - v0), outward) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces


def _remesh_all(meshes: list[tuple[np.ndarray, np.ndarray]], n_vertices: int):
    """Isotropic remeshing of several meshes in one fresh, single-threaded interpreter.

    See ``_remesh_worker``: pymeshlab is not reliably deterministic inside a busy process.
    """
    with tempfile.TemporaryDirectory(prefix="gwcnn-remesh-") as d:
        src, dst = Path(d) / "in.npz", Path(d) / "out.npz"
        arrays = {"n_vertices": np.array(n_vertices)}
        for k, (v, f) in enumerate(meshes):
            arrays[f"v{k}"], arrays[f"f{k}"] = v, f
        np.savez(src, **arrays)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        worker = Path(__file__).with_name("_remesh_worker.py")
        res = subprocess.run(
            [sys.executable, str(worker), str(src), str(dst)],
            env=env, capture_output=True, text=True,
        )
        if res.returncode != 0:
            raise RuntimeError(f"template remeshing failed:\n{res.stderr[-2000:]}")
        with np.load(dst, allow_pickle=False) as z:
            return [canonical_mesh(z[f"v{k}"], z[f"f{k}"]) for k in range(len(meshes))]


#: Decimals the remeshed templates are rounded to. Two installs of the same pymeshlab (one
#: version, two venvs) return a template's vertices within ~1e-12 of each other; 1e-9 (0.1 % of
#: the edge length at 500 vertices is ~1e-4) makes them equal bar a coordinate that straddles a
#: rounding boundary, and is far below any geometric scale of the shapes.
TEMPLATE_DECIMALS = 9


def canonical_mesh(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh in one order whatever order pymeshlab returned it in: vertices rounded to
    ``TEMPLATE_DECIMALS`` and sorted by (x, y, z), each face rotated to start at its smallest
    index (orientation kept), faces sorted.

    Two installs of the same pymeshlab return a remeshed template with its faces in different
    orders (measured: 313 of 928 face rows moved for the biped); the surface sampler draws its
    pool by face, so the order changed the sampled points and every smoke result downstream."""
    v = np.round(np.asarray(verts, dtype=np.float64), TEMPLATE_DECIMALS) + 0.0  # no -0.0
    f = np.asarray(faces, dtype=np.int64)
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    v, f = v[order], rank[f]
    shift = np.argmin(f, axis=1)[:, None]  # each row rolled left by it: a cyclic shift
    f = np.take_along_axis(f, (np.arange(3) + shift) % 3, axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return np.ascontiguousarray(v), np.ascontiguousarray(f)


# (class name, n_vertices) -> (skeleton, rest vertices, faces, skinning weights). A process-wide
# memo: building a template costs about a second, every pose of the class reuses it.
_TEMPLATES: dict[tuple[str, int], tuple] = {}


def _templates(names: list[str], n_vertices: int) -> list[tuple]:
    """Rest mesh and skinning weights of each class, building the missing ones in one batch."""
    missing = [c for c in dict.fromkeys(names) if (c, n_vertices) not in _TEMPLATES]
    if missing:
        skeletons = [SYNTHETIC_CLASSES[c]() for c in missing]
        remeshed = _remesh_all([_rest_surface(sk) for sk in skeletons], n_vertices)
        for c, sk, (verts, faces) in zip(missing, skeletons, remeshed, strict=True):
            d = np.stack(
                [_segment_distance(verts, sk.joints[s], sk.joints[e]) - r
                 for s, e, r, _ in sk.bones], 1,
            )  # (V, B) distance to each capsule
            w = np.exp(-(d - d.min(1, keepdims=True)) / _SKIN_TAU)
            w /= w.sum(1, keepdims=True)
            for a in (verts, faces, w):
                a.setflags(write=False)
            _TEMPLATES[c, n_vertices] = (sk, verts, faces, w)
    return [_TEMPLATES[c, n_vertices] for c in names]


def _rest_surface(sk: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Dense marching-tetrahedra surface of the blended capsules (before remeshing)."""
    pad = max(r for _, _, r, _ in sk.bones) + 3 * _CELL
    lo = sk.joints.min(0) - pad
    hi = sk.joints.max(0) + pad
    n = np.ceil((hi - lo) / _CELL).astype(int) + 1
    grid = lo + _CELL * np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1)
    values = _skeleton_sdf(sk, grid.reshape(-1, 3)).reshape(tuple(n))
    return marching_tetrahedra(values, lo, _CELL)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about a unit axis."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _pose(sk: Skeleton, rng: np.random.Generator):
    """Random joint bends; returns per-bone rotations (B,3,3), posed starts (B,3), posed joints."""
    parents = sk.parents()
    n_b = len(sk.bones)
    rot = np.empty((n_b, 3, 3))
    start = np.empty((n_b, 3))
    joints = sk.joints.copy()
    for b, (s, e, _, bend) in enumerate(sk.bones):
        d = sk.joints[e] - sk.joints[s]
        d /= np.linalg.norm(d)
        u = rng.normal(size=3)
        axis = u - (u @ d) * d
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(bend) * rng.uniform(-1.0, 1.0)
        r_par = np.eye(3) if parents[b] < 0 else rot[parents[b]]
        rot[b] = r_par @ _rotation(axis, angle)
        start[b] = joints[s]  # already posed: its parent came first
        joints[e] = start[b] + rot[b] @ (sk.joints[e] - sk.joints[s])
    return rot, start, joints


def _bone_gaps(sk: Skeleton, joints: np.ndarray) -> np.ndarray:
    """(B, B) clearance of each bone pair: closest approach / (sum of radii); inf on the diagonal.

    Bones that share a joint are compared on their halves away from it only.
    """
    t = np.linspace(0.0, 1.0, 9)
    n_b = len(sk.bones)
    gaps = np.full((n_b, n_b), np.inf)
    for i, (si, ei, ri, _) in enumerate(sk.bones):
        pi_all = joints[si] + t[:, None] * (joints[ei] - joints[si])
        for j in range(i + 1, n_b):
            sj, ej, rj, _ = sk.bones[j]
            pi = pi_all
            pj = joints[sj] + t[:, None] * (joints[ej] - joints[sj])
            for jt in {si, ei} & {sj, ej}:
                pi = pi[t >= 0.5] if jt == si else pi[t <= 0.5]
                pj = pj[t >= 0.5] if jt == sj else pj[t <= 0.5]
            gap = np.linalg.norm(pi[:, None] - pj[None], axis=-1).min()
            gaps[i, j] = gaps[j, i] = gap / (ri + rj)
    return gaps


def make_synthetic_shape(
    class_name: str, seed: int = 0, n_vertices: int = 500, rest: bool = False
) -> Mesh:
    """One posed shape of a synthetic class.

    Args:
        class_name: a key of ``SYNTHETIC_CLASSES``.
        seed: seed of the pose (same seed, same mesh).
        n_vertices: approximate vertex count of the class template.
        rest: return the unposed template instead.

    Returns:
        A watertight, connected ``Mesh``; all shapes of a class share vertex order and faces.
    """
    if class_name not in SYNTHETIC_CLASSES:
        raise DatasetError(
            f"unknown synthetic class {class_name!r}; have {list(SYNTHETIC_CLASSES)}"
        )
    ((sk, verts, faces, w),) = _templates([class_name], int(n_vertices))
    src = f"synthetic:{class_name}:{'rest' if rest else seed}"
    if rest:
        return Mesh(verts.copy(), faces.copy(), source=src)
    rng = np.random.default_rng(seed)
    # Bone pairs that touch at rest (a limb root inside the hub) are allowed to go on touching.
    checked = _bone_gaps(sk, sk.joints) >= _CLEARANCE
    for _ in range(200):
        rot, start, joints = _pose(sk, rng)
        if not (_bone_gaps(sk, joints)[checked] < _CLEARANCE).any():
            break
    else:
        raise RuntimeError(f"no collision-free pose of {class_name} in 200 draws")
    rest_start = sk.joints[[s for s, _, _, _ in sk.bones]]  # (B, 3)
    # Linear blend skinning: x' = sum_b w_b (R_b (x - s_b) + s'_b).
    moved = np.einsum("bij,vbj->vbi", rot, verts[:, None, :] - rest_start[None]) + start[None]
    posed = np.einsum("vb,vbi->vi", w, moved)
    return Mesh(posed, faces.copy(), source=src)


def make_synthetic_dataset(
    root: str | Path,
    n_classes: int = 5,
    n_per_class: int = 10,
    n_train: int = 6,
    seed: int = 0,
    n_vertices: int = 500,
    overwrite: bool = False,
    layout: str = "shrec",
    cloud_points: int = 1024,
) -> list[ShapeRecord]:
    """Write a synthetic dataset in the SHREC (MeshCNN) or a ModelNet layout and index it.

    Pose ``j`` of class ``c`` is shape ``T<c * n_per_class + j>`` (``"shrec"``) or
    ``<class>_<j + 1:04d>`` (``"modelnet"``, ``"modelnet_points"``); the first ``n_train`` poses
    of a class go to ``train/``, the rest to ``test/``. A ``SYNTHETIC.json`` manifest records the
    arguments: calling again with the same ones reuses the folder.

    Args:
        root: output folder (created; must be empty or hold a synthetic dataset).
        n_classes: how many of ``SYNTHETIC_CLASSES`` (in their order), 1 to 5.
        n_per_class: shapes per class.
        n_train: train shapes per class, 1 to ``n_per_class - 1``.
        seed: dataset seed; pose ``j`` of class ``c`` uses the seed ``(seed, c, j)``.
        n_vertices: approximate vertex count of each shape.
        overwrite: replace a folder that holds a different dataset.
        layout: ``"shrec"`` (OBJ files), ``"modelnet"`` (OFF files) or ``"modelnet_points"``
            (``.npy`` point clouds); see the module doc.
        cloud_points: P, points per cloud (``"modelnet_points"`` only; ModelNet40 has 1024).

    Returns:
        ``index_shrec(root, split="16")`` or ``index_modelnet(root)`` (the official split) of
        the written folder.
    """
    if layout not in LAYOUTS:
        raise SettingError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    points_layout = layout == "modelnet_points"
    if points_layout and (isinstance(cloud_points, bool) or not isinstance(cloud_points, int)
                          or cloud_points < 1):
        raise SettingError(f"cloud_points must be a positive integer, got {cloud_points!r}")
    if not 1 <= n_classes <= len(SYNTHETIC_CLASSES):
        raise DatasetError(f"n_classes must be in [1, {len(SYNTHETIC_CLASSES)}], got {n_classes}")
    if not 1 <= n_train < n_per_class:
        raise DatasetError(f"need 1 <= n_train < n_per_class, got {n_train}, {n_per_class}")
    root = Path(root)
    params = {
        "version": SYNTHETIC_VERSION, "n_classes": n_classes, "n_per_class": n_per_class,
        "n_train": n_train, "seed": seed, "n_vertices": n_vertices, "layout": layout,
    }
    if points_layout:  # only here, so the other layouts' manifests stay as they were
        params["cloud_points"] = cloud_points
    manifest = root / _MANIFEST
    if manifest.exists() and json.loads(manifest.read_text()) == params:
        return _index(root, layout)
    if root.exists() and any(root.iterdir()):
        if not (overwrite or manifest.exists()):
            raise DatasetError(f"{root}: not empty and not a synthetic dataset (use overwrite)")
        shutil.rmtree(root)
    names = list(SYNTHETIC_CLASSES)[:n_classes]
    _templates(names, int(n_vertices))  # one remeshing subprocess for all classes
    for c, name in enumerate(names):
        for j in range(n_per_class):
            pose_seed = np.random.SeedSequence([seed, c, j]).generate_state(1)[0]
            mesh = make_synthetic_shape(name, seed=int(pose_seed), n_vertices=n_vertices)
            split = "train" if j < n_train else "test"
            if layout == "shrec":
                write_obj(root / name / split / f"T{c * n_per_class + j}.obj", mesh)
            elif points_layout:
                cloud_rng = np.random.default_rng([seed, c, j])
                write_npy(root / name / split / f"{name}_{j + 1:04d}.npy",
                          sample_point_cloud(mesh, cloud_points, cloud_rng))
            else:
                number = j + 1
                write_off(root / name / split / f"{name}_{number:04d}.off", mesh,
                          fused_header=number % 2 == 0)
    _atomic_write_text(manifest, json.dumps(params, indent=1, sort_keys=True))
    return _index(root, layout)


def sample_point_cloud(mesh: Mesh, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """(P, 3) float16 area-uniform random surface points, in the unit sphere like ModelNet40's.

    Centred on their mean and divided by the largest norm (PointNet's normalisation), then
    rounded to float16 as in ``$GWCNN_DATA/modelnet40_points``.
    """
    v, f = mesh.vertices, mesh.faces
    tri = v[f]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(f), size=n_points, p=area / area.sum())
    uv = rng.random((n_points, 2))
    flip = uv.sum(axis=1) > 1.0  # reflect into the triangle: uniform on it
    uv[flip] = 1.0 - uv[flip]
    t = tri[face]  # (P, 3, 3)
    pts = t[:, 0] + uv[:, :1] * (t[:, 1] - t[:, 0]) + uv[:, 1:] * (t[:, 2] - t[:, 0])
    pts -= pts.mean(axis=0)
    pts /= np.linalg.norm(pts, axis=1).max()
    return pts.astype(np.float16)


def write_npy(path: str | Path, points: np.ndarray) -> None:
    """Write one array as ``.npy`` (no pickle), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "wb") as fh:
        np.save(fh, np.ascontiguousarray(points), allow_pickle=False)
    os.replace(tmp, path)


def _index(root: Path, layout: str) -> list[ShapeRecord]:
    return index_shrec(root, split="16") if layout == "shrec" else index_modelnet(root)


def write_obj(path: str | Path, mesh: Mesh) -> None:
    """Write a mesh as a plain OBJ (6 decimals, 1-based faces), atomically."""
    lines = [f"# {mesh.source}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    _atomic_write_text(Path(path), "\n".join(lines) + "\n")


def write_off(path: str | Path, mesh: Mesh, fused_header: bool = False) -> None:
    """Write a mesh as ASCII OFF (6 decimals, ``3 a b c`` faces), atomically.

    Args:
        fused_header: write ModelNet's quirky first line ``OFF<V> <F> 0`` instead of ``OFF``
            followed by a ``<V> <F> 0`` line.
    """
    counts = f"{len(mesh.vertices)} {len(mesh.faces)} 0"
    lines = [f"OFF{counts}"] if fused_header else ["OFF", counts]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    _atomic_write_text(Path(path), "\n".join(lines) + "\n")


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)
