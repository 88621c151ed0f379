"""The toy consistency experiment (paper §3.1) on two synthetic shapes of different classes."""

from __future__ import annotations

import numpy as np

from gwcnn_repro.data import make_synthetic_shape
from gwcnn_repro.geometry import prepare_shape
from gwcnn_repro.gw import GWSettings
from gwcnn_repro.toy import plot_toy, run_toy_experiment


def test_learning_d0_improves_consistency(tmp_path):
    a = prepare_shape(make_synthetic_shape("biped", seed=0), n_points=120, features=("wks",))
    b = prepare_shape(make_synthetic_shape("tripod", seed=1), n_points=120, features=("wks",))
    r = run_toy_experiment(a, b, grid_size=8, settings=GWSettings(n_iter_warm=3, n_iter_cold=30),
                           steps=12, lr=0.05, cold_every=4, progress=False)
    assert np.isfinite(r.losses).all()
    # The kept D0 is the one with the smallest cold loss among the checks (step 0 included),
    # and the final cold evaluation reproduces it.
    steps, colds = zip(*r.cold_losses, strict=True)
    assert steps == (0, 4, 8, 12)
    assert r.best_step == steps[int(np.argmin(colds))]
    assert abs(r.loss_after - min(colds)) <= 1e-4 * min(colds)
    # Judged by fresh cold solves, not by the warm-started losses that were optimised.
    assert r.loss_after < 0.8 * r.loss_before
    assert r.d0_change > 0
    # The map did not collapse to the uniform one (which would trivially equalise the images).
    assert r.gamma_max_after > 2.0
    plot_toy(r, str(tmp_path / "toy.png"))
    assert (tmp_path / "toy.png").stat().st_size > 10_000
