"""Implicit differentiation of a converged Sinkhorn projection (paper §3.2, Eq. 2).

Shape legend: B batch, M rows (grid cells), N columns (shape points).

For P = exp(C + F ⊕ G) with P·1 = a and Pᵀ·1 = b, and W = P ⊙ ∂L/∂P (= ∂L/∂log P), the
stationarity conditions give (derivation in docs/gradients.md, §2–3):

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
A system that CG does not solve within ``PCG_MAX_ITER`` falls back to the direct solve, whose
factor then preconditions the next system (``PCG_ENABLED`` switches the path off).

The factor also outlives the backward (issue 18): a Siamese epoch solves each training shape once,
from the previous epoch's Γ, so the couplings of consecutive epochs differ by a few per cent and
the factor made at the last one preconditions the first system of the next. Measured on a real
SHREC'11 shape (n = 1000, 32x32 grid, float32): a factor made at a coupling that differed from
the system's by 0.5 % to 28 % (relative Frobenius) let CG meet its tolerance in 1–4 iterations
(one more when the factor is kept in float16), in 7–22 ms, where the direct solve took 42–124 ms;
the solutions agreed with the direct one to 7e-7. So a warm-start store may hold each shape's
factor (:func:`pack_factor`, :class:`~gwcnn_repro.gw.warm_store.WarmStartStore`), and the layer
passes the factors of a batch in (:func:`assemble_factor`); rows without one, and rows CG does
not solve, are factorised directly (only those rows), and the backward reports the rows it
factorised (:attr:`SchurFactor.fresh`) so the store keeps the newest factor.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from gwcnn_repro.gw._sinkhorn import batched_mv, batched_vm

#: On by default. An earlier measurement in Siamese training (before the Sinkhorn changes of
#: issue 16 and with a 25-iteration cap) saw CG miss its float32 tolerance on every system and
#: fall back, so a warm step cost 0.623 s/shape against 0.347 s direct. Measured again on real
#: SHREC'11 shapes (n = 1000, float32): warm 5-iteration steps after D0 perturbations of
#: 0.2-20 % or a different grid distortion, and a Siamese loop (2 x 2 shapes, Adam lr 0.01,
#: 5 steps of drift between visits, dense and rank-64 D): every system after the first met the
#: tolerance in 1-3 iterations (no fallback), the gradient within 6e-8 of the direct solve's
#: (both 1e-5 from float64), the backward 0.35 -> 0.16 s at 1 thread. ``SOLVE_STATS`` counts
#: fallbacks; ``PCG_MAX_ITER`` bounds what a failed attempt costs (about 2 matvecs a step).
PCG_ENABLED = True
#: CG iterations allowed on a preconditioned system before the direct solve takes over: the
#: converging systems above needed at most 3; a failed attempt then costs at most ~8 matvec
#: pairs (~5 ms at n = 1000), a seventh of a direct solve.
PCG_MAX_ITER = 8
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
        have: (B,) bool, the rows whose L is a factor (the others hold the identity and are
            solved directly); None: every row.
        fresh: (B,) bool, the rows factorised by the solve that returned this factor (None:
            none); a store keeps these (the newest factor of the shape).
    """

    L: Tensor
    side: str
    have: Tensor | None = None
    fresh: Tensor | None = None

    def rows_with_factor(self) -> Tensor:
        """(B,) bool: the rows whose L is a factor."""
        if self.have is None:
            return torch.ones(self.L.shape[0], dtype=torch.bool, device=self.L.device)
        return self.have


@dataclass
class SolveStats:
    """How the Schur systems of a backward were solved (for tests and benchmarks)."""

    direct: int = 0
    pcg: int = 0
    pcg_iters: int = 0
    fallback: int = 0
    #: rows (shapes) solved by CG, and rows factorised directly, over all systems
    rows_pcg: int = 0
    rows_direct: int = 0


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
         max_iter: int, active: Tensor | None = None, per_row: bool = False):
    """Preconditioned CG on S z = r (B,n), M⁻¹ = (L Lᵀ)⁻¹, started from z = M⁻¹ r.

    Without ``per_row``: returns z when every row meets ‖r − S·z‖ ≤ rtol·‖r‖ within
    ``max_iter`` iterations, else None (the caller solves directly). With ``per_row``: returns
    (z, ok), ok (B,) bool the rows that met it; only the ``active`` rows (default: all) count,
    the others (whose L is the identity) are never ok, and the loop stops once every active row
    is done.
    """

    def prec(v: Tensor) -> Tensor:
        return torch.cholesky_solve(v[:, :, None], L)[:, :, 0]

    B = r.shape[0]
    if active is None:
        active = torch.ones(B, dtype=torch.bool, device=r.device)
    r_norm = r.norm(dim=1).clamp_min(torch.finfo(r.dtype).tiny)
    z = prec(r)
    res = r - matvec(z)
    u = prec(res)
    p = u
    ru = (res * u).sum(dim=1)
    done = torch.zeros_like(active)
    for it in range(max_iter + 1):
        met = res.norm(dim=1) <= rtol * r_norm
        newly = met & active & ~done
        if bool(newly.any()):
            SOLVE_STATS.pcg_iters += it * int(newly.sum())
            done = done | newly
        if bool((done | ~active).all()) or it == max_iter:
            break
        Sp = matvec(p)
        step = ru / (p * Sp).sum(dim=1)
        step = torch.where(done | ~active, torch.zeros_like(step), step)  # freeze solved rows
        z = z + step[:, None] * p
        res = res - step[:, None] * Sp
        u = prec(res)
        ru_next = (res * u).sum(dim=1)
        p = u + (ru_next / torch.where(ru == 0, torch.ones_like(ru), ru))[:, None] * p
        ru = ru_next
    if per_row:
        return z, done
    return z if bool(done.all()) else None


def assemble_factor(factors: list[tuple[Tensor, float] | None], n: int, side: str,
                    dtype: torch.dtype, device: torch.device | str) -> SchurFactor | None:
    """A batch's :class:`SchurFactor` from per-row packed factors (:func:`pack_factor`; None:
    that row has none, it gets the identity and ``have`` False); None when no row has one."""
    if not any(f is not None for f in factors):
        return None
    L = torch.zeros(len(factors), n, n, dtype=dtype, device=device)
    flat = _tril_flat(n, device)
    have = torch.zeros(len(factors), dtype=torch.bool, device=device)
    for j, f in enumerate(factors):
        if f is None:
            L[j].diagonal().fill_(1.0)
            continue
        packed, scale = f
        L[j].view(-1).index_copy_(0, flat, packed.to(device=device, dtype=dtype).mul_(scale))
        have[j] = True
    return SchurFactor(L, side, have=None if bool(have.all()) else have)


_TRIL: dict = {}


def _tril_flat(n: int, device) -> Tensor:
    """Flat indices of the lower triangle of an (n,n) matrix (row-major), cached per n."""
    key = (n, str(device))
    if key not in _TRIL:
        i = torch.tril_indices(n, n, device=device)
        _TRIL[key] = i[0] * n + i[1]
    return _TRIL[key]


def pack_factor(L: Tensor) -> tuple[Tensor, float]:
    """(packed, scale): an (n,n) lower-triangular factor's triangle as float16 on the CPU,
    scaled so that its largest entry is 1 (n(n+1)/2 values: 1 MB at n = 1000), and the scale.

    As a preconditioner the factor needs no more: float16's 11-bit mantissa cost CG at most
    one iteration on SHREC'11 (module docstring)."""
    n = L.shape[-1]
    tri = L.detach().reshape(-1)[_tril_flat(n, L.device)]
    scale = float(tri.abs().max()) or 1.0
    return (tri / scale).to("cpu", torch.float16), scale


Schur = tuple[Tensor, Callable[[Tensor], Tensor],
              Callable[[Tensor | None], tuple[Tensor, Tensor | None]]]


# The diagonal scalings diag(1/a), diag(1/b) are applied to vectors; only the direct solve forms
# a scaled copy of P (a (B,M,N) pass the CG systems do not need). The direct solve takes the
# rows to solve (an index tensor; None: all of them), so that rows CG solved are not factorised.


def _rows(sel: Tensor | None, *ts: Tensor | None) -> tuple:
    return ts if sel is None else tuple(None if t is None else t[sel] for t in ts)


def _schur_in_y(P, a, b, b_safe, valid, mask, s1, s2) -> Schur:
    """(r, S·v, the direct solve) of (diag(b) − Pᵀ diag(1/a) P) y = s2 − Pᵀ (s1 / a), the
    system in y (B,N), with the rank-one ridge along the null direction and identity rows on
    padded columns."""
    N = P.shape[2]
    n_valid = valid.sum(dim=1)  # (B,)
    r = (s2 - batched_vm(s1 / a, P)) * valid

    def matvec(v: Tensor) -> Tensor:
        Pv = batched_mv(P, v)  # (B,M)
        out = (b + (1.0 - valid)) * v - batched_vm(Pv / a, P)
        if mask is None:
            return out + v.sum(dim=1, keepdim=True) / N
        return out + valid * ((valid * v).sum(dim=1) / n_valid)[:, None]

    def direct(sel: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        Ps, as_, bs, vs, nv, rs = _rows(sel, P, a, b, valid, n_valid, r)
        Q = Ps / as_[:, :, None]
        S = torch.bmm(Q.transpose(1, 2), Ps).neg_()  # (B,N,N), negated in place
        S.diagonal(dim1=1, dim2=2).add_(bs + (1.0 - vs))  # padded rows: identity
        if mask is None:
            S.add_(1.0 / N)  # the ridge c·11ᵀ, in place
        else:
            S.add_((1.0 / nv)[:, None, None] * vs[:, :, None] * vs[:, None, :])
        return _chol_solve(S, rs)

    return r, matvec, direct


def _schur_in_x(P, a, b, b_safe, valid, mask, s1, s2) -> Schur:
    """The same for (diag(a) − P diag(1/b) Pᵀ) x = s1 − P (s2 / b), the system in x (B,M)."""
    M = P.shape[1]
    r = s1 - batched_mv(P, s2 / b_safe)

    def matvec(v: Tensor) -> Tensor:
        Ptv = batched_vm(v, P) / b_safe  # (B,N)
        return a * v - batched_mv(P, Ptv) + v.sum(dim=1, keepdim=True) / M

    def direct(sel: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        Ps, as_, bss, rs = _rows(sel, P, a, b_safe, r)
        Q = Ps / bss[:, None, :]
        S = torch.bmm(Q, Ps.transpose(1, 2)).neg_()  # (B,M,M), negated in place
        S.diagonal(dim1=1, dim2=2).add_(as_)
        S.add_(1.0 / M)  # the ridge c·11ᵀ, in place
        return _chol_solve(S, rs)

    return r, matvec, direct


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
    overwrite_W: bool = False,
    work: Tensor | None = None,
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
            dtype): the system is then solved by preconditioned CG, without forming S; the rows
            CG does not solve within ``PCG_MAX_ITER`` (and those without a factor, see
            :attr:`SchurFactor.have`) fall back to the direct solve, of those rows only.
        return_factor: also return the :class:`SchurFactor` to precondition the next system
            (``precond``'s, with the rows factorised here replaced and marked ``fresh``; None if
            no row has one).
        overwrite_W: W is the caller's scratch: ∂L/∂C is formed in its memory (when the
            dtypes agree).
        work: (B,M,N) scratch buffer in the solve dtype for x ⊕ y (saves an allocation).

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
                                or precond.L.shape[0] != B
                                or precond.L.shape[-1] != (N if side == "N" else M)):
        precond = None
    schur = _schur_in_y if side == "N" else _schur_in_x
    r, matvec, direct = schur(P64, a64, b64, b_safe, valid, mask, s1, s2)

    z, factor = _solve_schur(r, matvec, direct, precond, side, rtol)
    if side == "N":
        y = z
        x = (s1 - batched_mv(P64, y)) / a64
    else:
        x = z
        y = (s2 - batched_vm(x, P64)) / b_safe * valid
    # ∂L/∂C = W − P ⊙ (x ⊕ y), in three passes (x ⊕ y formed once, the rest in place).
    if work is None or work.dtype != solve_dtype:
        work = None
    xy = torch.add(x[:, :, None], y[:, None, :], out=work).mul_(P64)
    gC = (W64.sub_(xy) if overwrite_W else W64 - xy).to(out_dtype)
    out: tuple = (gC,)
    if return_xy:
        out += (x.to(out_dtype), y.to(out_dtype))
    if return_factor:
        out += (factor,)
    return out if len(out) > 1 else gC


def _solve_schur(r, matvec, direct, precond: SchurFactor | None, side: str,
                 rtol: float) -> tuple[Tensor, SchurFactor | None]:
    """z solving the Schur system, by CG where ``precond`` has a row's factor and CG meets
    ``rtol``, directly for the other rows; and the factor for the next system (module
    docstring), ``fresh`` on the rows factorised here."""
    B = r.shape[0]
    solved = torch.zeros(B, dtype=torch.bool, device=r.device)
    z = None
    if precond is not None and PCG_ENABLED:
        active = precond.rows_with_factor()
        got = _pcg(matvec, r, precond.L, rtol, PCG_MAX_ITER, active=active, per_row=True)
        if got is not None:
            z, solved = got
        n_ok = int(solved.sum())
        SOLVE_STATS.rows_pcg += n_ok
        if n_ok == B:
            SOLVE_STATS.pcg += 1
            return z, replace(precond, fresh=None)
        if bool((active & ~solved).any()):
            SOLVE_STATS.fallback += 1
    SOLVE_STATS.direct += 1
    need = ~solved
    SOLVE_STATS.rows_direct += int(need.sum())
    if precond is None or not bool(solved.any()):  # every row directly: a new factor
        z_all, L = direct(None)
        fresh = torch.ones(B, dtype=torch.bool, device=r.device)
        return z_all, (None if L is None else SchurFactor(L, side, fresh=fresh))
    sel = need.nonzero()[:, 0]
    z_sel, L_sel = direct(sel)
    z = z.clone()
    z[sel] = z_sel
    L, have = precond.L.clone(), precond.rows_with_factor().clone()
    fresh = torch.zeros(B, dtype=torch.bool, device=r.device)
    if L_sel is None:  # rounding left S indefinite: those rows lose their factor
        eye = torch.eye(L.shape[-1], dtype=L.dtype, device=L.device)
        L[sel] = eye
        have[sel] = False
    else:
        L[sel] = L_sel
        have[sel] = True
        fresh[sel] = True
    return z, SchurFactor(L, side, have=None if bool(have.all()) else have, fresh=fresh)
