"""Reading meshes from OBJ, OFF and PLY files, and point clouds from NumPy ``.npy`` files.

Shape legend: V vertices, F faces, P points of a point cloud.

OBJ and OFF use our own parsers: they are simple, and owning them gives exact error messages, the
ModelNet header quirk (``OFF8 6 0``: counts glued to the keyword) and speed on the 600 SHREC files.
PLY, with its binary variants, goes through trimesh (``process=False``) after our own header check.
No parser allocates from a header count before checking the file can hold that much data, so an
OFF claiming 10^12 vertices in 100 bytes fails at once.

``.npy`` files hold one (P, 3) array of point coordinates (ModelNet40's 1024-point clouds are
float16): :func:`load_point_cloud` reads them without pickle and returns a :class:`Mesh` with no
faces. :func:`load_shape` is the entry point of ``prepare_shape``: it picks the reader by extension.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry.types import Mesh
from gwcnn_repro.geometry.validate import clean_mesh, logger

SUPPORTED_EXTENSIONS = (".obj", ".off", ".ply")
#: Point-cloud files: a NumPy array of shape (P, 3).
POINT_CLOUD_EXTENSIONS = (".npy",)
#: Everything :func:`load_shape` reads.
SHAPE_EXTENSIONS = SUPPORTED_EXTENSIONS + POINT_CLOUD_EXTENSIONS
_NPY_MAGIC = b"\x93NUMPY"


def load_mesh(path: str | os.PathLike, *, allow_point_cloud: bool = False) -> Mesh:
    """Load and validate a triangle mesh; polygons are triangulated as fans.

    Args:
        path: an ``.obj``, ``.off`` or ``.ply`` file (extension is case-insensitive).
        allow_point_cloud: accept a file without faces and return a point cloud.

    Returns:
        A clean :class:`Mesh` (see :func:`gwcnn_repro.geometry.validate.clean_mesh` for the repairs,
        each logged as a warning) whose ``source`` is ``str(path)``.

    Raises:
        MeshError: unknown extension, unreadable, empty, malformed or invalid file. The message
            starts with the path.
    """
    p = Path(path)
    src = str(p)
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshError(
            src,
            f"unknown mesh extension {p.suffix!r} (expected one of "
            f"{', '.join(SUPPORTED_EXTENSIONS)})",
        )
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise MeshError(src, f"cannot read file ({exc.strerror or exc})") from None
    if not data.strip():
        raise MeshError(src, "empty file")
    if ext == ".ply":
        vertices, faces = _parse_ply(data, src)
    else:
        text = _decode_text(data, src)
        vertices, faces = _parse_off(text, src) if ext == ".off" else _parse_obj(text, src)
    return clean_mesh(vertices, faces, src, allow_point_cloud=allow_point_cloud)


def load_shape(path: str | os.PathLike, *, min_points: int = 1) -> Mesh:
    """Load a shape file: a triangle mesh (OBJ/OFF/PLY) or a point cloud (``.npy``).

    Mesh formats go through :func:`load_mesh` and must have faces (a PLY without faces is
    refused, as before); ``.npy`` files through :func:`load_point_cloud`.

    Args:
        path: the file; the extension (case-insensitive) picks the reader.
        min_points: point clouds only: fewer distinct points than this raise ``MeshError``
            (``prepare_shape`` passes its ``n_points``). Meshes are sampled on their surface and
            are not affected.

    Returns:
        A clean :class:`Mesh` (``is_point_cloud`` for ``.npy``) whose ``source`` is ``str(path)``.

    Raises:
        MeshError: unknown extension, or the reader's errors. The message starts with the path.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext in POINT_CLOUD_EXTENSIONS:
        return load_point_cloud(p, min_points=min_points)
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshError(
            str(p),
            f"unknown shape extension {p.suffix!r} (expected one of {', '.join(SHAPE_EXTENSIONS)})",
        )
    return load_mesh(p)


def load_point_cloud(path: str | os.PathLike, *, min_points: int = 1) -> Mesh:
    """Load a point cloud from a ``.npy`` file holding a (P, 3) array of coordinates.

    The array is read with ``allow_pickle=False`` (a file is data, never code), may be of any
    real integer or float dtype (ModelNet40's are float16) and is cast to float64. It then goes
    through :func:`clean_mesh` with no faces, like every point cloud (finite coordinates).
    Duplicate points are kept: each input point counts once in the measure mu (see
    ``sampling.sample_surface_points``).

    Args:
        path: an ``.npy`` file.
        min_points: fewer distinct points than this raise ``MeshError`` (at least 1).

    Returns:
        A :class:`Mesh` with (P, 3) float64 vertices and (0, 3) faces; ``source`` is ``str(path)``.

    Raises:
        MeshError: not an ``.npy`` file, unreadable, truncated, a pickled or object array, a
            non-numeric dtype, a shape other than (P, 3), non-finite values, or fewer than
            ``min_points`` distinct points. The message starts with the path.
    """
    p = Path(path)
    src = str(p)
    if p.suffix.lower() not in POINT_CLOUD_EXTENSIONS:
        raise MeshError(src, f"not an .npy point-cloud file (extension {p.suffix!r})")
    try:
        with open(p, "rb") as fh:
            magic = fh.read(len(_NPY_MAGIC))
    except OSError as exc:
        raise MeshError(src, f"cannot read file ({exc.strerror or exc})") from None
    # Without this check np.load would take any other file for a pickle and say so.
    if magic != _NPY_MAGIC:
        raise MeshError(src, f"not an .npy file ({_npy_impostor(magic)})")
    try:
        a = np.load(p, allow_pickle=False)
    except OSError as exc:
        raise MeshError(src, f"cannot read file ({exc.strerror or exc})") from None
    except (ValueError, EOFError) as exc:  # object arrays, truncated data, a bad header
        text = str(exc)
        pickled = "allow_pickle" in text or "pickled" in text
        problem = (
            "holds a pickled (object) array; refused (allow_pickle=False)"
            if pickled
            else f"malformed .npy data ({text})"
        )
        raise MeshError(src, problem) from None
    if a.dtype.names is not None or a.dtype.kind not in "iuf":
        raise MeshError(src, f"point coordinates must be real numbers, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise MeshError(src, f"expected a (P, 3) array of points, got shape {a.shape}")
    mesh = clean_mesh(
        a.astype(np.float64), np.zeros((0, 3), dtype=np.int64), src, allow_point_cloud=True
    )
    if min_points > 1:
        n_distinct = np.unique(mesh.vertices, axis=0).shape[0]
        if n_distinct < min_points:
            raise MeshError(
                src,
                f"only {n_distinct} distinct points (of {a.shape[0]}), fewer than the "
                f"{min_points} samples asked for",
            )
    return mesh


def _npy_impostor(magic: bytes) -> str:
    """What a file without the ``.npy`` magic looks like, for the error message."""
    if not magic:
        return "empty file"
    if magic.startswith(b"PK"):
        return "a zip archive, e.g. an .npz: save one array with np.save"
    if magic[:1] == b"\x80":
        return "a Python pickle"
    return f"no \\x93NUMPY magic; starts with {magic!r}"


def _decode_text(data: bytes, src: str) -> str:
    if b"\x00" in data:
        raise MeshError(src, "binary data in a text mesh format (garbage or binary file)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        # latin-1 decodes every byte; the format parser then rejects what is not a mesh.
        return data.decode("latin-1")


def _floats(tokens: list[str], src: str, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise MeshError(src, f"non-numeric value {bad!r} in {what}") from None


def _ints(tokens: list[str], src: str, what: str) -> np.ndarray:
    try:
        return np.array(tokens).astype(np.int64) if tokens else np.zeros(0, dtype=np.int64)
    except ValueError:
        bad = next(t for t in tokens if not re.fullmatch(r"[+-]?\d+", t.strip()))
        raise MeshError(src, f"non-integer value {bad!r} in {what}") from None


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _fan(polygon: np.ndarray) -> np.ndarray:
    """Triangulate a polygon (k,) as a fan around its first corner: (k - 2, 3)."""
    k = polygon.shape[0]
    return np.column_stack([np.full(k - 2, polygon[0]), polygon[1:-1], polygon[2:]])


def _polygons_to_triangles(polygons: list[np.ndarray]) -> np.ndarray:
    tris = [p.reshape(1, 3) if p.shape[0] == 3 else _fan(p) for p in polygons if p.shape[0] >= 3]
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(tris, axis=0)


# ----------------------------------------------------------------------------------------- OFF


def _parse_off(text: str, src: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse ASCII OFF (also COFF/NOFF/CNOFF, extra per-line values ignored)."""
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [t for t in lines if t]
    if not lines:
        raise MeshError(src, "empty file")
    head = lines[0]
    m = re.fullmatch(r"(ST)?(C)?(N)?(4)?(n)?OFF(.*)", head[0])
    if m is None:
        raise MeshError(src, f"not an OFF file (first token {head[0][:20]!r})")
    if m.group(4) or m.group(5):
        raise MeshError(src, "only 3-D OFF files are supported (got a 4OFF/nOFF header)")
    if len(head) > 1 and head[1].upper() == "BINARY":
        raise MeshError(src, "binary OFF is not supported")
    # ModelNet quirk: "OFF8 6 0" glues the vertex count to the keyword.
    counts = ([m.group(6)] if m.group(6) else []) + head[1:]
    body = lines[1:]
    while len(counts) < 2 and body:
        counts += body[0]
        body = body[1:]
    if len(counts) < 2:
        raise MeshError(src, "truncated header: vertex and face counts missing")
    n_v, n_f = (int(c) for c in _ints(counts[:2], src, "the header counts"))
    if n_v < 0 or n_f < 0:
        raise MeshError(src, f"negative counts in header ({n_v} vertices, {n_f} faces)")
    # Check what the header claims against what the file holds *before* allocating anything.
    if n_v + n_f > len(body):
        raise MeshError(
            src,
            f"truncated data: header claims {n_v} vertices and {n_f} faces but the file has only "
            f"{len(body)} data lines",
        )
    vlines = body[:n_v]
    if any(len(t) < 3 for t in vlines):
        i = next(i for i, t in enumerate(vlines) if len(t) < 3)
        raise MeshError(src, f"truncated vertex line {i} ({' '.join(vlines[i])!r})")
    vertices = _floats([x for t in vlines for x in t[:3]], src, "vertex coordinates").reshape(-1, 3)
    flines = body[n_v : n_v + n_f]
    if flines and all(len(t) == 4 and t[0] == "3" for t in flines):  # all triangles: fast path
        faces = _ints([x for t in flines for x in t[1:]], src, "face indices").reshape(-1, 3)
    else:
        polygons = []
        for i, t in enumerate(flines):
            k = int(_ints(t[:1], src, f"face {i}")[0])
            if k < 0 or len(t) < k + 1:
                raise MeshError(src, f"truncated face line {i} ({' '.join(t)!r})")
            polygons.append(_ints(t[1 : k + 1], src, f"face {i}"))
        short = sum(p.shape[0] < 3 for p in polygons)
        if short:
            logger.warning("%s: dropped %d faces with fewer than 3 corners", src, short)
        faces = _polygons_to_triangles(polygons)
    return vertices, faces


# ----------------------------------------------------------------------------------------- OBJ


def _parse_obj(text: str, src: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse the geometry of a Wavefront OBJ (``v`` and ``f`` records; others are ignored)."""
    vtok: list[str] = []
    ftok: list[list[str]] = []  # corner tokens of each face
    fbase: list[int] = []  # vertices defined before each face, for negative (relative) indices
    has_slash = "/" in text
    for lineno, line in enumerate(text.splitlines(), start=1):
        t = line.split()
        if not t or t[0][0] == "#":
            continue
        if t[0] == "v":
            if len(t) < 4 or t[3][0] == "#":
                raise MeshError(src, f"truncated vertex on line {lineno} ({line.strip()!r})")
            vtok += t[1:4]
        elif t[0] == "f":
            corners = line.split("#", 1)[0].split()[1:] if "#" in line else t[1:]
            if has_slash:  # "v/vt/vn" corners: keep the vertex index
                corners = [c.split("/", 1)[0] for c in corners]
            if len(corners) < 3:
                raise MeshError(src, f"face with fewer than 3 corners on line {lineno}")
            ftok.append(corners)
            fbase.append(len(vtok) // 3)
    vertices = _floats(vtok, src, "vertex coordinates").reshape(-1, 3)
    if all(len(c) == 3 for c in ftok):  # all triangles: one vectorised conversion
        idx = _ints([x for c in ftok for x in c], src, "face indices").reshape(-1, 3)
        base = np.asarray(fbase, dtype=np.int64)[:, None]
        return vertices, _obj_to_zero_based(idx, base, src)
    polygons = [
        _obj_to_zero_based(_ints(c, src, "face indices"), np.int64(b), src)
        for c, b in zip(ftok, fbase, strict=True)
    ]
    return vertices, _polygons_to_triangles(polygons)


def _obj_to_zero_based(idx: np.ndarray, base: np.ndarray, src: str) -> np.ndarray:
    if (idx == 0).any():
        raise MeshError(src, "face index 0 (OBJ indices start at 1)")
    # Negative OBJ indices count back from the latest vertex defined before the face.
    return np.where(idx > 0, idx - 1, base + idx)


# ----------------------------------------------------------------------------------------- PLY

_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip


def _check_ply_header(data: bytes, src: str) -> None:
    """Reject PLY headers whose element counts the file cannot hold (before trimesh allocates)."""
    if not data.startswith(b"ply"):
        raise MeshError(src, "not a PLY file (missing 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise MeshError(src, "truncated PLY header (no end_header)")
    body_start = data.find(b"\n", end)
    body = data[body_start + 1 :] if body_start >= 0 else b""
    fmt = None
    elements: list[list] = []  # [name, count, min_row_bytes]
    for raw in data[:end].decode("latin-1").splitlines()[1:]:
        t = raw.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format" and len(t) >= 2:
            fmt = t[1]
        elif t[0] == "element" and len(t) == 3:
            if not re.fullmatch(r"\d+", t[2]):
                raise MeshError(src, f"non-numeric element count {t[2]!r} in PLY header")
            elements.append([t[1], int(t[2]), 0])
        elif t[0] == "property" and elements and len(t) >= 3:
            # A list property costs at least its count field; a scalar its own size.
            size = _PLY_SIZES.get(t[2] if t[1] == "list" else t[1])
            if size is None:
                raise MeshError(src, f"unknown PLY property type in {raw.strip()!r}")
            elements[-1][2] += size
        else:
            raise MeshError(src, f"malformed PLY header line {raw.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(src, f"unknown PLY format {fmt!r}")
    if fmt == "ascii":
        available = len(body.split(b"\n"))
        needed = sum(count for _, count, _ in elements)  # at least one line per row
        unit = "lines"
    else:
        available = len(body)
        needed = sum(count * row for _, count, row in elements)
        unit = "bytes"
    if needed > available:
        claims = ", ".join(f"{count} {name}" for name, count, _ in elements)
        raise MeshError(
            src,
            f"truncated data: header claims {claims}, needing at least {needed} {unit}, "
            f"but the file holds {available}",
        )


def _parse_ply(data: bytes, src: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    _check_ply_header(data, src)
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception as exc:  # trimesh raises many types on malformed data
        raise MeshError(src, f"malformed PLY data ({type(exc).__name__}: {exc})") from None
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise MeshError(src, "PLY file holds no vertex geometry")
    faces = getattr(loaded, "faces", None)
    if faces is None:
        faces = np.zeros((0, 3), dtype=np.int64)
    return np.asarray(vertices), np.asarray(faces)
