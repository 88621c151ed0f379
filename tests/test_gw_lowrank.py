"""Factored metrics in the GW products (issue 16): D ≈ U·diag(s)·Uᵀ, a fixed D0 ≈ U0·diag(s0)·U0ᵀ.

The factored solve must be the dense solve of the matrix the factors stand for (to rounding),
its gradient in a dense D0 exact for that problem (gradcheck), padded batches mixing ranks inert,
and on real SHREC'11 shapes the factored map must stay within the rank's error of the exact one.
"""

from __future__ import annotations

import pytest
import torch
from test_gw_grad import GRADCHECK, rand_measure, rand_metric

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw import (
    GWSettings,
    LowRankMetric,
    MetricAlignment,
    factor_grid_metric,
    factor_metric,
    gw_solve,
    make_grid_metric,
)
from gwcnn_repro.gw.lowrank import randomized_factor, truncation_error

# float64, projections converged to 1e-14: the factored and the dense products of the same
# matrix differ only in the order of the sums, and the plans by that rounding amplified by
# 1/alpha over a few outer iterations (measured ~4e-15); 1e-10 leaves room, a formula error
# shows at 1e-3.
SAME_MATRIX_ATOL = 1e-10
TIGHT = GWSettings(alpha=0.05, sinkhorn_tol=1e-14, sinkhorn_max_iter=200_000)


def weights(M: int, N: int, seed: int, B: int | None = None) -> torch.Tensor:
    shape = (M, N) if B is None else (B, M, N)
    return torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def d0_grad(D0, D, mu0, mu, w, settings=TIGHT, n_iter=4, **kw):
    """(Γ, ∂⟨w, Γ⟩/∂D0) of one solve."""
    D0 = D0.detach().clone().requires_grad_()
    sol = gw_solve(D0, D, mu0, mu, settings, n_iter=n_iter, **kw)
    (grad,) = torch.autograd.grad((sol.gamma * w).sum(), D0)
    return sol.gamma.detach(), grad


# -- the factored problem is the dense problem of U·diag(s)·Uᵀ ------------------------------


@pytest.mark.parametrize("M,N,rank", [(9, 7, 3), (16, 10, 5), (9, 12, 4)])  # both Schur sides
@pytest.mark.parametrize("backward", ["implicit", "unrolled"])
def test_factored_d_equals_the_dense_solve_of_its_matrix(M, N, rank, backward):
    D0 = rand_metric(M, 2, 0)
    F = factor_metric(rand_metric(N, 3, 1), rank=rank)
    mu0, mu, w = rand_measure(M, 2), rand_measure(N, 3), weights(M, N, 4)
    g_dense, d_dense = d0_grad(D0, F.dense(), mu0, mu, w, backward=backward)
    g_fact, d_fact = d0_grad(D0, F, mu0, mu, w, backward=backward)
    assert d_dense.abs().max() > 1e-3  # a real signal, not two zeros agreeing
    assert torch.allclose(g_fact, g_dense, atol=SAME_MATRIX_ATOL, rtol=0)
    assert torch.allclose(d_fact, d_dense, atol=SAME_MATRIX_ATOL, rtol=0)


@pytest.mark.parametrize("M,N,rank", [(9, 6, 3), (12, 8, 4), (6, 10, 4)])
def test_gradcheck_in_d0_with_factored_d(M, N, rank):
    """The implicit backward through the factored products, against finite differences."""
    D0 = rand_metric(M, 2, 10).requires_grad_()
    F = factor_metric(rand_metric(N, 3, 11), rank=rank)
    mu0, mu, w = rand_measure(M, 12), rand_measure(N, 13), weights(M, N, 14)

    def f(d0):
        return (gw_solve(d0, F, mu0, mu, TIGHT, n_iter=4).gamma * w).sum()

    assert torch.autograd.gradcheck(f, (D0,), **GRADCHECK)


def test_gradcheck_in_d_with_factored_d0_and_eta_below_one():
    """A fixed factored grid metric, the gradient in a dense D (the other adjoint branch)."""
    M, N = 16, 7
    F0 = factor_grid_metric(make_grid_metric(4, dtype=torch.float64), rank=6)
    D = rand_metric(N, 3, 20).requires_grad_()
    mu0, mu, w = rand_measure(M, 21), rand_measure(N, 22), weights(M, N, 23)
    settings = GWSettings(alpha=0.05, eta=0.7, sinkhorn_tol=1e-14, sinkhorn_max_iter=200_000)

    def f(d):
        return (gw_solve(F0, d, mu0, mu, settings, n_iter=4).gamma * w).sum()

    assert torch.autograd.gradcheck(f, (D,), **GRADCHECK)
    dense = (gw_solve(F0.dense(), D, mu0, mu, settings, n_iter=4).gamma * w).sum()
    fact = (gw_solve(F0, D, mu0, mu, settings, n_iter=4).gamma * w).sum()
    g_dense, g_fact = (torch.autograd.grad(v, D)[0] for v in (dense, fact))
    assert torch.allclose(g_fact, g_dense, atol=SAME_MATRIX_ATOL, rtol=0)


@pytest.mark.parametrize("q,r", [(6, 3), (3, 6), (4, 4)])  # either factor sets the inner rank
def test_factored_d0_and_d_together(q, r):
    M, N = 16, 9
    F0 = factor_grid_metric(make_grid_metric(4, dtype=torch.float64), rank=q)
    F = factor_metric(rand_metric(N, 3, 30), rank=r)
    mu0, mu = rand_measure(M, 31), rand_measure(N, 32)
    dense = gw_solve(F0.dense(), F.dense(), mu0, mu, TIGHT, n_iter=8)
    for D0, D in ((F0, F), (F0, F.dense()), (F0.dense(), F)):
        sol = gw_solve(D0, D, mu0, mu, TIGHT, n_iter=8)
        assert torch.allclose(sol.gamma, dense.gamma, atol=SAME_MATRIX_ATOL, rtol=0)
    assert dense.gamma.max() > 1.5  # not the uniform map, which any product would give


def test_padded_batch_mixing_ranks_maps_each_shape_as_alone():
    """Shapes of 11, 8 and 6 points at ranks 5, 3 and 2 in one batch: zero rows on padding and
    zero columns with s = 0 where a shape has fewer eigenpairs add nothing."""
    M, sizes, ranks = 9, [11, 8, 6], [5, 3, 2]
    D0 = make_grid_metric(3, "distorted", dtype=torch.float64)
    mu0 = torch.full((M,), 1.0 / M, dtype=torch.float64)
    Nmax, r = max(sizes), max(ranks)
    U = torch.zeros(3, Nmax, r, dtype=torch.float64)
    s = torch.zeros(3, r, dtype=torch.float64)
    mu = torch.zeros(3, Nmax, dtype=torch.float64)
    mask = torch.zeros(3, Nmax, dtype=torch.bool)
    w = weights(M, Nmax, 40, B=3)
    singles = []
    for i, (n, k) in enumerate(zip(sizes, ranks, strict=True)):
        Fi, mui = factor_metric(rand_metric(n, 3, 41 + i), rank=k), rand_measure(n, 44 + i)
        U[i, :n, :k], s[i, :k], mu[i, :n], mask[i, :n] = Fi.U, Fi.s, mui, True
        singles.append(d0_grad(D0, Fi, mu0, mui, w[i, :, :n]))
    gamma, grad = d0_grad(D0, LowRankMetric(U, s), mu0, mu, w, mask=mask)
    for i, n in enumerate(sizes):
        assert torch.allclose(gamma[i, :, :n], singles[i][0], atol=1e-9)
        assert (gamma[i, :, n:] == 0).all()
    # A shared D0 gets the sum of the shapes' gradients.
    assert torch.allclose(grad, sum(g for _, g in singles), atol=1e-9)


# -- factors and their rank --------------------------------------------------------------


def test_rank_tolerance_is_honoured_and_minimal():
    D = rand_metric(60, 3, 50)
    spectrum = torch.linalg.eigvalsh(D)
    spectrum = spectrum[torch.argsort(-spectrum.abs())].numpy()
    err = truncation_error(spectrum)
    for tol in (5e-2, 1e-2, 5e-3):
        F = factor_metric(D, rank="auto", tol=tol)
        assert err[F.rank] <= tol < err[F.rank - 1]
        actual = float((F.dense() - D).norm() / D.norm())
        assert abs(actual - err[F.rank]) < 1e-12  # Eckart–Young: the spectrum gives the error
    assert factor_metric(D, rank=7).rank == 7 and factor_metric(D, rank=500).rank == 60


def test_float32_factors_carry_only_float32_rounding():
    """Factors are computed in float64 and cast, so a float32 U·diag(s)·Uᵀ is the float64 one
    to ~1e-7 relative, far below any truncation error used (>= 1e-3)."""
    D = rand_metric(200, 3, 51)
    F64, F32 = factor_metric(D, rank=40), factor_metric(D.float(), rank=40)
    assert F32.dtype == torch.float32
    rel = float((F32.dense().double() - F64.dense()).norm() / F64.dense().norm())
    assert rel < 1e-6


def test_auto_rank_per_shape_in_a_batch_with_a_mask():
    D = torch.zeros(2, 30, 30, dtype=torch.float64)
    D[0] = rand_metric(30, 3, 52)
    D[1, :20, :20] = rand_metric(20, 2, 53)
    D[1, 20:, :] = 9.0  # junk in the padding must not enter the factors
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 20:] = False
    F = factor_metric(D, rank="auto", tol=1e-2, mask=mask)
    alone = [factor_metric(D[0], "auto", 1e-2), factor_metric(D[1, :20, :20], "auto", 1e-2)]
    assert F.rank == max(a.rank for a in alone) and alone[0].rank != alone[1].rank
    for i, a in enumerate(alone):
        n = a.n
        assert torch.allclose(F.dense()[i, :n, :n], a.dense(), atol=1e-12)
        assert (F.U[i, n:] == 0).all() and (F.s[i, a.rank:] == 0).all()


def test_factors_that_require_grad_are_refused():
    F = factor_metric(rand_metric(8, 3, 54), rank=3)
    U = F.U.clone().requires_grad_()
    D0, mu0, mu = rand_metric(9, 2, 55), rand_measure(9, 56), rand_measure(8, 57)
    with pytest.raises(GWInputError, match="factored D"):
        gw_solve(D0, LowRankMetric(U, F.s), mu0, mu, TIGHT, n_iter=2)
    with pytest.raises(GWInputError, match="U .*s"):
        gw_solve(D0, LowRankMetric(F.U, F.s[:2]), mu0, mu, TIGHT, n_iter=2)


# -- the layer -----------------------------------------------------------------------------


def test_layer_takes_factors_and_factors_a_fixed_grid():
    """With factors and fingerprints the layer never needs dense D; d0_rank factors a fixed D0
    once; both give the dense layer's images on the same matrices."""
    B, N = 2, 12
    Fs = [factor_metric(rand_metric(N, 3, 60 + i), rank=4) for i in range(2)]
    F = LowRankMetric(torch.stack([f.U for f in Fs]), torch.stack([f.s for f in Fs]))
    mu = torch.stack([rand_measure(N, 62), rand_measure(N, 63)])
    f = torch.randn(B, N, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(64))
    base = dict(alpha=0.05, n_iter_cold=8, n_iter_warm=3, sinkhorn_tol=1e-13,
                sinkhorn_max_iter=100_000, store_dtype="float64")
    dense = MetricAlignment(GWSettings(**base), grid_size=3, learn_metric=False).double()
    fact = MetricAlignment(GWSettings(**base, d0_rank=9), grid_size=3, learn_metric=False)
    fact = fact.double()
    ids, fps = ["a", "b"], ["key-a", "key-b"]
    for _ in range(2):  # cold, then warm from the store
        img_d = dense(F.dense(), mu, f, shape_ids=ids, fingerprints=fps)
        img_f = fact(F, mu, f, shape_ids=ids, fingerprints=fps)
        assert torch.allclose(img_f, img_d, atol=SAME_MATRIX_ATOL)
    assert fact.stats["warm"] == 2 and fact._d0_factors is not None
    # Without fingerprints the factors themselves are hashed.
    fact.reset_warm_starts()
    fact(F, mu, f, shape_ids=ids)
    fact(F, mu, f, shape_ids=ids)
    assert fact.stats["warm"] == 4


def test_layer_factors_dense_d_when_the_settings_ask():
    N = 14
    D = rand_metric(N, 3, 70)[None]
    mu = rand_measure(N, 71)[None]
    f = torch.randn(1, N, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(72))
    s = dict(alpha=0.05, n_iter_cold=6, sinkhorn_tol=1e-13, sinkhorn_max_iter=100_000)
    layer = MetricAlignment(GWSettings(**s, d_rank=5), grid_size=3).double()
    ref = MetricAlignment(GWSettings(**s), grid_size=3).double()
    F = factor_metric(D, rank=5)
    assert torch.allclose(layer(D, mu, f), ref(F.dense(), mu, f), atol=SAME_MATRIX_ATOL)


# -- a learned D0's cold start: undifferentiated iterations on randomized factors ------------


@pytest.mark.parametrize("tol", [1e-2, 5e-3, 1e-3])
def test_randomized_factor_meets_its_tolerance_exactly(tol):
    """The error the rank is chosen by is the returned factors' true error (Q orthonormal), so
    it is <= tol; the rank is near the optimal (eigh) one; the factors are deterministic."""
    D0 = make_grid_metric(12, "distorted").double()
    F = randomized_factor(D0, tol)
    err = float((D0 - F.dense()).norm() / D0.norm())
    assert err <= tol
    s_all = torch.linalg.eigvalsh(D0)
    r_opt = int((truncation_error(s_all[torch.argsort(-s_all.abs())].numpy()) <= tol).argmax())
    assert r_opt <= F.rank <= r_opt + 8
    again = randomized_factor(D0, tol)
    assert torch.equal(again.U, F.U) and torch.equal(again.s, F.s)


def test_randomized_factor_gives_none_when_no_rank_meets_the_tolerance():
    X = torch.randn(40, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    assert randomized_factor(X + X.T, 1e-3, max_rank=16) is None


def _cold_learned(d0_rank, N=14, seed=80):
    D = rand_metric(N, 3, seed)[None]
    mu = rand_measure(N, seed + 1)[None]
    f = torch.randn(1, N, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    s = GWSettings(alpha=0.05, n_iter_cold=12, n_iter_warm=3, sinkhorn_tol=1e-13,
                   sinkhorn_max_iter=100_000, store_dtype="float64", d0_rank=d0_rank,
                   d_rank_tol=1e-3)
    layer = MetricAlignment(s, grid_size=4, grid="distorted").double()
    img = layer(D, mu, f)
    (g,) = torch.autograd.grad((img * torch.cos(img)).sum(), layer.metric.W)
    return layer, img.detach(), g


def test_cold_start_of_a_learned_d0_runs_its_prefix_on_factors():
    """d0_rank on a learned D0: the first n_iter_cold − n_iter_warm iterations of a cold solve
    run on D0's randomized factors (counted), the differentiated ones on D0; images and
    gradient stay within the factors' error (1e-3 here) of the all-dense solve."""
    fact, img_f, g_f = _cold_learned("auto")
    dense, img_d, g_d = _cold_learned(None)
    assert fact.stats["factored_prefix"] == 1 and dense.stats["factored_prefix"] == 0
    assert float((img_f - img_d).norm() / img_d.norm()) < 1e-3
    assert float((g_f - g_d).norm() / g_d.norm()) < 1e-2
    assert not torch.equal(img_f, img_d)  # the prefix did run on the factors


def test_no_prefix_without_a_gradient_or_on_a_warm_solve():
    layer, _, _ = _cold_learned("auto")
    D = rand_metric(14, 3, 80)[None]
    mu = rand_measure(14, 81)[None]
    f = torch.ones(1, 14, 2, dtype=torch.float64)
    with torch.no_grad():  # a fixed D0's cold maps are factored by _grid_metric instead
        layer(D, mu, f)
    layer(D, mu, f, shape_ids=["a"])  # cold: a prefix
    layer(D, mu, f, shape_ids=["a"])  # warm from the store: none
    assert layer.stats["factored_prefix"] == 2


# -- real shapes: the factored map is within the rank's error of the exact one ---------------

# Γ and the D0 gradient move less than D does: measured on 3 SHREC'11 shapes (n = 400, 16×16
# distorted grid, alpha 0.005, 30 iterations, rank 'auto' at 5e-3, i.e. D off by 5.0e-3) the
# relative errors were Γ 2.6e-4..7.4e-4 (0.05-0.15 of D's) and gradient 1.1e-3..1.7e-3 (0.2-0.33
# of D's), in float64 and float32 alike. Bounds of 0.5 and 1.0 times D's error leave 3x room;
# a wrong factored product would miss by orders of magnitude.
GAMMA_PER_D_ERROR = 0.5
GRAD_PER_D_ERROR = 1.0


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_factored_map_is_within_the_rank_error_on_real_shapes(shrec_dir, dtype):
    from gwcnn_repro.geometry import prepare_shape

    paths = sorted(shrec_dir.glob("*/train/*.obj"))[::150][:3]
    D0 = make_grid_metric(16, "distorted", dtype=dtype)
    M = D0.shape[0]
    mu0 = torch.full((M,), 1.0 / M, dtype=dtype)
    settings = GWSettings(sinkhorn_tol=1e-10 if dtype == torch.float64 else 1e-6,
                          sinkhorn_max_iter=20_000)
    for path in paths:
        s = prepare_shape(path, n_points=400, distance="geodesic", features=("gc",))
        D = torch.as_tensor(s.D, dtype=dtype)
        mu = torch.as_tensor(s.mu, dtype=dtype)
        w = torch.randn(M, D.shape[0], generator=torch.Generator().manual_seed(0)).to(dtype)
        g_ref, d_ref = d0_grad(D0, D, mu0, mu, w, settings, n_iter=30, n_iter_grad=5)
        errors = []
        for rank in (32, "auto"):
            F = factor_metric(D, rank=rank, tol=5e-3)
            d_err = float((F.dense() - D).norm() / D.norm())
            g, d = d0_grad(D0, F, mu0, mu, w, settings, n_iter=30, n_iter_grad=5)
            g_err = float((g - g_ref).norm() / g_ref.norm())
            errors.append(g_err)
            if rank == "auto":
                assert d_err <= 5e-3 + 1e-6
                assert g_err <= GAMMA_PER_D_ERROR * d_err, (path.name, g_err, d_err)
                grad_err = float((d - d_ref).norm() / d_ref.norm())
                assert grad_err <= GRAD_PER_D_ERROR * d_err, (path.name, grad_err, d_err)
        assert errors[1] < errors[0]  # more eigenpairs, closer map
