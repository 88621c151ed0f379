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
