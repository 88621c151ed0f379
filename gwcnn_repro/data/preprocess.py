"""Prepare a whole dataset index in parallel, through the shape cache.

Cache hits are loaded in the calling process (threads: the reads and checksums release the GIL);
misses go to a joblib (loky) pool of ``n_jobs`` workers, each limited to one BLAS/OpenMP thread,
which prepare the shape, store it in the cache and send it back. A mesh that fails is skipped and
recorded with its reason; the run goes on. Every stored shape also gets D's eigenpairs
(``cache.with_eigen_factors``, in the worker: 0.3-0.7 s of ``eigh`` per shape at N = 1000, about
as long as the rest of ``prepare_shape``; and each worker imports torch for it once, ~5 s).

Filled once across processes (issue 16): parallel jobs (a sweep's cells) that need the same
uncached shapes prepare each exactly once. A worker takes the entry's lock without waiting
(``ShapeCache.lock``, an ``flock``); a shape another job holds is left for later, the job goes on
with the others, then waits for the held ones at the end and reads them from the cache. Under
the lock the worker looks again (the other job may have just finished it) before preparing. A
crashed holder's lock is dropped by the OS, and the waiter then prepares the shape itself.

Failures are recorded in the cache (``<key>.failed.json``, with the reason) by whichever job tried
the shape, and every later pass (the parallel job, or a rerun) reports it skipped with that reason
instead of preparing it again: the key covers the file's bytes, the settings and the geometry
code, so a ``MeshError`` is deterministic. ``retry_failed=True`` retries the failures recorded
before the call began (e.g. an out-of-memory that was not the mesh's fault), still never one
recorded during it; ``strict=True`` retries them too, to raise with a traceback.

``preprocess_dataset`` keeps every shape in memory (float64: 4.7 GB for SHREC'11 at N = 1000).
``prepare_lazy_dataset`` runs the same pass but keeps nothing: workers write to the cache and send
back only success or the failure's reason, hits are checked and dropped, and the result is a
``ShapeDataset`` that loads one shape per item.
"""

from __future__ import annotations

import importlib
import logging
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from joblib import Parallel, delayed
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from gwcnn_repro.data.cache import ShapeCache, _meta_roundtrip, _with_meta, with_eigen_factors
from gwcnn_repro.data.records import ShapeRecord
from gwcnn_repro.diskspace import require_space, shape_entry_bytes
from gwcnn_repro.errors import DatasetError, MeshError
from gwcnn_repro.geometry.types import PreparedShape

if TYPE_CHECKING:
    import torch

    from gwcnn_repro.data.dataset import ShapeDataset
    from gwcnn_repro.geometry import FeatureNormalizer

log = logging.getLogger(__name__)

PrepareFn = Callable[..., PreparedShape]


@dataclass(frozen=True)
class SkippedShape:
    """A shape left out of a prepared dataset, and why (e.g. the ``MeshError`` message)."""

    path: str
    reason: str


@dataclass
class PreparedDataset:
    """Prepared shapes aligned with their records; ``skipped`` lists the shapes that failed.

    Attributes:
        records: the records that were prepared, in index order.
        shapes: ``shapes[i]`` is the prepared ``records[i]``.
        skipped: the records that failed, with the reason.
        n_cache_hits: how many shapes came from the cache.
        keys: ``keys[i]`` is the cache key of ``records[i]`` (file bytes, settings, code
            version); empty for a dataset built by hand.
        n_prepared: how many shapes this call prepared (tried, failures included); the others
            came from the cache, some of them filled by a parallel job meanwhile.
    """

    records: list[ShapeRecord]
    shapes: list[PreparedShape]
    skipped: list[SkippedShape] = field(default_factory=list)
    n_cache_hits: int = 0
    keys: list[str] = field(default_factory=list)
    n_prepared: int = 0

    def __post_init__(self) -> None:
        if len(self.records) != len(self.shapes):
            raise ValueError(f"{len(self.records)} records but {len(self.shapes)} shapes")
        if self.keys and len(self.keys) != len(self.records):
            raise ValueError(f"{len(self.records)} records but {len(self.keys)} keys")

    def __len__(self) -> int:
        return len(self.records)

    @property
    def labels(self) -> np.ndarray:
        """(S,) int64 class labels."""
        return np.array([r.label for r in self.records], dtype=np.int64)

    def split(self, name: str) -> PreparedDataset:
        """The sub-dataset of one split (``"train"``, ``"val"`` or ``"test"``)."""
        keep = [i for i, r in enumerate(self.records) if r.split == name]
        return PreparedDataset(
            records=[self.records[i] for i in keep],
            shapes=[self.shapes[i] for i in keep],
            skipped=list(self.skipped),
            n_cache_hits=self.n_cache_hits,
            keys=[self.keys[i] for i in keep] if self.keys else [],
            n_prepared=self.n_prepared,
        )

    def fit_normalizer(self, split: str = "train") -> FeatureNormalizer:
        """A ``FeatureNormalizer`` fitted on the descriptors of one split (the train split)."""
        from gwcnn_repro.geometry import FeatureNormalizer

        shapes = [s for r, s in zip(self.records, self.shapes, strict=True) if r.split == split]
        if not shapes:
            raise DatasetError(f"no {split!r} shapes to fit a FeatureNormalizer on")
        return FeatureNormalizer(shapes[0].feature_names).fit([s.features for s in shapes])


def preprocess_dataset(
    records: Sequence[ShapeRecord],
    n_points: int = 1000,
    distance: str = "geodesic",
    features: Sequence[str] = ("gc", "cf", "wks"),
    seed: int = 0,
    n_jobs: int = 2,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    progress: bool = True,
    prepare_fn: PrepareFn | str | None = None,
    prepare_kwargs: Mapping[str, object] | None = None,
    cache_code: str | None = None,
    strict: bool = False,
    retry_failed: bool = False,
) -> PreparedDataset:
    """Prepare every record with ``prepare_fn(path, n_points=..., distance=..., ...)``.

    Args:
        records: the dataset index (e.g. from ``index_shrec``).
        n_points, distance, features, seed: passed to ``prepare_fn``; all are part of the key.
        n_jobs: worker processes for the misses (1: run in this process).
        cache_dir: cache folder; default ``settings.cache_root()/"shapes"``.
        use_cache: read and write the cache (``False``: always recompute, write nothing).
        progress: show a tqdm bar.
        prepare_fn: the preparation function, or its dotted path (for configs); default
            ``gwcnn_repro.geometry.prepare_shape``. Its dotted name is part of the key.
        prepare_kwargs: further keyword arguments of ``prepare_fn`` (json values; in the key).
        cache_code: code version in the keys; default geometry's and the package's versions.
        strict: re-raise the first failure instead of skipping the shape (failures recorded in
            the cache are retried, to raise them here).
        retry_failed: retry the shapes whose failure was recorded in the cache before this call
            began (default: report them skipped with the recorded reason; see the module doc).

    Returns:
        The prepared shapes of the records that succeeded, in index order, their cache keys, and
        the skipped ones. Each shape carries D's eigenpairs (``eig_U``, ``eig_s``).
    """
    out = _prepare_all(
        records, n_points, distance, features, seed, n_jobs, cache_dir, use_cache, progress,
        prepare_fn, prepare_kwargs, cache_code, strict, keep_shapes=True,
        retry_failed=retry_failed,
    )
    return PreparedDataset(
        records=[records[i] for i in out.ok],
        shapes=[out.shapes[i] for i in out.ok],  # type: ignore[misc]
        skipped=out.skipped,
        n_cache_hits=out.n_hits,
        keys=[out.keys[i] for i in out.ok],  # type: ignore[misc]
        n_prepared=out.n_prepared,
    )


def prepare_lazy_dataset(
    records: Sequence[ShapeRecord],
    n_points: int = 1000,
    distance: str = "geodesic",
    features: Sequence[str] = ("gc", "cf", "wks"),
    seed: int = 0,
    n_jobs: int = 2,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    prepare_fn: PrepareFn | str | None = None,
    prepare_kwargs: Mapping[str, object] | None = None,
    cache_code: str | None = None,
    strict: bool = False,
    normalizer: FeatureNormalizer | None = None,
    dtype: torch.dtype | None = None,
    retry_failed: bool = False,
    dense_d: bool = True,
    on_prepared: Callable[[int, int], None] | None = None,
) -> tuple[ShapeDataset, list[SkippedShape]]:
    """Make sure every record is in the cache, and return a lazy dataset over the entries.

    The same pass as :func:`preprocess_dataset` (same arguments, same keys, so either one's
    cache serves the other), but no shape is kept: a worker stores its shape and sends back only
    its index, and a hit is read in full (so a corrupt entry is found and recomputed now) and
    dropped. Peak memory is O(n_jobs) shapes.

    Args:
        records ... strict: as in :func:`preprocess_dataset` (the cache is always used).
        normalizer: a fitted ``FeatureNormalizer`` the items apply; usually set later with
            ``ShapeDataset.with_normalizer(ds.fit_normalizer("train"))``.
        dtype: dtype of the items' tensors; default float32.
        retry_failed: as in :func:`preprocess_dataset`.
        dense_d: keep each entry's dense D (``data.dense_d``); False: new entries are lean (D's
            eigenpairs only), any entry serves, and the items' D is rebuilt from the eigenpairs
            (``ShapeDataset(dense_d=False)``). True: a lean entry is prepared again, in full.
        on_prepared: called as ``on_prepared(done, total)`` after each shape a worker settles
            (prepared, failed, or found made by another job); ``done`` counts the cache hits
            read before too. A campaign's progress lines (``CellHooks.within``).

    Returns:
        ``(dataset, skipped)``: the records that succeeded in index order, and the failures;
        ``dataset.n_prepared``: how many entries this call prepared (the rest were hits).
        Factors: ``dataset.with_factors(rank)``.
    """
    import torch

    from gwcnn_repro.data.dataset import ShapeDataset

    out = _prepare_all(
        records, n_points, distance, features, seed, n_jobs, cache_dir, True, progress,
        prepare_fn, prepare_kwargs, cache_code, strict, keep_shapes=False,
        retry_failed=retry_failed, dense_d=dense_d, on_prepared=on_prepared,
    )
    ds = ShapeDataset(
        [records[i] for i in out.ok],
        [out.keys[i] for i in out.ok],  # type: ignore[misc]
        cache_dir=out.cache_root,
        normalizer=normalizer,
        dtype=torch.float32 if dtype is None else dtype,
        dense_d=dense_d,
    )
    ds.n_prepared = out.n_prepared  # this call's (not kept by with_normalizer and the like)
    log.info("lazy dataset: %d shapes (%d cache hits, %d prepared here), %d skipped", len(ds),
             out.n_hits, out.n_prepared, len(out.skipped))
    return ds, out.skipped


@dataclass
class _Outcome:
    """Per-record results of one pass; ``ok`` lists the indices that succeeded."""

    ok: list[int]
    keys: list[str | None]
    shapes: list[PreparedShape | None]
    skipped: list[SkippedShape]
    n_hits: int
    cache_root: str | None
    n_prepared: int = 0


@dataclass
class _Pass:
    """The state of one pass over ``n`` records, as results come in."""

    n: int
    keys: list[str | None] = field(init=False)
    shapes: list[PreparedShape | None] = field(init=False)
    done: list[bool] = field(init=False)
    reasons: dict[int, str] = field(default_factory=dict)
    # hit (found by this process's read), filled (found under the lock: another job made it
    # meanwhile), prepared, failed (prepared and failed), recorded (a recorded failure)
    counts: Counter = field(default_factory=Counter)
    # called as on_taken(done, n) after each worker's result (done: the records settled so far)
    on_taken: Callable[[int, int], None] | None = None

    def __post_init__(self) -> None:
        self.keys, self.shapes, self.done = [None] * self.n, [None] * self.n, [False] * self.n

    def take(self, results: Iterator[tuple], bar: tqdm) -> list[int]:
        """Record the workers' ``(i, shape, reason, status)``; returns the busy indices."""
        busy = []
        for i, shape, reason, status in results:
            if status == "busy":
                busy.append(i)
                continue
            self.counts[status] += 1
            if reason is not None:
                self.reasons[i] = reason
            else:
                self.shapes[i], self.done[i] = shape, True
            bar.update()
            if self.on_taken is not None:
                self.on_taken(sum(self.counts.values()), self.n)
        return busy


def _prepare_all(
    records: Sequence[ShapeRecord],
    n_points: int,
    distance: str,
    features: Sequence[str],
    seed: int,
    n_jobs: int,
    cache_dir: str | Path | None,
    use_cache: bool,
    progress: bool,
    prepare_fn: PrepareFn | str | None,
    prepare_kwargs: Mapping[str, object] | None,
    cache_code: str | None,
    strict: bool,
    keep_shapes: bool,
    retry_failed: bool = False,
    dense_d: bool = True,
    on_prepared: Callable[[int, int], None] | None = None,
) -> _Outcome:
    started = time.time()  # failures recorded from now on are honoured even by retry_failed
    fn = _resolve(prepare_fn)
    settings, key_settings = _settings(n_points, distance, features, seed, fn, prepare_kwargs)
    # Keys are computed even without the cache: they are the shapes' fingerprints.
    keyer = ShapeCache(cache_dir, code=cache_code)
    cache = keyer if use_cache else None
    st = _Pass(len(records), on_taken=on_prepared)
    # strict retries every recorded failure (to raise it); retry_failed those older than the call
    honour_after = None if strict else (started if retry_failed else 0.0)

    def jobs(ids: Sequence[int], wait: bool) -> Iterator:
        root = None if cache is None else str(cache.root)
        return (
            delayed(_fill_one)(i, records[i].path, fn, settings, st.keys[i], root, cache_code,
                               strict, keep_shapes, wait, honour_after, dense_d)
            for i in ids
        )

    with tqdm(total=len(records), desc="preprocess", unit="shape", disable=not progress) as bar:
        todo = _compute_keys(records, keyer, key_settings, st, bar)
        if cache is not None:
            todo = _read_hits(cache, todo, st, keep_shapes, n_jobs, bar, dense_d)
            todo = _recorded_failures(cache, todo, st, honour_after, bar)
            require_space(cache.root, len(todo) * shape_entry_bytes(n_points, dense_d=dense_d),
                          f"preparing {len(todo)} shapes at n = {n_points} (shape cache)")
        busy = st.take(_run(jobs(todo, wait=False), n_jobs, len(todo)), bar)
        if busy:  # held by other jobs: wait for them now that everything else is done
            log.info("waiting for %d shapes that other jobs are preparing", len(busy))
            bar.set_postfix_str(f"waiting for {len(busy)} held by other jobs")
            if st.take(_run(jobs(busy, wait=True), n_jobs, len(busy)), bar):
                raise RuntimeError("a blocking entry lock came back busy")  # cannot happen

    skipped = [SkippedShape(records[i].path, st.reasons[i]) for i in sorted(st.reasons)]
    for s in skipped:
        log.warning("skipped %s: %s", s.path, s.reason)
    c = st.counts
    if c["recorded"]:
        log.info("%d shapes skipped from failures recorded in the cache (retry_failed=True "
                 "retries them)", c["recorded"])
    return _Outcome(
        ok=[i for i in range(len(records)) if st.done[i]],
        keys=st.keys,
        shapes=st.shapes,
        skipped=skipped,
        n_hits=c["hit"] + c["filled"],
        cache_root=None if cache is None else str(cache.root),
        n_prepared=c["prepared"] + c["failed"],
    )


def _settings(n_points: int, distance: str, features: Sequence[str], seed: int, fn: PrepareFn,
              prepare_kwargs: Mapping[str, object] | None) -> tuple[dict, dict]:
    """``prepare_fn``'s keyword arguments, and the settings a cache key covers (the same and
    the function's dotted name)."""
    settings = {
        "n_points": int(n_points),
        "distance": str(distance),
        "features": list(features),
        "seed": int(seed),
        **dict(prepare_kwargs or {}),
    }
    return settings, {**settings, "prepare_fn": f"{fn.__module__}.{fn.__qualname__}"}


def shapes_to_prepare(
    records: Sequence[ShapeRecord],
    n_points: int = 1000,
    distance: str = "geodesic",
    features: Sequence[str] = ("gc", "cf", "wks"),
    seed: int = 0,
    cache_dir: str | Path | None = None,
    prepare_fn: PrepareFn | str | None = None,
    prepare_kwargs: Mapping[str, object] | None = None,
    cache_code: str | None = None,
) -> int:
    """How many of ``records`` a pass with these settings would prepare into the shape cache:
    those with neither an entry nor a recorded failure there (each file is hashed for its key,
    as the pass does; nothing is read from the cache but the names). An entry is not checked,
    so a corrupt one, or a lean one where the pass wants the dense D, counts as present; an
    unreadable file counts as nothing to prepare (the pass skips it). On a new machine (no
    cache) it is every record: a campaign's progress page prices that preprocessing.
    """
    _, key_settings = _settings(n_points, distance, features, seed, _resolve(prepare_fn),
                                prepare_kwargs)
    cache = ShapeCache(cache_dir, code=cache_code)
    n = 0
    for r in records:
        try:
            key = cache.key(r.path, key_settings)
        except OSError:
            continue
        n += not (cache.entry_path(key).exists() or cache.failure_path(key).exists())
    return n


def _compute_keys(
    records: Sequence[ShapeRecord], keyer: ShapeCache, key_settings: dict, st: _Pass, bar: tqdm
) -> list[int]:
    """Fill ``st.keys``; an unreadable file is skipped. Returns the indices with a key."""
    for i, r in enumerate(records):
        try:
            st.keys[i] = keyer.key(r.path, key_settings)
        except OSError as e:
            st.reasons[i] = f"cannot read file: {e.strerror or e}"
            bar.update()
    return [i for i in range(len(records)) if st.keys[i] is not None]


def _read_hits(
    cache: ShapeCache, ids: list[int], st: _Pass, keep_shapes: bool, n_jobs: int, bar: tqdm,
    dense_d: bool = True,
) -> list[int]:
    """Read the cached shapes among ``ids`` (threads); returns the misses.

    The lazy pass (``keep_shapes`` False) reads each hit in full too, so that a corrupt entry is
    found (and recomputed) now, and drops it.
    """

    def get(key: str):
        return cache.get(key, dense_d)

    def check(key: str) -> bool:
        return cache.valid(key, dense_d)  # read and checked in full, not built (no lean D)

    todo = []
    with ThreadPoolExecutor(max(1, n_jobs)) as ex:
        loaded = ex.map(get if keep_shapes else check, [st.keys[i] for i in ids])
        for i, got in zip(ids, loaded, strict=True):
            if got is None or got is False:
                todo.append(i)
            else:
                st.shapes[i] = got if keep_shapes else None
                st.done[i] = True
                st.counts["hit"] += 1
                bar.update()
    return todo


def _recorded_failures(
    cache: ShapeCache, ids: list[int], st: _Pass, honour_after: float | None, bar: tqdm
) -> list[int]:
    """Skip the misses whose failure is recorded (and honoured); returns the others."""
    todo = []
    for i in ids:
        rec = _honoured_failure(cache, st.keys[i], honour_after)  # type: ignore[arg-type]
        if rec is None:
            todo.append(i)
        else:
            st.reasons[i] = rec["reason"]
            st.counts["recorded"] += 1
            bar.update()
    return todo


def _honoured_failure(cache: ShapeCache, key: str, honour_after: float | None) -> dict | None:
    """The failure recorded for ``key`` if it is to be honoured (recorded at or after
    ``honour_after``; None: honour none), else None."""
    if honour_after is None:
        return None
    rec = cache.get_failure(key)
    if rec is None or float(rec.get("time", 0.0)) < honour_after:
        return None
    return rec


def _run(jobs: Iterator, n_jobs: int, n_todo: int) -> Iterator[tuple]:
    if n_todo == 0:
        return iter(())
    if n_jobs == 1 or n_todo == 1:
        return (f(*a, **kw) for f, a, kw in jobs)
    return Parallel(n_jobs=n_jobs, return_as="generator_unordered")(jobs)


def _fill_one(
    i: int,
    path: str,
    fn: PrepareFn,
    settings: dict,
    key: str | None,
    cache_dir: str | None,
    cache_code: str | None,
    strict: bool,
    return_shape: bool,
    wait: bool,
    honour_after: float | None,
    dense_d: bool = True,
) -> tuple[int, PreparedShape | None, str | None, str]:
    """Worker: prepare shape ``i`` under its entry's lock, unless another job has or holds it.

    Returns:
        ``(i, shape, reason, status)``, status one of ``"busy"`` (another job holds the lock and
        ``wait`` is False: nothing done), ``"filled"`` (found in the cache under the lock; the
        shape is read and returned if ``return_shape``), ``"recorded"`` (its failure was
        recorded meanwhile), ``"prepared"`` or ``"failed"`` (prepared here; ``reason`` set).
    """
    if cache_dir is None or key is None:  # no cache: nothing to share with other jobs
        i, shape, reason = _prepare_one(i, path, fn, settings, None, None, cache_code, strict,
                                        return_shape, dense_d)
        return i, shape, reason, "prepared" if reason is None else "failed"
    cache = ShapeCache(cache_dir, code=cache_code)
    lock = cache.lock(key, wait=wait)
    if lock is None:
        return i, None, None, "busy"
    with lock:
        # Look again under the lock: the job that held it may have just stored (or failed) it.
        got = cache.get(key, dense_d) if return_shape else None
        if got is not None or (not return_shape and cache.valid(key, dense_d)):
            return i, got, None, "filled"
        rec = _honoured_failure(cache, key, honour_after)
        if rec is not None:
            return i, None, rec["reason"], "recorded"
        i, shape, reason = _prepare_one(i, path, fn, settings, key, cache_dir, cache_code, strict,
                                        return_shape, dense_d)
    return i, shape, reason, "prepared" if reason is None else "failed"


def _prepare_one(
    i: int,
    path: str,
    fn: PrepareFn,
    settings: dict,
    key: str | None,
    cache_dir: str | None,
    cache_code: str | None,
    strict: bool,
    return_shape: bool = True,
    dense_d: bool = True,
) -> tuple[int, PreparedShape | None, str | None]:
    """Worker: prepare one shape on one BLAS/OpenMP thread and store it; raise only if strict.

    The shape gets D's eigenpairs here (``with_eigen_factors``), on the worker's one thread. A
    failure is recorded in the cache (``ShapeCache.put_failure``), strict or not, so parallel
    jobs and later passes do not try it again (see the module doc).

    Returns ``(i, shape, None)`` on success (``shape`` is None unless ``return_shape``: the lazy
    pass does not ship the arrays back) and ``(i, None, reason)`` on failure.
    """
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    cache = ShapeCache(cache_dir, code=cache_code) if cache_dir is not None and key else None
    try:
        with threadpool_limits(limits=1), _RepairLog() as repairs:
            shape = with_eigen_factors(fn(path, **settings))
        shape = _with_meta(shape, {**shape.meta, "repairs": repairs.messages(path)})
        if cache is not None:
            cache.put(key, shape, dense_d)  # type: ignore[arg-type]
        if not return_shape:
            return i, None, None
        return i, _with_meta(shape, _meta_roundtrip(shape.meta)), None
    except Exception as e:  # noqa: BLE001 - a dataset run records any failure and goes on
        reason = str(e) if isinstance(e, MeshError) else f"{type(e).__name__}: {e}"
        if cache is not None:
            try:
                cache.put_failure(key, reason)  # type: ignore[arg-type]
            except OSError as e2:  # e.g. the disk is full: the failure itself still counts
                log.warning("cannot record the failure of %s in the cache: %s", path, e2)
        if strict:
            raise
        return i, None, reason


#: The logger whose warnings are a mesh's repairs (``geometry.validate``: duplicate vertices
#: merged, degenerate faces or unreferenced vertices dropped).
REPAIR_LOGGER = "gwcnn_repro.geometry"


class _RepairLog(logging.Handler):
    """The warnings of :data:`REPAIR_LOGGER` while one shape is prepared: its repairs, kept in
    the entry's meta (``meta["repairs"]``) so that a run reading the cache reports them too.
    The warnings still reach the log as before."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[str] = []
        self._logger = logging.getLogger(REPAIR_LOGGER)

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record.getMessage())

    def messages(self, path: str) -> list[str]:
        """The repairs, without the leading "<path>: " the warnings name the file with."""
        head = f"{path}: "
        return [m.removeprefix(head) for m in self.records]

    def __enter__(self) -> _RepairLog:
        self._level = self._logger.level
        if not self._logger.isEnabledFor(logging.WARNING):  # e.g. a quiet worker's logging
            self._logger.setLevel(logging.WARNING)
        self._logger.addHandler(self)
        return self

    def __exit__(self, *exc) -> None:
        self._logger.removeHandler(self)
        self._logger.setLevel(self._level)


def shape_repairs(ds: ShapeDataset) -> tuple[list[tuple[str, list[str]]], int]:
    """The repairs of a lazy dataset's meshes, read from their cache entries' meta.

    Returns:
        ``(repaired, n_unrecorded)``: (path, repairs) of each shape with at least one repair,
        in the dataset's order, and how many entries do not record repairs (prepared before
        they were kept: such a shape may have been repaired or not).
    """
    repaired, unrecorded = [], 0
    for r, key in zip(ds.records, ds.keys, strict=True):
        meta = ds.cache.read_meta(key)
        got = None if meta is None else meta.get("repairs")
        if got is None:
            unrecorded += 1
        elif got:
            repaired.append((r.path, [str(m) for m in got]))
    return repaired, unrecorded


def _resolve(prepare_fn: PrepareFn | str | None) -> PrepareFn:
    if prepare_fn is None:
        from gwcnn_repro.geometry import prepare_shape

        return prepare_shape
    if isinstance(prepare_fn, str):
        module, _, name = prepare_fn.rpartition(".")
        try:
            return getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError, ValueError) as e:
            raise ValueError(f"cannot import prepare_fn {prepare_fn!r}: {e}") from e
    return prepare_fn
