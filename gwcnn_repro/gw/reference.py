"""A slow, literal numpy transcription of Solomon et al. 2016, Alg. 1, in the paper's convention.

Shape legend: M target points (rows), N source points (columns).

Everything is kept as densities, as in GWCNN Eq. 1–2: Γ (M,N) with Γμ = 1 and Γᵀμ0 = 1, and
each Sinkhorn projection is Γ = diag(v)·K·diag(w). The scalings live in the log domain so that
α = 1e-3 does not overflow float64. It shares no code with the fast solver, so agreement
between the two is evidence for both.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp


def gw_alg1_reference(
    D0: np.ndarray,
    D: np.ndarray,
    mu0: np.ndarray,
    mu: np.ndarray,
    alpha: float,
    n_iter: int,
    eta: float = 1.0,
    sinkhorn_tol: float = 1e-13,
    sinkhorn_max_iter: int = 100_000,
) -> np.ndarray:
    """Γ after ``n_iter`` outer iterations from Γ = 1 (float64 throughout)."""
    D0, D = np.asarray(D0, np.float64), np.asarray(D, np.float64)
    mu0, mu = np.asarray(mu0, np.float64), np.asarray(mu, np.float64)
    M, N = D0.shape[0], D.shape[0]
    log_gamma = np.zeros((M, N))
    for _ in range(n_iter):
        gamma = np.exp(log_gamma)
        # K = exp(η·D0·diag(μ0)·Γ·diag(μ)·D/α) ⊙ Γ^(1−η), in logs.
        logK = eta * (D0 @ np.diag(mu0) @ gamma @ np.diag(mu) @ D) / alpha
        logK += (1.0 - eta) * log_gamma
        # Sinkhorn on densities: v = 1 / (K (w ⊙ μ)), w = 1 / (Kᵀ (v ⊙ μ0)).
        logv, logw = np.zeros(M), np.zeros(N)
        for _ in range(sinkhorn_max_iter):
            logv = -logsumexp(logK + logw[None, :] + np.log(mu)[None, :], axis=1)
            logw = -logsumexp(logK + logv[:, None] + np.log(mu0)[:, None], axis=0)
            log_gamma = logv[:, None] + logK + logw[None, :]
            row = np.exp(log_gamma) @ mu  # should be 1
            if np.abs(row - 1.0) @ mu0 < sinkhorn_tol:
                break
    return np.exp(log_gamma)
