"""Implicit differentiation of a converged Sinkhorn projection (paper §3.2, Eq. 2).

Shape legend: B batch, M rows (grid cells), N columns (shape points).

For P = exp(C + F ⊕ G) with P·1 = a and Pᵀ·1 = b, and W = P ⊙ ∂L/∂P (= ∂L/∂log P), the
stationarity conditions give (derivation in NOTES.md, "Implicit differentiation"):

    H [x; y] = [W·1; Wᵀ·1],   H = [[diag(a), P], [Pᵀ, diag(b)]],
    ∂L/∂C = W − P ⊙ (x ⊕ y).

H is singular along [1; −1] and the right-hand side is orthogonal to it, so we solve the Schur
complement on the smaller side with a rank-one ridge along the null direction (which leaves the
solution of the consistent system unchanged and makes the matrix positive definite), by Cholesky.

The GW backward solves one such system per differentiated outer iteration, at couplings that
differ by well under 1 % late in a solve. Forming S is a full (N,M)x(M,N) product and its
Cholesky factorisation N³/3 flops, as much as the rest of the iteration's backward; so the
factor of the first system (:class:`SchurFactor`) preconditions conjugate gradients on the next
ones, which touch S only through two (M,N) matrix-vector products per iteration. On SHREC'11
(n = 1000, 32x32 grid, cond(S) ~ 4e3) CG met its tolerance in 1–2 iterations, and the solution
differed from a fresh Cholesky solve by 1.7e-5 relative, the float32 direct solve's own error.
A system that CG does not solve within ``PCG_MAX_ITER`` falls back to the direct solve.
In Siamese training that happened on every system, so the path is off (``PCG_ENABLED``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

#: Off by default. In Siamese training (D0 changing each step, warm starts from the previous
#: epoch), CG missed its float32 tolerance on every system and fell back (16 of 16 on SHREC'11
#: at n = 1000), so a warm step cost 0.623 s/shape against 0.347 s with the direct solve
#: (same run, /tmp A/B of 2 x 16 shapes). It met the tolerance in 1 iteration only on
#: converged cold solves at a fixed D0. Kept, tested, for a better stopping rule later.
PCG_ENABLED = False
#: CG iterations allowed on a preconditioned system before the direct solve takes over.
PCG_MAX_ITER = 25
#: CG stops at this relative residual ‖r − S·z‖/‖r‖, in units of the solve dtype's machine
#: epsilon: 100·eps is 1.2e-5 in float32 (the direct float32 solve's residual is of that order
#: at cond(S) ~ 1e3–1e4) and 2.2e-14 in float64, where the gradient checks run.
PCG_RTOL_EPS = 100.0


@dataclass(frozen=True)
class SchurFactor:
    """Cholesky factor of the Schur complement at one coupling, reused as a preconditioner.

    Attributes:
        L: (B,n,n) lower-triangular factor, n the eliminated-into side's size.
        side: "N" (the system in y, when N <= M) or "M" (in x).
    """

    L: Tensor
    side: str


@dataclass
class SolveStats:
    """How the Schur systems of a backward were solved (for tests and benchmarks)."""

    direct: int = 0
    pcg: int = 0
    pcg_iters: int = 0
    fallback: int = 0


#: Counts over the whole process; reset it to measure one backward.
SOLVE_STATS = SolveStats()


def _chol_solve(S: Tensor, r: Tensor) -> tuple[Tensor, Tensor | None]:
    """Solve S z = r for symmetric positive definite S (B,n,n), r (B,n); also the factor."""
    L, info = torch.linalg.cholesky_ex(S)
    if bool((info == 0).all()):
        return torch.cholesky_solve(r[:, :, None], L)[:, :, 0], L
    # Rounding left S indefinite (only for pathological plans): a general solve still works.
    return torch.linalg.solve(S, r), None


def _pcg(matvec: Callable[[Tensor], Tensor], r: Tensor, L: Tensor, rtol: float,
         max_iter: int) -> Tensor | None:
    """Preconditioned CG on S z = r (B,n), M⁻¹ = (L Lᵀ)⁻¹, started from z = M⁻¹ r.

    Returns z when every row meets ‖r − S·z‖ ≤ rtol·‖r‖ within ``max_iter`` iterations, else
    None (the caller solves directly).
    """

    def prec(v: Tensor) -> Tensor:
        return torch.cholesky_solve(v[:, :, None], L)[:, :, 0]

    r_norm = r.norm(dim=1).clamp_min(torch.finfo(r.dtype).tiny)
    z = prec(r)
    res = r - matvec(z)
    u = prec(res)
    p = u
    ru = (res * u).sum(dim=1)
    for it in range(max_iter + 1):
        if bool((res.norm(dim=1) <= rtol * r_norm).all()):
            SOLVE_STATS.pcg_iters += it
            return z
        if it == max_iter:
            break
        Sp = matvec(p)
        step = ru / (p * Sp).sum(dim=1)
        z = z + step[:, None] * p
        res = res - step[:, None] * Sp
        u = prec(res)
        ru_next = (res * u).sum(dim=1)
        p = u + (ru_next / ru)[:, None] * p
        ru = ru_next
    return None


def sinkhorn_implicit_vjp(
    P: Tensor,
    a: Tensor,
    b: Tensor,
    W: Tensor,
    mask: Tensor | None = None,
    solve_dtype: torch.dtype | None = None,
    return_xy: bool = False,
    precond: SchurFactor | None = None,
    return_factor: bool = False,
) -> Tensor | tuple:
    """Vector-Jacobian product of the Sinkhorn projection C -> P at its fixed point.

    Args:
        P: (B,M,N) converged coupling.
        a: (B,M) row marginal. b: (B,N) column marginal (0 on padded columns).
        W: (B,M,N) P ⊙ ∂L/∂P.
        mask: (B,N) bool, False on padded columns.
        solve_dtype: dtype of the Schur complement and its Cholesky factorisation (None: P's).

        return_xy: also return x (B,M) and y (B,N), which are ∂L/∂a and ∂L/∂b: for marginals
            perturbed without changing their (equal) masses, dL = ⟨x, da⟩ + ⟨y, db⟩ exactly;
            x, y themselves are defined up to the gauge (x + c, y − c).
        precond: the factor of a nearby coupling's Schur complement (same a, b, mask and
            dtype): the system is then solved by preconditioned CG, without forming S; it
            falls back to the direct solve if CG does not converge.
        return_factor: also return the :class:`SchurFactor` to precondition the next system
            (``precond`` itself when it was used; None if S could not be factorised).

    Returns:
        (B,M,N) ∂L/∂C, in P's dtype (then x, y with ``return_xy``; then the factor with
        ``return_factor``).
    """
    out_dtype = P.dtype
    solve_dtype = solve_dtype or P.dtype
    P64 = P.to(solve_dtype)
    a64 = a.to(solve_dtype)
    b64 = b.to(solve_dtype)
    W64 = W.to(solve_dtype)
    s1 = W64.sum(dim=2)  # (B,M)
    s2 = W64.sum(dim=1)  # (B,N)
    B, M, N = P.shape
    valid = (
        mask.to(solve_dtype)
        if mask is not None
        else torch.ones(B, N, dtype=solve_dtype, device=P.device)
    )
    b_safe = torch.where(valid > 0, b64, torch.ones_like(b64))
    side = "N" if N <= M else "M"
    rtol = PCG_RTOL_EPS * torch.finfo(solve_dtype).eps
    if precond is not None and (precond.side != side or precond.L.dtype != solve_dtype
                                or precond.L.shape[0] != B):
        precond = None
    factor = precond
    if side == "N":
        # Eliminate x: (diag(b) − Pᵀ diag(1/a) P) y = s2 − Pᵀ (s1 / a).
        Q = P64 / a64[:, :, None]
        n_valid = valid.sum(dim=1)  # (B,)
        r = (s2 - torch.bmm(Q.transpose(1, 2), s1[:, :, None])[:, :, 0]) * valid

        def matvec(v: Tensor) -> Tensor:
            Pv = torch.bmm(P64, v[:, :, None])  # (B,M,1)
            out = (b64 + (1.0 - valid)) * v - torch.bmm(Q.transpose(1, 2), Pv)[:, :, 0]
            if mask is None:
                return out + v.sum(dim=1, keepdim=True) / N
            return out + valid * ((valid * v).sum(dim=1) / n_valid)[:, None]

        def direct() -> tuple[Tensor, Tensor | None]:
            S = torch.bmm(Q.transpose(1, 2), P64).neg_()  # (B,N,N), negated in place
            S.diagonal(dim1=1, dim2=2).add_(b64 + (1.0 - valid))  # padded rows: identity
            if mask is None:
                S.add_(1.0 / N)  # the ridge c·11ᵀ, in place
            else:
                S.add_((1.0 / n_valid)[:, None, None] * valid[:, :, None] * valid[:, None, :])
            return _chol_solve(S, r)
    else:
        # Eliminate y: (diag(a) − P diag(1/b) Pᵀ) x = s1 − P (s2 / b).
        Q = P64 / b_safe[:, None, :]
        r = s1 - torch.bmm(Q, s2[:, :, None])[:, :, 0]

        def matvec(v: Tensor) -> Tensor:
            Ptv = torch.bmm(P64.transpose(1, 2), v[:, :, None])  # (B,N,1)
            return a64 * v - torch.bmm(Q, Ptv)[:, :, 0] + v.sum(dim=1, keepdim=True) / M

        def direct() -> tuple[Tensor, Tensor | None]:
            S = torch.bmm(Q, P64.transpose(1, 2)).neg_()  # (B,M,M), negated in place
            S.diagonal(dim1=1, dim2=2).add_(a64)
            S.add_(1.0 / M)  # the ridge c·11ᵀ, in place
            return _chol_solve(S, r)

    z = None
    if precond is not None and PCG_ENABLED:
        z = _pcg(matvec, r, precond.L, rtol, PCG_MAX_ITER)
        if z is None:
            SOLVE_STATS.fallback += 1
        else:
            SOLVE_STATS.pcg += 1
    if z is None:
        z, L = direct()
        SOLVE_STATS.direct += 1
        factor = None if L is None else SchurFactor(L, side)
    if side == "N":
        y = z
        x = (s1 - torch.bmm(P64, y[:, :, None])[:, :, 0]) / a64
    else:
        x = z
        y = (s2 - torch.bmm(P64.transpose(1, 2), x[:, :, None])[:, :, 0]) / b_safe * valid
    gC = (W64 - P64 * (x[:, :, None] + y[:, None, :])).to(out_dtype)
    out: tuple = (gC,)
    if return_xy:
        out += (x.to(out_dtype), y.to(out_dtype))
    if return_factor:
        out += (factor,)
    return out if len(out) > 1 else gC
