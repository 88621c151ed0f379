"""Sinkhorn projection of a log-kernel onto couplings with given marginals.

Shape legend: B batch, M rows (grid cells), N columns (shape points).

Given a log-kernel C (B,M,N) and marginals a (B,M), b (B,N), find potentials F (B,M), G (B,N)
such that the coupling P = exp(C + F ⊕ G) has P·1 = a and Pᵀ·1 = b. Two implementations:

- :func:`sinkhorn_stabilized`: the fast path, no autograd. Scaling iterations on an
  absorbed kernel (Schmitzer 2019, "Stabilized sparse scaling algorithms", Alg. 2): the kernel
  2^(C + F ⊕ G) is formed with the current potentials folded in, so its entries stay in range
  even at alpha = 1e-3 in float32, and the cheap u/v scalings are absorbed back into F, G
  whenever they leave a safe range. It works in **base-2 logs** (P = 2^(C + F ⊕ G)): torch's
  CPU exp2 takes half the time of exp (1.1 against 2.2 ms for 1M float32 on one core), and
  the GW solver folds log2(e) into its products for free. It returns the plan factored,
  P = diag(u)·K·diag(v) (:class:`ScaledKernel`), since the next GW product does not need P
  itself and forming it costs two (B,M,N) passes. A CPU batch whose kernels outgrow the cache
  is projected shape by shape (``PER_SHAPE``).
- :func:`sinkhorn_log`: the slow, obviously correct log-domain reference (logsumexp updates, in
  natural logs), differentiable by plain autograd; used by the unrolled reference mode and the
  tests.

Padded columns (``mask`` False) carry b = 0; their kernel entries are 0 and their potentials 0.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

#: log2(e): a natural-log kernel C is the base-2 kernel C·LOG2E.
LOG2E = 1.0 / math.log(2.0)

# Scalings u, v are absorbed into the potentials once they leave [1/_ABSORB, _ABSORB]; far from
# float32's 3e38 limit so one more matvec cannot overflow, yet rarely hit after a warm start.
_ABSORB = 1e8


# ω is re-estimated every _RATE_ITERS iterations from the error ratio over them; the plain rate
# q is capped so that ω stays below 1.82, inside the convergent range (0, 2); the stall check
# falls back to ω = 1 if that overshoots.
_RATE_ITERS = 4
_MAX_RATE = 0.99


def batched_mv(A: Tensor, x: Tensor) -> Tensor:
    """(B,m) A·x for A (B,m,n), x (B,n).

    torch.bmm(A, x[:, :, None]) takes a slow batched path for B > 1 (measured here: 5 ms for
    B = 2 at 1024x1000, against 0.25 ms a shape as a row vector times Aᵀ); B = 1 uses mv.
    """
    if A.shape[0] == 1:
        return torch.mv(A[0], x[0])[None]
    return torch.bmm(x[:, None, :], A.transpose(1, 2))[:, 0, :]


def batched_vm(x: Tensor, A: Tensor) -> Tensor:
    """(B,n) xᵀ·A for x (B,m), A (B,m,n)."""
    if A.shape[0] == 1:
        return torch.mv(A[0].T, x[0])[None]
    return torch.bmm(x[:, None, :], A)[:, 0, :]


def _log2_floor(dtype: torch.dtype) -> float:
    """Smallest base-2 exponent kept before exp2: 64 times the smallest normal number.

    exp2() of arguments that underflow to subnormals or zero takes a slow path on CPUs (measured
    here for exp: 39 ms instead of 2.3 ms for a 1024x1000 float32 block of values in [-200, 0]).
    After the row maximum is subtracted, entries clamped this way are below 2^-120 ≈ 1e-36
    (float32) of their row maximum, far under any tolerance we use.
    """
    return math.log2(torch.finfo(dtype).tiny) + 6.0


@dataclass(frozen=True)
class ScaledKernel:
    """A coupling kept factored, P = diag(u)·K·diag(v).

    Attributes:
        K: (B,M,N) the absorbed kernel (in a buffer the solver reuses).
        u: (B,M) row scaling. v: (B,N) column scaling (0 on padded columns).
    """

    K: Tensor
    u: Tensor
    v: Tensor

    def plan(self) -> Tensor:
        """(B,M,N) P, formed in place of K (two passes over it)."""
        return self.K.mul_(self.u[:, :, None]).mul_(self.v[:, None, :])


@dataclass(frozen=True)
class SinkhornResult:
    """Output of one projection.

    Attributes:
        P: (B,M,N) the coupling, rows summing to a and columns to b (:func:`sinkhorn_log`);
            None from :func:`sinkhorn_stabilized`, which returns ``kernel`` instead.
        F: (B,M) row potentials, P = exp(C + F ⊕ G) (base 2 for :func:`sinkhorn_stabilized`).
        G: (B,N) column potentials (0 on padded columns), in the same base.
        n_iter: scaling iterations used.
        error: (B,) L1 error of the row marginal (columns are exact after the last v-update).
        omega: the over-relaxation used at the end, to seed the next projection of a sequence
            (a tuple, one per shape, from a CPU batch projected shape by shape: ``PER_SHAPE``).
        kernel: the coupling as diag(u)·K·diag(v) (:func:`sinkhorn_stabilized`).
    """

    P: Tensor | None
    F: Tensor
    G: Tensor
    n_iter: int
    error: Tensor
    omega: float | tuple[float, ...] | None = None
    kernel: ScaledKernel | None = None


def _masked_log_kernel(C: Tensor, mask: Tensor | None, inplace: bool = False) -> Tensor:
    # An all-True mask (every shape at full size, as at the paper's n) changes nothing; the
    # fill would still be a read-write pass over (B,M,N): 5 % of a Siamese epoch's time here.
    if mask is None or bool(mask.all()):
        return C
    if inplace:
        return C.masked_fill_(~mask[:, None, :], float("-inf"))
    return C.masked_fill(~mask[:, None, :], float("-inf"))


def _absorbed_kernel(
    C: Tensor, a: Tensor, G: Tensor | None, out: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Kernel E = 2^(C + F ⊕ G) with F = −(row max), and the row scaling u that balances rows.

    Subtracting each row's maximum means no entry exceeds 1, whatever C and G are, so nothing
    overflows even at alpha = 1e-3 in float32; u = a / (E·1) then makes the rows exact. C is
    left intact (absorptions rebuild the kernel from it). Returns E (B,M,N) (in ``out`` when
    given), F (B,M) and u (B,M).
    """
    if G is None:
        m = C.amax(dim=-1, keepdim=True)  # (B,M,1)
        m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
        E = torch.sub(C, m, out=out)
    else:
        E = torch.add(C, G[:, None, :], out=out)  # (B,M,N)
        m = E.amax(dim=-1, keepdim=True)
        m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
        E.sub_(m)
    E.clamp_(min=_log2_floor(E.dtype)).exp2_()
    r = E.sum(dim=-1)  # (B,M)
    return E, -m[:, :, 0], a / r


#: A row shift is trusted when the shifted kernel's row sums lie in [2^-SHIFT_RANGE,
#: 2^SHIFT_RANGE]: its row maxima are then within 2^(SHIFT_RANGE + log2 N) of 1, so nothing
#: overflows and the clamp at 2^-120 stays below 2^-80 of every row's maximum.
_SHIFT_RANGE = 30.0


def _shifted_kernel(C: Tensor, a: Tensor, out: Tensor | None) -> tuple[Tensor, Tensor] | None:
    """Kernel E = 2^C for a C that already holds a row shift; (E, u) or None if the shift is off.

    Saves the row-maximum pass and the subtraction of :func:`_absorbed_kernel` (2 of its 5
    passes) when the caller's shift is good, as the previous projection's potentials are.
    """
    E = torch.clamp(C, min=_log2_floor(C.dtype), out=out).exp2_()
    r = E.sum(dim=-1)  # (B,M)
    lo, hi = torch.stack(torch.aminmax(r)).tolist()
    if not (2.0**-_SHIFT_RANGE <= lo and hi <= 2.0**_SHIFT_RANGE):
        return None
    return E, a / r


def _sor_omega(ratio: float, steps: int, omega: float) -> float:
    """Next over-relaxation from an error ratio observed over ``steps`` iterations at ``omega``.

    For an SOR-type iteration the relaxed rate ρ and the plain rate q obey Young's relation
    (ρ + ω − 1)² = ω²·q·ρ; we invert it for q and return the optimum 2/(1 + sqrt(1 − q)).
    """
    if not 0.0 < ratio < 1.0:
        return 1.0  # stalling or diverging: back to plain Sinkhorn
    rho = ratio ** (1.0 / steps)
    q = min(max((rho + omega - 1.0) ** 2 / (omega * omega * rho), 0.0), _MAX_RATE)
    return 2.0 / (1.0 + math.sqrt(1.0 - q))


def sinkhorn_stabilized(
    C: Tensor,
    a: Tensor,
    b: Tensor,
    *,
    mask: Tensor | None = None,
    tol: float = 1e-6,
    max_iter: int = 1000,
    omega: float | None = None,
    omega_init: float | Sequence[float] = 1.0,
    out: Tensor | None = None,
    row_shifted: bool = False,
) -> SinkhornResult:
    """Fast Sinkhorn projection (no autograd) of the **base-2** log-kernel C: P = 2^(C + F ⊕ G).

    Warm starts are the caller's: shift C by the previous column potentials (C + G0) and add G0
    back to the returned G. The solver fuses that shift into its GEMM.

    Args:
        C: (B,M,N) base-2 log-kernel, the caller's scratch: its padded columns are set to −inf
            in place; it is otherwise left intact (absorptions rebuild the kernel from it).
        a: (B,M) positive row marginal.
        b: (B,N) column marginal, zero on padded columns.
        mask: (B,N) bool, False on padded columns.
        tol: stop when the L1 row-marginal error, relative to the total mass, is below tol.
        max_iter: cap on scaling iterations.
        omega: fixed over-relaxation of the row scaling, u ← u·(a/(K·v)/u)^ω (Thibault et al.
            2017, "Overrelaxed Sinkhorn–Knopp"); the fixed point is unchanged. None (default)
            adapts ω from the observed convergence rate (:func:`_sor_omega`), starting at
            ``omega_init`` (the solver passes the previous projection's final ω). On a SHREC'11
            shape at alpha = 0.005 this cut 50 outer iterations from 853 scaling iterations to
            about 600, and it stays at ω ≈ 1 on easy problems, where relaxation would hurt.
        omega_init: starting ω of the adaptive rule: one, or one per shape (a previous
            result's ``omega``).
        out: (B,M,N) buffer for the kernel K (saves an allocation); may alias nothing else that
            is read here.
        row_shifted: C already holds a row shift that puts each row's sum near 1 (the solver
            passes the previous projection's row potentials minus log2 a); the kernel is then
            formed without subtracting row maxima, unless the row sums leave
            [2^-30, 2^30] (:func:`_shifted_kernel`). F is returned relative to that shift.

    Returns:
        A :class:`SinkhornResult` with ``kernel`` = diag(u)·K·diag(v) (``P`` is None: call
        ``kernel.plan()`` to form it) and base-2 potentials.
    """
    if omega is not None and not 0 < omega < 2:
        raise ValueError(f"sinkhorn over-relaxation omega must be in (0, 2), got {omega}")
    if _per_shape(C):
        return _each_shape(C, a, b, mask=mask, tol=tol, max_iter=max_iter, omega=omega,
                           omega_init=omega_init, out=out, row_shifted=row_shifted)
    if not isinstance(omega_init, (int, float)):  # one shape's entry of a per-shape list
        (omega_init,) = omega_init
    with torch.no_grad():
        C = _masked_log_kernel(C, mask, inplace=True)
        shifted = _shifted_kernel(C, a, out) if row_shifted else None
        if shifted is not None:
            (K, u), F = shifted, torch.zeros_like(a)
        else:
            K, F, u = _absorbed_kernel(C, a, None, out)
        state = _Scalings(K, F, u, a, b, mask, omega_init if omega is None else omega)
        n_done = state.run(C, tol, max_iter, adaptive=omega is None)
        u, v, err = state.torch_scalings()
        F_out = state.F + torch.log2(u)
        G_out = state.G + torch.log2(torch.where(v > 0, v, torch.ones_like(b)))
        if mask is not None:
            G_out.masked_fill_(~mask, 0.0)
        return SinkhornResult(
            P=None, F=F_out, G=G_out, n_iter=n_done, error=err, omega=state.w,
            kernel=ScaledKernel(state.K, u, v),
        )


#: Project a large CPU batch shape by shape, each until its own error is below tol, with its
#: own over-relaxation: a shape's result is then the same whatever its batch mates (batched,
#: each runs until the batch's worst error is below tol). On this project's 2-core AMD EPYC
#: (32 MiB L3) one scaling iteration of 8 shapes at M = 1024, N = 1000 float32 (31 MiB of
#: kernel, streamed from memory twice an iteration when batched; one shape's 4 MiB stays in
#: cache) took 2.0 ms shape by shape against 2.6 batched; they were even at 16 MiB and batched
#: won below (the loop's per-call overhead). A 32-shape Siamese stage ran 79.7 / 73.8 s against
#: 83.9 / 83.1 s batched, the gain in its cold epoch. Figures: docs/facts.md, "Sinkhorn schedule
#: of a CPU batch". GPUs keep the batched loop.
PER_SHAPE = True
#: The kernel size (bytes, the whole batch) from which a CPU batch is projected shape by shape.
PER_SHAPE_MIN_BYTES = 24 * 2**20


def projects_per_shape(shape: tuple[int, ...], dtype: torch.dtype,
                       device: torch.device | str) -> bool:
    """Whether :func:`sinkhorn_stabilized` projects a (B,M,N) batch of this dtype and device
    shape by shape (``PER_SHAPE``, ``PER_SHAPE_MIN_BYTES``)."""
    nbytes = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
    return (PER_SHAPE and shape[0] > 1 and torch.device(device).type == "cpu"
            and nbytes >= PER_SHAPE_MIN_BYTES)


def _per_shape(C: Tensor) -> bool:
    return projects_per_shape(tuple(C.shape), C.dtype, C.device)


def _each_shape(C, a, b, *, mask, tol, max_iter, omega, omega_init, out, row_shifted):
    """:func:`sinkhorn_stabilized` of each shape of the batch alone, into slices of one kernel
    buffer; ``omega_init`` is a float or one per shape, and the result's ``omega`` is a tuple
    (one per shape), ``n_iter`` the most any shape used."""
    B = C.shape[0]
    w0 = [float(omega_init)] * B if isinstance(omega_init, (int, float)) else list(omega_init)
    if len(w0) != B:
        raise ValueError(f"sinkhorn: {len(w0)} over-relaxations for a batch of {B}")
    K = torch.empty_like(C) if out is None else out
    with _one_blas_thread():
        parts = [
            sinkhorn_stabilized(
                C[i : i + 1], a[i : i + 1], b[i : i + 1],
                mask=None if mask is None else mask[i : i + 1], tol=tol, max_iter=max_iter,
                omega=omega, omega_init=w0[i], out=K[i : i + 1], row_shifted=row_shifted,
            )
            for i in range(B)
        ]
    cat = lambda xs: torch.cat(xs, dim=0)  # noqa: E731
    return SinkhornResult(
        P=None, F=cat([r.F for r in parts]), G=cat([r.G for r in parts]),
        n_iter=max(r.n_iter for r in parts), error=cat([r.error for r in parts]),
        omega=tuple(float(r.omega) for r in parts),
        kernel=ScaledKernel(K, cat([r.kernel.u for r in parts]), cat([r.kernel.v for r in parts])),
    )


#: Run the scaling loop of CPU projections on numpy views of the same memory (one OpenBLAS
#: thread). Measured on this project's 2-core AMD EPYC (1024x1000 float32 kernel): torch's
#: (MKL) gemv took 0.10-0.13 ms and numpy's single-threaded OpenBLAS gemv 0.07-0.09 ms; numpy's
#: elementwise ops on 1000-vectors cost about 1 µs against torch's 2-4 µs; a whole scaling
#: iteration 0.41 ms in torch against 0.17 ms in numpy. OpenBLAS is held to one thread while
#: the loop runs: its idle threads spin and slowed the torch GEMMs and exp2 after it by 2-7x.
NUMPY_SCALING = True


class _Scalings:
    """The state of one stabilized projection: kernel K = 2^(C + F ⊕ G), scalings u, v.

    K, F, G are torch tensors; u, v and the error live in the loop's backend (torch tensors,
    or numpy views on the CPU, see ``NUMPY_SCALING``) and come back as torch via
    :meth:`torch_scalings`.
    """

    def __init__(self, K, F, u, a, b, mask, w):
        self.K, self.F, self.a, self.b, self.mask, self.w = K, F, a, b, mask, w
        self.G = torch.zeros_like(b)
        self.np = NUMPY_SCALING and K.device.type == "cpu" and _openblas_limit() is not None
        self.squeeze = self.np and K.shape[0] == 1  # B = 1: 1-D vectors, 2-D K (fastest)
        self.u = self._back(u)
        self.v = self._back(torch.ones_like(b))
        inv_mass = 1.0 / a.sum(dim=-1)  # (B,)
        self.inv_mass = self._back(inv_mass) if not self.squeeze else float(inv_mass)
        self.err = self._back(torch.full_like(inv_mass, float("inf")))
        self.tiny = torch.finfo(K.dtype).tiny  # guards 0/0 on padded columns (b = 0 there)

    def _back(self, t: Tensor):
        """A torch tensor in the loop's backend (a numpy view shares its memory)."""
        if not self.np:
            return t
        x = t.detach().numpy()
        return x[0] if self.squeeze and x.ndim > 1 and x.shape[0] == 1 else x

    def _torch(self, x) -> Tensor:
        if not self.np:
            return x
        t = torch.from_numpy(x)
        return t[None] if self.squeeze and t.ndim == 1 else t

    def torch_scalings(self) -> tuple[Tensor, Tensor, Tensor]:
        """(u (B,M), v (B,N), error (B,)) as torch tensors."""
        err = self._torch(self.err)
        return self._torch(self.u), self._torch(self.v), err.reshape(-1)

    def _rebuild(self, C: Tensor) -> None:
        """Absorb v into G and form the kernel again from C (into K's own buffer)."""
        self.K, self.F, u = _absorbed_kernel(C, self.a, self.G, out=self.K)
        self.u = self._back(u)
        self.v = self._back(torch.ones_like(self.b))

    def run(self, C: Tensor, tol: float, max_iter: int, adaptive: bool) -> int:
        """Scaling iterations until the row error is below ``tol``; returns how many ran."""
        if not self.np:
            return self._run(C, tol, max_iter, adaptive, _torch_step)
        with _one_blas_thread():
            return self._run(C, tol, max_iter, adaptive, _numpy_step)

    def _run(self, C, tol, max_iter, adaptive, step) -> int:
        back = (self._back(self.a), self._back(self.b), self.inv_mass, self.tiny)
        K = self._back(self.K)
        errs: list[float] = []
        n_done = 0
        for it in range(1, max_iter + 1):
            n_done = it
            v, err, u_next, (worst, u_max, v_max, u_min) = step(K, self.u, *back, self.w)
            self.v, self.err = v, err
            if not math.isfinite(worst):
                # A column of the kernel underflowed completely: one exact log-domain column
                # step, then rebuild the kernel around it, without relaxation.
                F = self.F + torch.log2(self._torch(self.u))
                self.G = _log2_col_update(C, F, self.b, self.mask)
                self._rebuild(C)
                K, self.w, errs = self._back(self.K), 1.0, []
                continue
            if worst < tol:
                break  # keep u: the error was measured for it
            errs.append(worst)
            if len(errs) > _RATE_ITERS and errs[-1] >= errs[-1 - _RATE_ITERS]:
                self.w = 1.0  # relaxation is not helping here: plain Sinkhorn always converges
            elif adaptive and len(errs) % _RATE_ITERS == 0 and len(errs) > _RATE_ITERS:
                self.w = _sor_omega(errs[-1] / errs[-1 - _RATE_ITERS], _RATE_ITERS, self.w)
            self.u = u_next
            if max(u_max, v_max) > _ABSORB or u_min < 1 / _ABSORB:
                vt = self._torch(v)
                self.G = self.G + torch.log2(torch.where(vt > 0, vt, torch.ones_like(vt)))
                self._rebuild(C)
                K = self._back(self.K)
        return n_done


def _torch_step(K, u, a, b, inv_mass, tiny, w):
    """One scaling iteration on torch tensors: K (B,M,N), u, a (B,M), b (B,N), inv_mass (B,).

    Returns v, the row error (B,), the next u, and (worst error, max u, max v, min u) as
    floats: one host sync per iteration for the convergence and absorption tests. On the CPU
    that costs about 10 µs of a 0.2-0.4 ms iteration, while checking only every k-th iteration
    would run (k − 1)/2 extra iterations per projection on average, a net loss; on a GPU,
    where a sync stalls the queue, checking less often may pay (not measured: no GPU here)."""
    c = batched_vm(u, K)  # (B,N) column sums of diag(u)·K
    v = b / c.clamp_min_(tiny)
    r = batched_mv(K, v)  # (B,M) row sums of K·diag(v)
    err = torch.addcmul(a, u, r, value=-1.0).abs_().sum(dim=-1).mul_(inv_mass)
    u_next = a / r.clamp_min_(tiny)
    if w != 1.0:
        u_next.div_(u).pow_(w).mul_(u)
    stats = torch.stack((err.max(), u_next.max(), v.max(), u_next.min())).tolist()
    return v, err, u_next, stats


def _numpy_step(K, u, a, b, inv_mass, tiny, w):
    """:func:`_torch_step` on numpy arrays; K (M,N) with 1-D vectors when B = 1."""
    if K.ndim == 2:
        c = u @ K
        np.maximum(c, tiny, out=c)
        v = b / c
        r = K @ v
    else:
        c = np.matmul(u[:, None, :], K)[:, 0, :]
        np.maximum(c, tiny, out=c)
        v = b / c
        r = np.matmul(K, v[:, :, None])[:, :, 0]
    e = u * r
    e -= a
    np.abs(e, out=e)
    err = np.atleast_1d(e.sum(axis=-1) * inv_mass)
    np.maximum(r, tiny, out=r)
    u_next = a / r
    if w != 1.0:
        u_next /= u
        u_next **= w
        u_next *= u
    stats = (float(err.max()), float(u_next.max()), float(v.max()), float(u_next.min()))
    return v, err, u_next, stats


_blas_depth = 0  # how many _one_blas_thread() blocks are open (the outermost sets the limit)


@contextlib.contextmanager
def _one_blas_thread():
    """numpy's BLAS held to one thread; nested blocks cost nothing (entering threadpoolctl's
    limit takes about 1 ms, which a batch projected shape by shape would pay per shape)."""
    global _blas_depth
    limit = _openblas_limit()
    outer = limit is not None and not _blas_depth
    with limit(limits=1, user_api="blas") if outer else contextlib.nullcontext():
        _blas_depth += 1
        try:
            yield
        finally:
            _blas_depth -= 1


@functools.cache
def _openblas_limit():
    """threadpoolctl's limiter for the BLAS numpy uses, or None (then the loop runs in torch)."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - scikit-learn brings it
        return None
    return ThreadpoolController().limit


def _log2_col_update(C: Tensor, F: Tensor, b: Tensor, valid: Tensor | None) -> Tensor:
    """Exact base-2 column potentials G = log2 b − log2 Σ_i 2^(C + F)."""
    lse = torch.logsumexp((C + F[:, :, None]) / LOG2E, dim=1) * LOG2E  # (B,N)
    G = torch.log2(b) - lse
    if valid is not None:
        G = torch.where(valid, G, torch.zeros_like(G))
    return G


def sinkhorn_log(
    C: Tensor,
    a: Tensor,
    b: Tensor,
    *,
    mask: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 5000,
) -> SinkhornResult:
    """Reference log-domain Sinkhorn: alternating exact logsumexp updates, autograd-friendly.

    Slow (two full exp passes per iteration) and memory-hungry under autograd, but each line is
    the textbook update, so it serves as ground truth for :func:`sinkhorn_stabilized` and for the
    implicit gradient. Natural logs: P = exp(C + F ⊕ G).
    """
    C = _masked_log_kernel(C, mask)
    loga = torch.log(a)
    logb = torch.log(b)
    F = torch.zeros_like(a)
    G = torch.zeros_like(b)
    err = torch.full_like(a[:, 0], float("inf"))
    n_done = 0
    for it in range(1, max_iter + 1):
        n_done = it
        F = loga - torch.logsumexp(C + G[:, None, :], dim=2)
        G = logb - torch.logsumexp(C + F[:, :, None], dim=1)
        if mask is not None:
            G = torch.where(mask, G, torch.zeros_like(G))
        with torch.no_grad():
            P = torch.exp(C + F[:, :, None] + G[:, None, :])
            err = (P.sum(dim=-1) - a).abs().sum(dim=-1) / a.sum(dim=-1)
            if float(err.max()) < tol:
                break
    P = torch.exp(C + F[:, :, None] + G[:, None, :])
    return SinkhornResult(P=P, F=F, G=G, n_iter=n_done, error=err)
