"""Grids, D4, the learnable metric and the MetricAlignment layer."""

from __future__ import annotations

import pytest
import torch

from gwcnn_repro.errors import GWInputError, SettingError
from gwcnn_repro.gw import (
    GWSettings,
    LearnableMetric,
    MetricAlignment,
    apply_d4,
    d4_orbit,
    grid_points,
    make_grid_metric,
)
from gwcnn_repro.gw.grid import d4_cell_permutation


def shape_batch(B: int, N: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(B, N, 3, generator=g)
    D = torch.cdist(X, X)
    D = D / D.amax(dim=(1, 2), keepdim=True)
    mu = torch.full((B, N), 1.0 / N)
    f = torch.randn(B, N, 2, generator=g)
    return D, mu, f


def test_distorted_grid_formula():
    k = 5
    reg = grid_points(k, dtype=torch.float64)
    dis = grid_points(k, (1.1, 1.2), dtype=torch.float64)
    x, y = reg[:, 0], reg[:, 1]
    assert torch.allclose(dis[:, 0], x * (1 + 0.1 * y))
    assert torch.allclose(dis[:, 1], y * (1 + 0.2 * x))
    # Row-major layout: cell r*k + c has x from c and y from r.
    assert torch.allclose(reg[1 * k + 3], torch.tensor([0.75, 0.25], dtype=torch.float64))
    D0 = make_grid_metric(k, "distorted", dtype=torch.float64)
    assert D0.max() == 1 and torch.equal(D0, D0.T) and (D0.diagonal() == 0).all()


def test_d4_is_a_group_of_eight_that_fixes_the_regular_grid_only():
    k = 6
    img = torch.arange(k * k, dtype=torch.float32).reshape(k, k)
    orbit = d4_orbit(img)
    assert orbit.shape == (8, k, k)
    assert len({tuple(o.reshape(-1).tolist()) for o in orbit}) == 8
    # Closure: composing two elements gives an element of the orbit.
    for g in range(8):
        for h in range(8):
            comp = apply_d4(apply_d4(img, g), h).reshape(-1)
            assert any(torch.equal(comp, o.reshape(-1)) for o in orbit)
    reg, dis = make_grid_metric(k, "regular"), make_grid_metric(k, "distorted")
    moved = 0
    for g in range(8):
        p = d4_cell_permutation(k, g)
        assert torch.allclose(reg[p][:, p], reg, atol=1e-6)  # D4 is an isometry of the grid
        moved += not torch.allclose(dis[p][:, p], dis, atol=1e-3)
    assert moved == 7  # ...and the distortion breaks every non-trivial one (paper §4)


def test_learnable_metric_init_and_constraints_after_a_step():
    D0 = make_grid_metric(4, "distorted", dtype=torch.float64)
    metric = LearnableMetric(D0)
    assert torch.allclose(metric(), D0, atol=1e-12)
    opt = torch.optim.SGD(metric.parameters(), lr=5.0)
    target = torch.randn(16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (metric() * target).sum().backward()
    opt.step()
    out = metric()
    assert not torch.allclose(out, D0, atol=1e-3)
    assert torch.equal(out, out.T) and (out >= 0).all() and (out.diagonal() == 0).all()


def test_learnable_metric_rejects_bad_init():
    with pytest.raises(GWInputError, match="symmetric"):
        LearnableMetric(torch.tensor([[0.0, 1.0], [2.0, 0.0]]))
    with pytest.raises(GWInputError, match="positive"):
        LearnableMetric(torch.zeros(3, 3))


def test_constant_descriptor_gives_constant_image():
    D, mu, _ = shape_batch(2, 40)
    f = torch.full((2, 40, 1), 3.5)
    layer = MetricAlignment(GWSettings(n_iter_cold=10, alpha=0.01), grid_size=6)
    img = layer(D, mu, f)
    assert img.shape == (2, 1, 6, 6)
    assert torch.allclose(img, torch.full_like(img, 3.5), atol=1e-4)  # Γμ = 1


def test_layer_output_equals_gamma_mu_f_and_warm_starts_per_id():
    D, mu, f = shape_batch(3, 30)
    layer = MetricAlignment(GWSettings(n_iter_warm=3, n_iter_cold=15, alpha=0.02), grid_size=5)
    img = layer(D, mu, f, shape_ids=["a", "b", "c"])
    gamma = layer.solve(D, mu)  # no ids: a fresh cold solve, same as the first call
    expected = torch.bmm(gamma, mu[:, :, None] * f).transpose(1, 2).reshape(3, 2, 5, 5)
    assert torch.allclose(img, expected, atol=1e-5)
    # Second call: "a" and "c" are warm (3 outer iterations), "z" is new (15).
    layer(D[[0, 2, 1]], mu[[0, 2, 1]], f[[0, 2, 1]], shape_ids=["a", "c", "z"])
    outer = sorted(s.n_outer for s in layer.last_solutions)
    assert outer == [3, 15]
    assert sorted(s.gamma.shape[0] for s in layer.last_solutions) == [1, 2]


def test_layer_gradient_reaches_metric_and_respects_mask():
    D, mu, f = shape_batch(2, 20)
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1, 12:] = False
    mu[1] = torch.where(mask[1], torch.full((20,), 1 / 12), torch.zeros(20))
    f[1, 12:] = float("nan")  # junk in the padding must not reach the output
    layer = MetricAlignment(GWSettings(n_iter_cold=5, alpha=0.02), grid_size=4)
    img = layer(D, mu, f, mask=mask)
    assert torch.isfinite(img).all()
    img.square().sum().backward()
    grad = layer.metric.W.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().max() > 0


def test_layer_follows_input_dtype():
    D, mu, f = shape_batch(1, 10)
    layer = MetricAlignment(GWSettings(n_iter_cold=3, alpha=0.05), grid_size=3)
    img = layer(D.double(), mu.double(), f.double())
    assert img.dtype == torch.float64


def test_layer_rejects_bad_shapes():
    D, mu, f = shape_batch(2, 10)
    layer = MetricAlignment(grid_size=3)
    with pytest.raises(GWInputError, match="f must be"):
        layer(D, mu, f[:, :5])
    with pytest.raises(GWInputError, match="shape ids"):
        layer(D, mu, f, shape_ids=["only-one"])


def test_store_dtype_comes_from_the_settings():
    assert MetricAlignment(grid_size=3).store_dtype == torch.float16
    layer = MetricAlignment(GWSettings(store_dtype="float32"), grid_size=3)
    assert layer.store_dtype == torch.float32 and layer.settings.store_dtype == "float32"
    with pytest.raises(SettingError, match="store_dtype"):
        GWSettings(store_dtype="float17")
    with pytest.raises(GWInputError, match="settings must be a GWSettings"):
        MetricAlignment({"alpha": 0.01}, grid_size=3)


def test_fingerprint_tag_follows_the_settings_key_and_the_grid():
    """The warm-start tag is one derivation from settings.key() and the grid: it changes with
    anything that changes Γ and ignores what does not (the backward's n_iter_grad, the store
    dtype)."""
    tag = MetricAlignment(grid_size=3)._settings_tag
    same = [GWSettings(n_iter_grad=50), GWSettings(store_dtype="float32")]
    assert all(MetricAlignment(s, grid_size=3)._settings_tag == tag for s in same)
    other = [MetricAlignment(GWSettings(alpha=0.01), grid_size=3),
             MetricAlignment(GWSettings(n_iter_warm=4), grid_size=3),
             MetricAlignment(GWSettings(d_rank=16), grid_size=3),
             MetricAlignment(grid_size=4),
             MetricAlignment(grid_size=3, grid="regular"),
             MetricAlignment(grid_size=3, distortion=(1.2, 1.1))]
    tags = {layer._settings_tag for layer in other}
    assert tag not in tags and len(tags) == len(other)
