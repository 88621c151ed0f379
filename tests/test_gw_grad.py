"""Gradients of Γ(D0, D): implicit backward against finite differences and the unrolled
autograd reference, in float64 on tiny problems, including the edge cases."""

from __future__ import annotations

import pytest
import torch

from gwcnn_repro.gw import GWSettings, gw_solve, make_grid_metric
from gwcnn_repro.gw._solver import saved_couplings

# Central differences with eps = 1e-6 on a function with O(1) second derivatives are accurate to
# ~1e-10 absolute, but the forward is only converged to the Sinkhorn tolerance 1e-14 amplified by
# 1/alpha over a few outer steps; 1e-5 absolute and 1e-4 relative leave room for that.
GRADCHECK = dict(eps=1e-6, atol=1e-5, rtol=1e-4)
# Implicit and unrolled gradients differ only by the unrolled run's convergence error.
IMPLICIT_VS_UNROLLED_ATOL = 1e-9

SOLVE = dict(sinkhorn_tol=1e-14, sinkhorn_max_iter=200_000)


def tight(**kw) -> GWSettings:
    """Settings converged far below the gradient checks' tolerances (``kw``: alpha, eta)."""
    return GWSettings(**SOLVE, **kw)


def rand_metric(n: int, dim: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, dim, generator=g, dtype=torch.float64)
    D = torch.cdist(X, X)
    return D / D.max()


def rand_measure(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mu = torch.rand(n, generator=g, dtype=torch.float64) + 0.3
    return mu / mu.sum()


def loss_fn(M, N, mu0, mu, weights, n_iter, **kw):
    def f(D0, D):
        return (gw_solve(D0, D, mu0, mu, tight(**kw), n_iter=n_iter).gamma * weights).sum()

    return f


@pytest.mark.parametrize("M,N", [(7, 5), (5, 8), (6, 6)])  # both Schur-complement sides
@pytest.mark.parametrize("eta", [1.0, 0.6])
def test_gradcheck_implicit(M, N, eta):
    D0 = rand_metric(M, 2, 0).requires_grad_()
    D = rand_metric(N, 3, 1).requires_grad_()
    mu0, mu = rand_measure(M, 2), rand_measure(N, 3)
    w = torch.randn(M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    f = loss_fn(M, N, mu0, mu, w, alpha=0.05, n_iter=4, eta=eta)
    assert torch.autograd.gradcheck(f, (D0, D), **GRADCHECK)


@pytest.mark.parametrize("alpha", [1e-3, 1e-2, 1.0])
def test_gradcheck_across_alpha(alpha):
    M, N = 6, 5
    D0 = rand_metric(M, 2, 5).requires_grad_()
    D = rand_metric(N, 3, 6)
    mu0, mu = rand_measure(M, 7), rand_measure(N, 8)
    w = torch.randn(M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    f = loss_fn(M, N, mu0, mu, w, alpha=alpha, n_iter=3)
    assert torch.autograd.gradcheck(lambda d0: f(d0, D), (D0,), **GRADCHECK)


def test_gradcheck_with_ties_in_d0():
    D0 = make_grid_metric(3, "regular", dtype=torch.float64).requires_grad_()
    D = rand_metric(5, 3, 1)
    mu0, mu = torch.full((9,), 1 / 9, dtype=torch.float64), rand_measure(5, 2)
    w = torch.randn(9, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    f = loss_fn(9, 5, mu0, mu, w, alpha=0.05, n_iter=3)
    assert torch.autograd.gradcheck(lambda d0: f(d0, D), (D0,), **GRADCHECK)


def test_gradcheck_single_point():
    """N = 1: Γ ≡ 1 whatever D0 is, so the gradient must be exactly zero (not NaN)."""
    D0 = rand_metric(4, 2, 0).requires_grad_()
    D = torch.zeros(1, 1, dtype=torch.float64)
    mu0, mu = torch.full((4,), 0.25, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
    g = gw_solve(D0, D, mu0, mu, GWSettings(alpha=0.05), n_iter=3).gamma
    (grad,) = torch.autograd.grad((g * torch.arange(4.0, dtype=torch.float64)[:, None]).sum(), D0)
    assert torch.isfinite(grad).all() and grad.abs().max() < 1e-12


@pytest.mark.parametrize("eta", [1.0, 0.5])
def test_implicit_equals_unrolled(eta):
    M, N = 9, 7
    D0 = rand_metric(M, 2, 10).requires_grad_()
    D = rand_metric(N, 3, 11).requires_grad_()
    mu0, mu = rand_measure(M, 12), rand_measure(N, 13)
    w = torch.randn(M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(14))
    grads = {}
    for mode in ("implicit", "unrolled"):
        sol = gw_solve(D0, D, mu0, mu, tight(alpha=0.02, eta=eta), n_iter=5, backward=mode)
        L = (sol.gamma * w).sum()
        grads[mode] = torch.autograd.grad(L, (D0, D))
    for gi, gu in zip(grads["implicit"], grads["unrolled"], strict=True):
        assert gi.abs().max() > 1e-3  # a real signal, not two zeros agreeing
        assert torch.allclose(gi, gu, atol=IMPLICIT_VS_UNROLLED_ATOL, rtol=0)


def test_batched_gradient_with_shared_d0_and_padding():
    """A shared D0 receives the sum of per-shape gradients; padding contributes nothing."""
    M = 9
    D0 = make_grid_metric(3, "distorted", dtype=torch.float64).requires_grad_()
    mu0 = torch.full((M,), 1 / M, dtype=torch.float64)
    sizes, Nmax = [6, 4], 6
    D = torch.zeros(2, Nmax, Nmax, dtype=torch.float64)
    mu = torch.zeros(2, Nmax, dtype=torch.float64)
    mask = torch.zeros(2, Nmax, dtype=torch.bool)
    w = torch.randn(2, M, Nmax, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    expected = torch.zeros_like(D0)
    for i, n in enumerate(sizes):
        Di, mui = rand_metric(n, 3, i), rand_measure(n, 5 + i)
        D[i, :n, :n], mu[i, :n], mask[i, :n] = Di, mui, True
        L = (gw_solve(D0, Di, mu0, mui, tight(alpha=0.05), n_iter=3).gamma * w[i, :, :n]).sum()
        expected += torch.autograd.grad(L, D0)[0]
    L = (gw_solve(D0, D, mu0, mu, tight(alpha=0.05), n_iter=3, mask=mask).gamma * w).sum()
    (got,) = torch.autograd.grad(L, D0)
    assert torch.allclose(got, expected, atol=1e-10)


def test_float32_gradient_is_finite_at_paper_alpha():
    D0 = make_grid_metric(8).requires_grad_()
    X = torch.rand(60, 3, generator=torch.Generator().manual_seed(0))
    D = torch.cdist(X, X)
    D = D / D.max()
    mu0, mu = torch.full((64,), 1 / 64), torch.full((60,), 1 / 60)
    g = gw_solve(D0, D, mu0, mu, n_iter=5).gamma
    (grad,) = torch.autograd.grad(g[:10].sum() - g[10:20].sum(), D0)
    assert torch.isfinite(grad).all() and grad.abs().max() > 0


@pytest.mark.parametrize("eta", [1.0, 0.6])
@pytest.mark.parametrize("M,N", [(6, 5), (4, 7)])
def test_gradcheck_measures_through_softmax(eta, M, N):
    """mu and mu0 as softmax(logits): every perturbation keeps both masses at 1, the only
    feasible directions, where the implicit gradient in the measures is exact."""
    D0, D = rand_metric(M, 2, 20), rand_metric(N, 3, 21)
    g = torch.Generator().manual_seed(22)
    th0 = torch.randn(M, dtype=torch.float64, generator=g).requires_grad_()
    th = torch.randn(N, dtype=torch.float64, generator=g).requires_grad_()
    w = torch.randn(M, N, dtype=torch.float64, generator=g)

    def f(th0, th):
        mu0, mu = torch.softmax(th0, 0), torch.softmax(th, 0)
        sol = gw_solve(D0, D, mu0, mu, tight(alpha=0.05, eta=eta), n_iter=4)
        return (sol.gamma * w).sum()

    assert torch.autograd.gradcheck(f, (th0, th), **GRADCHECK)


def test_measure_gradient_implicit_equals_unrolled_and_padding_is_inert():
    M, Nmax, n = 8, 7, 5
    D0, Dn = rand_metric(M, 2, 30), rand_metric(n, 3, 31)
    g = torch.Generator().manual_seed(3)
    th_n = torch.randn(n, dtype=torch.float64, generator=g)
    w = torch.randn(M, Nmax, dtype=torch.float64, generator=g)
    mu0 = torch.full((M,), 1 / M, dtype=torch.float64)
    kw = dict(settings=tight(alpha=0.05, eta=0.7), n_iter=3)

    def grad_unpadded(mode):
        th = th_n.clone().requires_grad_()
        sol = gw_solve(D0, Dn, mu0, torch.softmax(th, 0), backward=mode, **kw)
        return torch.autograd.grad((sol.gamma * w[:, :n]).sum(), th)[0]

    implicit, unrolled = grad_unpadded("implicit"), grad_unpadded("unrolled")
    assert implicit.abs().max() > 1e-3
    assert torch.allclose(implicit, unrolled, atol=IMPLICIT_VS_UNROLLED_ATOL)

    # The same shape padded to Nmax inside a batch: same gradient on its points.
    D = torch.zeros(1, Nmax, Nmax, dtype=torch.float64)
    D[0, :n, :n] = Dn
    mask = torch.zeros(1, Nmax, dtype=torch.bool)
    mask[0, :n] = True
    th = th_n.clone().requires_grad_()
    mu = torch.zeros(1, Nmax, dtype=torch.float64)
    mu = mu.index_put((torch.zeros(n, dtype=torch.long), torch.arange(n)), torch.softmax(th, 0))
    sol = gw_solve(D0, D, mu0, mu, mask=mask, **kw)
    (padded,) = torch.autograd.grad((sol.gamma * w).sum(), th)
    assert torch.allclose(padded, implicit, atol=1e-10)


def test_float32_gradient_matches_float64():
    """The default float32 path (float32 Schur solve) against a float64 run of the same problem.

    float32 rounding of A = D0·T·D/alpha (entries up to 1/alpha = 200) perturbs the map by
    ~1e-5 relative and the gradient a little more; measured 2e-6..4e-4 on SHREC'11 at N = 1000.
    """
    F32_GRAD_RTOL = 2e-3
    D0 = make_grid_metric(8, dtype=torch.float64)
    X = torch.rand(60, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    D = torch.cdist(X, X)
    D = D / D.max()
    mu0, mu = torch.full((64,), 1 / 64, dtype=torch.float64), rand_measure(60, 1)
    w = torch.randn(64, 60, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    grads = []
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
        D0g = D0.to(dtype).clone().requires_grad_()
        g = gw_solve(
            D0g, D.to(dtype), mu0.to(dtype), mu.to(dtype), GWSettings(sinkhorn_tol=tol), n_iter=5
        ).gamma
        (g * w.to(dtype)).sum().backward()
        grads.append(D0g.grad.double())
    rel = (grads[1] - grads[0]).norm() / grads[0].norm()
    assert rel < F32_GRAD_RTOL


def test_implicit_backward_stores_only_the_outer_couplings():
    """Memory O(I·M·N): the backward keeps T^0..T^I and nothing from the Sinkhorn iterations,
    whereas the unrolled reference saves tensors for every inner iteration."""
    M, N, n_iter = 9, 7, 4
    D0 = rand_metric(M, 2, 40).requires_grad_()
    D, mu0, mu = rand_metric(N, 3, 41), rand_measure(M, 42), rand_measure(N, 43)

    gamma = gw_solve(D0, D, mu0, mu, tight(alpha=0.05), n_iter=n_iter).gamma
    Ts = saved_couplings(gamma)
    assert len(Ts) == n_iter + 1 and all(t.shape == (1, M, N) for t in Ts)

    saved = []
    with torch.autograd.graph.saved_tensors_hooks(
        lambda t: saved.append(t.numel()) or t, lambda t: t
    ):
        sol = gw_solve(D0, D, mu0, mu, tight(alpha=0.05), n_iter=n_iter, backward="unrolled")
    # At least one (M,N) tensor per inner iteration, several times the implicit mode's I + 1.
    assert sum(saved) >= sum(sol.inner_iters) * M * N > 5 * (n_iter + 1) * M * N
