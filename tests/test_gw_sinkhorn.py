"""The stabilized Sinkhorn projection (gwcnn_repro/gw/_sinkhorn.py) against the log-domain
reference: base-2 kernels, the numpy and torch scaling loops, the trusted row shift."""

from __future__ import annotations

import math

import pytest
import torch

from gwcnn_repro.gw import _sinkhorn
from gwcnn_repro.gw._sinkhorn import LOG2E, sinkhorn_log, sinkhorn_stabilized

# float64 projections converged to 1e-13: plans agree to rounding times the kernel's dynamic
# range (entries span ~e^40 here); 1e-10 of the largest entry catches any formula error.
PLAN_RTOL_F64 = 1e-10
# float32 at tol 1e-6: the two loops sum in different orders, so they may stop one iteration
# apart; plans then differ by about the tolerance.
PLAN_RTOL_F32 = 2e-5


def problem(B: int, M: int, N: int, dtype=torch.float64, seed: int = 0, scale: float = 40.0):
    """A sharp log-kernel (natural logs) and positive marginals, the last column padded."""
    g = torch.Generator().manual_seed(seed)
    C = (torch.rand(B, M, N, generator=g, dtype=torch.float64) * scale).to(dtype)
    a = torch.rand(B, M, generator=g, dtype=torch.float64) + 0.5
    b = torch.rand(B, N, generator=g, dtype=torch.float64) + 0.5
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[-1, -1] = False
    b = torch.where(mask, b, torch.zeros_like(b))
    a, b = a / a.sum(-1, keepdim=True), b / b.sum(-1, keepdim=True)
    return C, a.to(dtype), b.to(dtype), mask


def fast_plan(C, a, b, mask, **kw):
    """The stabilized projection of a natural-log kernel (it takes base-2 logs)."""
    res = sinkhorn_stabilized(C * LOG2E, a, b, mask=mask, **kw)
    return res, res.kernel.plan()


@pytest.mark.parametrize("numpy_loop", [True, False])
@pytest.mark.parametrize("B", [1, 2])
def test_matches_the_log_domain_reference(numpy_loop, B, monkeypatch):
    monkeypatch.setattr(_sinkhorn, "NUMPY_SCALING", numpy_loop)
    C, a, b, mask = problem(B, 12, 9)
    ref = sinkhorn_log(C, a, b, mask=mask, tol=1e-14, max_iter=100_000)
    res, P = fast_plan(C, a, b, mask, tol=1e-13, max_iter=100_000)
    assert res.n_iter < 100_000 and float(res.error.max()) < 1e-13
    assert torch.allclose(P, ref.P, atol=PLAN_RTOL_F64 * float(ref.P.max()), rtol=0)
    assert (P[-1, :, -1] == 0).all() and (res.G[-1, -1] == 0)
    # Base-2 potentials: P = 2^(C·log2 e + F ⊕ G), so F·ln 2 and G·ln 2 are the natural ones
    # up to the gauge (F + c, G − c).
    F, G = res.F / LOG2E, res.G / LOG2E
    assert torch.allclose(torch.exp(C + F[:, :, None] + G[:, None, :]) * mask[:, None, :], P,
                          atol=1e-12)


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-9), (torch.float32, PLAN_RTOL_F32)])
def test_numpy_and_torch_loops_agree(dtype, rtol, monkeypatch):
    C, a, b, mask = problem(2, 64, 50, dtype, seed=3)
    plans = []
    for numpy_loop in (True, False):
        monkeypatch.setattr(_sinkhorn, "NUMPY_SCALING", numpy_loop)
        tol = 1e-12 if dtype == torch.float64 else 1e-6
        res, P = fast_plan(C.clone(), a, b, mask, tol=tol, max_iter=10_000)
        assert P.dtype == dtype and float(res.error.max()) < tol
        plans.append(P)
    assert torch.allclose(plans[0], plans[1], atol=rtol * float(plans[1].max()), rtol=0)


def test_trusted_row_shift_and_a_bad_one_give_the_same_plan():
    """A C that holds the previous potentials skips the row-maximum pass; a shift far off
    (rows summing to 2^±200) is detected and the kernel formed as usual."""
    C, a, b, mask = problem(1, 20, 15, seed=5)
    C2 = C * LOG2E
    first = sinkhorn_stabilized(C2.clone(), a, b, mask=mask, tol=1e-13, max_iter=100_000)
    P = first.kernel.plan().clone()
    shift = (first.F - torch.log2(a))[:, :, None]
    for f in (shift, shift + 200.0, shift - 200.0):
        res = sinkhorn_stabilized(C2 + f, a, b, mask=mask, tol=1e-13, max_iter=100_000,
                                  row_shifted=True)
        assert torch.allclose(res.kernel.plan(), P, atol=1e-12 * float(P.max()), rtol=0)
    # With the column potentials as well, C holds the fixed point: one scaling step.
    warm = C2 + shift + first.G[:, None, :]
    res = sinkhorn_stabilized(warm, a, b, mask=mask, tol=1e-13, max_iter=100_000,
                              row_shifted=True)
    assert res.n_iter == 1


def test_float32_sharp_kernel_stays_finite():
    """Entries of exp(C) up to e^400 would overflow float32 forty times over; the absorbed
    kernel keeps them in range."""
    C, a, b, mask = problem(1, 40, 30, torch.float32, seed=7, scale=400.0)
    res, P = fast_plan(C, a, b, mask, tol=1e-6, max_iter=20_000)
    assert torch.isfinite(P).all() and float(res.error.max()) < 1e-6
    assert math.isfinite(float(res.F.abs().max()))
