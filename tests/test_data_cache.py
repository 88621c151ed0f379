"""The content-addressed shape cache: keys, hits, corruption recovery, concurrent writers."""

from __future__ import annotations

import multiprocessing as mp
import zipfile
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.data import ShapeCache, cache_key, file_sha256
from gwcnn_repro.data.cache import _fast_checksum, code_version, with_eigen_factors
from gwcnn_repro.geometry.types import PreparedShape

CODE = "test-code-v1"  # fixed code version: these tests do not depend on geometry's version
SETTINGS = {"n_points": 64, "distance": "geodesic", "features": ["gc", "cf"], "seed": 0}


def _shape(seed: int = 0, n: int = 64) -> PreparedShape:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    D = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return PreparedShape(
        points=x,
        mu=np.full(n, 1.0 / n),
        D=D / D.max(),
        features=rng.normal(size=(n, 5)),
        feature_names=("gc", "cf"),
        meta={"source": "T1.obj", "n_points": n, "sizes": (1, 4)},
    )


def _assert_same(a: PreparedShape, b: PreparedShape) -> None:
    for name in ("points", "mu", "D", "features"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name  # a cache round trip is bit-exact
    assert a.feature_names == b.feature_names


@pytest.fixture
def mesh_file(tmp_path: Path) -> Path:
    p = tmp_path / "T1.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return p


def test_key_covers_bytes_settings_and_code_not_path(tmp_path, mesh_file):
    cache = ShapeCache(tmp_path / "c", code=CODE)
    k = cache.key(mesh_file, SETTINGS)
    assert k == cache.key(mesh_file, dict(reversed(SETTINGS.items())))  # order-free
    assert k == cache.key(mesh_file, {**SETTINGS, "features": ("gc", "cf")})  # tuple == list
    for change in ({"n_points": 65}, {"distance": "euclidean"}, {"features": ["gc"]},
                   {"seed": 1}, {"extra": True}):
        assert cache.key(mesh_file, {**SETTINGS, **change}) != k, change
    assert ShapeCache(tmp_path / "c", code="other").key(mesh_file, SETTINGS) != k
    moved = tmp_path / "sub" / "renamed.obj"
    moved.parent.mkdir()
    moved.write_bytes(mesh_file.read_bytes())
    assert cache.key(moved, SETTINGS) == k  # same bytes elsewhere: same key
    moved.write_bytes(mesh_file.read_bytes() + b"\n")
    assert cache.key(moved, SETTINGS) != k  # one byte more: new key
    assert k == cache_key(file_sha256(mesh_file), SETTINGS, CODE)
    with pytest.raises(TypeError, match="not a plain json value"):
        cache.key(mesh_file, {"n_points": object()})


def test_code_version_hashes_the_geometry_sources(tmp_path):
    import shutil

    import gwcnn_repro.geometry as geometry
    from gwcnn_repro.geometry import GEOMETRY_VERSION

    src = Path(geometry.__file__).parent
    v = code_version()
    assert v == code_version() == code_version(src)  # stable across calls
    assert f"geometry={GEOMETRY_VERSION};" in v
    copy = tmp_path / "geometry"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert code_version(copy) == v  # names and bytes only, not the folder's path
    target = copy / "sampling.py"
    text = target.read_text()
    target.write_text(text.replace("MU_SAMPLES_PER_POINT = 100", "MU_SAMPLES_PER_POINT = 101"))
    assert target.read_text() != text
    changed = code_version(copy)
    assert changed != v  # a one-character edit, GEOMETRY_VERSION untouched: new keys
    target.write_text(text)
    assert code_version(copy) == v
    (copy / "new_module.py").write_text("X = 1\n")
    assert code_version(copy) not in (v, changed)
    with pytest.raises(FileNotFoundError, match="no geometry sources"):
        code_version(tmp_path / "empty")


def test_miss_then_hit(tmp_path, mesh_file):
    cache = ShapeCache(tmp_path / "c", code=CODE)
    calls = []

    def compute() -> PreparedShape:
        calls.append(1)
        return _shape()

    a, hit_a = cache.get_or_compute(mesh_file, SETTINGS, compute)
    b, hit_b = cache.get_or_compute(mesh_file, SETTINGS, compute)
    assert (hit_a, hit_b, len(calls)) == (False, True, 1)
    _assert_same(a, _shape())
    _assert_same(a, b)
    assert a.meta == b.meta == {"source": "T1.obj", "n_points": 64, "sizes": [1, 4]}
    _, hit_c = cache.get_or_compute(mesh_file, {**SETTINGS, "seed": 1}, compute)
    assert not hit_c and len(calls) == 2


def test_entry_is_a_plain_npz_without_pickle(tmp_path):
    cache = ShapeCache(tmp_path, code=CODE)
    path = cache.put("ab" * 32, _shape())
    assert path == tmp_path / "ab" / f"{'ab' * 32}.npz"
    with np.load(path, allow_pickle=False) as z:
        assert np.array_equal(z["D"], _shape().D)
        assert list(z["feature_names"]) == ["gc", "cf"]
    with zipfile.ZipFile(path) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    assert not list(tmp_path.rglob("*.tmp"))


def _corrupt_truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _corrupt_flip_in_D(p: Path) -> None:
    raw = bytearray(p.read_bytes())
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("D.npy")
    raw[info.header_offset + 200 + info.file_size // 2] ^= 0x01  # one bit inside D's data
    p.write_bytes(bytes(raw))


def _corrupt_fortran_flag(p: Path) -> None:
    """Same length, valid npy: only the manifest tells that D is now read transposed."""
    raw = p.read_bytes()
    i = raw.index(b"'fortran_order': False", raw.index(b"D.npy"))
    p.write_bytes(raw[:i] + b"'fortran_order': True " + raw[i + 22 :])


def _corrupt_garbage(p: Path) -> None:
    p.write_bytes(b"not a zip file at all")


def _corrupt_empty(p: Path) -> None:
    p.write_bytes(b"")


@pytest.mark.parametrize(
    "corrupt",
    [
        _corrupt_truncate, _corrupt_flip_in_D, _corrupt_fortran_flag, _corrupt_garbage,
        _corrupt_empty,
    ],
)
def test_corrupt_entry_is_deleted_and_recomputed(tmp_path, mesh_file, caplog, corrupt):
    cache = ShapeCache(tmp_path / "c", code=CODE)
    key = cache.key(mesh_file, SETTINGS)
    entry = cache.put(key, _shape())
    corrupt(entry)
    assert cache.get(key) is None
    assert "corrupt" in caplog.text
    assert not entry.exists()
    shape, hit = cache.get_or_compute(mesh_file, SETTINGS, _shape)
    assert not hit and entry.exists()
    _assert_same(cache.get(key), shape)


def test_fast_checksum_sees_flips_swaps_and_length():
    a = np.random.default_rng(0).normal(size=(300, 100))  # 240 kB: 58 blocks of 4 KiB + rest
    ref = _fast_checksum(a)
    assert _fast_checksum(a.copy()) == ref
    raw = a.reshape(-1).view(np.uint8)
    for pos in np.random.default_rng(1).choice(raw.size, 20, replace=False):
        for bit in (0, 7):
            b = raw.copy()
            b[pos] ^= 1 << bit
            assert _fast_checksum(b) != ref
    w = raw.copy().view("<u8")
    w[0:512], w[512:1024] = w[512:1024].copy(), w[0:512].copy()  # swap two 4 KiB blocks
    assert _fast_checksum(w) != ref
    assert _fast_checksum(raw[:-8]) != ref and _fast_checksum(raw[:-3]) != ref


def test_entry_under_the_wrong_key_is_rejected(tmp_path, caplog):
    cache = ShapeCache(tmp_path, code=CODE)
    good = cache.put("cd" * 32, _shape())
    wrong = cache.entry_path("ef" * 32)
    wrong.parent.mkdir()
    wrong.write_bytes(good.read_bytes())
    assert cache.get("ef" * 32) is None
    assert "invalid" in caplog.text and not wrong.exists()


def _writer(root: str, key: str, expected: PreparedShape, barrier) -> str:
    cache = ShapeCache(root, code=CODE)
    barrier.wait()  # start all writers together to maximise the overlap
    for _ in range(5):
        cache.put(key, expected)
        got = cache.get(key)  # read while the others replace the entry
        if got is None or not np.array_equal(got.D, expected.D):
            return "reader saw a missing or partial entry"
    return "ok"


def test_parallel_writers_of_one_key(tmp_path):
    key = "12" * 32
    ctx = mp.get_context("spawn")  # no fork of the pytest process with its threads
    n_proc = 4
    with ctx.Manager() as manager:
        barrier = manager.Barrier(n_proc)
        with ctx.Pool(n_proc) as pool:
            # factors computed here: the writers then need not import torch (gw.lowrank) for them
            args = (str(tmp_path), key, with_eigen_factors(_shape(seed=7, n=300)), barrier)
            res = [pool.apply_async(_writer, args) for _ in range(n_proc)]
            assert [r.get(timeout=120) for r in res] == ["ok"] * n_proc
    got = ShapeCache(tmp_path, code=CODE).get(key)
    assert got is not None
    _assert_same(got, _shape(seed=7, n=300))
    assert not list(tmp_path.rglob("*.tmp"))  # no temporary file left behind
