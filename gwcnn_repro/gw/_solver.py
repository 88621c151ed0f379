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

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import torch
from torch import Tensor

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw._implicit import sinkhorn_implicit_vjp
from gwcnn_repro.gw._sinkhorn import sinkhorn_log, sinkhorn_stabilized

Backward = Literal["implicit", "unrolled"]

# Measures must sum to one (Γμ = 1 and Γᵀμ0 = 1 force equal masses); float32 sums of ~1000
# positive entries drift by ~1e-6, so 1e-4 only rejects genuinely unnormalised input.
MASS_TOL = 1e-4


@dataclass(frozen=True)
class WarmStart:
    """State carried from one solve to the next (paper §3.2: Γ of the previous epoch).

    Attributes:
        gamma: (B,M,N) or (M,N) density to start the outer iterations from.
        G: (B,N) or (N,) column potentials of the last Sinkhorn projection, or None.
    """

    gamma: Tensor
    G: Tensor | None = None


@dataclass(frozen=True)
class GWSolution:
    """Result of :func:`gw_solve`.

    Attributes:
        plan: (B,M,N) or (M,N) the coupling T = diag(μ0)·Γ·diag(μ) (sums to 1), differentiable.
            Images need only T: Γ·diag(μ)·f = diag(1/μ0)·T·f, which saves forming Γ.
        G: column potentials of the last projection (detached), for warm starts.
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
    G: Tensor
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
        return WarmStart(gamma=self.gamma.detach(), G=self.G.detach())

    def coupling(self, mu0: Tensor, mu: Tensor) -> Tensor:
        """T = diag(μ0)·Γ·diag(μ), the transport plan (sums to 1)."""
        return mu0[..., :, None] * self.gamma * mu[..., None, :]


@dataclass(frozen=True)
class _Config:
    alpha: float
    eta: float
    n_iter: int
    tol: float
    max_iter: int
    solve_dtype: torch.dtype


def _check_inputs(D0: Tensor, D: Tensor, mu0: Tensor, mu: Tensor, mask: Tensor | None) -> None:
    def fail(msg: str) -> None:
        raise GWInputError(f"entropic_gw: {msg}")

    for name, t in (("D0", D0), ("D", D), ("mu0", mu0), ("mu", mu)):
        if not isinstance(t, Tensor):
            fail(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            fail(f"{name} must be floating point, got {t.dtype}")
    if D.ndim not in (2, 3) or D.shape[-1] != D.shape[-2]:
        fail(f"D must be (N,N) or (B,N,N), got {tuple(D.shape)}")
    if D0.ndim not in (2, 3) or D0.shape[-1] != D0.shape[-2]:
        fail(f"D0 must be (M,M) or (B,M,M), got {tuple(D0.shape)}")
    batched = D.ndim == 3
    B = D.shape[0] if batched else 1
    M, N = D0.shape[-1], D.shape[-1]
    if D0.ndim == 3 and (not batched or D0.shape[0] != B):
        fail(
            f"batched D0 {tuple(D0.shape)} needs a batched D with the same B, got {tuple(D.shape)}"
        )
    want_mu = (B, N) if batched else (N,)
    if tuple(mu.shape) != want_mu:
        fail(f"mu must have shape {want_mu} to match D {tuple(D.shape)}, got {tuple(mu.shape)}")
    if mu0.shape[-1] != M or mu0.ndim not in (1, 2) or (mu0.ndim == 2 and mu0.shape[0] != B):
        fail(f"mu0 must be (M,) or (B,M) with M={M}, got {tuple(mu0.shape)}")
    dtypes = {D0.dtype, D.dtype, mu0.dtype, mu.dtype}
    if len(dtypes) != 1:
        fail(f"all inputs must share one dtype, got {sorted(str(d) for d in dtypes)}")
    devices = {D0.device, D.device, mu0.device, mu.device}
    if len(devices) != 1:
        fail(f"all inputs must be on one device, got {sorted(str(d) for d in devices)}")
    if mask is not None:
        if mask.dtype != torch.bool or tuple(mask.shape) != want_mu:
            fail(f"mask must be bool with shape {want_mu}, got {mask.dtype} {tuple(mask.shape)}")
        if not bool(mask.any(dim=-1).all()):
            fail("every shape needs at least one unmasked point")
    with torch.no_grad():
        for name, t in (("D0", D0), ("D", D), ("mu0", mu0), ("mu", mu)):
            if not bool(torch.isfinite(t).all()):
                fail(f"{name} contains NaN or inf")
        if bool((mu0 <= 0).any()):
            fail("mu0 must be positive")
        valid_mu = mu if mask is None else torch.where(mask, mu, torch.ones_like(mu))
        if bool((valid_mu <= 0).any()):
            fail("mu must be positive on unmasked points (mask out points with zero mass)")
        masked_mu = mu if mask is None else torch.where(mask, mu, torch.zeros_like(mu))
        for name, t in (("mu0", mu0), ("mu", masked_mu)):
            err = float((t.sum(dim=-1) - 1.0).abs().max())
            if err > MASS_TOL:
                fail(f"{name} must sum to 1 (off by {err:.3g}); normalise the measure")


def _gw_forward(
    D0: Tensor,
    D: Tensor,
    a: Tensor,
    b: Tensor,
    T0: Tensor,
    G0: Tensor | None,
    mask: Tensor | None,
    cfg: _Config,
    n_keep: int,
) -> tuple[list[Tensor], Tensor, list[int], Tensor]:
    """Outer loop of Alg. 1 without autograd; returns the couplings T^(I−n_keep)..T^I.

    ``n_keep`` = I keeps T^0..T^I (a backward through every iteration); ``n_keep`` = k < I keeps
    only what a backward through the last k iterations needs; 0 keeps T^I alone (no backward).
    A coupling that is not kept is overwritten by the next one, so that part of the loop
    allocates nothing.
    """
    first_kept = cfg.n_iter - n_keep  # index of the first coupling returned
    Ts = [T0] if first_kept == 0 else []
    G = G0
    inner: list[int] = []
    err = torch.zeros_like(a[:, 0])
    loga_logb = None
    if cfg.eta != 1.0:
        loga_logb = (
            torch.log(a)[:, :, None]
            + torch.log(torch.where(b > 0, b, torch.ones_like(b)))[:, None, :]
        )
    T = T0
    scale = cfg.eta / cfg.alpha
    omega = 1.0  # over-relaxation, adapted inside each projection and carried to the next
    B, M, N = T0.shape
    D0s = D0 * scale  # η/α folded into D0 once, so the GEMMs need no extra pass
    D0x = D0s.expand(B, M, M) if D0.ndim == 2 else D0s
    # Two (B,M,N) work buffers reused by every outer iteration: fresh 4 MB allocations cost
    # about 1 ms each in page faults here, as much as the elementwise passes themselves.
    D0T = torch.empty_like(T0)
    C = torch.empty_like(T0)
    for i in range(1, cfg.n_iter + 1):
        # C = η·D0·T·D/α + G (the warm-start shift). baddbmm with a broadcast G measured 2.5 ms
        # slower than bmm followed by an in-place add.
        torch.bmm(D0x, T, out=D0T)  # (B,M,N)
        torch.bmm(D0T, D, out=C)
        if G is not None:
            C.add_(G[:, None, :])
        if loga_logb is not None:
            C.add_((1.0 - cfg.eta) * (torch.log(T) - loga_logb))
        # T^{i-1} is dead once D0·T^{i-1} (and log T^{i-1}) are formed, unless it is returned
        # (or is the caller's T^0): then its memory takes T^i.
        reuse = T if (i - 1 < first_kept and T is not T0) else None
        res = sinkhorn_stabilized(
            C, a, b, mask=mask, tol=cfg.tol, max_iter=cfg.max_iter, omega_init=omega, out=reuse,
            overwrite_C=True,
        )
        omega = res.omega
        T = res.P
        G = res.G if G is None else res.G.add_(G)
        if mask is not None:
            G.masked_fill_(~mask, 0.0)
        if i >= first_kept:
            Ts.append(T)
        inner.append(res.n_iter)
        err = res.error
    if G is None:
        G = torch.zeros_like(b)
    return Ts, G, inner, err


class _EntropicGW(torch.autograd.Function):
    """Γ(D0, D) with the implicit backward; stores only the couplings it differentiates
    (T^(I−k)..T^I for the last k = ``diag["n_grad"]`` iterations: memory O(k·M·N))."""

    @staticmethod
    def forward(ctx, D0, D, a, b, T0, G0, mask, cfg, diag):  # type: ignore[override]
        n_keep = diag["n_grad"] if diag["need_grad"] else 0
        Ts, G, inner, err = _gw_forward(D0, D, a, b, T0, G0, mask, cfg, n_keep)
        diag["G"], diag["inner"], diag["err"] = G, inner, err
        ctx.cfg = cfg
        ctx.mask = mask
        # Saved (not kept as a ctx attribute) so autograd frees them after the backward: as an
        # attribute they lived as long as anything referenced the graph, and a Siamese loop's
        # peak RSS grew by ~0.5 GB a step (scripts/bench_step_memory.py).
        ctx.n_couplings = len(Ts)
        # Truncated (k < I): T^(I−k) is treated as a constant, as a detached warm start is.
        ctx.reaches_T0 = n_keep == cfg.n_iter
        ctx.save_for_backward(D0, D, a, b, *Ts)
        return Ts[-1]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gT):  # type: ignore[override]
        D0, D, a, b, *Ts = ctx.saved_tensors
        cfg: _Config = ctx.cfg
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
        # The Schur factor at T^I preconditions the systems at T^(I-1), ... (see _implicit).
        factor = None
        for i in range(len(Ts) - 1, 0, -1):
            gC, x, y, factor = sinkhorn_implicit_vjp(
                Ts[i], a, b, W, ctx.mask, cfg.solve_dtype, return_xy=True, precond=factor,
                return_factor=True,
            )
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
            gA = gC * (cfg.eta / cfg.alpha)  # ∂L/∂(D0·T·D), with 1/α folded in
            T_prev = Ts[i - 1]
            X = torch.matmul(gA, D.transpose(-1, -2))  # (B,M,N) gA·Dᵀ
            if need_D0:
                if D0.ndim == 2:
                    # Shared D0: accumulate Σ_b X_b·T_bᵀ in place, no (B,M,M) buffer to sum.
                    for xb, tb in zip(X, T_prev, strict=True):
                        gD0.addmm_(xb, tb.T)
                else:
                    gD0.baddbmm_(X, T_prev.transpose(-1, -2))
            if need_D:
                gD += torch.matmul(torch.matmul(D0, T_prev).transpose(-1, -2), gA)
            if i == 1 and not need_T0:
                break
            gT_prev = torch.matmul(D0.transpose(-1, -2), X)  # ∂L/∂T^{i−1} through A^i
            if i > 1:
                W = T_prev * gT_prev
                if cfg.eta != 1.0:
                    W = W + (1.0 - cfg.eta) * gC
            elif need_T0:
                gT0 = gT_prev
                if cfg.eta != 1.0:
                    T0_safe = torch.where(T_prev > 0, T_prev, torch.ones_like(T_prev))
                    gT0 = gT0 + (1.0 - cfg.eta) * torch.where(T_prev > 0, gC / T0_safe, 0.0)
        return gD0, gD, ga, gb, gT0, None, None, None, None


def _gw_unrolled(D0, D, a, b, T0, mask, cfg: _Config, n_grad: int):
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
            T, G, n, err = _unrolled_step(D0, D, a, b, T, logb, mask, cfg)
        inner.append(n)
    return T, G.detach(), inner, err


def _unrolled_step(D0, D, a, b, T, logb, mask, cfg: _Config):
    """One outer iteration of the reference, differentiable by plain autograd."""
    C = torch.matmul(torch.matmul(D0, T), D) * (cfg.eta / cfg.alpha)
    if cfg.eta != 1.0:
        C = C + (1.0 - cfg.eta) * (torch.log(T) - torch.log(a)[:, :, None] - logb[:, None, :])
    res = sinkhorn_log(C, a, b, mask=mask, tol=cfg.tol, max_iter=cfg.max_iter)
    return res.P, res.G, res.n_iter, res.error


def gw_solve(
    D0: Tensor,
    D: Tensor,
    mu0: Tensor,
    mu: Tensor,
    *,
    alpha: float = 0.005,
    n_iter: int = 50,
    n_iter_grad: int | None = None,
    eta: float = 1.0,
    init: WarmStart | Tensor | None = None,
    mask: Tensor | None = None,
    sinkhorn_tol: float = 1e-6,
    sinkhorn_max_iter: int = 2000,
    backward: Backward = "implicit",
    solve_dtype: torch.dtype | None = None,
) -> GWSolution:
    """Entropic GW soft map Γ between the grid (D0, μ0) and a shape (D, μ), Alg. 1 of [SPKS16].

    Args:
        D0: (M,M) or (B,M,M) target metric (the grid's, learnable).
        D: (N,N) or (B,N,N) source metric, normalised by its maximum (paper §3.2).
        mu0: (M,) or (B,M) target measure, sums to 1.
        mu: (N,) or (B,N) source measure, sums to 1 over unmasked points.
        alpha: entropic regularisation α of Eq. 1 (paper: 0.005).
        n_iter: outer iterations I (paper: 50 from a cold start, 5 when warm).
        n_iter_grad: differentiate only the last k of the I iterations (None: all of them);
            the first I − k run without a graph and T^(I−k) enters the backward as a constant,
            exactly as a detached warm start does. The paper differentiates 5 iterations from
            the previous epoch's Γ (§3.2); k = 5 on a cold 50-iteration solve does the same from
            the 45th iterate, at a ninth of the memory and backward time of k = 50.
        eta: step size η in (0, 1]; η = 1 is the plain fixed-point iteration.
        init: a :class:`WarmStart` (or a bare Γ) from a previous solve; default Γ = 1.
        mask: (N,) or (B,N) bool, False on padding so shapes with different N share a batch.
        sinkhorn_tol: relative L1 marginal error at which each projection stops.
        sinkhorn_max_iter: cap on scaling iterations per projection.
        backward: "implicit" (default; implicit differentiation of each converged projection,
            chained through the outer iterations) or "unrolled" (autograd through every
            log-domain Sinkhorn iteration: slow, memory-hungry, the reference).
        solve_dtype: dtype of the implicit Schur-complement solve; None uses the inputs' dtype.
            A float32 solve changed SHREC'11 gradients by < 1e-5 relative at alpha 1e-3..2e-2,
            below the float32 pipeline's own error against float64 (2e-6..4e-4), at 0.6x the cost.

    Returns:
        A :class:`GWSolution`; ``.gamma`` is differentiable with respect to D0, D, mu0 and mu.
        Gradients in mu, mu0 are exact along perturbations that keep both masses equal (the
        only feasible ones); the mass direction itself carries an arbitrary gauge.
    """
    _check_inputs(D0, D, mu0, mu, mask)
    if not alpha > 0:
        raise GWInputError(f"entropic_gw: alpha must be positive, got {alpha}")
    if not 0 < eta <= 1:
        raise GWInputError(f"entropic_gw: eta must be in (0, 1], got {eta}")
    if n_iter < 1:
        raise GWInputError(f"entropic_gw: n_iter must be >= 1, got {n_iter}")
    if n_iter_grad is None:
        n_iter_grad = n_iter
    if not 1 <= n_iter_grad <= n_iter:
        raise GWInputError(
            f"entropic_gw: n_iter_grad must be in [1, n_iter={n_iter}], got {n_iter_grad}"
        )
    if backward not in ("implicit", "unrolled"):
        raise GWInputError(
            f"entropic_gw: backward must be 'implicit' or 'unrolled', got {backward!r}"
        )
    batched = D.ndim == 3
    if not batched:
        D, mu = D[None], mu[None]
        mask = None if mask is None else mask[None]
        if D0.ndim == 3:
            raise GWInputError("entropic_gw: batched D0 needs a batched D")
    B, N, M = D.shape[0], D.shape[-1], D0.shape[-1]
    a = mu0.expand(B, M) if mu0.ndim == 1 else mu0
    b = mu if mask is None else torch.where(mask, mu, torch.zeros_like(mu))

    G0 = None
    if init is None:
        gamma0 = None
    elif isinstance(init, WarmStart):
        gamma0, G0 = init.gamma, init.G
    elif isinstance(init, Tensor):
        gamma0 = init
    else:
        raise GWInputError(f"entropic_gw: init must be a WarmStart or a Tensor, got {type(init)}")
    if gamma0 is None:
        T0 = a[:, :, None] * b[:, None, :]
    else:
        gamma0 = gamma0.detach().to(device=D.device, dtype=D.dtype)
        if gamma0.ndim == 2:
            gamma0 = gamma0[None]
        if tuple(gamma0.shape) != (B, M, N):
            raise GWInputError(
                f"entropic_gw: init gamma must be {(B, M, N)}, got {tuple(gamma0.shape)}"
            )
        T0 = a[:, :, None] * gamma0 * b[:, None, :]
        T0 = T0 / T0.sum(dim=(1, 2), keepdim=True)
    if G0 is not None:
        G0 = G0.detach().to(device=D.device, dtype=D.dtype).reshape(B, N)

    cfg = _Config(alpha, eta, n_iter, sinkhorn_tol, sinkhorn_max_iter, solve_dtype or D.dtype)
    if backward == "implicit":
        need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (D0, D, mu0, mu))
        diag: dict = {"need_grad": need_grad, "n_grad": n_iter_grad}
        T = _EntropicGW.apply(D0, D, a, b, T0, G0, mask, cfg, diag)
        G, inner, err = diag["G"], diag["inner"], diag["err"]
    else:
        T, G, inner, err = _gw_unrolled(D0, D, a, b, T0, mask, cfg, n_iter_grad)

    hit_cap = max(inner) >= sinkhorn_max_iter
    shape_ok = (err <= sinkhorn_tol) & (not hit_cap)
    converged = bool(shape_ok.all())
    if not batched:
        T, G, err, shape_ok, a, b = T[0], G[0], err[0], shape_ok[0], a[0], b[0]
    return GWSolution(
        plan=T,
        G=G.detach(),
        n_outer=n_iter,
        n_grad=n_iter_grad,
        inner_iters=tuple(inner),
        marginal_error=err.detach(),
        converged=converged,
        shape_converged=shape_ok,
        row_marginal=a,
        col_marginal=b,
    )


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
            return list(fn.saved_tensors[4:])
        todo.extend(nxt for nxt, _ in fn.next_functions)
    return []


def entropic_gw(D0: Tensor, D: Tensor, mu0: Tensor, mu: Tensor, **kwargs) -> Tensor:
    """Γ of :func:`gw_solve` (same arguments); use ``gw_solve`` for diagnostics and warm starts."""
    return gw_solve(D0, D, mu0, mu, **kwargs).gamma
