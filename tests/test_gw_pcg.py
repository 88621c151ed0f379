"""The GW backward's Schur systems: the first is factorised, the later ones are solved by CG
preconditioned with that factor (gwcnn_repro/gw/_implicit.py). The gradients must equal those
of a direct solve at every step."""

from __future__ import annotations

import pytest
import torch
from test_gw_solver import rand_measure, rand_metric

from gwcnn_repro.gw import GWSettings, _implicit, gw_solve, make_grid_metric
from gwcnn_repro.gw._implicit import _pcg

# float64: CG stops at 100·eps relative residual, so PCG and direct gradients agree to ~1e-12
# relative; 1e-9 leaves room for the cond(S) ~ 1e2–1e4 amplification.
FLOAT64_PCG_VS_DIRECT_RTOL = 1e-9
# float32: both solves err against float64 by the float32 pipeline's own error (2e-6..4e-4);
# the PCG gradient may be at most twice as far from the float64 one as the direct gradient,
# plus 1e-5 of its norm.
FLOAT32_ERROR_FACTOR, FLOAT32_ERROR_FLOOR = 2.0, 1e-5


@pytest.fixture(autouse=True)
def pcg_on(monkeypatch):
    """The path is on by default (_implicit.PCG_ENABLED); these tests make sure of it."""
    monkeypatch.setattr(_implicit, "PCG_ENABLED", True)


def test_pcg_is_on_by_default(monkeypatch):
    monkeypatch.undo()
    assert _implicit.PCG_ENABLED is True


def grads(D0, D, mu0, mu, w, mask=None, n_iter=None, n_iter_grad=None, **settings):
    """Gradients in D0, D, mu; ``settings``: GWSettings fields (alpha, sinkhorn_tol, ...)."""
    D0 = D0.clone().requires_grad_()
    D = D.clone().requires_grad_()
    mu = mu.clone().requires_grad_()
    sol = gw_solve(D0, D, mu0, mu, GWSettings(**settings), n_iter=n_iter,
                   n_iter_grad=n_iter_grad, mask=mask)
    (sol.plan * w).sum().backward()
    return D0.grad, D.grad, mu.grad


def direct_only(monkeypatch):
    monkeypatch.setattr(_implicit, "_pcg", lambda *a, **k: None)


def reset_stats():
    _implicit.SOLVE_STATS.__init__()
    return _implicit.SOLVE_STATS


@pytest.mark.parametrize("M,N", [(16, 12), (12, 16)])  # both Schur-complement sides
def test_pcg_gradients_equal_direct_float64(M, N, monkeypatch):
    D0, D = rand_metric(M, 2, 0), rand_metric(N, 3, 1)
    mu0, mu = rand_measure(M, 2), rand_measure(N, 3)
    w = torch.randn(M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    kw = dict(alpha=0.02, n_iter=30, n_iter_grad=5, sinkhorn_tol=1e-13, sinkhorn_max_iter=100_000)
    stats = reset_stats()
    g_pcg = grads(D0, D, mu0, mu, w, **kw)
    assert stats.direct == 1 and stats.pcg == 4 and stats.fallback == 0  # 5 systems
    direct_only(monkeypatch)
    stats = reset_stats()
    g_dir = grads(D0, D, mu0, mu, w, **kw)
    assert stats.direct == 5 and stats.pcg == 0
    for a, b in zip(g_pcg, g_dir, strict=True):
        assert torch.allclose(a, b, rtol=FLOAT64_PCG_VS_DIRECT_RTOL, atol=1e-14 * b.abs().max())


def test_pcg_with_padding_masks_equals_direct(monkeypatch):
    """A padded batch: the implicit matvec must reproduce S's identity rows and masked ridge."""
    M, N = 16, 14
    D0 = rand_metric(M, 2, 10)
    D = torch.stack([rand_metric(N, 3, 11), rand_metric(N, 3, 12)])
    mask = torch.ones(2, N, dtype=torch.bool)
    mask[1, 10:] = False
    D[1, 10:, :] = 0.0
    D[1, :, 10:] = 0.0
    mu = torch.stack([rand_measure(N, 13), torch.cat([rand_measure(10, 14), torch.zeros(4,
                      dtype=torch.float64)])])
    mu0 = rand_measure(M, 15)
    w = torch.randn(2, M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(16))
    kw = dict(alpha=0.02, n_iter=25, n_iter_grad=4, sinkhorn_tol=1e-13, sinkhorn_max_iter=100_000)
    stats = reset_stats()
    g_pcg = grads(D0, D, mu0, mu, w, mask=mask, **kw)
    assert stats.pcg == 3 and stats.fallback == 0
    direct_only(monkeypatch)
    g_dir = grads(D0, D, mu0, mu, w, mask=mask, **kw)
    for a, b in zip(g_pcg, g_dir, strict=True):
        a, b = a.nan_to_num(), b.nan_to_num()
        assert torch.allclose(a, b, rtol=FLOAT64_PCG_VS_DIRECT_RTOL, atol=1e-14 * b.abs().max())


def test_pcg_float32_is_as_accurate_as_the_direct_solve(monkeypatch):
    """At the layer's sizes' shape (a distorted grid, float32), PCG loses nothing against the
    direct float32 solve, both measured against the float64 gradient."""
    D0 = make_grid_metric(8, "distorted").double()
    M, N = D0.shape[0], 80
    D, mu0, mu = rand_metric(N, 3, 20), torch.full((M,), 1.0 / M, dtype=torch.float64), \
        rand_measure(N, 21)
    w = torch.randn(M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(22))
    kw = dict(alpha=0.005, n_iter=50, n_iter_grad=5)
    g64 = grads(D0, D, mu0, mu, w, sinkhorn_tol=1e-12, sinkhorn_max_iter=100_000, **kw)[0]
    args32 = (D0.float(), D.float(), mu0.float(), mu.float(), w.float())
    stats = reset_stats()
    g_pcg = grads(*args32, **kw)[0].double()
    assert stats.pcg == 4
    direct_only(monkeypatch)
    g_dir = grads(*args32, **kw)[0].double()
    err_pcg, err_dir = (g_pcg - g64).norm(), (g_dir - g64).norm()
    assert err_pcg <= FLOAT32_ERROR_FACTOR * err_dir + FLOAT32_ERROR_FLOOR * g64.norm()


def test_pcg_gives_up_on_a_poor_preconditioner_and_converges_with_a_good_one():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(1, 30, 30, generator=g, dtype=torch.float64)
    S = A @ A.transpose(1, 2) + 0.01 * torch.eye(30, dtype=torch.float64)  # cond ~ 1e5
    r = torch.randn(1, 30, generator=g, dtype=torch.float64)
    z_true = torch.linalg.solve(S, r)

    def matvec(v):
        return (S @ v[:, :, None])[:, :, 0]

    poor = torch.eye(30, dtype=torch.float64)[None]  # no preconditioning
    assert _pcg(matvec, r, poor, 1e-12, max_iter=2) is None
    near = torch.linalg.cholesky(1.01 * S + 1e-3 * torch.eye(30, dtype=torch.float64))
    z = _pcg(matvec, r, near, 1e-12, max_iter=25)
    assert z is not None and torch.allclose(z, z_true, rtol=1e-8)
