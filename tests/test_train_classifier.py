"""The classifier of Fig. 6 and its training: learns, D4 feeds all 8 copies, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gwcnn_repro.errors import GWCNNError, SettingError
from gwcnn_repro.gw import d4_orbit
from gwcnn_repro.nets import GWCNNClassifier
from gwcnn_repro.nets.classifier import weight_penalty
from gwcnn_repro.train.classifier import predict, train_classifier
from gwcnn_repro.train.config import ModelConfig, TrainerConfig

FAST = TrainerConfig(epochs=25, batch_size=16, lr=3e-3)


def blob_images(n_per_class: int, n_classes: int, seed: int, k: int = 16):
    """Each class is a Gaussian blob at its own place on the grid, plus noise."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(k), torch.arange(k), indexing="ij")
    imgs, labels = [], []
    for c in range(n_classes):
        cy, cx = 3 + (c * 5) % (k - 6), 3 + (c * 7) % (k - 6)
        blob = torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 8.0)
        for _ in range(n_per_class):
            imgs.append(blob[None] + 0.3 * torch.randn(2, k, k, generator=g))
            labels.append(c)
    return torch.stack(imgs), np.array(labels)


def test_classifier_beats_chance_by_far():
    x, y = blob_images(12, 5, seed=0)
    xt, yt = blob_images(6, 5, seed=1)
    res = train_classifier(x, y, 5, FAST)
    pred, desc = predict(res.model, xt)
    acc = float((pred.numpy() == yt).mean())
    assert acc >= 0.9  # chance is 0.2
    assert desc.shape == (30, 128)
    assert res.losses[-1] < res.losses[0]


def test_d4_augmentation_feeds_all_eight_images_of_each_shape(monkeypatch):
    x, y = blob_images(3, 2, seed=2)
    seen = []
    real_forward = GWCNNClassifier.forward

    def spy(self, batch):
        if self.training:
            seen.append(batch.detach().clone())
        return real_forward(self, batch)

    monkeypatch.setattr(GWCNNClassifier, "forward", spy)
    cfg = TrainerConfig(epochs=1, batch_size=4, augment_d4=True)
    res = train_classifier(x, y, 2, cfg, ModelConfig(dropout=0.0))
    assert res.n_train_images == 8 * len(x)
    fed = torch.cat(seen)
    assert fed.shape[0] == 8 * len(x)
    # Every one of the 8 symmetric copies of every image was fed exactly once.
    want = d4_orbit(x).reshape(-1, *x.shape[1:])
    for img in want:
        assert int(((fed - img).abs().flatten(1).amax(1) < 1e-6).sum()) >= 1
    assert len({tuple(img.flatten()[:20].tolist()) for img in fed}) >= 8 * len(x) - 2


def test_same_seed_same_training():
    x, y = blob_images(6, 3, seed=3)
    cfg = TrainerConfig(epochs=3, batch_size=8)
    a, b = train_classifier(x, y, 3, cfg, seed=7), train_classifier(x, y, 3, cfg, seed=7)
    assert a.losses == b.losses
    for pa, pb in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_penalty_counts_conv_and_linear_weights_only():
    m = GWCNNClassifier(2, 3, grid_size=8, channels=(4,), hidden=5)
    w = [mod.weight.detach() for mod in m.modules()
         if isinstance(mod, torch.nn.Conv2d | torch.nn.Linear)]
    expect = 0.5 * sum(float(t.abs().sum()) for t in w) + 0.25 * sum(
        float(t.square().sum()) for t in w
    )
    assert float(weight_penalty(m, 0.5, 0.25).detach()) == pytest.approx(expect, rel=1e-6)


def test_bad_inputs_and_settings():
    with pytest.raises(GWCNNError, match="divisible"):
        GWCNNClassifier(3, 4, grid_size=30)
    x, y = blob_images(2, 2, seed=4)
    with pytest.raises(SettingError, match="trainer.epochs"):
        train_classifier(x, y, 2, TrainerConfig(epochs=0))
    with pytest.raises(SettingError, match="labels"):
        train_classifier(x, y[:-1], 2, FAST)
    with pytest.raises(GWCNNError, match="expects images"):
        GWCNNClassifier(3, 4, grid_size=16)(torch.zeros(1, 2, 16, 16))


def test_validation_selects_the_best_epoch_and_returns_its_weights():
    """ModelNet's cross-validation (§5): with a held-out fold the model kept is that of the first
    epoch with the best validation accuracy; its predictions on the fold reproduce that score."""
    x, y = blob_images(8, 4, seed=3)
    xv, yv = blob_images(5, 4, seed=4)
    cfg = TrainerConfig(epochs=12, batch_size=16, lr=3e-3)
    res = train_classifier(x, y, 4, cfg, val=(xv, yv))
    assert len(res.val_accuracy) == 12
    best = max(res.val_accuracy)
    assert res.best_epoch == res.val_accuracy.index(best) + 1
    pred, _ = predict(res.model, xv)
    assert float((pred.numpy() == yv).mean()) == pytest.approx(best)
    plain = train_classifier(x, y, 4, cfg)
    assert plain.best_epoch == 12 and plain.val_accuracy == []
    # The same seed gives the same training curve with or without validation (eval-mode
    # scoring draws no random numbers).
    assert plain.losses == res.losses
    with pytest.raises(SettingError, match="validation"):
        train_classifier(x, y, 4, cfg, val=(xv[:, :1], yv))
