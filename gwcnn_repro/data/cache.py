"""Content-addressed on-disk cache of ``PreparedShape``s.

Key: sha256 over (the mesh file's bytes, every preprocessing setting, the code version, the cache
format). Moving or touching a file keeps its key; changing a byte or a setting changes it. The code
version (``code_version``) hashes the source of every ``gwcnn_repro/geometry/*.py`` file, so editing
the geometry code invalidates the cache without anyone having to remember a version bump.

Entry: ``<root>/<key[:2]>/<key>.npz``, an uncompressed npz (no pickle) holding the arrays, the
feature names, the json meta, the key and a ``manifest``: each member's dtype, shape and a 64-bit
checksum of its bytes (``_fast_checksum``). The reader checks the manifest's zip CRC-32, then every
member against it; an entry that fails (truncated, flipped bits, wrong key) is logged, deleted and
treated as a miss. Why not the zip CRC-32 of every member: at 2 GB/s on this machine it doubled
the load time of a 1000 x 1000 D (8 ms vs 4 ms); the word sums run at 13 GB/s.

Writes go to a temporary file in the entry's folder, are fsynced, then ``os.replace``d into place,
so readers never see a partial entry and concurrent writers of one key all succeed (the last
replace wins; every candidate is a complete, equivalent entry).

Factored D (issue 16): every entry also holds ``eig_U`` (N,R) float32, the eigenvectors of D's
R = min(``EIG_MAX_RANK``, N) largest-|λ| eigenvalues, and ``eig_s`` (N,) float64, the whole
spectrum by decreasing |λ| (``gw.lowrank.eigen_factors``), so a dataset can serve D ≈ U·diag(s)·Uᵀ
at any rank <= R and pick a rank from a tolerance without reading D. ``put`` computes them when
the shape comes without them.

Filling once across processes (issue 16): beside an entry, ``<key>.lock`` is the file a job
``flock``s while it prepares that shape (:meth:`ShapeCache.lock`; the OS drops the lock of a
crashed holder, so a stale lock file is harmless and is never deleted: deleting it would let two
jobs lock two different files), and ``<key>.failed.json`` records a shape that failed (its
reason), so that other jobs skip it instead of preparing it again (:meth:`ShapeCache.get_failure`).

Shape legend: N points, K descriptor channels, R stored eigenpairs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
import socket
import struct
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from gwcnn_repro.atomic import EntryLock, atomic_write, entry_lock, fsync_dir
from gwcnn_repro.geometry.types import PreparedShape
from gwcnn_repro.settings import cache_root

log = logging.getLogger(__name__)

#: Bump when the entry layout changes; it is part of every key (3: eig_U and eig_s added).
CACHE_FORMAT = 3
#: R, the most eigenvectors an entry stores (capped at N). Issue 16 measured, at N = 1000, a
#: relative D error of 3.5e-3 to 4.1e-3 at rank 128 and then a Γ relative error of ~1e-4, below
#: what the maps need, so ranks above 128 buy nothing; and U costs N·R·4 bytes (0.5 MB at
#: N = 1000, 6 % of the float64 D). Part of every key, so changing it gives new entries.
EIG_MAX_RANK = 128
_ARRAYS = ("points", "mu", "D", "features", "eig_U", "eig_s")
_MEMBERS = (*_ARRAYS, "feature_names", "meta", "key", "manifest")
_LOCAL_HEADER = b"PK\x03\x04"


class CorruptEntryError(Exception):
    """A cache entry that cannot be trusted (internal: turned into a miss by ``ShapeCache.get``)."""


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def code_version(geometry_dir: str | Path | None = None) -> str:
    """The code version that every key covers: a hash of the geometry sources, and the versions.

    sha256 over the name and bytes of every ``*.py`` file of ``gwcnn_repro/geometry``, sorted by
    name, so that any change to the geometry code gives new keys, even one that forgets to bump
    ``GEOMETRY_VERSION``. ``GEOMETRY_VERSION`` and the package version stay in the string (and the
    package version is hashed with it), so a key also changes when either is bumped.

    Args:
        geometry_dir: folder whose ``*.py`` files are hashed; default the imported
            ``gwcnn_repro.geometry`` package's folder (tests pass a copy).

    Returns:
        e.g. ``"geometry=2;sources=<16 hex digits>;gwcnn_repro=0.1.0"``.
    """
    from gwcnn_repro import __version__, geometry
    from gwcnn_repro.geometry import GEOMETRY_VERSION

    root = Path(geometry_dir) if geometry_dir is not None else Path(geometry.__file__).parent
    files = sorted(root.glob("*.py"), key=lambda p: p.name)
    if not files:
        raise FileNotFoundError(f"no geometry sources (*.py) in {root}")
    h = hashlib.sha256(f"gwcnn_repro={__version__}\n".encode())
    for p in files:
        data = p.read_bytes()
        h.update(f"{p.name}\0{len(data)}\0".encode())  # name and length: no two file sets collide
        h.update(data)
    return f"geometry={GEOMETRY_VERSION};sources={h.hexdigest()[:16]};gwcnn_repro={__version__}"


def cache_key(content_sha256: str, settings: Mapping[str, object], code: str) -> str:
    """Hex sha256 of the canonical json of (content hash, settings, code version, format)."""
    payload = {
        "format": CACHE_FORMAT,
        "eig_max_rank": EIG_MAX_RANK,
        "content_sha256": content_sha256,
        "settings": _canonical(dict(settings)),
        "code": code,
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _canonical(x: object) -> object:
    """Settings as plain json types (tuples become lists); anything else is refused."""
    if isinstance(x, np.generic):
        x = x.item()
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, (list, tuple)):
        return [_canonical(v) for v in x]
    if isinstance(x, Mapping):
        if not all(isinstance(k, str) for k in x):
            raise TypeError(f"setting keys must be str, got {list(x)}")
        return {k: _canonical(v) for k, v in x.items()}
    raise TypeError(f"setting value {x!r} ({type(x).__name__}) is not a plain json value")


def _json_default(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)  # paths and other odd meta values are kept as their text


def _meta_roundtrip(meta: Mapping) -> dict:
    return json.loads(json.dumps(meta, default=_json_default, sort_keys=True))


class ShapeCache:
    """Content-addressed store of prepared shapes.

    Args:
        root: cache folder (created on first write); default ``settings.cache_root()/"shapes"``.
        code: code version covered by the keys; default ``code_version()``. Tests pass their own.
    """

    def __init__(self, root: str | Path | None = None, code: str | None = None):
        self.root = Path(root) if root is not None else cache_root() / "shapes"
        self._code = code

    @property
    def code(self) -> str:
        if self._code is None:
            self._code = code_version()
        return self._code

    def key(self, path: str | Path, settings: Mapping[str, object]) -> str:
        """Key of the mesh file at ``path`` prepared with ``settings``."""
        return cache_key(file_sha256(path), settings, self.code)

    def entry_path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npz"

    def get(self, key: str, dense_d: bool = True) -> PreparedShape | None:
        """The cached shape, or ``None`` on a miss or a corrupt entry (which is deleted).

        ``dense_d`` False: the shape's D is :func:`factored_D` of the stored eigenpairs, whether
        or not the entry stores D (``data.dense_d``). True: a lean entry (no D) is a miss, kept
        on disk for the caller to replace by a full one."""
        return self._read(key, dense_d, build=True)

    def valid(self, key: str, dense_d: bool = True) -> bool:
        """Whether :meth:`get` would return a shape: the entry read and checked in full (a
        corrupt one is deleted), without building the shape (nor a lean entry's D)."""
        return self._read(key, dense_d, build=False) is not None

    def read_meta(self, key: str) -> dict | None:
        """The entry's json meta alone (its zip member checked by CRC-32), or None when the
        entry is missing or unreadable (left for :meth:`get` to judge and replace)."""
        p = self.entry_path(key)
        try:
            with open(p, "rb") as f:
                infos = {i.filename.removesuffix(".npy"): i
                         for i in zipfile.ZipFile(f).infolist()}
                return json.loads(str(_read_member(f, infos["meta"], None)))
        except (FileNotFoundError, CorruptEntryError, OSError, KeyError, ValueError,
                zipfile.BadZipFile):
            return None

    def _read(self, key: str, dense_d: bool, build: bool) -> PreparedShape | bool | None:
        p = self.entry_path(key)
        try:
            z = _read_npz(p)
        except FileNotFoundError:
            return None
        except (CorruptEntryError, OSError, ValueError, zipfile.BadZipFile) as e:
            log.warning("cache entry %s is corrupt (%s); deleting it and recomputing", p, e)
            try:
                p.unlink()
            except FileNotFoundError:
                pass  # another worker deleted or replaced it first
            return None
        if dense_d and "D" not in z and str(z["key"]) == key:
            return None  # lean: a miss for a reader of the stored D (not corrupt)
        try:
            if str(z["key"]) != key:
                raise CorruptEntryError(f"entry holds key {str(z['key'])[:12]}...")
            if not build:
                json.loads(str(z["meta"]))
                return True
            return PreparedShape(
                points=z["points"],
                mu=z["mu"],
                D=z["D"] if dense_d else factored_D(z["eig_U"], z["eig_s"]),
                features=z["features"],
                feature_names=tuple(str(s) for s in z["feature_names"]),
                meta=json.loads(str(z["meta"])),
                eig_U=z["eig_U"],
                eig_s=z["eig_s"],
            )
        except (CorruptEntryError, KeyError, ValueError) as e:
            log.warning("cache entry %s is invalid (%s); deleting it and recomputing", p, e)
            p.unlink(missing_ok=True)
            return None

    def put(self, key: str, shape: PreparedShape, dense_d: bool = True) -> Path:
        """Store ``shape`` under ``key`` atomically; returns the entry's path.

        Computes D's eigenpairs first when ``shape`` has none (:func:`with_eigen_factors`), and
        removes a failure record of ``key`` (a retry that succeeded). ``dense_d`` False: a lean
        entry, without the dense D (0.58 MB instead of 8.6 MB at n = 1000).
        """
        shape = with_eigen_factors(shape)
        p = self.entry_path(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: np.ascontiguousarray(getattr(shape, name)) for name in _ARRAYS
                  if dense_d or name != "D"}
        for name, a in arrays.items():
            if a.dtype.hasobject:
                raise TypeError(f"PreparedShape.{name} has object dtype; cannot cache it")
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:12]}.", suffix=".tmp", dir=p.parent)
        try:
            members = {
                **arrays,
                "feature_names": np.array(list(shape.feature_names), dtype=np.str_),
                "meta": np.array(json.dumps(shape.meta, default=_json_default, sort_keys=True)),
                "key": np.array(key),
            }
            manifest = {
                name: {"dtype": a.dtype.str, "shape": list(a.shape), "sum": _fast_checksum(a)}
                for name, a in members.items()
            }
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **members, manifest=np.array(json.dumps(manifest, sort_keys=True)))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        fsync_dir(p.parent)
        self.failure_path(key).unlink(missing_ok=True)
        return p

    def get_or_compute(
        self,
        path: str | Path,
        settings: Mapping[str, object],
        compute: Callable[[], PreparedShape],
        key: str | None = None,
    ) -> tuple[PreparedShape, bool]:
        """The cached shape of ``path`` under ``settings``, computing and storing it on a miss.

        Returns:
            ``(shape, hit)``. A miss returns the computed shape with its meta passed through
            json, exactly as a later hit will return it.
        """
        key = key or self.key(path, settings)
        shape = self.get(key)
        if shape is not None:
            return shape, True
        shape = with_eigen_factors(compute())
        self.put(key, shape)
        return _with_meta(shape, _meta_roundtrip(shape.meta)), False

    # --- filling once across processes (see the module doc) ------------------------------------

    def lock_path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.lock"

    def failure_path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.failed.json"

    def lock(self, key: str, wait: bool = False) -> EntryLock | None:
        """Take the exclusive lock of ``key``'s entry, for the time it is being prepared.

        Args:
            key: the entry's key.
            wait: block until the lock is free; False: return None at once if another holder
                (process, or open file in this process) has it.

        Returns:
            The held :class:`EntryLock` (release it, or use it as a context manager), or None
            when ``wait`` is False and the entry is locked. Where ``flock`` is unavailable (not
            POSIX, or a file system that refuses it) the lock is a no-op that always succeeds:
            parallel jobs then may prepare a shape twice, as before locking existed.
        """
        return entry_lock(self.lock_path(key), wait)

    def get_failure(self, key: str) -> dict | None:
        """The failure recorded for ``key`` (``reason``, ``time``, ``host``, ``pid``), or None.

        An unreadable record (torn by a crash, or not ours) counts as none: the shape is retried.
        """
        try:
            rec = json.loads(self.failure_path(key).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != key or "reason" not in rec:
            return None
        return rec

    def put_failure(self, key: str, reason: str) -> Path:
        """Record that preparing ``key`` failed with ``reason`` (atomically, like ``put``)."""
        rec = {"key": key, "reason": str(reason), "time": time.time(),
               "host": socket.gethostname(), "pid": os.getpid()}
        return atomic_write(self.failure_path(key), lambda f: json.dump(rec, f, sort_keys=True),
                            text=True, prefix=f".{key[:12]}.")


def factored_D(eig_U: np.ndarray, eig_s: np.ndarray) -> np.ndarray:
    """(N,N) float64 U·diag(s)·Uᵀ from every stored eigenpair (rank R = U's columns): the D of
    a lean entry (``data.dense_d`` false), symmetric, its diagonal set to 0 as D's is."""
    U = eig_U.astype(np.float64)
    D = (U * eig_s[: U.shape[1]]) @ U.T
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    return D


def with_eigen_factors(shape: PreparedShape, max_rank: int = EIG_MAX_RANK) -> PreparedShape:
    """``shape`` with ``eig_U`` (N,R) float32 and ``eig_s`` (N,) float64 of its D.

    R = min(``max_rank``, N); the eigenpairs come from ``gw.lowrank.eigen_factors`` (by
    decreasing |λ|). Cost, measured for issue 16 on SHREC'11 geodesic D at N = 1000, one BLAS
    thread, on the 2-core dev machine while it ran at load 4-5: the full ``eigh`` takes
    0.55-0.7 s per shape, against 0.7-0.9 s for ``prepare_shape`` itself (0.25-0.4 s on a less
    loaded machine); at N = 500 about 0.08 s. It needs every eigenvalue (for the truncation
    errors), so a partial solver would not save the O(N³) reduction. ``gw.lowrank`` imports
    torch (~5 s and +170 MB per process, once per preprocessing worker), so it is imported here,
    where factors are computed, not at module import.

    Raises:
        ValueError: the shape carries factors of the wrong shape.
    """
    n = shape.D.shape[0]
    if shape.has_factors:
        U, s = shape.eig_U, shape.eig_s
        if U.ndim != 2 or U.shape[0] != n or not 1 <= U.shape[1] <= n or s.shape != (n,):
            raise ValueError(
                f"{shape.meta.get('source', '<shape>')}: eig_U {U.shape} / eig_s {s.shape} do not "
                f"fit D {shape.D.shape}; expected (N, R) with 1 <= R <= N and (N,)"
            )
        return shape
    from gwcnn_repro.gw.lowrank import eigen_factors

    U, s = eigen_factors(shape.D, max_rank=max_rank)
    return dataclasses.replace(shape, eig_U=U.astype(np.float32), eig_s=s.astype(np.float64))


def _with_meta(shape: PreparedShape, meta: dict) -> PreparedShape:
    return dataclasses.replace(shape, meta=meta)


def _fast_checksum(a: np.ndarray) -> str:
    """Length and two wrapping 64-bit sums of a C-contiguous array's bytes.

    ``s1`` sums the little-endian 64-bit words (any single flipped bit changes it); ``s2`` weights
    the sums of 4 KiB blocks by their position (moved or swapped blocks change it). Integer sums
    are exact, so the result does not depend on numpy's summation order.
    """
    raw = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
    n8 = raw.size - raw.size % 8
    w = raw[:n8].view("<u8")
    nb = w.size // 512
    blocks = w[: nb * 512].reshape(nb, 512).sum(1, dtype=np.uint64)  # (nb,) wrapping sums
    rest = int(w[nb * 512 :].sum(dtype=np.uint64))
    weighted = int((blocks * np.arange(1, nb + 1, dtype=np.uint64)).sum(dtype=np.uint64))
    mask = (1 << 64) - 1
    s1 = (int(blocks.sum(dtype=np.uint64)) + rest) & mask
    s2 = (weighted + rest * (nb + 1)) & mask
    tail = int(raw[n8:].sum(dtype=np.uint64))
    return f"{raw.size}:{s1:016x}:{s2:016x}:{tail:x}"


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Read a cache entry, checking each member against the manifest (see the module doc).

    Faster than ``np.load`` (one copy per array, straight into an aligned array) and stricter:
    a truncated file, a flipped bit or a missing member raises ``CorruptEntryError``.
    """
    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f:
        try:
            infos = {i.filename.removesuffix(".npy"): i for i in zipfile.ZipFile(f).infolist()}
        except zipfile.BadZipFile as e:
            raise CorruptEntryError(f"bad zip directory: {e}") from e
        lean = "D" not in infos  # a lean entry (data.dense_d false): no dense D
        members = [m for m in _MEMBERS if not (lean and m == "D")]
        missing = [m for m in members if m not in infos]
        if missing:
            raise CorruptEntryError(f"missing members {missing}")
        try:
            manifest = json.loads(str(_read_member(f, infos["manifest"], None)))
        except json.JSONDecodeError as e:
            raise CorruptEntryError(f"bad manifest: {e}") from e
        if lean and "D" in manifest:
            raise CorruptEntryError("member D is listed but missing")
        for name in members[:-1]:
            if name not in manifest:
                raise CorruptEntryError(f"manifest lacks {name}")
            out[name] = _read_member(f, infos[name], manifest[name])
    return out


def _read_member(
    f: io.BufferedReader, info: zipfile.ZipInfo, expect: dict | None
) -> np.ndarray:
    """One .npy member; checked by its zip CRC-32 if ``expect`` is None, else by the manifest."""
    name = info.filename
    if info.compress_type != zipfile.ZIP_STORED:
        raise CorruptEntryError(f"member {name} is compressed")
    f.seek(info.header_offset)
    local = f.read(30)
    if len(local) != 30 or local[:4] != _LOCAL_HEADER:
        raise CorruptEntryError(f"bad local header of {name}")
    n_name, n_extra = struct.unpack("<HH", local[26:30])
    f.seek(info.header_offset + 30 + n_name + n_extra)
    head = f.read(min(info.file_size, 1 << 16))
    bio = io.BytesIO(head)
    major, _ = np.lib.format.read_magic(bio)
    if major == 1:
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(bio)
    elif major == 2:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(bio)
    else:
        raise CorruptEntryError(f"{name}: unsupported npy version {major}")
    if dtype.hasobject:
        raise CorruptEntryError(f"{name}: object dtype (pickle) is not allowed")
    if expect is not None and (
        fortran or dtype.str != expect["dtype"] or list(shape) != expect["shape"]
    ):
        raise CorruptEntryError(f"{name}: header {dtype.str} {shape} disagrees with the manifest")
    n_head = bio.tell()
    flat = np.empty(int(np.prod(shape, dtype=np.int64)), dtype=dtype)
    raw = flat.view(np.uint8)
    if n_head + raw.size != info.file_size:
        raise CorruptEntryError(f"{name}: {info.file_size} bytes for shape {shape} of {dtype}")
    f.seek(info.header_offset + 30 + n_name + n_extra + n_head)
    if f.readinto(memoryview(raw)) != raw.size:
        raise CorruptEntryError(f"{name}: truncated")
    if expect is None:
        if zlib.crc32(raw, zlib.crc32(head[:n_head])) != info.CRC:
            raise CorruptEntryError(f"CRC-32 mismatch in {name}")
    elif _fast_checksum(raw) != expect["sum"]:
        raise CorruptEntryError(f"checksum mismatch in {name}")
    if fortran:
        return flat.reshape(shape[::-1]).T
    return flat.reshape(shape)
