"""The shape cache is filled once, even by parallel jobs (issue 16).

Each call of the preparation is counted in a file (``counting_prepare``), so the tests see how
many times each shape was actually prepared, across processes and their joblib workers.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.data import (
    ShapeCache,
    index_shrec,
    make_synthetic_dataset,
    prepare_lazy_dataset,
    preprocess_dataset,
)
from gwcnn_repro.geometry import prepare_shape

TESTS = Path(__file__).resolve().parent
PREPARE = "test_data_fill_once.counting_prepare"  # by dotted path: spawned jobs import it
N_POINTS = 40
N_GOOD, BAD = 12, ("T900", "T901")
SLEEP_S = 0.5  # per prepared shape: keeps both jobs busy at the same time


def counting_prepare(path, **kwargs):
    """``prepare_shape``, after appending ``"<job> <pid> <path>"`` to ``$FILL_COUNT_DIR/calls``."""
    with open(Path(os.environ["FILL_COUNT_DIR"]) / "calls", "a") as f:  # O_APPEND: atomic lines
        f.write(f"{os.environ.get('FILL_JOB', 'main')} {os.getpid()} {path}\n")
    time.sleep(float(os.environ.get("FILL_SLEEP", "0")))
    return prepare_shape(path, **kwargs)


def _calls(count_dir: Path) -> list[tuple[str, str]]:
    """(job, path) of every counted preparation."""
    p = count_dir / "calls"
    if not p.exists():
        return []
    return [(ln.split(" ", 2)[0], ln.split(" ", 2)[2]) for ln in p.read_text().splitlines()]


def _digest(shape) -> str:
    h = hashlib.sha256()
    for name in ("points", "mu", "D", "features", "eig_U", "eig_s"):
        h.update(np.ascontiguousarray(getattr(shape, name)).tobytes())
    h.update(repr(shape.feature_names).encode())
    return h.hexdigest()


def _warm_worker() -> int:
    import gwcnn_repro.gw.lowrank  # noqa: F401 - what a worker imports for its first shape

    return os.getpid()


def _job(root: str, cache_dir: str, out: str, job: str, mode: str, n_jobs: int) -> None:
    """One sweep job: prepare every shape under ``root`` into ``cache_dir``, report to ``out``."""
    from joblib import Parallel, delayed

    recs = index_shrec(root, split="16")
    if n_jobs > 1:  # start the loky workers now, so that both jobs start preparing together
        Parallel(n_jobs=n_jobs)(delayed(_warm_worker)() for _ in range(n_jobs))
    sync = Path(out).parent
    (sync / f"ready-{job}").touch()
    deadline = time.monotonic() + 120
    while len(list(sync.glob("ready-*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.perf_counter()
    kw = {"n_points": N_POINTS, "n_jobs": n_jobs, "cache_dir": cache_dir, "progress": False,
          "prepare_fn": PREPARE}
    if mode == "lazy":
        ds, skipped = prepare_lazy_dataset(recs, **kw)
        keys, ids = ds.keys, [r.shape_id for r in ds.records]
        digests = [_digest(ShapeCache(cache_dir).get(k)) for k in keys]
    else:
        res = preprocess_dataset(recs, **kw)
        keys, ids, skipped = res.keys, [r.shape_id for r in res.records], res.skipped
        digests = [_digest(s) for s in res.shapes]
    Path(out).write_text(json.dumps({
        "keys": keys, "ids": ids, "digests": digests, "wall_s": time.perf_counter() - t0,
        "skipped": sorted([Path(s.path).stem, s.reason] for s in skipped),
    }))


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    """12 synthetic meshes (3 classes x 4) and 2 garbage ones, in the SHREC layout."""
    root = tmp_path_factory.mktemp("fill") / "ds"
    recs = make_synthetic_dataset(root, n_classes=3, n_per_class=4, n_train=2, n_vertices=300)
    assert len(recs) == N_GOOD
    d = Path(recs[0].path).parent
    (d / f"{BAD[0]}.obj").write_text("v 1 2 banana\nf 1 2 3\n")
    (d / f"{BAD[1]}.obj").write_bytes(b"\x00\xff garbage \x13")
    return root


def _spawn(job: str, mode: str, n_jobs: int, root: Path, cache: Path, work: Path):
    env = {**os.environ, "FILL_COUNT_DIR": str(work), "FILL_JOB": job, "FILL_SLEEP": str(SLEEP_S),
           "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    code = (f"import test_data_fill_once as t; t._job({str(root)!r}, {str(cache)!r}, "
            f"{str(work / (job + '.json'))!r}, {job!r}, {mode!r}, {n_jobs})")
    return subprocess.Popen([sys.executable, "-c", code], env=env, cwd=str(work),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_two_parallel_jobs_prepare_each_shape_once(dataset_root, tmp_path):
    """A lazy job with 2 joblib workers and an in-memory job in-process, started together."""
    cache, work = tmp_path / "cache", tmp_path / "work"
    work.mkdir()
    procs = {"A": _spawn("A", "lazy", 2, dataset_root, cache, work),
             "B": _spawn("B", "memory", 1, dataset_root, cache, work)}
    for job, p in procs.items():
        log, _ = p.communicate(timeout=300)
        assert p.returncode == 0, f"job {job} failed:\n{log}"
    a, b = (json.loads((work / f"{j}.json").read_text()) for j in "AB")
    calls = _calls(work)
    per_path = Counter(path for _, path in calls)
    assert len(per_path) == N_GOOD + len(BAD) and set(per_path.values()) == {1}, per_path
    per_job = Counter(job for job, _ in calls)
    assert per_job["A"] >= 1 and per_job["B"] >= 1, per_job  # the jobs did share the work
    assert a["keys"] == b["keys"] and a["ids"] == b["ids"] and len(a["ids"]) == N_GOOD
    assert a["digests"] == b["digests"]  # identical data from one entry per shape
    assert a["skipped"] == b["skipped"] and [s for s, _ in a["skipped"]] == list(BAD)
    assert all(reason.startswith(str(dataset_root)) for _, reason in a["skipped"])
    assert not list(cache.rglob("*.tmp"))


# --- in one process ------------------------------------------------------------------------------


@pytest.fixture
def counted(monkeypatch, tmp_path) -> Path:
    """Count this process's preparations in ``tmp_path/"count"``."""
    d = tmp_path / "count"
    d.mkdir()
    monkeypatch.setenv("FILL_COUNT_DIR", str(d))
    monkeypatch.setenv("FILL_SLEEP", "0")
    monkeypatch.syspath_prepend(str(TESTS))
    return d


def _pass(recs, cache_dir, **kw):
    kw = {"n_points": N_POINTS, "n_jobs": 1, "cache_dir": str(cache_dir), "progress": False,
          "prepare_fn": PREPARE, **kw}
    return preprocess_dataset(recs, **kw)


def _key(rec, counted: Path) -> str:
    """The pass's key of ``rec`` (from an uncached pass, whose preparation is not counted)."""
    key = _pass([rec], counted / "unused", use_cache=False).keys[0]
    (counted / "calls").unlink()
    return key


def test_a_locked_shape_is_left_for_the_end_then_read_from_the_cache(
    dataset_root, tmp_path, counted
):
    recs = index_shrec(dataset_root, split="16")[:4]
    key0 = _key(recs[0], counted)
    cache = ShapeCache(tmp_path / "c")
    held = cache.lock(key0)  # "another job" is preparing shape 0
    assert held is not None and cache.lock(key0) is None  # exclusive, even within one process
    result = {}
    t = threading.Thread(target=lambda: result.update(out=_pass(recs, tmp_path / "c")))
    t.start()
    deadline = time.monotonic() + 60
    while len(_calls(counted)) < 3 and time.monotonic() < deadline:  # shapes 1-3 go on
        time.sleep(0.05)
    time.sleep(0.3)
    assert t.is_alive()  # ... and then the pass waits for shape 0
    mine = prepare_shape(recs[0].path, n_points=N_POINTS)
    cache.put(key0, mine)  # the other job finishes shape 0 and lets go
    held.release()
    t.join(60)
    out = result["out"]
    assert [p for _, p in _calls(counted)] == [r.path for r in recs[1:]]  # shape 0: not again
    assert (len(out), out.n_prepared, out.n_cache_hits) == (4, 3, 1)
    assert np.array_equal(out.shapes[0].D, mine.D) and out.shapes[0].eig_U is not None


def test_a_crashed_holder_leaves_a_harmless_lock_file(dataset_root, tmp_path, counted):
    recs = index_shrec(dataset_root, split="16")[:2]
    key0 = _key(recs[0], counted)
    code = ("import sys, time; from gwcnn_repro.data import ShapeCache; "
            f"lock = ShapeCache({str(tmp_path / 'c')!r}).lock({key0!r}); "
            "print('locked' if lock else 'busy', flush=True); time.sleep(600)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert ShapeCache(tmp_path / "c").lock(key0) is None  # held by the other process
    finally:
        holder.send_signal(signal.SIGKILL)  # a crash: no clean-up runs
        holder.wait(30)
    assert ShapeCache(tmp_path / "c").lock_path(key0).exists()  # the stale lock file stays
    out = _pass(recs, tmp_path / "c")
    assert len(out) == 2 and out.n_prepared == 2 and len(_calls(counted)) == 2


def test_a_failure_is_recorded_once_and_honoured_until_retried(dataset_root, tmp_path, counted):
    recs = [r for r in index_shrec(dataset_root, split="16") if r.shape_id in BAD]
    first = _pass(recs, tmp_path / "c")
    assert len(first) == 0 and first.n_prepared == 2 and len(_calls(counted)) == 2
    reasons = [s.reason for s in first.skipped]
    again = _pass(recs, tmp_path / "c", n_jobs=2)  # a later pass (or a parallel job) ...
    assert [s.reason for s in again.skipped] == reasons  # ... reports them with the reason
    assert again.n_prepared == 0 and len(_calls(counted)) == 2  # ... without preparing again
    retried = _pass(recs, tmp_path / "c", retry_failed=True)  # recorded before the call: retried
    assert retried.n_prepared == 2 and [s.reason for s in retried.skipped] == reasons
    assert len(_calls(counted)) == 4
    with pytest.raises(ValueError, match="banana|garbage|T90"):  # strict retries, to raise
        _pass(recs, tmp_path / "c", strict=True)
    assert len(_calls(counted)) == 5
    # a record whose shape later succeeds (e.g. after a transient error) is cleared by put
    cache = ShapeCache(tmp_path / "c")
    good = index_shrec(dataset_root, split="16")[0]
    key = _key(good, counted)
    cache.put_failure(key, "MemoryError: transient")
    assert _pass([good], tmp_path / "c").skipped[0].reason == "MemoryError: transient"
    ok = _pass([good], tmp_path / "c", retry_failed=True)
    assert len(ok) == 1 and cache.get_failure(key) is None
