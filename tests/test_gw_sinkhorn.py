"""The stabilized Sinkhorn projection (gwcnn_repro/gw/_sinkhorn.py) against the log-domain
reference: base-2 kernels, the numpy and torch scaling loops, the trusted row shift."""

from __future__ import annotations

import math

import pytest
import torch
from torch.overrides import TorchFunctionMode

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


def schedule(monkeypatch, per_shape: bool) -> None:
    """Project CPU batches shape by shape (whatever their size) or batched."""
    monkeypatch.setattr(_sinkhorn, "PER_SHAPE", per_shape)
    monkeypatch.setattr(_sinkhorn, "PER_SHAPE_MIN_BYTES", 0)


def fast_plan(C, a, b, mask, **kw):
    """The stabilized projection of a natural-log kernel (it takes base-2 logs)."""
    res = sinkhorn_stabilized(C * LOG2E, a, b, mask=mask, **kw)
    return res, res.kernel.plan()


@pytest.mark.parametrize("per_shape", [True, False])
@pytest.mark.parametrize("numpy_loop", [True, False])
@pytest.mark.parametrize("B", [1, 2])
def test_matches_the_log_domain_reference(numpy_loop, B, per_shape, monkeypatch):
    monkeypatch.setattr(_sinkhorn, "NUMPY_SCALING", numpy_loop)
    schedule(monkeypatch, per_shape)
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
@pytest.mark.parametrize("per_shape", [True, False])
def test_numpy_and_torch_loops_agree(dtype, rtol, per_shape, monkeypatch):
    schedule(monkeypatch, per_shape)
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


def _batch_of_unequal_shapes(dtype=torch.float32):
    """Three shapes of one batch: a sharp kernel (many iterations), a flat one (few), and one
    with padded columns, so each stops at its own iteration."""
    parts = [problem(1, 48, 40, dtype, seed=s, scale=sc) for s, sc in ((11, 60.0), (12, 2.0),
                                                                        (13, 20.0))]
    C, a, b, mask = (torch.cat(x) for x in zip(*parts, strict=True))
    mask[:2] = True  # problem() pads its last column; keep that only in the third shape
    b = torch.cat([p[2] if i == 2 else torch.full_like(p[2], 1 / 40) for i, p in
                   enumerate(parts)])
    return C, a, b, mask


@pytest.mark.parametrize("numpy_loop", [True, False])
def test_a_cpu_batch_is_projected_shape_by_shape(numpy_loop, monkeypatch):
    """PER_SHAPE: each shape of a batch gets exactly what it gets projected alone (its own
    stopping point and over-relaxation, whatever its batch mates), into one kernel buffer."""
    monkeypatch.setattr(_sinkhorn, "NUMPY_SCALING", numpy_loop)
    schedule(monkeypatch, True)
    C, a, b, mask = _batch_of_unequal_shapes()
    w0 = (1.0, 1.3, 1.1)
    out = torch.empty_like(C)
    res = sinkhorn_stabilized(C.clone() * LOG2E, a, b, mask=mask, tol=1e-6, max_iter=5000,
                              omega_init=w0, out=out)
    assert res.kernel.K.data_ptr() == out.data_ptr()
    assert isinstance(res.omega, tuple) and len(res.omega) == 3
    P = res.kernel.plan()
    iters = []
    for i in range(3):
        one = sinkhorn_stabilized(C[i : i + 1].clone() * LOG2E, a[i : i + 1], b[i : i + 1],
                                  mask=mask[i : i + 1], tol=1e-6, max_iter=5000,
                                  omega_init=w0[i])
        iters.append(one.n_iter)
        assert torch.equal(P[i : i + 1], one.kernel.plan())
        assert torch.equal(res.F[i], one.F[0]) and torch.equal(res.G[i], one.G[0])
        assert res.omega[i] == one.omega and torch.equal(res.error[i : i + 1], one.error)
    # The shapes really stop apart (the batched loop would run all to the slowest's count).
    assert res.n_iter == max(iters) and min(iters) < max(iters)
    assert float(res.error.max()) < 1e-6 and (P[2, :, -1] == 0).all()


def test_shape_by_shape_and_batched_agree_to_the_tolerance(monkeypatch):
    """The two schedules reach the same fixed point; they stop at different iterations, so
    their plans differ by about the tolerance (PLAN_RTOL_F32)."""
    C, a, b, mask = _batch_of_unequal_shapes()
    plans = []
    for per_shape in (True, False):
        schedule(monkeypatch, per_shape)
        res, P = fast_plan(C.clone(), a, b, mask, tol=1e-6, max_iter=5000)
        assert float(res.error.max()) < 1e-6
        plans.append(P)
    assert torch.allclose(plans[0], plans[1], atol=PLAN_RTOL_F32 * float(plans[1].max()), rtol=0)


def test_per_shape_over_relaxations_must_match_the_batch(monkeypatch):
    schedule(monkeypatch, True)
    C, a, b, mask = _batch_of_unequal_shapes()
    with pytest.raises(ValueError, match="2 over-relaxations for a batch of 3"):
        sinkhorn_stabilized(C * LOG2E, a, b, mask=mask, omega_init=(1.0, 1.2))


class _Calls(TorchFunctionMode):
    """Records the torch functions and methods called under it, as (name, dims of the first
    argument)."""

    def __init__(self):
        super().__init__()
        self.names: list[tuple[str, int]] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        first = args[0] if args else None
        self.names.append((getattr(func, "__name__", str(func)),
                           first.ndim if isinstance(first, torch.Tensor) else -1))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("per_shape", [True, False])
def test_a_mask_with_nothing_padded_is_not_applied(per_shape, monkeypatch):
    """An all-True mask gives what no mask gives, without the fill: a read-write pass over C
    (B,M,N) that changed nothing (5 % of a Siamese epoch at the paper's size); a real mask is
    still applied."""
    schedule(monkeypatch, per_shape)
    C, a, b, mask = problem(2, 16, 12, seed=9)
    C2 = C * LOG2E
    full = torch.ones(2, 12, dtype=torch.bool)
    b_full = torch.full((2, 12), 1 / 12, dtype=C.dtype)
    with _Calls() as calls:
        with_mask = sinkhorn_stabilized(C2.clone(), a, b_full, mask=full, tol=1e-12,
                                        max_iter=100_000)
    assert ("masked_fill_", 3) not in calls.names
    without = sinkhorn_stabilized(C2.clone(), a, b_full, tol=1e-12, max_iter=100_000)
    assert torch.equal(with_mask.kernel.plan(), without.kernel.plan())
    with _Calls() as calls:
        padded = sinkhorn_stabilized(C2.clone(), a, b, mask=mask, tol=1e-12, max_iter=100_000)
    assert ("masked_fill_", 3) in calls.names and (padded.kernel.plan()[-1, :, -1] == 0).all()


def test_only_a_batch_of_large_kernels_is_projected_shape_by_shape(monkeypatch):
    """Small batches stay in cache batched (the per-shape loop's overhead would dominate):
    the schedule switches at PER_SHAPE_MIN_BYTES of kernel, and never for one shape."""
    monkeypatch.setattr(_sinkhorn, "PER_SHAPE", True)
    monkeypatch.setattr(_sinkhorn, "PER_SHAPE_MIN_BYTES", 2 * 16 * 12 * 8)  # B=2 float64 below
    C, a, b, mask = problem(2, 16, 12, seed=4)
    assert _sinkhorn._per_shape(C) and not _sinkhorn._per_shape(C[:1])
    assert not _sinkhorn._per_shape(C.float())  # half the bytes
    res = sinkhorn_stabilized(C * LOG2E, a, b, mask=mask)
    assert isinstance(res.omega, tuple)
    res = sinkhorn_stabilized(C.float() * LOG2E, a.float(), b.float(), mask=mask)
    assert isinstance(res.omega, float)
    monkeypatch.setattr(_sinkhorn, "PER_SHAPE", False)
    assert not _sinkhorn._per_shape(C)
