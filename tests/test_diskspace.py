"""Stages refuse work that would fill the disk (gwcnn_repro/diskspace.py): the shape cache, the
Γ cache and the Siamese warm-start store check their estimate against the free space first."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest
import torch

from gwcnn_repro import diskspace
from gwcnn_repro.diskspace import (
    RESERVE_BYTES,
    DiskSpaceError,
    gamma_bytes,
    require_space,
    shape_entry_bytes,
)

Usage = collections.namedtuple("Usage", "total used free")


def _free(monkeypatch, free: int) -> list:
    """Make every folder report ``free`` bytes; returns the folders asked about."""
    asked = []

    def usage(path):
        asked.append(Path(path))
        return Usage(10 * free, 9 * free, free)

    monkeypatch.setattr(diskspace.shutil, "disk_usage", usage)
    return asked


def test_require_space_names_the_folder_the_estimate_and_the_free_space(monkeypatch, tmp_path):
    asked = _free(monkeypatch, RESERVE_BYTES + 10**9)
    require_space(tmp_path / "not" / "yet", 0.9e9, "x")  # fits: no error
    assert asked == [tmp_path]  # asked about the nearest folder that exists
    with pytest.raises(DiskSpaceError) as e:
        require_space(tmp_path / "cache", 1.5e9, "preparing 3 shapes")
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    assert str(tmp_path / "cache") in msg and "preparing 3 shapes writes about 1.5 GB" in msg
    assert f"{(RESERVE_BYTES + 10**9) / 1e9:.1f} GB is free" in msg
    monkeypatch.setenv(diskspace.SKIP_ENV, "1")
    require_space(tmp_path, 1e15, "anything")  # the escape hatch


def test_the_estimates_match_what_the_caches_write(tmp_path):
    """A real entry of the shape cache, and a stored Γ, against the estimates (within 2 %)."""
    from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset

    recs = make_synthetic_dataset(tmp_path / "d", n_classes=1, n_per_class=2, n_train=1,
                                  n_vertices=600)
    n = 150
    prepare_lazy_dataset(recs[:1], n_points=n, cache_dir=str(tmp_path / "cache"),
                         progress=False, n_jobs=1)
    (entry,) = list((tmp_path / "cache").rglob("*.npz"))
    assert entry.stat().st_size == pytest.approx(shape_entry_bytes(n), rel=0.02)
    g = tmp_path / "g.npy"
    np.save(g, np.zeros((1024, 1000), np.float16))
    assert g.stat().st_size == pytest.approx(gamma_bytes(1024, 1000), rel=0.001)
    # the paper's size, as the module docstring says
    assert shape_entry_bytes(1000) == pytest.approx(8_584_076, rel=0.01)


def test_preprocessing_more_shapes_than_fit_fails_before_preparing_any(monkeypatch, tmp_path):
    from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset

    recs = make_synthetic_dataset(tmp_path / "d", n_classes=2, n_per_class=2, n_train=1,
                                  n_vertices=300)
    _free(monkeypatch, RESERVE_BYTES + 3 * shape_entry_bytes(40))  # 3 of the 4 entries fit
    with pytest.raises(DiskSpaceError, match=r"preparing 4 shapes at n = 40 \(shape cache\)"):
        prepare_lazy_dataset(recs, n_points=40, cache_dir=str(tmp_path / "cache"),
                             progress=False, n_jobs=1)
    assert not list((tmp_path / "cache").rglob("*.npz"))


def test_maps_and_the_warm_store_check_their_space(monkeypatch, tmp_path, synthetic_train):
    from gwcnn_repro.gw.grid import make_grid_metric
    from gwcnn_repro.gw.settings import GWSettings
    from gwcnn_repro.train.checkpoint import CellHooks, Checkpointer
    from gwcnn_repro.train.config import MetricLearningConfig
    from gwcnn_repro.train.mapping import map_images
    from gwcnn_repro.train.metric_learning import learn_metric

    torch.set_num_threads(1)
    D0 = make_grid_metric(4, "distorted")
    settings = GWSettings(n_iter_cold=3, n_iter_warm=2)
    n_shapes = len(synthetic_train)
    _free(monkeypatch, RESERVE_BYTES + (n_shapes - 1) * gamma_bytes(16, 40))  # one short
    with pytest.raises(DiskSpaceError, match=rf"storing {n_shapes} maps of 16 x 40"):
        map_images(synthetic_train, D0, settings, cache_dir=tmp_path / "gamma", progress=False)
    cfg = MetricLearningConfig(epochs=1, store_backing="disk", pairs_per_step=2, val_pairs=2,
                               margin=1.0, margin_shapes=4)
    hooks = CellHooks(Checkpointer(tmp_path / "ck"), every_s=0, attempt=1)
    with pytest.raises(DiskSpaceError, match=rf"warm-start store of {n_shapes} training"):
        learn_metric(synthetic_train, cfg, settings, D0, progress=False, hooks=hooks)
    # with room, both run
    _free(monkeypatch, 10**12)
    images, info = map_images(synthetic_train, D0, settings, cache_dir=tmp_path / "gamma",
                              progress=False)
    assert info["solved"] == n_shapes and images.shape[0] == n_shapes
