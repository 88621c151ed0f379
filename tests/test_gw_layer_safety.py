"""Issue 6: the layer is safe to train on. Warm starts never reach the wrong problem, the store
travels with the module, cold solves differentiate only their last iterations, non-converged
solves are reported, and finite differences through the layer match on a real mesh."""

from __future__ import annotations

import io
import logging

import pytest
import torch

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw import GWSettings, MetricAlignment, WarmStart, gw_solve
from gwcnn_repro.gw._solver import saved_couplings

# A cold solve reproduced by the layer, both in float64 at a tight Sinkhorn tolerance: only
# rounding separates them.
SAME_SOLVE_ATOL = 1e-10
TIGHT = dict(sinkhorn_tol=1e-13, sinkhorn_max_iter=100_000)


def cloud_problem(N: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, 3, generator=g, dtype=dtype) * torch.tensor([3.0, 1.0, 0.5], dtype=dtype)
    D = torch.cdist(X, X)
    mu = torch.rand(N, generator=g, dtype=dtype) + 0.5
    f = torch.randn(N, 2, generator=g, dtype=dtype)
    return (D / D.max())[None], (mu / mu.sum())[None], f[None]


def small_layer(grid_size: int = 4, store_backing: str = "memory", store_dir=None,
                **settings) -> MetricAlignment:
    """A float64 layer at a tight tolerance; ``settings``: GWSettings fields to change."""
    args = dict(alpha=0.02, n_iter_warm=3, n_iter_cold=30, store_dtype="float64", **TIGHT)
    args.update(settings)
    return MetricAlignment(GWSettings(**args), grid_size=grid_size, store_backing=store_backing,
                           store_dir=store_dir).double()


def test_same_id_other_shape_starts_cold():
    """Before fingerprints, shape B under A's id got 3 warm iterations from A's map; measured
    here that left its image far from B's own cold image. Now it is solved cold."""
    DA, muA, fA = cloud_problem(30, 0)
    DB, muB, fB = cloud_problem(30, 1)
    layer = small_layer()
    layer(DA, muA, fA, shape_ids=["T0"])
    with torch.no_grad():
        img = layer(DB, muB, fB, shape_ids=["T0"])
    assert layer.stats["stale"] == 1 and layer.stats["cold"] == 2 and layer.stats["warm"] == 0
    cold = small_layer()(DB, muB, fB)
    assert torch.allclose(img, cold, atol=SAME_SOLVE_ATOL)


def test_fingerprint_separates_problems_on_the_same_points():
    """Euclidean and geodesic D of one point set (Table 3's ablation) share an id but not a
    fingerprint: the second is cold. The same D again is warm."""
    D, mu, f = cloud_problem(25, 2)
    D2 = D.sqrt() / D.sqrt().max()  # another metric on the same points
    layer = small_layer()
    layer(D, mu, f, shape_ids=["s"])
    layer(D2, mu, f, shape_ids=["s"])
    assert (layer.stats["cold"], layer.stats["stale"]) == (2, 1)
    layer(D2, mu, f, shape_ids=["s"])
    assert layer.stats["warm"] == 1
    # Explicit fingerprints (a dataset's cache keys) take precedence over hashing D and mu.
    layer(D2, mu, f, shape_ids=["s"], fingerprints=["key-1"])
    layer(D2, mu, f, shape_ids=["s"], fingerprints=["key-1"])
    assert (layer.stats["cold"], layer.stats["warm"]) == (3, 2)


def test_store_is_in_state_dict_and_resumes_warm():
    D, mu, f = cloud_problem(20, 3)
    layer = small_layer()
    layer(D, mu, f, shape_ids=["a"])
    buf = io.BytesIO()
    torch.save(layer.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    resumed = small_layer()
    resumed.load_state_dict(state)
    assert len(resumed.store) == 1
    with torch.no_grad():
        img_resumed = resumed(D, mu, f, shape_ids=["a"])
        img_orig = layer(D, mu, f, shape_ids=["a"])
    assert resumed.stats["warm"] == 1 and resumed.stats["cold"] == 0
    assert torch.allclose(img_resumed, img_orig, atol=SAME_SOLVE_ATOL)
    # A store saved with other layer settings (here alpha) is refused, not silently used.
    with pytest.raises(GWInputError, match="settings"):
        small_layer(alpha=0.05).load_state_dict(state)


def test_store_moves_with_the_module():
    D, mu, f = cloud_problem(12, 4)
    layer = small_layer()
    layer(D, mu, f, shape_ids=["a"])
    layer.to("meta")
    entry = layer.store._entries["a"]
    assert layer.store.device.type == "meta" and entry.gamma.device.type == "meta"
    assert entry.gamma.dtype == torch.float64  # a move keeps the store's dtype


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_store_follows_layer_to_cuda():
    D, mu, f = cloud_problem(12, 4, torch.float32)
    layer = MetricAlignment(GWSettings(alpha=0.02, n_iter_cold=10), grid_size=4).cuda()
    layer(D.cuda(), mu.cuda(), f.cuda(), shape_ids=["a"])
    assert layer.store._entries["a"].gamma.is_cuda
    layer.cpu()
    assert layer.store._entries["a"].gamma.device.type == "cpu"


def test_twin_shares_metric_store_and_stats():
    D, mu, f = cloud_problem(15, 5)
    a = small_layer()
    b = a.twin()
    a(D, mu, f, shape_ids=["x"])
    b(D, mu, f, shape_ids=["x"])
    assert b.metric is a.metric and a.stats["warm"] == 1
    assert list(dict(b.named_parameters())) == ["metric.W"]
    assert b.get_extra_state() == {}  # only the owner checkpoints the shared store


def test_cold_solve_differentiates_only_its_last_iterations():
    """By default (n_iter_grad None) a cold solve keeps n_iter_warm + 1 couplings (it kept
    n_iter_cold + 1 before), and its gradient equals that of n_iter_warm warm iterations from the
    detached (n_iter_cold − n_iter_warm)-th iterate: the paper's warm-start gradient."""
    D, mu, f = cloud_problem(20, 6)
    n_iter, n_cold = 3, 12
    layer = small_layer(n_iter_warm=n_iter, n_iter_cold=n_cold)
    img = layer(D, mu, f)
    assert len(saved_couplings(img)) == n_iter + 1
    (img**2).sum().backward()
    g_last = layer.metric.W.grad.clone()

    full = small_layer(n_iter_warm=n_iter, n_iter_cold=n_cold, n_iter_grad=n_cold)
    img_full = full(D, mu, f)
    assert len(saved_couplings(img_full)) == n_cold + 1
    assert torch.allclose(img, img_full, atol=SAME_SOLVE_ATOL)  # same forward

    # Reference: no-grad prefix, then a differentiated warm start.
    ref = small_layer(n_iter_warm=n_iter, n_iter_cold=n_cold)
    D0 = ref.metric()
    mu0 = torch.full((16,), 1 / 16, dtype=torch.float64)
    with torch.no_grad():
        pre = gw_solve(D0, D, mu0, mu, ref.settings, n_iter=n_cold - n_iter)
    sol = gw_solve(D0, D, mu0, mu, ref.settings, n_iter=n_iter, init=WarmStart(pre.gamma))
    cells = torch.bmm(sol.gamma, mu[:, :, None] * f)
    (cells**2).sum().backward()
    assert g_last.abs().max() > 1e-6
    assert torch.allclose(g_last, ref.metric.W.grad, atol=1e-9, rtol=1e-7)


def test_non_converged_solve_is_logged_and_counted(caplog):
    D, mu, f = cloud_problem(20, 7, torch.float32)
    layer = MetricAlignment(GWSettings(n_iter_cold=3, sinkhorn_max_iter=2), grid_size=4)
    with caplog.at_level(logging.WARNING, logger="gwcnn_repro.gw.layer"):
        layer(D, mu, f, shape_ids=["T42"])
    assert layer.stats["not_converged"] == 1
    assert any("T42" in r.getMessage() and "did not converge" in r.getMessage()
               for r in caplog.records)
    ok = MetricAlignment(GWSettings(alpha=0.05, n_iter_cold=3), grid_size=4)
    ok(D, mu, f, shape_ids=["T42"])
    assert ok.stats["not_converged"] == 0


def test_images_sum_is_blind_to_d0_but_squares_are_not():
    """The old README quick start backpropagated images.sum(): Σ_cells Γ·diag(μ)·f = M·Σμf for
    every D0 (Γᵀμ0 = 1), so its gradient is rounding noise. (images**2).sum() depends on D0."""
    D, mu, f = cloud_problem(20, 8)
    layer = small_layer()
    layer(D, mu, f).sum().backward()
    g_sum = layer.metric.W.grad.abs().max()
    layer.metric.W.grad = None
    (layer(D, mu, f) ** 2).sum().backward()
    g_sq = layer.metric.W.grad.abs().max()
    assert g_sum < 1e-9 * g_sq


@pytest.mark.slow
def test_finite_differences_through_the_layer_on_a_real_mesh_from_a_warm_start(shrec_dir):
    """Directional derivative of a loss through the layer, from a warm start on a real SHREC'11
    mesh, in float64 at Sinkhorn tolerance 1e-13, against central finite differences.

    At the default tolerance 1e-6 a warm projection stops after 1–2 Sinkhorn steps, so each
    forward is a slightly different function of D0 and the finite differences of that noisy
    function disagreed with the implicit gradient (which assumes converged projections) by
    12–65 % when measured; a converged forward is what the implicit gradient differentiates.
    """
    from gwcnn_repro.geometry import prepare_shape

    path = sorted(shrec_dir.glob("*/train/*.obj"))[0]
    s = prepare_shape(path, n_points=40, features=("cf",))
    D = torch.as_tensor(s.D)[None]
    mu = torch.as_tensor(s.mu)[None]
    f = torch.as_tensor((s.features - s.features.mean()) / s.features.std())[None]
    layer = small_layer(grid_size=5, alpha=0.01, n_iter_warm=5, n_iter_cold=40)
    with torch.no_grad():
        layer(D, mu, f, shape_ids=["real"])  # fill the store: the next calls are warm
    snapshot = layer.store.state_dict()
    W0 = layer.metric.W.detach().clone()
    direction = torch.randn(W0.shape, generator=torch.Generator().manual_seed(0),
                            dtype=torch.float64)

    def loss_at(W: torch.Tensor) -> torch.Tensor:
        layer.store.load_state_dict(snapshot)  # every evaluation starts from the same map
        with torch.no_grad():
            layer.metric.W.copy_(W)
        return (layer(D, mu, f, shape_ids=["real"]) ** 2).sum()

    def value_at(W: torch.Tensor) -> float:
        return float(loss_at(W).detach())

    layer.metric.W.grad = None
    loss_at(W0).backward()
    analytic = float((layer.metric.W.grad * direction).sum())
    eps = 1e-6
    fd = (value_at(W0 + eps * direction) - value_at(W0 - eps * direction)) / (2 * eps)
    assert layer.stats["warm"] >= 3 and layer.stats["cold"] == 1
    # Central differences at eps 1e-6 are accurate to ~1e-9 relative on this smooth loss; the
    # forward's own convergence error (1e-13, amplified by 1/alpha) stays far below 1e-6.
    assert abs(analytic) > 1e-3
    assert abs(fd - analytic) <= 1e-6 * abs(analytic), (fd, analytic)


def test_cold_path_memory_shrinks_with_batch():
    """By default a cold batch keeps (n_iter_warm+1)·B·M·N floats for the backward."""
    D1, mu1, f1 = cloud_problem(16, 9)
    D2, mu2, f2 = cloud_problem(16, 10)
    D, mu, f = torch.cat([D1, D2]), torch.cat([mu1, mu2]), torch.cat([f1, f2])
    layer = small_layer(n_iter_warm=2, n_iter_cold=10)
    kept = sum(t.numel() for t in saved_couplings(layer(D, mu, f)))
    assert kept == 3 * 2 * 16 * 16  # n_iter_grad=10 would keep 11 · 2 · 16 · 16
