"""The Γ cache is filled once by parallel jobs that map the same shapes at the same D0 (issue 16).

Two jobs are two threads here: an ``flock`` conflicts between two open files of one process as
between two processes, so the locking is the same; the solves are counted by wrapping the
layer's ``solve_plans`` (each call solves one batch) and slowed so that the jobs overlap.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest
import torch

from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset
from gwcnn_repro.gw import GWSettings, MetricAlignment, make_grid_metric
from gwcnn_repro.gw.warm_store import tensor_fingerprint
from gwcnn_repro.train import map_images
from gwcnn_repro.train.mapping import GammaCache, map_key

SOLVER = GWSettings(alpha=0.01, n_iter_cold=10)
GRID = 5
SLEEP_S = 0.2  # per solved batch: keeps both jobs solving at the same time


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("fill")
    recs = make_synthetic_dataset(root / "d", n_classes=2, n_per_class=6, n_train=4,
                                  n_vertices=200)
    ds, skipped = prepare_lazy_dataset(recs, n_points=30, cache_dir=str(root / "cache"),
                                       progress=False, n_jobs=1)
    assert not skipped
    return ds


@pytest.fixture
def counted(monkeypatch):
    """Shape keys solved, per thread, across every ``map_images`` call of the test."""
    solved: Counter = Counter()
    per_job: Counter = Counter()
    orig = MetricAlignment.solve_plans

    def solve_plans(self, metric, mu, mask=None):
        time.sleep(SLEEP_S)
        out = orig(self, metric, mu, mask=mask)
        per_job[threading.current_thread().name] += mu.shape[0]
        return out

    monkeypatch.setattr(MetricAlignment, "solve_plans", solve_plans)
    return solved, per_job


def _run_jobs(ds, D0, gdir, n_jobs=2, batch_size=2):
    out: dict = {}

    def job(name):
        out[name] = map_images(ds, D0, SOLVER, cache_dir=gdir, progress=False,
                               batch_size=batch_size)

    threads = [threading.Thread(target=job, args=(f"job{j}",), name=f"job{j}")
               for j in range(n_jobs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def test_two_jobs_on_one_uncached_dataset_solve_each_shape_once(ds, counted, tmp_path):
    _, per_job = counted
    D0 = make_grid_metric(GRID, "distorted")
    out = _run_jobs(ds, D0, tmp_path / "gamma")
    assert sum(per_job.values()) == len(ds)  # each shape solved once, over both jobs
    assert len(per_job) == 2  # and both jobs did part of it
    for name, (_, info) in out.items():
        assert info["hits"] + info["solved"] + info["filled_elsewhere"] == len(ds), name
        assert info["solved"] == per_job[name]
    (a, _), (b, _) = out.values()
    assert torch.equal(a, b)  # both read the same stored Γ
    # The images equal a single job's on a fresh cache (the batches differ, the maps do not
    # beyond float16 storage: the same shape's Γ is solved the same way in any batch).
    alone, _ = map_images(ds, D0, SOLVER, cache_dir=tmp_path / "alone", progress=False,
                          batch_size=2)
    assert (a - alone).abs().max() <= 2e-3 * alone.abs().max()


def test_an_entry_whose_holder_dies_is_solved_by_the_waiting_job(ds, counted, tmp_path):
    """An entry locked by another job that then stops without storing it (a crashed holder: its
    lock is released, nothing is written) is solved by the job that waited for it."""
    _, per_job = counted
    D0 = make_grid_metric(GRID, "distorted")
    cache = GammaCache(tmp_path / "gamma")
    key = map_key(ds[3].key, tensor_fingerprint(D0.detach().float().cpu()), SOLVER)
    held = cache.lock(key)
    assert held is not None and cache.lock(key) is None  # another open file cannot take it
    threading.Timer(1.0, held.release).start()  # the "holder" dies after 1 s, storing nothing
    images, info = map_images(ds, D0, SOLVER, cache_dir=cache.root, progress=False)
    assert info["solved"] == len(ds) and info["filled_elsewhere"] == 0
    assert sum(per_job.values()) == len(ds)
    assert cache.get(key, (GRID * GRID, ds[3].mu.shape[0])) is not None
    assert torch.isfinite(images).all()


def test_keeping_images_gives_the_images_of_keeping_gamma_and_serves_a_rerun(ds, tmp_path):
    """A run's own maps (keep="images", a learned D0) keep the images computed from the same
    rounded Γ: bit-identical to the shared Γ cache's, and a rerun reads every one of them."""
    D0 = make_grid_metric(4, "distorted")
    ref, _ = map_images(ds, D0, SOLVER, cache_dir=tmp_path / "g", progress=False)
    own, info = map_images(ds, D0, SOLVER, cache_dir=tmp_path / "i", progress=False,
                           keep="images")
    assert torch.equal(own, ref) and info["solved"] == len(ds)
    files = list((tmp_path / "i").rglob("*.npy"))
    assert len(files) == len(ds) and all(p.name.endswith(".img.npy") for p in files)
    again, info2 = map_images(ds, D0, SOLVER, cache_dir=tmp_path / "i", progress=False,
                              keep="images")
    assert info2["hits"] == len(ds) and info2["solved"] == 0 and torch.equal(again, ref)
    with pytest.raises(ValueError, match="keep must be"):
        map_images(ds, D0, SOLVER, cache_dir=tmp_path / "x", progress=False, keep="both")
