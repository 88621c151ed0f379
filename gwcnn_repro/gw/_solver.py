"""Entropic Gromov–Wasserstein maps (Solomon, Peyré, Kim, Sra 2016, Alg. 1) with implicit gradients.

Shape legend: B batch, M grid cells (rows, the target domain Σ0), N shape points (columns).

The objective (paper Eq. 1) over densities Γ (M,N) with Γμ = 1 and Γᵀμ0 = 1 is

    Σ (D0_ij − D_kl)² Γ_ik Γ_jl μ0_i μ0_j μ_k μ_l − α H(Γ),

and its coupling is T = diag(μ0)·Γ·diag(μ). One outer iteration of Alg. 1 is

    A = D0·T·D / α,   K = exp(η·A) ⊙ Γ^(1−η),   Γ ← Sinkhorn projection of K,

where the marginal-only terms of the GW gradient are rank-one and absorbed by the Sinkhorn
scalings. POT's ``entropic_gromov_wasserstein`` (square loss, PGD) uses the Sinkhorn cost
2·(constC − 2·D0·T·D) with regulariser ε, i.e. the kernel exp(4·D0·T·D/ε): the same iteration
as η = 1 here when ε = 4α (checked in ``tests/test_gw_solver.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import torch
from torch import Tensor

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw._implicit import SchurFactor, sinkhorn_implicit_vjp
from gwcnn_repro.gw._products import GWProducts
from gwcnn_repro.gw._sinkhorn import LOG2E, ScaledKernel, sinkhorn_log, sinkhorn_stabilized
from gwcnn_repro.gw.lowrank import LowRankMetric
from gwcnn_repro.gw.settings import GWSettings

Backward = Literal["implicit", "unrolled"]
#: A metric as the solver takes it: dense (a Tensor) or factored (U·diag(s)·Uᵀ).
Metric = Tensor | LowRankMetric

#: β of the potentials' extrapolation between outer iterations (see :func:`_extrapolate`).
_G_EXTRAPOLATION = 0.8

# Measures must sum to one (Γμ = 1 and Γᵀμ0 = 1 force equal masses); float32 sums of ~1000
# positive entries drift by ~1e-6, so 1e-4 only rejects genuinely unnormalised input.
MASS_TOL = 1e-4


@dataclass(frozen=True)
class WarmStart:
    """State carried from one solve to the next (paper §3.2: Γ of the previous epoch).

    Attributes:
        gamma: (B,M,N) or (M,N) density to start the outer iterations from.
        potentials: (B,N) or (N,) column potentials of the last Sinkhorn projection, or None.
    """

    gamma: Tensor
    potentials: Tensor | None = None


@dataclass(frozen=True)
class GWSolution:
    """Result of :func:`gw_solve`.

    Attributes:
        plan: (B,M,N) or (M,N) the coupling T = diag(μ0)·Γ·diag(μ) (sums to 1), differentiable.
            Images need only T: Γ·diag(μ)·f = diag(1/μ0)·T·f, which saves forming Γ.
        potentials: (B,N) or (N,) column potentials of the last projection (detached), for
            warm starts.
        n_outer: outer (GW) iterations run.
        n_grad: how many of the last outer iterations the backward differentiates.
        inner_iters: Sinkhorn scaling iterations used at each outer iteration.
        marginal_error: (B,) or () relative L1 error of the row marginal of the final coupling.
        converged: every projection reached the Sinkhorn tolerance.
        shape_converged: (B,) or () bool, per shape: the last projection met the tolerance and
            no projection ran into the iteration cap.
        row_marginal, col_marginal: the μ0 (B,M)/(M,) and masked μ (B,N)/(N,) that T matches.
    """

    plan: Tensor
    potentials: Tensor
    n_outer: int
    n_grad: int
    inner_iters: tuple[int, ...]
    marginal_error: Tensor
    converged: bool
    shape_converged: Tensor
    row_marginal: Tensor
    col_marginal: Tensor

    @cached_property
    def gamma(self) -> Tensor:
        """(B,M,N) or (M,N) the soft map Γ = T / (μ0 ⊗ μ), a density (Γμ = 1, Γᵀμ0 = 1).

        Formed on first access (a full copy of the plan), differentiable; 0 on padded columns.
        """
        b = self.col_marginal
        b_safe = torch.where(b > 0, b, torch.ones_like(b))
        return self.plan / (self.row_marginal[..., :, None] * b_safe[..., None, :])

    def warm_start(self) -> WarmStart:
        """Detached state for the next call on the same shape(s)."""
        return WarmStart(gamma=self.gamma.detach(), potentials=self.potentials.detach())

    def coupling(self, mu0: Tensor, mu: Tensor) -> Tensor:
        """T = diag(μ0)·Γ·diag(μ), the transport plan (sums to 1)."""
        return mu0[..., :, None] * self.gamma * mu[..., None, :]


@dataclass(frozen=True)
class _Run:
    """What one call solves with: the caller's settings plus the two things the call fixes."""

    settings: GWSettings
    n_iter: int  # outer iterations of this call (cold or warm)
    solve_dtype: torch.dtype  # of the implicit Schur-complement solve

    @property
    def eta(self) -> float:
        return self.settings.eta

    @property
    def scale(self) -> float:
        """η/α, the factor of D0·T·D in the log-kernel."""
        return self.settings.eta / self.settings.alpha


def _fail(msg: str) -> None:
    raise GWInputError(f"entropic_gw: {msg}")


def _metric_parts(name: str, X: Metric, sym: str) -> tuple[int | None, int, list[Tensor]]:
    """(batch size or None, side n, the tensors holding X) of a dense or factored metric."""
    if isinstance(X, LowRankMetric):
        U, s = X.U, X.s
        for part, t in (("U", U), ("s", s)):
            if not isinstance(t, Tensor) or not t.is_floating_point():
                _fail(f"{name}.{part} must be a floating-point torch.Tensor")
        if U.ndim not in (2, 3) or tuple(s.shape) != (*U.shape[:-2], U.shape[-1]):
            _fail(
                f"factored {name} needs U ({sym},r) with s (r,), or U (B,{sym},r) with s (B,r); "
                f"got U {tuple(U.shape)}, s {tuple(s.shape)}"
            )
        if torch.is_grad_enabled() and (U.requires_grad or s.requires_grad):
            _fail(
                f"gradients with respect to a factored {name} (its U, s) are not supported: "
                f"pass {name} dense to differentiate in it, or detach the factors"
            )
        return (U.shape[0] if U.ndim == 3 else None), U.shape[-2], [U, s]
    if not isinstance(X, Tensor):
        _fail(f"{name} must be a torch.Tensor or a LowRankMetric, got {type(X).__name__}")
    if not X.is_floating_point():
        _fail(f"{name} must be floating point, got {X.dtype}")
    if X.ndim not in (2, 3) or X.shape[-1] != X.shape[-2]:
        _fail(f"{name} must be ({sym},{sym}) or (B,{sym},{sym}), got {tuple(X.shape)}")
    return (X.shape[0] if X.ndim == 3 else None), X.shape[-1], [X]


def _check_inputs(D0: Metric, D: Metric, mu0: Tensor, mu: Tensor, mask: Tensor | None) -> None:
    B0, M, parts0 = _metric_parts("D0", D0, "M")
    B, N, parts = _metric_parts("D", D, "N")
    for name, t in (("mu0", mu0), ("mu", mu)):
        if not isinstance(t, Tensor):
            _fail(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            _fail(f"{name} must be floating point, got {t.dtype}")
    if B0 is not None and B0 != B:
        _fail(f"a batched D0 (B={B0}) needs a batched D with the same B, got B={B}")
    want_mu = (B, N) if B is not None else (N,)
    if tuple(mu.shape) != want_mu:
        _fail(f"mu must have shape {want_mu} to match D, got {tuple(mu.shape)}")
    Bm = 1 if B is None else B
    if mu0.shape[-1] != M or mu0.ndim not in (1, 2) or (mu0.ndim == 2 and mu0.shape[0] != Bm):
        _fail(f"mu0 must be (M,) or (B,M) with M={M}, got {tuple(mu0.shape)}")
    tensors = [*parts0, *parts, mu0, mu]
    dtypes = {t.dtype for t in tensors}
    if len(dtypes) != 1:
        _fail(f"all inputs must share one dtype, got {sorted(str(d) for d in dtypes)}")
    devices = {t.device for t in tensors}
    if len(devices) != 1:
        _fail(f"all inputs must be on one device, got {sorted(str(d) for d in devices)}")
    if mask is not None:
        if mask.dtype != torch.bool or tuple(mask.shape) != want_mu:
            _fail(f"mask must be bool with shape {want_mu}, got {mask.dtype} {tuple(mask.shape)}")
        if not bool(mask.any(dim=-1).all()):
            _fail("every shape needs at least one unmasked point")
    with torch.no_grad():
        named = [("D0", t) for t in parts0] + [("D", t) for t in parts]
        for name, t in [*named, ("mu0", mu0), ("mu", mu)]:
            if not bool(torch.isfinite(t).all()):
                _fail(f"{name} contains NaN or inf")
        _check_measures(mu0, mu, mask)


def _check_measures(mu0: Tensor, mu: Tensor, mask: Tensor | None) -> None:
    if bool((mu0 <= 0).any()):
        _fail("mu0 must be positive")
    valid_mu = mu if mask is None else torch.where(mask, mu, torch.ones_like(mu))
    if bool((valid_mu <= 0).any()):
        _fail("mu must be positive on unmasked points (mask out points with zero mass)")
    masked_mu = mu if mask is None else torch.where(mask, mu, torch.zeros_like(mu))
    for name, t in (("mu0", mu0), ("mu", masked_mu)):
        err = float((t.sum(dim=-1) - 1.0).abs().max())
        if err > MASS_TOL:
            _fail(f"{name} must sum to 1 (off by {err:.3g}); normalise the measure")


#: The forward keeps T·U of each differentiated coupling for the backward's gradient in D0
#: (``GWProducts.last_TU``: the same product, bit for bit); False recomputes it there (a switch
#: for benchmarks: (B,M,r) floats a coupling, against one (B,M,N)x(N,r) GEMM each).
KEEP_TU = True


def _gw_forward(
    prod: GWProducts,
    a: Tensor,
    b: Tensor,
    T0: Tensor,
    G0: Tensor | None,
    mask: Tensor | None,
    cfg: _Run,
    n_keep: int,
) -> tuple[list[Tensor], Tensor, list[int], Tensor, list[Tensor]]:
    """Outer loop of Alg. 1 without autograd; returns the couplings T^(I−n_keep)..T^I (and,
    last, T·U for each of them but T^I where the products formed it: ``GWProducts.last_TU``).

    ``n_keep`` = I keeps T^0..T^I (a backward through every iteration); ``n_keep`` = k < I keeps
    only what a backward through the last k iterations needs; 0 keeps T^I alone (no backward).
    ``prod`` is built with the base-2 scale (η/α)·log2(e) (see ``_sinkhorn``). A coupling that
    is not kept is never formed when a metric is factored (the next product takes it as
    diag(u)·K·diag(v)), and its kernel buffer takes the next one, so that part of the loop
    allocates nothing.
    """
    first_kept = cfg.n_iter - n_keep  # index of the first coupling returned
    Ts = [T0] if first_kept == 0 else []
    TUs: list[Tensor] = []
    G = None if G0 is None else G0 * LOG2E  # base-2 column potentials
    G_prev = None
    inner: list[int] = []
    err = torch.zeros_like(a[:, 0])
    loga_logb = None
    if cfg.eta != 1.0:
        loga_logb = (
            torch.log(a)[:, :, None]
            + torch.log(torch.where(b > 0, b, torch.ones_like(b)))[:, None, :]
        )
    T: Tensor | ScaledKernel = T0
    omega = 1.0  # over-relaxation, adapted inside each projection and carried to the next
    # Work buffers reused by every outer iteration: fresh 4 MB allocations cost about 1 ms
    # each in page faults here, as much as the elementwise passes themselves.
    prod.prepare(T0)
    C = torch.empty_like(T0)
    K_buf = None
    F = None  # base-2 row potentials of the last projection (only where the GEMM adds them)
    log2a = torch.log2(a)
    for i in range(1, cfg.n_iter + 1):
        G_start = _extrapolate(G, G_prev)
        # Row shift: the last row potentials, less log2 a so that the rows sum to about 1.
        f = None if F is None else F - log2a
        prod.kernel_into(T, G_start, out=C, f=f)  # C = log2(e)·(η·D0·T·D/α + G) (+ f)
        if KEEP_TU and n_keep and i - 1 >= first_kept and prod.last_TU is not None:
            TUs.append(prod.last_TU)  # T^(i−1)·U, which the backward's gradient in D0 needs
        if loga_logb is not None:
            C.add_(((1.0 - cfg.eta) * LOG2E) * (torch.log(T) - loga_logb))
        res = sinkhorn_stabilized(
            C, a, b, mask=mask, tol=cfg.settings.sinkhorn_tol,
            max_iter=cfg.settings.sinkhorn_max_iter, omega_init=omega, out=K_buf,
            row_shifted=f is not None,
        )
        omega = res.omega
        if prod.fuses_row_shift:
            F = res.F if f is None else res.F.add_(f)
        G_prev = G
        G = res.G if G_start is None else res.G.add_(G_start)
        if mask is not None:
            G.masked_fill_(~mask, 0.0)
        kept = i >= first_kept
        if kept or prod.dense or loga_logb is not None or i == cfg.n_iter:
            T = res.kernel.plan()
            K_buf = None if kept else T  # a kept coupling keeps its memory
        else:
            T, K_buf = res.kernel, res.kernel.K
        if kept:
            Ts.append(T)
        inner.append(res.n_iter)
        err = res.error
    G = torch.zeros_like(b) if G is None else G / LOG2E
    if len(TUs) != len(Ts) - 1:
        TUs = []  # not every coupling's (the dense product): the backward forms them itself
    return Ts, G, inner, err, TUs


def _extrapolate(G: Tensor | None, G_prev: Tensor | None) -> Tensor | None:
    """Starting column potentials of the next projection: G + β·(G − G_prev).

    The potentials drift smoothly from one outer iteration to the next; starting from the
    linear extrapolation instead of G cut the Sinkhorn iterations of cold 50-iteration solves
    of 5 SHREC'11 shapes (n = 1000, alpha = 0.005, rank-64 D) from 2768 to 1891 in all, and of
    the warm 5-iteration solves after them from 63 to 36, at β = 0.8 (β = 0.5: 2337 and 47;
    β = 1: 2176 and 44; β = 1.5 overshoots: 4033 and 582). The fixed point is unchanged: only
    where the projection starts.
    """
    if G is None or G_prev is None:
        return G
    return torch.lerp(G_prev, G, 1.0 + _G_EXTRAPOLATION)


class _EntropicGW(torch.autograd.Function):
    """Γ(D0, D) with the implicit backward; stores only the couplings it differentiates
    (T^(I−k)..T^I for the last k = ``diag["n_grad"]`` iterations: memory O(k·M·N)).

    D0 and D are the dense tensors (None where that metric comes factored); factors travel in
    ``forms`` = (F0, F) and are constants of the backward."""

    @staticmethod
    def forward(ctx, D0, D, a, b, T0, G0, mask, forms, cfg, diag):  # type: ignore[override]
        n_keep = diag["n_grad"] if diag["need_grad"] else 0
        F0, F = forms
        prod = GWProducts(D0, F0, D, F, cfg.scale * LOG2E)  # the loop's base-2 kernel
        Ts, G, inner, err, TUs = _gw_forward(prod, a, b, T0, G0, mask, cfg, n_keep)
        diag["G"], diag["inner"], diag["err"] = G, inner, err
        ctx.cfg = cfg
        ctx.mask = mask
        # A factor of each shape's Schur complement at a nearby coupling (the warm store's, see
        # _implicit), and who is told of the rows the backward factorises afresh.
        ctx.precond, ctx.on_factor = diag.get("precond"), diag.get("on_factor")
        # Saved (not kept as a ctx attribute) so autograd frees them after the backward: as an
        # attribute they lived as long as anything referenced the graph, and a Siamese loop's
        # peak RSS grew by ~0.5 GB a step (scripts/bench_step_memory.py).
        ctx.n_couplings = len(Ts)
        ctx.n_tu = len(TUs)
        # Truncated (k < I): T^(I−k) is treated as a constant, as a detached warm start is.
        ctx.reaches_T0 = n_keep == cfg.n_iter
        factors = [t for f in (F0, F) for t in ((f.U, f.s) if f is not None else (None, None))]
        ctx.save_for_backward(D0, D, *factors, a, b, *TUs, *Ts)  # couplings last
        return Ts[-1]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gT):  # type: ignore[override]
        D0, D, U0, s0, U, s, a, b, *rest = ctx.saved_tensors
        TUs, Ts = rest[:ctx.n_tu], rest[ctx.n_tu:]
        F0 = None if U0 is None else LowRankMetric(U0, s0)
        F = None if U is None else LowRankMetric(U, s)
        cfg: _Run = ctx.cfg
        prod = GWProducts(D0, F0, D, F, cfg.scale)  # adjoint() takes ∂L/∂C, applies η/α
        need_D0, need_D, need_a, need_b, need_T0 = ctx.needs_input_grad[:5]
        need_T0 = need_T0 and ctx.reaches_T0
        gD0 = torch.zeros_like(D0) if need_D0 else None
        gD = torch.zeros_like(D) if need_D else None
        ga = torch.zeros_like(a) if need_a else None
        gb = torch.zeros_like(b) if need_b else None
        gT0 = None
        valid_b = b > 0
        b_safe = torch.where(valid_b, b, torch.ones_like(b))
        W = Ts[-1] * gT  # ∂L/∂log T^I
        # The Schur factor at T^I preconditions the systems at T^(I-1), ... (see _implicit);
        # a factor passed in (a previous epoch's) preconditions T^I's as well.
        factor = ctx.precond
        # Two (B,M,N) buffers for every iteration (fresh 4 MB allocations page-fault): x ⊕ y
        # in the VJP, and ∂L/∂T^{i−1}; ∂L/∂C takes W's memory, and the next W takes its.
        work, gT_buf = torch.empty_like(W), torch.empty_like(W)
        for i in range(len(Ts) - 1, 0, -1):
            gC, x, y, factor = sinkhorn_implicit_vjp(
                Ts[i], a, b, W, ctx.mask, cfg.solve_dtype, return_xy=True, precond=factor,
                return_factor=True, overwrite_W=True, work=work,
            )
            if ctx.on_factor is not None and factor is not None and factor.fresh is not None \
                    and bool(factor.fresh.any()):
                ctx.on_factor(factor)
            if need_a:
                ga += x
            if need_b:
                gb += torch.where(valid_b, y, torch.zeros_like(y))
            if cfg.eta != 1.0:
                # C^i holds (1 − η)·log Γ^{i−1} = (1 − η)·(log T^{i−1} − log a ⊕ log b).
                if need_a:
                    ga -= (1.0 - cfg.eta) * gC.sum(dim=2) / a
                if need_b:
                    gb -= (1.0 - cfg.eta) * torch.where(valid_b, gC.sum(dim=1) / b_safe, 0.0)
            T_prev = Ts[i - 1]
            need_T = not (i == 1 and not need_T0)
            # ∂L/∂T^{i−1} through A^i; gC·(η/α) = ∂L/∂(D0·T·D), the scale applied inside.
            gT_prev = prod.adjoint(gC, T_prev, gD0, gD, need_T, out=gT_buf,
                                   TU=TUs[i - 1] if TUs else None)
            if not need_T:
                break
            if i > 1:
                if cfg.eta == 1.0:
                    W = torch.mul(T_prev, gT_prev, out=gC)  # gC is dead once gT_prev is formed
                else:
                    W = T_prev * gT_prev + (1.0 - cfg.eta) * gC
            elif need_T0:
                gT0 = gT_prev
                if cfg.eta != 1.0:
                    T0_safe = torch.where(T_prev > 0, T_prev, torch.ones_like(T_prev))
                    gT0 = gT0 + (1.0 - cfg.eta) * torch.where(T_prev > 0, gC / T0_safe, 0.0)
        return gD0, gD, ga, gb, gT0, None, None, None, None, None


def _gw_unrolled(prod: GWProducts, a, b, T0, mask, cfg: _Run, n_grad: int):
    """Slow reference: the same outer loop with autograd through every log-domain iteration
    (of the last ``n_grad``; the ones before run without a graph)."""
    T = T0
    inner: list[int] = []
    err = torch.zeros_like(a[:, 0])
    G = torch.zeros_like(b)
    logb = torch.log(torch.where(b > 0, b, torch.ones_like(b)))
    for i in range(cfg.n_iter):
        if i == cfg.n_iter - n_grad and i > 0:
            T = T.detach()
        with torch.set_grad_enabled(torch.is_grad_enabled() and i >= cfg.n_iter - n_grad):
            T, G, n, err = _unrolled_step(prod, a, b, T, logb, mask, cfg)
        inner.append(n)
    return T, G.detach(), inner, err


def _unrolled_step(prod: GWProducts, a, b, T, logb, mask, cfg: _Run):
    """One outer iteration of the reference, differentiable by plain autograd."""
    C = prod.kernel(T)
    if cfg.eta != 1.0:
        C = C + (1.0 - cfg.eta) * (torch.log(T) - torch.log(a)[:, :, None] - logb[:, None, :])
    s = cfg.settings
    res = sinkhorn_log(C, a, b, mask=mask, tol=s.sinkhorn_tol, max_iter=s.sinkhorn_max_iter)
    return res.P, res.G, res.n_iter, res.error


def gw_solve(
    D0: Metric,
    D: Metric,
    mu0: Tensor,
    mu: Tensor,
    settings: GWSettings | None = None,
    *,
    n_iter: int | None = None,
    n_iter_grad: int | None = None,
    init: WarmStart | Tensor | None = None,
    mask: Tensor | None = None,
    backward: Backward = "implicit",
    solve_dtype: torch.dtype | None = None,
    precond: SchurFactor | None = None,
    on_factor: Callable[[SchurFactor], None] | None = None,
) -> GWSolution:
    """Entropic GW soft map Γ between the grid (D0, μ0) and a shape (D, μ), Alg. 1 of [SPKS16].

    Args:
        D0: (M,M) or (B,M,M) target metric (the grid's, learnable), or a fixed grid metric
            factored, a :class:`LowRankMetric` with U0 (M,q) or (B,M,q).
        D: (N,N) or (B,N,N) source metric, normalised by its maximum (paper §3.2), or its
            factors, a :class:`LowRankMetric` with U (N,r) or (B,N,r) (zero rows on padding;
            zero columns with s = 0 where a batch mixes ranks). The products then cost
            O(M·N·r) instead of O(M·N·(M + N)), and the gradient in a dense D0 is the exact
            gradient of Γ(D0, U·diag(s)·Uᵀ). Factors are constants: a factor that requires
            grad raises :class:`GWInputError`. The forms are used as given: this function
            does not apply ``settings.d_rank`` / ``d0_rank`` (the layer does).
        mu0: (M,) or (B,M) target measure, sums to 1.
        mu: (N,) or (B,N) source measure, sums to 1 over unmasked points.
        settings: α, η and the Sinkhorn tolerance and cap (None: ``GWSettings()``, the paper's).
        n_iter: outer iterations I of this call (None: ``settings.n_iter_cold``; pass
            ``settings.n_iter_warm`` for a warm start, as :class:`MetricAlignment` does).
        n_iter_grad: differentiate only the last k of the I iterations. None differentiates
            all I: this low-level function does not apply ``settings.grad_iters_for`` (the
            layer does). The first I − k iterations run without a graph and T^(I−k) enters the
            backward as a constant, exactly as a detached warm start does; k = 5 on a cold
            50-iteration solve costs a ninth of the memory and backward time of k = 50.
        init: a :class:`WarmStart` (or a bare Γ) from a previous solve; default Γ = 1.
        mask: (N,) or (B,N) bool, False on padding so shapes with different N share a batch.
        backward: "implicit" (default; implicit differentiation of each converged projection,
            chained through the outer iterations) or "unrolled" (autograd through every
            log-domain Sinkhorn iteration: slow, memory-hungry, the reference).
        solve_dtype: dtype of the implicit Schur-complement solve; None uses the inputs' dtype.
            A float32 solve changed SHREC'11 gradients by < 1e-5 relative at alpha 1e-3..2e-2,
            below the float32 pipeline's own error against float64 (2e-6..4e-4), at 0.6x the cost.
        precond: (implicit backward) a :class:`~gwcnn_repro.gw._implicit.SchurFactor` of each
            shape's Schur complement at a nearby coupling, e.g. the shape's previous epoch
            (:func:`~gwcnn_repro.gw._implicit.assemble_factor`; in the solve dtype): the first
            Schur system of the backward is then solved by CG instead of being factorised.
            Rows it does not fit are factorised directly; the gradient is the same to the CG
            tolerance.
        on_factor: called during the backward with each factor that has rows factorised
            afresh (``factor.fresh``), so a store can keep them for the next solve.

    Returns:
        A :class:`GWSolution`; ``.gamma`` is differentiable with respect to D0, D, mu0 and mu.
        Gradients in mu, mu0 are exact along perturbations that keep both masses equal (the
        only feasible ones); the mass direction itself carries an arbitrary gauge.

    Raises:
        GWInputError: naming the argument, for bad shapes, dtypes, devices, values or
            measures that do not sum to 1.
    """
    settings = _settings(settings)
    _check_inputs(D0, D, mu0, mu, mask)
    n_iter, n_iter_grad = _iterations(settings, n_iter, n_iter_grad)
    if backward not in ("implicit", "unrolled"):
        raise GWInputError(
            f"entropic_gw: backward must be 'implicit' or 'unrolled', got {backward!r}"
        )
    batched = D.ndim == 3
    if not batched:
        D = LowRankMetric(D.U[None], D.s[None]) if isinstance(D, LowRankMetric) else D[None]
        mu = mu[None]
        mask = None if mask is None else mask[None]
    B, M = mu.shape[0], (D0.n if isinstance(D0, LowRankMetric) else D0.shape[-1])
    dtype, device = mu.dtype, mu.device
    a = mu0.expand(B, M) if mu0.ndim == 1 else mu0
    b = mu if mask is None else torch.where(mask, mu, torch.zeros_like(mu))
    # Both marginals must carry the same mass, exactly: a mismatch (allowed up to MASS_TOL, e.g.
    # a float32-rounded μ used in float64) bounds the row error from below, and a projection
    # asked for less ran to its iteration cap (3000 of 3000 at tolerance 1e-10, measured).
    b = b * (a.sum(dim=-1, keepdim=True) / b.sum(dim=-1, keepdim=True))
    T0, G0 = _initial_coupling(init, a, b, dtype, device)

    cfg = _Run(settings, n_iter, solve_dtype or dtype)
    D0d, F0 = (None, D0) if isinstance(D0, LowRankMetric) else (D0, None)
    Dd, F = (None, D) if isinstance(D, LowRankMetric) else (D, None)
    if backward == "implicit":
        dense = [t for t in (D0d, Dd, mu0, mu) if t is not None]
        need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in dense)
        diag: dict = {"need_grad": need_grad, "n_grad": n_iter_grad, "precond": precond,
                      "on_factor": on_factor}
        T = _EntropicGW.apply(D0d, Dd, a, b, T0, G0, mask, (F0, F), cfg, diag)
        G, inner, err = diag["G"], diag["inner"], diag["err"]
    else:
        prod = GWProducts(D0d, F0, Dd, F, cfg.scale)
        T, G, inner, err = _gw_unrolled(prod, a, b, T0, mask, cfg, n_iter_grad)

    hit_cap = max(inner) >= settings.sinkhorn_max_iter
    shape_ok = (err <= settings.sinkhorn_tol) & (not hit_cap)
    converged = bool(shape_ok.all())
    if not batched:
        T, G, err, shape_ok, a, b = T[0], G[0], err[0], shape_ok[0], a[0], b[0]
    return GWSolution(
        plan=T,
        potentials=G.detach(),
        n_outer=n_iter,
        n_grad=n_iter_grad,
        inner_iters=tuple(inner),
        marginal_error=err.detach(),
        converged=converged,
        shape_converged=shape_ok,
        row_marginal=a,
        col_marginal=b,
    )


def _settings(settings: GWSettings | None) -> GWSettings:
    if settings is None:
        return GWSettings()
    if not isinstance(settings, GWSettings):
        raise GWInputError(
            f"entropic_gw: settings must be a GWSettings, got {type(settings).__name__}"
        )
    return settings


def _iterations(settings: GWSettings, n_iter: int | None, n_iter_grad: int | None):
    """(I, k): the outer iterations of this call and how many of the last ones to differentiate."""
    n_iter = settings.n_iter_cold if n_iter is None else n_iter
    if isinstance(n_iter, bool) or not isinstance(n_iter, int) or n_iter < 1:
        raise GWInputError(f"entropic_gw: n_iter must be an integer >= 1, got {n_iter!r}")
    n_iter_grad = n_iter if n_iter_grad is None else n_iter_grad
    if isinstance(n_iter_grad, bool) or not isinstance(n_iter_grad, int) or not (
        1 <= n_iter_grad <= n_iter
    ):
        raise GWInputError(
            f"entropic_gw: n_iter_grad must be in [1, n_iter={n_iter}], got {n_iter_grad!r}"
        )
    return n_iter, n_iter_grad


def _initial_coupling(
    init: WarmStart | Tensor | None, a: Tensor, b: Tensor, dtype: torch.dtype,
    device: torch.device,
) -> tuple[Tensor, Tensor | None]:
    """T^0 (B,M,N) from ``init`` (the product coupling when None) and the warm potentials."""
    B, M, N = a.shape[0], a.shape[1], b.shape[1]
    G0 = None
    if init is None:
        gamma0 = None
    elif isinstance(init, WarmStart):
        gamma0, G0 = init.gamma, init.potentials
    elif isinstance(init, Tensor):
        gamma0 = init
    else:
        raise GWInputError(f"entropic_gw: init must be a WarmStart or a Tensor, got {type(init)}")
    if gamma0 is None:
        T0 = a[:, :, None] * b[:, None, :]
    else:
        gamma0 = gamma0.detach().to(device=device, dtype=dtype)
        if gamma0.ndim == 2:
            gamma0 = gamma0[None]
        if tuple(gamma0.shape) != (B, M, N):
            raise GWInputError(
                f"entropic_gw: init gamma must be {(B, M, N)}, got {tuple(gamma0.shape)}"
            )
        T0 = a[:, :, None] * gamma0 * b[:, None, :]
        T0 = T0 / T0.sum(dim=(1, 2), keepdim=True)
    if G0 is not None:
        G0 = G0.detach().to(device=device, dtype=dtype).reshape(B, N)
    return T0, G0


def saved_couplings(t: Tensor) -> list[Tensor]:
    """The couplings that the implicit GW backward feeding ``t`` keeps (empty if none): how a
    test or a benchmark sees what a solve holds in memory for its backward."""
    todo, seen = [t.grad_fn], set()
    while todo:
        fn = todo.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        if hasattr(fn, "n_couplings"):
            return list(fn.saved_tensors[-fn.n_couplings:])
        todo.extend(nxt for nxt, _ in fn.next_functions)
    return []


def entropic_gw(
    D0: Metric, D: Metric, mu0: Tensor, mu: Tensor, settings: GWSettings | None = None, **kwargs
) -> Tensor:
    """Γ of :func:`gw_solve` (same arguments); use ``gw_solve`` for diagnostics and warm starts."""
    return gw_solve(D0, D, mu0, mu, settings, **kwargs).gamma
