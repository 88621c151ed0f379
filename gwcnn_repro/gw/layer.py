"""The metric alignment layer (paper §3, Fig. 5): descriptors on a shape -> images on the grid.

Shape legend: B batch, N points (padded), K descriptor channels, k grid side, M = k·k cells.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import torch
from torch import Tensor, nn

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw._solver import Backward, GWSolution, WarmStart, gw_solve
from gwcnn_repro.gw.grid import LearnableMetric, images_from_cells, make_grid_metric


class MetricAlignment(nn.Module):
    """Maps per-point descriptors f (B,N,K) to images f0 = Γ·diag(μ)·f, reshaped (B,K,k,k).

    Γ is the entropic GW map between the shape (D, μ) and the grid (D0, μ0 uniform), with D0 a
    :class:`LearnableMetric`. With ``shape_ids``, each shape's Γ and potentials are kept and the
    next call starts from them with ``n_iter`` outer iterations (paper §3.2: 5 iterations from the
    previous epoch's Γ); shapes seen for the first time get ``n_iter_cold`` (paper: 50).

    Args:
        grid_size: k (paper: 32).
        grid: "distorted" (paper §4) or "regular".
        alpha: entropic regularisation (paper: 0.005).
        n_iter: outer iterations from a warm start.
        n_iter_cold: outer iterations from the product coupling.
        eta: step size of Alg. 1.
        learn_metric: whether D0 is a trainable parameter.
        warm_start: keep per-shape state between calls (requires ``shape_ids`` in forward).
        store_dtype: dtype of the stored Γ, a torch.dtype or its name as configs give it
            ("bfloat16" halves memory: 2 MB per 1000-point shape).
        sinkhorn_tol, sinkhorn_max_iter, backward: passed to :func:`gw_solve`.
        alpha_x, alpha_y: grid distortion factors (paper: 1.1, 1.2).
    """

    def __init__(
        self,
        grid_size: int = 32,
        grid: str = "distorted",
        alpha: float = 0.005,
        n_iter: int = 5,
        n_iter_cold: int = 50,
        eta: float = 1.0,
        learn_metric: bool = True,
        warm_start: bool = True,
        store_dtype: torch.dtype | str = torch.bfloat16,
        sinkhorn_tol: float = 1e-6,
        sinkhorn_max_iter: int = 2000,
        backward: Backward = "implicit",
        alpha_x: float = 1.1,
        alpha_y: float = 1.2,
    ):
        super().__init__()
        self.grid_size = grid_size
        D0 = make_grid_metric(grid_size, grid, alpha_x=alpha_x, alpha_y=alpha_y)
        self.metric = LearnableMetric(D0, learnable=learn_metric)
        self.alpha, self.eta = alpha, eta
        self.n_iter, self.n_iter_cold = n_iter, n_iter_cold
        self.warm_start = warm_start
        dtype = getattr(torch, store_dtype, None) if isinstance(store_dtype, str) else store_dtype
        if not isinstance(dtype, torch.dtype):
            raise GWInputError(f"store_dtype must name a torch dtype, got {store_dtype!r}")
        self.store_dtype = dtype
        self.sinkhorn_tol, self.sinkhorn_max_iter = sinkhorn_tol, sinkhorn_max_iter
        self.backward_mode: Backward = backward
        self._store: dict[Hashable, tuple[Tensor, Tensor]] = {}
        self.last_solutions: list[GWSolution] = []

    @property
    def n_cells(self) -> int:
        return self.grid_size * self.grid_size

    def reset_warm_starts(self) -> None:
        self._store.clear()

    def _solve(self, D0, D, mu0, mu, mask, n_iter, init) -> GWSolution:
        return gw_solve(
            D0,
            D,
            mu0,
            mu,
            alpha=self.alpha,
            n_iter=n_iter,
            eta=self.eta,
            init=init,
            mask=mask,
            sinkhorn_tol=self.sinkhorn_tol,
            sinkhorn_max_iter=self.sinkhorn_max_iter,
            backward=self.backward_mode,
        )

    def solve(
        self,
        D: Tensor,
        mu: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Γ (B,M,N) for a batch, using and updating the per-shape warm starts."""
        if D.ndim != 3 or mu.ndim != 2:
            raise GWInputError(
                f"MetricAlignment expects D (B,N,N), mu (B,N); got {D.shape}, {mu.shape}"
            )
        B, N = mu.shape
        if shape_ids is not None and len(shape_ids) != B:
            raise GWInputError(f"got {len(shape_ids)} shape ids for a batch of {B}")
        D0 = self.metric().to(dtype=D.dtype, device=D.device)
        mu0 = torch.full((self.n_cells,), 1.0 / self.n_cells, dtype=D.dtype, device=D.device)
        valid = mask if mask is not None else torch.ones(B, N, dtype=torch.bool, device=D.device)
        use_store = self.warm_start and shape_ids is not None
        warm = [
            i
            for i in range(B)
            if use_store
            and shape_ids[i] in self._store
            and self._store[shape_ids[i]][1].shape[0] == int(valid[i].sum())
        ]
        warm_set = set(warm)
        cold = [i for i in range(B) if i not in warm_set]
        gammas: list[Tensor] = []
        order: list[int] = []
        self.last_solutions = []
        for idx, n_iter in ((cold, self.n_iter_cold), (warm, self.n_iter)):
            if not idx:
                continue
            sel = torch.tensor(idx, device=D.device)
            init = None
            if idx is warm:
                init = self._load(idx, shape_ids, valid, D.dtype, D.device)
            sol = self._solve(
                D0, D[sel], mu0, mu[sel], None if mask is None else mask[sel], n_iter, init
            )
            self.last_solutions.append(sol)
            gammas.append(sol.gamma)
            order.extend(idx)
            if use_store:
                for j, i in enumerate(idx):
                    cols = valid[i]
                    self._store[shape_ids[i]] = (
                        sol.gamma[j][:, cols].detach().to("cpu", self.store_dtype),
                        sol.G[j][cols].detach().to("cpu", torch.float32),
                    )
        gamma = torch.cat(gammas, dim=0)
        inverse = torch.empty(B, dtype=torch.long, device=D.device)
        inverse[torch.tensor(order, device=D.device)] = torch.arange(B, device=D.device)
        return gamma[inverse]

    def _load(self, idx, shape_ids, valid, dtype, device) -> WarmStart:
        M, N = self.n_cells, valid.shape[1]
        gamma = torch.zeros(len(idx), M, N, dtype=dtype, device=device)
        G = torch.zeros(len(idx), N, dtype=dtype, device=device)
        for j, i in enumerate(idx):
            g, pot = self._store[shape_ids[i]]
            cols = valid[i]
            gamma[j][:, cols] = g.to(device=device, dtype=dtype)
            G[j][cols] = pot.to(device=device, dtype=dtype)
        return WarmStart(gamma=gamma, G=G)

    def forward(
        self,
        D: Tensor,
        mu: Tensor,
        f: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Images (B,K,k,k) from D (B,N,N), μ (B,N), f (B,N,K) (paper §3.2 "Mapped descriptors")."""
        if f.ndim != 3 or f.shape[:2] != mu.shape:
            raise GWInputError(
                f"f must be (B,N,K) matching mu {tuple(mu.shape)}, got {tuple(f.shape)}"
            )
        gamma = self.solve(D, mu, shape_ids, mask)  # (B,M,N)
        wf = mu[:, :, None] * f  # (B,N,K)
        if mask is not None:
            wf = torch.where(mask[:, :, None], wf, torch.zeros_like(wf))  # padding may hold junk
        cells = torch.bmm(gamma, wf)  # (B,M,K) = Γ·diag(μ)·f
        return images_from_cells(cells, self.grid_size)
