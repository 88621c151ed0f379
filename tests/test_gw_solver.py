"""Forward values of the entropic GW solver against POT, the numpy Alg. 1 reference, and
known answers (marginals, isometric copies, N = 1)."""

from __future__ import annotations

import numpy as np
import ot
import pytest
import torch

from gwcnn_repro.errors import GWInputError, SettingError
from gwcnn_repro.gw import (
    GWSettings,
    WarmStart,
    entropic_gw,
    gw_alg1_reference,
    gw_solve,
    make_grid_metric,
)

# float64 projections converged to 1e-13 leave plan differences near 1e-10 after 30 outer
# iterations (the iteration amplifies rounding by the sharpness 1/alpha); 1e-8 of the plan's
# largest entry leaves margin but catches any real formula error, which shows up at 1e-3.
PLAN_RTOL = 1e-8
# The paper-convention reference and our coupling-form solver differ only by rounding.
REF_RTOL = 1e-9
# float32: a converged projection meets the tolerance we asked for (1e-6) up to the sum's
# rounding over ~1000 entries.
MARGINAL_TOL_F32 = 5e-6
MARGINAL_TOL_F64 = 1e-10


def rand_metric(n: int, dim: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, dim, generator=g, dtype=torch.float64)
    D = torch.cdist(X, X)
    return (D / D.max()).to(dtype)


def rand_measure(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mu = torch.rand(n, generator=g, dtype=torch.float64) + 0.3
    return (mu / mu.sum()).to(dtype)


def uniform(n: int, dtype=torch.float64) -> torch.Tensor:
    return torch.full((n,), 1.0 / n, dtype=dtype)


def check_marginals(gamma, mu0, mu, tol):
    assert torch.allclose(gamma @ mu, torch.ones_like(gamma[..., 0]), atol=tol * len(mu0))
    assert torch.allclose(mu0 @ gamma, torch.ones_like(gamma[..., 0, :]), atol=tol * len(mu))


@pytest.mark.parametrize("alpha", [0.05, 0.01, 0.005])
@pytest.mark.parametrize("M,N", [(40, 30), (25, 36)])
def test_matches_pot_with_eps_4alpha(alpha, M, N):
    """POT's kernel is exp(-2(constC - 2 D0 T D)/eps): the constC terms are a row term plus a
    column term (absorbed by the Sinkhorn scalings), leaving exp(4 D0 T D/eps), which is
    Alg. 1's exp(D0 T D/alpha) with eta = 1 exactly when eps = 4 alpha."""
    D0, D = rand_metric(M, 2, 0), rand_metric(N, 3, 1)
    mu0, mu = rand_measure(M, 2), rand_measure(N, 3)
    settings = GWSettings(alpha=alpha, sinkhorn_tol=1e-13, sinkhorn_max_iter=50_000)
    sol = gw_solve(D0, D, mu0, mu, settings, n_iter=30)
    T = sol.coupling(mu0, mu).numpy()
    T_pot = ot.gromov.entropic_gromov_wasserstein(
        D0.numpy(),
        D.numpy(),
        mu0.numpy(),
        mu.numpy(),
        loss_fun="square_loss",
        epsilon=4 * alpha,
        max_iter=30,
        tol=0.0,
        solver="PGD",
        numItermax=50_000,
        stopThr=1e-14,
    )
    assert np.abs(T - T_pot).max() <= PLAN_RTOL * T_pot.max()


def test_eps_alpha_is_a_different_problem():
    """Guard against the tempting mistake eps = alpha: it must NOT match."""
    D0, D = rand_metric(30, 2, 0), rand_metric(30, 3, 1)
    mu0, mu = uniform(30), uniform(30)
    T = gw_solve(D0, D, mu0, mu, GWSettings(alpha=0.05), n_iter=20).coupling(mu0, mu).numpy()
    T_pot = ot.gromov.entropic_gromov_wasserstein(
        D0.numpy(), D.numpy(), mu0.numpy(), mu.numpy(), epsilon=0.05, max_iter=20, tol=0.0
    )
    assert np.abs(T - T_pot).max() > 10 * PLAN_RTOL * T_pot.max()


@pytest.mark.parametrize("eta", [1.0, 0.7, 0.3])
@pytest.mark.parametrize("alpha", [1e-3, 1e-2, 1.0])
def test_matches_alg1_reference(eta, alpha):
    M, N = 16, 11
    D0, D = rand_metric(M, 2, 4), rand_metric(N, 3, 5)
    mu0, mu = rand_measure(M, 6), rand_measure(N, 7)
    settings = GWSettings(alpha=alpha, eta=eta, sinkhorn_tol=1e-14, sinkhorn_max_iter=200_000)
    g = gw_solve(D0, D, mu0, mu, settings, n_iter=8).gamma.numpy()
    ref = gw_alg1_reference(D0.numpy(), D.numpy(), mu0.numpy(), mu.numpy(), alpha, 8, eta)
    assert np.isfinite(g).all()
    assert np.abs(g - ref).max() <= REF_RTOL * max(1.0, ref.max())


@pytest.mark.parametrize(
    "dtype,tol", [(torch.float64, MARGINAL_TOL_F64), (torch.float32, MARGINAL_TOL_F32)]
)
def test_marginals(dtype, tol):
    M, N = 64, 50
    D0, D = rand_metric(M, 2, 0, dtype), rand_metric(N, 3, 1, dtype)
    mu0, mu = uniform(M, dtype), rand_measure(N, 2, dtype)
    sinkhorn_tol = 1e-12 if dtype == torch.float64 else 1e-6
    sol = gw_solve(D0, D, mu0, mu, GWSettings(alpha=0.01, sinkhorn_tol=sinkhorn_tol), n_iter=10)
    assert sol.converged
    check_marginals(sol.gamma, mu0, mu, tol)
    assert (sol.gamma >= 0).all()


@pytest.mark.parametrize("alpha", [0.005, 0.001])
def test_float32_small_alpha_is_finite(alpha):
    """exp(D0 T D / alpha) reaches exp(200..1000): the stabilised projection must not overflow."""
    M, N = 256, 200
    D0 = make_grid_metric(16, "distorted")
    D = rand_metric(N, 3, 3, torch.float32)
    mu0, mu = uniform(M, torch.float32), uniform(N, torch.float32)
    sol = gw_solve(D0, D, mu0, mu, GWSettings(alpha=alpha), n_iter=20)
    assert torch.isfinite(sol.gamma).all()
    assert sol.converged
    check_marginals(sol.gamma, mu0, mu, MARGINAL_TOL_F32)
    # At this sharpness the map is far from the uniform density Γ = 1 (measured: max ≈ 40).
    assert sol.gamma.max() > 10


def test_isometric_copy_gives_permutation():
    n = 20
    D0 = rand_metric(n, 2, 11)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    D = D0[perm][:, perm]  # point j of the copy is point perm[j] of the original
    mu = uniform(n)
    # Sinkhorn converges slowly on a 20-point problem this sharp (inherent: the log-domain
    # reference is as slow); capping the inner iterations keeps the test at a few seconds and
    # the warm-started potentials carry the progress from one outer iteration to the next.
    settings = GWSettings(alpha=0.001, sinkhorn_max_iter=500)
    gamma = gw_solve(D0, D, mu, mu, settings, n_iter=60).gamma
    T = gamma / n / n
    assert torch.equal(T.argmax(dim=0), perm)
    # Entropy keeps the map soft, but each point sends far more than the uniform share 1/n to
    # its match (measured 0.47-0.57 over seeds at alpha = 1e-3; uniform would be 0.05).
    assert (T.max(dim=0).values * n).min() > 0.4


def test_single_point_shape():
    """N = 1: the only map sends every grid cell to the point, Γ = 1."""
    D0 = make_grid_metric(4, "distorted", dtype=torch.float64)
    D = torch.zeros(1, 1, dtype=torch.float64)
    gamma = entropic_gw(D0, D, uniform(16), torch.ones(1, dtype=torch.float64), n_iter=3)
    assert torch.allclose(gamma, torch.ones(16, 1, dtype=torch.float64), atol=1e-12)


def test_ties_in_grid_metric():
    """The regular grid has many equal distances; the solver must still meet the marginals and
    agree with POT."""
    D0 = make_grid_metric(5, "regular", dtype=torch.float64)
    D = rand_metric(20, 3, 9)
    mu0, mu = uniform(25), rand_measure(20, 1)
    T = (
        gw_solve(
            D0, D, mu0, mu, GWSettings(alpha=0.02, sinkhorn_tol=1e-13, sinkhorn_max_iter=50_000),
            n_iter=15,
        )
        .coupling(mu0, mu)
        .numpy()
    )
    T_pot = ot.gromov.entropic_gromov_wasserstein(
        D0.numpy(),
        D.numpy(),
        mu0.numpy(),
        mu.numpy(),
        epsilon=0.08,
        max_iter=15,
        tol=0.0,
        numItermax=50_000,
        stopThr=1e-14,
    )
    assert np.abs(T - T_pot).max() <= PLAN_RTOL * T_pot.max()


def test_batched_equals_per_shape_with_padding():
    M = 36
    D0 = make_grid_metric(6, "distorted", dtype=torch.float64)
    sizes = [20, 14, 9]
    settings = GWSettings(alpha=0.01, sinkhorn_tol=1e-12)
    Nmax = max(sizes)
    D = torch.zeros(3, Nmax, Nmax, dtype=torch.float64)
    mu = torch.zeros(3, Nmax, dtype=torch.float64)
    mask = torch.zeros(3, Nmax, dtype=torch.bool)
    singles = []
    for i, n in enumerate(sizes):
        Di, mui = rand_metric(n, 3, 20 + i), rand_measure(n, 30 + i)
        D[i, :n, :n], mu[i, :n], mask[i, :n] = Di, mui, True
        singles.append(
            gw_solve(D0, Di, uniform(M), mui, settings, n_iter=10).gamma
        )
    D[2, 9:, :] = 7.0  # junk in the padding must not leak into the map
    sol = gw_solve(D0, D, uniform(M), mu, settings, n_iter=10, mask=mask)
    for i, n in enumerate(sizes):
        assert torch.allclose(sol.gamma[i, :, :n], singles[i], atol=1e-9, rtol=1e-7)
        assert (sol.gamma[i, :, n:] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_and_device_preserved(dtype):
    D0 = make_grid_metric(4, dtype=dtype)
    D = rand_metric(10, 3, 0, dtype)
    sol = gw_solve(D0, D, uniform(16, dtype), uniform(10, dtype), GWSettings(alpha=0.05), n_iter=3)
    assert sol.gamma.dtype == dtype and sol.gamma.device == D.device
    assert sol.gamma.shape == (16, 10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    D0 = make_grid_metric(8)
    D = rand_metric(50, 3, 0, torch.float32)
    args = (uniform(64, torch.float32), uniform(50, torch.float32))
    cpu = entropic_gw(D0, D, *args, n_iter=10)
    gpu = entropic_gw(D0.cuda(), D.cuda(), *(a.cuda() for a in args), n_iter=10)
    assert gpu.device.type == "cuda"
    assert torch.allclose(cpu, gpu.cpu(), atol=1e-3, rtol=1e-3)


def test_warm_start_continues_iteration():
    """5 iterations warm-started from 10 equal 15 from scratch (eta = 1 needs only Gamma)."""
    D0, D = rand_metric(30, 2, 0), rand_metric(25, 3, 1)
    mu0, mu = uniform(30), rand_measure(25, 2)
    settings = GWSettings(alpha=0.02, sinkhorn_tol=1e-13, sinkhorn_max_iter=50_000)
    first = gw_solve(D0, D, mu0, mu, settings, n_iter=10)
    cont = gw_solve(D0, D, mu0, mu, settings, n_iter=5, init=first.warm_start())
    full = gw_solve(D0, D, mu0, mu, settings, n_iter=15)
    assert torch.allclose(cont.gamma, full.gamma, atol=1e-8)
    # The warm potentials make the first projection of the continuation cheaper than cold.
    cold_first = gw_solve(D0, D, mu0, mu, settings, n_iter=5, init=WarmStart(first.gamma))
    assert cont.inner_iters[0] < cold_first.inner_iters[0]


def test_diagnostics_report_nonconvergence():
    D0, D = rand_metric(30, 2, 0), rand_metric(25, 3, 1)
    settings = GWSettings(alpha=0.001, sinkhorn_max_iter=2)
    sol = gw_solve(D0, D, uniform(30), uniform(25), settings, n_iter=2)
    assert not sol.converged
    assert sol.inner_iters == (2, 2)
    assert float(sol.marginal_error) > 1e-6


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda a: a.update(D=a["D"][:, :-1]), "D must be"),
        (lambda a: a.update(mu=a["mu"] * 2), "must sum to 1"),
        (lambda a: a.update(mu=a["mu"][:-1]), "mu must have shape"),
        (lambda a: a.update(mu0=-a["mu0"]), "mu0 must be positive"),
        (lambda a: a.update(D=a["D"].clone().fill_(float("nan"))), "NaN"),
        (lambda a: a.update(D=a["D"].float()), "share one dtype"),
        (lambda a: a.update(n_iter=0), "n_iter must be"),
        (lambda a: a.update(n_iter=3, n_iter_grad=4), "n_iter_grad must be"),
        (lambda a: a.update(settings={"alpha": 0.01}), "settings must be a GWSettings"),
        (lambda a: a.update(backward="magic"), "backward must be"),
        (lambda a: a.update(D=a["D"].long()), "floating point"),
    ],
)
def test_bad_inputs_raise_value_errors(change, message):
    args = dict(D0=rand_metric(9, 2, 0), D=rand_metric(7, 3, 1), mu0=uniform(9), mu=uniform(7))
    change(args)
    with pytest.raises(GWInputError, match=message) as info:
        gw_solve(**args)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "field,value", [("alpha", 0.0), ("eta", 1.5), ("n_iter_cold", 0), ("sinkhorn_tol", 2.0)]
)
def test_bad_settings_name_the_field(field, value):
    """Solver settings are checked once, where they are made (GWSettings), naming the field."""
    with pytest.raises(SettingError, match=f"solver.{field}={value!r}") as info:
        GWSettings(**{field: value})
    assert isinstance(info.value, ValueError)


def test_defaults_come_from_the_settings():
    """gw_solve(settings=None) is GWSettings(): n_iter from n_iter_cold, alpha 0.005."""
    D0, D = rand_metric(12, 2, 0, torch.float32), rand_metric(9, 3, 1, torch.float32)
    mu0, mu = uniform(12, torch.float32), uniform(9, torch.float32)
    default = gw_solve(D0, D, mu0, mu)
    explicit = gw_solve(D0, D, mu0, mu, GWSettings(), n_iter=GWSettings().n_iter_cold)
    assert default.n_outer == 50 and default.n_grad == 50
    assert torch.equal(default.plan, explicit.plan)
    short = gw_solve(D0, D, mu0, mu, GWSettings(n_iter_cold=7))
    assert short.n_outer == 7


def test_float64_solve_of_float32_rounded_measures_converges():
    """μ rounded to float32 sums to 1 only to ~1e-8; the solver equalises the masses, so a
    float64 projection can still meet a 1e-12 tolerance (before: every projection ran to its
    cap, the row error stuck at the mass mismatch)."""
    D0, D = rand_metric(30, 2, 0), rand_metric(25, 3, 1)
    mu0 = uniform(30)
    mu = rand_measure(25, 2) * (1.0 + 3e-8)  # what float32 rounding leaves (~1e-8 off)
    assert abs(float(mu.sum()) - 1.0) > 1e-8
    settings = GWSettings(alpha=0.02, sinkhorn_tol=1e-12, sinkhorn_max_iter=5000)
    sol = gw_solve(D0, D, mu0, mu, settings, n_iter=5)
    assert sol.converged and max(sol.inner_iters) < 5000
    assert abs(float(sol.plan.sum()) - 1.0) < 1e-12
