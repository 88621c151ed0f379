"""Shared fixtures: real-data folders (skipped only when absent) and small synthetic meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.settings import data_root


def pytest_configure(config) -> None:
    """Under pytest-xdist (``scripts/test.sh`` runs one worker a core), each worker's torch
    takes one thread: two workers of torch's default (a thread a core) would oversubscribe the
    cores, and OpenMP threads spin while they wait. The jobs the tests start take
    ``resources.torch_threads`` (1) anyway."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def _data_dir(name: str) -> Path:
    # absolute: the README's GWCNN_DATA=../shared/data is relative, and tests link to its files
    path = (data_root() / name).absolute()
    if not path.is_dir():
        pytest.skip(f"real data folder {path} absent (set GWCNN_DATA)")
    return path


@pytest.fixture(scope="session")
def shrec_dir() -> Path:
    """``$GWCNN_DATA/shrec_16``: 600 SHREC'11 OBJ meshes in <class>/{train,test}/."""
    return _data_dir("shrec_16")


@pytest.fixture(scope="session")
def modelnet_dir() -> Path:
    """``$GWCNN_DATA/modelnet_samples``: 12 real ModelNet OFF files."""
    return _data_dir("modelnet_samples")


@pytest.fixture
def icosphere():
    """Factory: ``icosphere(subdivisions=3, radius=1.0)`` -> clean geometry ``Mesh``."""
    import trimesh

    from gwcnn_repro.geometry import clean_mesh

    def make(subdivisions: int = 3, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
        tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
        return clean_mesh(np.asarray(tm.vertices) + np.asarray(center), tm.faces, "icosphere")

    return make


@pytest.fixture(scope="session")
def modelnet10_dir() -> Path:
    """``$GWCNN_DATA/modelnet10``: the official ModelNet10 layout (decimated meshes)."""
    return _data_dir("modelnet10")


@pytest.fixture(scope="session")
def modelnet40_points_dir() -> Path:
    """``$GWCNN_DATA/modelnet40_points``: ModelNet40 as (1024, 3) float16 .npy point clouds."""
    return _data_dir("modelnet40_points")


@pytest.fixture(scope="module")
def synthetic_train(tmp_path_factory):
    """The training split of 15 synthetic shapes (3 classes, 4 train + 1 test each, n = 40),
    normalised: the Siamese stage's data in the checkpoint and protocol tests."""
    from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset

    root = tmp_path_factory.mktemp("syn")
    recs = make_synthetic_dataset(root / "d", n_classes=3, n_per_class=5, n_train=4,
                                  n_vertices=300)
    ds, _ = prepare_lazy_dataset(recs, n_points=40, cache_dir=str(root / "cache"),
                                 progress=False, n_jobs=1)
    return ds.with_normalizer(ds.fit_normalizer("train")).split("train")


def kill_group_when(proc, ready, timeout_s: float, why) -> None:
    """SIGKILL the process group of ``proc`` (started with ``start_new_session=True``) once
    ``ready()`` is true; fails with ``why()`` if ``proc`` ends first or ``timeout_s`` passes.
    The group is killed on every way out, so no sweep outlives its test."""
    import os
    import signal
    import time

    try:
        deadline = time.time() + timeout_s
        while not ready():
            assert proc.poll() is None and time.time() < deadline, why()
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
