"""Low-rank factors of a symmetric metric: D ≈ U·diag(s)·Uᵀ (truncated eigendecomposition).

Shape legend: B batch, N points, r rank, R the most eigenpairs stored.

With D ≈ U·diag(s)·Uᵀ at rank r, the GW product D0·T·D becomes D0·((T·U)·diag(s))·Uᵀ, which costs
O(M·N·r) instead of O(M·N²) (Scetbon, Peyré, Cuturi, ICML 2022, factor the costs the same way;
our coupling stays full-rank and only the metrics are factored). The eigenpairs are kept in
order of decreasing |s|, so the best rank-r approximation in Frobenius norm is the first r of
them (Eckart–Young), and its relative error is

    ‖D − D_r‖_F / ‖D‖_F = sqrt(Σ_{i>r} s_i²) / sqrt(Σ_i s_i²),

which :func:`truncation_error` computes from the spectrum alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gwcnn_repro.errors import GWInputError


@dataclass(frozen=True)
class LowRankMetric:
    """A symmetric metric in factored form, D ≈ U·diag(s)·Uᵀ.

    Attributes:
        U: (N,r) or (B,N,r) eigenvectors (0 on padded rows; a batch mixing ranks pads the
            columns with zeros and their ``s`` with 0, which adds nothing to U·diag(s)·Uᵀ).
        s: (r,) or (B,r) eigenvalues, largest |s| first.
    """

    U: Tensor
    s: Tensor

    @property
    def rank(self) -> int:
        return int(self.s.shape[-1])

    @property
    def n(self) -> int:
        return int(self.U.shape[-2])

    @property
    def ndim(self) -> int:  # as the dense (N,N) / (B,N,N) tensor it stands for
        return self.U.ndim

    @property
    def dtype(self) -> torch.dtype:
        return self.U.dtype

    @property
    def device(self) -> torch.device:
        return self.U.device

    def dense(self) -> Tensor:
        """(N,N) or (B,N,N) U·diag(s)·Uᵀ."""
        return (self.U * self.s[..., None, :]) @ self.U.transpose(-1, -2)

    def to(self, *args, **kwargs) -> LowRankMetric:
        return LowRankMetric(self.U.to(*args, **kwargs), self.s.to(*args, **kwargs))

    def select(self, index: Tensor | list[int]) -> LowRankMetric:
        """The shapes ``index`` of a batched (B,N,r) metric, as a batch."""
        if self.U.ndim != 3:
            raise GWInputError("LowRankMetric.select needs batched factors U (B,N,r)")
        return LowRankMetric(self.U[index], self.s[index])

    def detach(self) -> LowRankMetric:
        return LowRankMetric(self.U.detach(), self.s.detach())


def eigen_factors(D: np.ndarray, max_rank: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The eigenpairs of a symmetric D, ordered by decreasing |eigenvalue|.

    Args:
        D: (N,N) symmetric matrix.
        max_rank: keep the eigenvectors of the first ``max_rank`` eigenvalues (None: all).

    Returns:
        ``(U, s)``: U (N,R) with R = min(max_rank, N), and s (N,) the *whole* spectrum (so that
        the error of any truncation can be computed later, see :func:`truncation_error`).
    """
    D = np.asarray(D, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise GWInputError(f"eigen_factors: D must be (N,N), got {D.shape}")
    s, U = np.linalg.eigh(0.5 * (D + D.T))
    order = np.argsort(-np.abs(s), kind="stable")
    s, U = s[order], U[:, order]
    R = D.shape[0] if max_rank is None else min(int(max_rank), D.shape[0])
    return U[:, :R], s


def truncation_error(s: np.ndarray) -> np.ndarray:
    """(N+1,) relative Frobenius error of keeping the first r eigenpairs, r = 0..N.

    ``s`` is the whole spectrum ordered by decreasing |s| (as :func:`eigen_factors` gives it)."""
    sq = np.asarray(s, dtype=np.float64) ** 2
    total = sq.sum()
    if total <= 0:
        return np.zeros(len(sq) + 1)
    tail = np.concatenate([np.cumsum(sq[::-1])[::-1], [0.0]])  # tail[r] = Σ_{i>=r} s_i²
    return np.sqrt(np.maximum(tail, 0.0) / total)


def rank_for_tolerance(s: np.ndarray, tol: float, max_rank: int | None = None) -> int:
    """The smallest r >= 1 whose truncation error is <= ``tol`` (capped at ``max_rank``)."""
    err = truncation_error(s)
    ok = np.flatnonzero(err <= tol)
    r = max(int(ok[0]) if len(ok) else len(s), 1)
    return r if max_rank is None else min(r, int(max_rank))


def factor_metric(
    D: Tensor,
    rank: int | str = "auto",
    tol: float = 5e-3,
    mask: Tensor | None = None,
    max_rank: int | None = None,
) -> LowRankMetric:
    """Truncated eigendecomposition of dense metrics, D ≈ U·diag(s)·Uᵀ (Eckart–Young).

    Each shape's valid block is decomposed in float64 (so that float32 factors carry only their
    own rounding) and the factors are returned in D's dtype and device.

    Args:
        D: (N,N) or (B,N,N) symmetric metric(s).
        rank: an int (that rank, at most the shape's point count) or "auto" (per shape, the
            smallest rank whose relative Frobenius error ``‖D − D_r‖_F / ‖D‖_F`` is <= ``tol``).
        tol: the error ``rank="auto"`` allows.
        mask: (N,) or (B,N) bool, False on padding: padded rows of U are 0.
        max_rank: cap on the rank (either mode).

    Returns:
        A :class:`LowRankMetric`, U (N,r) / (B,N,r) and s (r,) / (B,r). In a batch whose shapes
        get different ranks, r is the largest, and the others' extra columns are 0 with s = 0.
    """
    if not isinstance(D, Tensor) or D.ndim not in (2, 3) or D.shape[-1] != D.shape[-2]:
        got = tuple(D.shape) if isinstance(D, Tensor) else type(D).__name__
        raise GWInputError(f"factor_metric: D must be (N,N) or (B,N,N), got {got}")
    if not (rank == "auto" or (isinstance(rank, int) and not isinstance(rank, bool)
                               and rank >= 1)):
        raise GWInputError(f"factor_metric: rank must be 'auto' or an int >= 1, got {rank!r}")
    if rank == "auto" and not 0 < tol < 1:
        raise GWInputError(f"factor_metric: tol must be in (0, 1), got {tol!r}")
    batched = D.ndim == 3
    Db = D if batched else D[None]
    B, N = Db.shape[0], Db.shape[-1]
    if mask is not None:
        mask = mask if batched else mask[None]
        if mask.dtype != torch.bool or tuple(mask.shape) != (B, N):
            raise GWInputError(f"factor_metric: mask must be bool {(B, N)}, got "
                               f"{mask.dtype} {tuple(mask.shape)}")
    pairs = [_factor_one(Db[i], rank, tol, None if mask is None else mask[i], max_rank)
             for i in range(B)]
    r = max(len(sv) for _, sv in pairs)
    U = torch.zeros(B, N, r, dtype=torch.float64)
    s = torch.zeros(B, r, dtype=torch.float64)
    for i, (Ui, si) in enumerate(pairs):
        rows = slice(None) if mask is None else mask[i].cpu()
        U[i, rows, : len(si)] = Ui
        s[i, : len(si)] = si
    out = LowRankMetric(U, s).to(dtype=D.dtype, device=D.device)
    return out if batched else LowRankMetric(out.U[0], out.s[0])


def _factor_one(
    D: Tensor, rank: int | str, tol: float, valid: Tensor | None, max_rank: int | None
) -> tuple[Tensor, Tensor]:
    """(U (n,r), s (r,)) float64 CPU factors of one shape's valid block."""
    X = D.detach().to("cpu", torch.float64)
    if valid is not None:
        keep = valid.cpu()
        X = X[keep][:, keep]
    s, U = torch.linalg.eigh(0.5 * (X + X.T))
    order = torch.argsort(-s.abs(), stable=True)
    s, U = s[order], U[:, order]
    if rank == "auto":
        r = rank_for_tolerance(s.numpy(), tol, max_rank)
    else:
        r = min(int(rank), len(s), max_rank or len(s))
    return U[:, :r], s[:r]


#: Randomized factoring (:func:`randomized_factor`): first subspace size, its growth factor,
#: subspace (power) iterations, and the fixed seed of the test matrix (deterministic factors).
RANDOMIZED_START = 64
RANDOMIZED_GROWTH = 2
RANDOMIZED_POWER_ITERS = 2
RANDOMIZED_SEED = 0


def randomized_factor(D: Tensor, tol: float = 5e-3, max_rank: int = 256) -> LowRankMetric | None:
    """Factors of one symmetric (M,M) metric at relative Frobenius error <= ``tol``, without a
    full eigendecomposition: for a D0 that changes every Siamese step.

    A randomized range finder with subspace iterations (Halko, Martinsson, Tropp 2011, Alg.
    4.4) gives an orthonormal Q (M,k); B = Qᵀ·D·Q (k,k) is decomposed exactly. For orthonormal Q,
    D − Q·B·Qᵀ is Frobenius-orthogonal to Q·B·Qᵀ, so truncating B's eigenpairs to the first r
    leaves the *exact* error ‖D − U_r·diag(s_r)·U_rᵀ‖²_F = ‖D‖²_F − Σ_{i<=r} s_i² of the
    factors returned: the tolerance is met by construction, not estimated. When even all k
    pairs miss it, k grows (×``RANDOMIZED_GROWTH``, up to ``max_rank``). Cost: about
    2·M²·k·(2·``RANDOMIZED_POWER_ITERS`` + 2) flops (k = 64 at M = 1024: 0.8 GFLOP) against a
    dense eigh's ~10·M³ = 11 GFLOP.

    Returns:
        U (M,r), s (r,) in D's dtype and device, |s| decreasing (the rank r may exceed the
        truncated eigendecomposition's by a few, since Q only approximates its subspace); or
        None when no rank <= ``max_rank`` meets ``tol`` (the metric is then best used dense).
    """
    if not isinstance(D, Tensor) or D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise GWInputError("randomized_factor: D must be one (M,M) tensor")
    if not 0 < tol < 1:
        raise GWInputError(f"randomized_factor: tol must be in (0, 1), got {tol!r}")
    X = D.detach().to(torch.float64)
    X = 0.5 * (X + X.T)
    M = X.shape[0]
    total = float((X * X).sum())
    gen = torch.Generator(device=X.device).manual_seed(RANDOMIZED_SEED)
    k = min(RANDOMIZED_START, M, max_rank)
    while True:
        Q = torch.linalg.qr(X @ torch.randn(M, k, dtype=X.dtype, device=X.device,
                                            generator=gen))[0]
        for _ in range(RANDOMIZED_POWER_ITERS):
            Q = torch.linalg.qr(X @ Q)[0]
        w, V = torch.linalg.eigh(Q.T @ X @ Q)
        order = torch.argsort(-w.abs(), stable=True)
        w, V = w[order], V[:, order]
        err = torch.sqrt(torch.clamp(total - torch.cumsum(w * w, 0), min=0.0) / total)
        ok = torch.nonzero(err <= tol)
        if len(ok):
            r = int(ok[0]) + 1
            return LowRankMetric((Q @ V[:, :r]).to(D.dtype), w[:r].to(D.dtype))
        if k >= min(M, max_rank):
            return None
        k = min(k * RANDOMIZED_GROWTH, M, max_rank)


def factor_grid_metric(
    D0: Tensor, rank: int | str = "auto", tol: float = 5e-3
) -> LowRankMetric:
    """Factors of a *fixed* grid metric D0 (M,M) for the GW products (cold maps at a fixed D0).

    The distorted 32×32 grid's Euclidean D0 has relative error 2.9 % at rank 8, 1.3 % at 16,
    0.6 % at 32 and 0.3 % at 64; ``rank="auto"`` at the default ``tol`` picks about 40. A learned
    D0 stays dense (its gradient needs every entry).
    """
    if not isinstance(D0, Tensor) or D0.ndim != 2:
        raise GWInputError("factor_grid_metric: D0 must be one (M,M) tensor")
    return factor_metric(D0, rank, tol)
