"""Siamese metric learning selected on cold maps, the cold-refresh schedule, and the cached
fixed-D0 maps (issue 6, item 1), on the synthetic articulated shapes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset
from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw import GWSettings, MetricAlignment, make_grid_metric
from gwcnn_repro.gw.grid import LearnableMetric
from gwcnn_repro.train import (
    MetricLearningConfig,
    MetricLearningResult,
    map_images,
)
from gwcnn_repro.train import learn_metric as _learn_metric
from gwcnn_repro.train.metric_learning import (
    _pair_loss,
    balanced_epoch_pairs,
    cold_images,
    epoch_pairs,
    validation_pairs,
)

# float16 Γ on disk: images from it differ from a float32 solve by the rounding of Γ (~5e-4
# relative per entry), averaged over the cells' ~60 points.
F16_IMAGE_RTOL = 2e-3

CFG = MetricLearningConfig(epochs=3, pairs_per_step=3, val_pairs=8, lr=0.05, margin_shapes=8)
SOLVER = GWSettings(alpha=0.01, n_iter_warm=3, n_iter_cold=20)
GRID = 6  # a 6x6 distorted grid


def learn_metric(train, cfg: MetricLearningConfig):
    return _learn_metric(train, cfg, SOLVER, make_grid_metric(GRID, "distorted"))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    recs = make_synthetic_dataset(root / "d", n_classes=3, n_per_class=5, n_train=4,
                                  n_vertices=300)
    ds, skipped = prepare_lazy_dataset(recs, n_points=50, cache_dir=str(root / "cache"),
                                       progress=False, n_jobs=2)
    assert not skipped
    return ds.with_normalizer(ds.fit_normalizer("train")), root


@pytest.fixture(scope="module")
def learned(data):
    ds, _ = data
    return learn_metric(ds.split("train"), CFG)


def test_d0_is_selected_on_the_cold_validation_loss(data, learned):
    ds, _ = data
    train = ds.split("train")
    h = learned.history
    assert [r.epoch for r in h] == [0, 1, 2, 3]
    assert all(np.isfinite(r.val_loss_cold) for r in h)
    assert learned.best_epoch == int(np.argmin([r.val_loss_cold for r in h]))
    # Re-scoring the returned D0 on fresh cold maps gives the recorded best loss.
    layer = MetricAlignment(GWSettings(alpha=0.01, n_iter_cold=20), grid_size=6,
                            metric=LearnableMetric(learned.D0, learnable=False))
    rng = np.random.default_rng(0)  # the seed learn_metric ran with
    pairs = validation_pairs(train.labels, CFG.val_pairs, rng)
    idx = np.unique(pairs)
    pos = {int(s): p for p, s in enumerate(idx)}
    local = np.vectorize(pos.__getitem__)(pairs)
    imgs = cold_images(layer, train, idx, torch.device("cpu"))
    loss = _pair_loss(imgs, local, train.labels[idx], learned.margin)
    assert loss == pytest.approx(h[learned.best_epoch].val_loss_cold, rel=1e-5)


def test_warm_chain_then_cold_refresh_schedule(data, learned):
    ds, _ = data
    n_train = len(ds.split("train"))
    n_paired = 2 * (n_train // 2)
    h = learned.history
    assert (h[1].n_cold, h[1].n_warm) == (n_paired, 0)  # first visit of each shape: cold
    assert h[2].n_warm + h[2].n_cold == n_paired and h[2].n_warm >= n_paired - 1
    refreshed = learn_metric(ds.split("train"),
                             dataclasses.replace(CFG, cold_refresh_every=1))
    assert all(r.n_cold == n_paired and r.n_warm == 0 for r in refreshed.history[1:])


def test_same_seed_same_history(data, learned):
    ds, _ = data
    again = learn_metric(ds.split("train"), CFG)
    assert [r.val_loss_cold for r in again.history] == [r.val_loss_cold for r in learned.history]
    assert torch.equal(again.D0, learned.D0)


def test_save_and_load_the_selected_metric(learned, tmp_path):
    p = learned.save(tmp_path / "d0.pt")
    back = MetricLearningResult.load(p)
    assert torch.equal(back.D0, learned.D0) and back.best_epoch == learned.best_epoch
    assert back.config["solver"]["alpha"] == SOLVER.alpha
    assert [r.val_loss_cold for r in back.history] == [r.val_loss_cold for r in learned.history]


@pytest.mark.parametrize(
    "change,name",
    [({"margin": 0.0}, "margin"), ({"margin": "mean"}, "margin"), ({"epochs": 0}, "epochs"),
     ({"lr": -1.0}, "lr"), ({"cold_refresh_every": -2}, "cold_refresh_every"),
     ({"pairs": "random"}, "pairs")],
)
def test_bad_settings_name_the_setting(data, change, name):
    ds, _ = data
    with pytest.raises(SettingError, match=f"metric_learning.{name}"):
        learn_metric(ds.split("train"), dataclasses.replace(CFG, **change))


def test_fixed_d0_maps_are_cached_and_equal_a_fresh_cold_solve(data, learned):
    ds, root = data
    settings = SOLVER
    gdir = root / "gamma"
    calls, calls2 = [], []
    imgs, info = map_images(ds, learned.D0, settings, cache_dir=gdir, progress=False,
                            batch_size=4, on_solved=lambda k, n: calls.append((k, n)))
    assert info["solved"] == len(ds) and info["hits"] == 0
    # the progress callback: after each batch of 4, the maps solved of those to solve
    assert calls == [(min(k, len(ds)), len(ds)) for k in range(4, len(ds) + 4, 4)]
    again, info2 = map_images(ds, learned.D0, settings, cache_dir=gdir, progress=False,
                              on_solved=lambda k, n: calls2.append((k, n)))
    assert info2["hits"] == len(ds) and torch.equal(again, imgs)
    assert calls2 == []  # nothing solved: no progress lines
    layer = MetricAlignment(GWSettings(alpha=0.01, n_iter_cold=20), grid_size=6,
                            metric=LearnableMetric(learned.D0, learnable=False))
    fresh = cold_images(layer, ds, list(range(len(ds))), torch.device("cpu"))
    scale = fresh.abs().max()
    assert (imgs - fresh).abs().max() <= F16_IMAGE_RTOL * scale
    # Another D0 is another map: nothing is reused.
    other = learned.D0 * 1.01
    _, info3 = map_images(ds, other, settings, cache_dir=gdir, progress=False)
    assert info3["hits"] == 0


def test_siamese_learning_lowers_the_cold_loss_and_pulls_classes_together(data):
    """8 epochs on 12 synthetic shapes (3 classes): the kept D0's cold validation loss is below
    the initial grid's (measured 1.27 -> 1.09), and on fresh cold maps of every training shape
    same-class images are closer, relative to different-class ones, than on the grid (measured
    on a fresh clone: same 2.01 -> 1.78, different 3.60 -> 3.30, ratio 0.559 -> 0.540)."""
    ds, _ = data
    train = ds.split("train")
    res = learn_metric(train, dataclasses.replace(CFG, epochs=8))
    assert res.best_epoch > 0
    assert res.history[res.best_epoch].val_loss_cold < 0.95 * res.history[0].val_loss_cold

    def class_distances(D0):
        layer = MetricAlignment(GWSettings(alpha=0.01, n_iter_cold=20), grid_size=6,
                                metric=LearnableMetric(D0, learnable=False))
        im = cold_images(layer, train, list(range(len(train))), torch.device("cpu")).flatten(1)
        d = torch.cdist(im, im)
        lab = torch.as_tensor(train.labels)
        same = (lab[:, None] == lab[None]) & ~torch.eye(len(lab), dtype=torch.bool)
        return float(d[same].mean()), float(d[lab[:, None] != lab[None]].mean())

    same_grid, diff_grid = class_distances(make_grid_metric(6))
    same_learned, diff_learned = class_distances(res.D0)
    assert same_learned < same_grid
    assert same_learned / diff_learned < same_grid / diff_grid


def test_balanced_pairs_are_half_same_class_where_permutation_pairs_are_rare():
    labels = np.repeat(np.arange(30), 10)  # SHREC'11 split 10: 30 classes x 10 shapes
    same = lambda p: float(np.mean(labels[p[:, 0]] == labels[p[:, 1]]))  # noqa: E731
    rng = np.random.default_rng(0)
    perm = np.concatenate([epoch_pairs(len(labels), rng) for _ in range(20)])
    bal = np.concatenate([balanced_epoch_pairs(labels, rng) for _ in range(20)])
    assert same(perm) < 0.1  # ~ 9/299
    assert 0.5 <= same(bal) < 0.55  # every second pair, plus the permutation's own
    assert (bal[:, 0] != bal[:, 1]).all() and len(bal) == 20 * 150


def test_balanced_pairing_trains(data):
    ds, _ = data
    res = learn_metric(ds.split("train"), dataclasses.replace(CFG, pairs="balanced", epochs=2))
    assert len(res.history) == 3 and np.isfinite(res.history[-1].train_loss_warm)
    assert res.config["pairs"] == "balanced"


def test_keeping_epoch_0_returns_the_initial_grid_exactly(data):
    """A run whose learning never beats the initial grid returns that grid bit for bit (not the
    softplus parametrisation's rounded copy), so it maps at the same D0, and reads the same Γ
    cache entries, as the fixed-grid cells. A huge step wrecks D0 in epoch 1 to force it."""
    ds, _ = data
    res = learn_metric(ds.split("train"), dataclasses.replace(CFG, epochs=1, lr=50.0))
    assert res.best_epoch == 0, [r.val_loss_cold for r in res.history]
    assert torch.equal(res.D0, make_grid_metric(GRID, "distorted"))
    rounded = LearnableMetric(make_grid_metric(GRID, "distorted"))().detach()
    assert not torch.equal(rounded, res.D0)  # the copy it used to return
