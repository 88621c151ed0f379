"""The metric alignment layer (paper §3, Fig. 5): descriptors on a shape -> images on the grid.

Shape legend: B batch, N points (padded), K descriptor channels, k grid side, M = k·k cells.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Hashable, Sequence
from typing import Literal

import torch
from torch import Tensor, nn

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw._solver import Backward, GWSolution, WarmStart, gw_solve
from gwcnn_repro.gw.grid import LearnableMetric, images_from_cells, make_grid_metric
from gwcnn_repro.gw.warm_store import make_store, tensor_fingerprint

log = logging.getLogger(__name__)

ColdGrad = Literal["last", "all"]

class MetricAlignment(nn.Module):
    """Maps per-point descriptors f (B,N,K) to images f0 = Γ·diag(μ)·f, reshaped (B,K,k,k).

    Γ is the entropic GW map between the shape (D, μ) and the grid (D0, μ0 uniform), with D0 a
    :class:`LearnableMetric`. With ``shape_ids``, each shape's Γ and potentials are kept in a
    :class:`WarmStartStore` and the next call on the *same problem* starts from them with
    ``n_iter`` outer iterations (paper §3.2: 5 iterations from the previous epoch's Γ); shapes
    seen for the first time, or whose fingerprint changed, get ``n_iter_cold`` (paper: 50).

    The store lives on the layer's device (it moves with ``.to()``) and is part of
    ``state_dict()``, so a checkpoint resumes warm.

    Args:
        grid_size: k (paper: 32).
        grid: "distorted" (paper §4) or "regular".
        alpha: entropic regularisation (paper: 0.005).
        n_iter: outer iterations from a warm start.
        n_iter_cold: outer iterations from the product coupling.
        cold_grad: "last" (default): a cold solve differentiates only its last ``n_iter``
            iterations, as a warm one does (the first ones run without a graph; measured at
            B·M·N = 1M: a ninth of the memory and of the backward time of "all"); "all"
            differentiates the whole cold chain.
        eta: step size of Alg. 1.
        learn_metric: whether D0 is a trainable parameter.
        warm_start: keep per-shape state between calls (requires ``shape_ids`` in forward).
        store_dtype: dtype of the stored Γ, a torch.dtype or its name as configs give it
            (float16 by default: see :class:`WarmStartStore`).
        sinkhorn_tol, sinkhorn_max_iter, backward: passed to :func:`gw_solve`.
        alpha_x, alpha_y: grid distortion factors (paper: 1.1, 1.2).
        metric: share this :class:`LearnableMetric` (and then grid, grid_size and the
            distortion are taken from it; see :meth:`twin`).
        store_backing: "memory" (default) keeps the stored Γ in RAM; "disk" writes each to a
            file (:class:`~gwcnn_repro.gw.warm_store.DiskWarmStartStore`), so a long training
            run holds O(batch) maps. Identical values either way.
        store_dir: parent folder of a disk store's temporary files (default: ``$TMPDIR``).

    Attributes:
        stats: counts since construction (or :meth:`reset_stats`): ``solves`` (shapes solved),
            ``cold``, ``warm``, ``stale`` (cold because the stored fingerprint differed) and
            ``not_converged`` (shapes whose Sinkhorn projections missed the tolerance; each is
            also logged as a warning with its shape id).
    """

    def __init__(
        self,
        grid_size: int = 32,
        grid: str = "distorted",
        alpha: float = 0.005,
        n_iter: int = 5,
        n_iter_cold: int = 50,
        cold_grad: ColdGrad = "last",
        eta: float = 1.0,
        learn_metric: bool = True,
        warm_start: bool = True,
        store_dtype: torch.dtype | str = torch.float16,
        sinkhorn_tol: float = 1e-6,
        sinkhorn_max_iter: int = 2000,
        backward: Backward = "implicit",
        alpha_x: float = 1.1,
        alpha_y: float = 1.2,
        metric: LearnableMetric | None = None,
        store_backing: str = "memory",
        store_dir: str | None = None,
    ):
        super().__init__()
        if cold_grad not in ("last", "all"):
            raise GWInputError(f"cold_grad must be 'last' or 'all', got {cold_grad!r}")
        if n_iter < 1 or n_iter_cold < 1:
            raise GWInputError(f"n_iter and n_iter_cold must be >= 1, got {n_iter}, {n_iter_cold}")
        if metric is None:
            D0 = make_grid_metric(grid_size, grid, alpha_x=alpha_x, alpha_y=alpha_y)
            metric = LearnableMetric(D0, learnable=learn_metric)
        else:
            k = int(round(metric.size**0.5))
            if k * k != metric.size:
                raise GWInputError(f"shared metric has {metric.size} cells, not a square grid")
            grid_size = k
        self.grid_size = grid_size
        self.metric = metric
        self.alpha, self.eta = alpha, eta
        self.n_iter, self.n_iter_cold = n_iter, n_iter_cold
        self.cold_grad: ColdGrad = cold_grad
        self.warm_start = warm_start
        dtype = getattr(torch, store_dtype, None) if isinstance(store_dtype, str) else store_dtype
        if not isinstance(dtype, torch.dtype):
            raise GWInputError(f"store_dtype must name a torch dtype, got {store_dtype!r}")
        self.sinkhorn_tol, self.sinkhorn_max_iter = sinkhorn_tol, sinkhorn_max_iter
        self.backward_mode: Backward = backward
        # Settings that define Γ for a given shape: part of every warm-start fingerprint, so a
        # store loaded into a layer with another grid or alpha is never used.
        self._settings_tag = (
            f"k={grid_size};grid={grid};ax={alpha_x};ay={alpha_y};alpha={alpha};eta={eta}"
        )
        self.store = make_store(store_backing, dtype, metric.W.device, store_dir)
        self._owns_store = True
        self.stats: Counter[str] = Counter()
        self.last_solutions: list[GWSolution] = []

    @property
    def store_dtype(self) -> torch.dtype:
        return self.store.dtype

    @property
    def n_cells(self) -> int:
        return self.grid_size * self.grid_size

    def twin(self) -> MetricAlignment:
        """A second copy sharing this layer's metric D0, warm-start store and stats (Siamese
        branches, paper §4). Only this layer saves the store in ``state_dict``."""
        other = MetricAlignment.__new__(MetricAlignment)
        nn.Module.__init__(other)
        for name, value in self.__dict__.items():
            if name not in ("_parameters", "_buffers", "_modules", "training"):
                other.__dict__[name] = value
        other.metric = self.metric
        other._owns_store = False
        other.last_solutions = []
        return other

    def reset_warm_starts(self) -> None:
        self.store.clear()

    def reset_stats(self) -> None:
        self.stats.clear()

    # -- state: the store travels with the module ------------------------------------------

    def get_extra_state(self) -> dict:
        if not self._owns_store:
            return {}
        return {"settings": self._settings_tag, "store": self.store.state_dict()}

    def set_extra_state(self, state: dict) -> None:
        if not state:
            return
        if state.get("settings") != self._settings_tag:
            raise GWInputError(
                f"warm-start store was saved by a layer with settings {state.get('settings')!r}, "
                f"this one has {self._settings_tag!r}"
            )
        self.store.load_state_dict(state["store"])

    def _apply(self, fn, recurse=True):  # moves the store with .to()/.cuda()/.cpu()
        super()._apply(fn, recurse)
        if self._owns_store:
            self.store.apply(fn)
        return self

    # -- solving -----------------------------------------------------------------------------

    def _solve(self, D0, D, mu0, mu, mask, n_iter, n_grad, init) -> GWSolution:
        return gw_solve(
            D0,
            D,
            mu0,
            mu,
            alpha=self.alpha,
            n_iter=n_iter,
            n_iter_grad=n_grad,
            eta=self.eta,
            init=init,
            mask=mask,
            sinkhorn_tol=self.sinkhorn_tol,
            sinkhorn_max_iter=self.sinkhorn_max_iter,
            backward=self.backward_mode,
        )

    def _fingerprints(self, D, mu, valid, fingerprints) -> list[str]:
        if fingerprints is not None:
            if len(fingerprints) != D.shape[0]:
                raise GWInputError(
                    f"got {len(fingerprints)} fingerprints for a batch of {D.shape[0]}"
                )
            base = [str(fp) for fp in fingerprints]
        else:
            base = []
            for i in range(D.shape[0]):
                cols = valid[i]
                base.append(tensor_fingerprint(D[i][cols][:, cols], mu[i][cols]))
        return [f"{b}|{self._settings_tag}" for b in base]

    def solve_plans(
        self,
        D: Tensor,
        mu: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
        fingerprints: Sequence[str] | None = None,
        update_store: bool = True,
    ) -> list[tuple[list[int], GWSolution]]:
        """Solve a batch in (at most) two groups, cold and warm; returns (batch indices, solution)
        per group, and updates the store. See :meth:`forward` for the arguments."""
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
        n_valid = valid.sum(dim=1).tolist()
        fps = self._fingerprints(D, mu, valid, fingerprints) if use_store else None
        entries = {}
        if use_store:
            for i in range(B):
                e = self.store.lookup(shape_ids[i], fps[i], n_valid[i])
                if e is not None:
                    entries[i] = e
                elif self.store.is_stale(shape_ids[i], fps[i]):
                    self.stats["stale"] += 1
        warm = sorted(entries)
        cold = [i for i in range(B) if i not in entries]
        n_grad_cold = self.n_iter_cold if self.cold_grad == "all" else min(
            self.n_iter, self.n_iter_cold
        )
        groups: list[tuple[list[int], GWSolution]] = []
        self.last_solutions = []
        for idx, n_iter, n_grad in (
            (cold, self.n_iter_cold, n_grad_cold),
            (warm, self.n_iter, self.n_iter),
        ):
            if not idx:
                continue
            whole = len(idx) == B  # the common case: no gather copies of D, μ, mask
            sel = None if whole else torch.tensor(idx, device=D.device)
            init = self._load([entries[i] for i in idx], valid, sel, D) if idx is warm else None
            sol = self._solve(
                D0,
                D if whole else D[sel],
                mu0,
                mu if whole else mu[sel],
                mask if (mask is None or whole) else mask[sel],
                n_iter,
                n_grad,
                init,
            )
            self.last_solutions.append(sol)
            groups.append((idx, sol))
            self._record(idx, sol, valid, shape_ids, fps if update_store else None, idx is cold)
        return groups

    def _record(self, idx, sol: GWSolution, valid, shape_ids, fps, cold: bool) -> None:
        self.stats["solves"] += len(idx)
        self.stats["cold" if cold else "warm"] += len(idx)
        ok = sol.shape_converged.tolist()
        for j, i in enumerate(idx):
            if not ok[j]:
                self.stats["not_converged"] += 1
                name = shape_ids[i] if shape_ids is not None else f"batch item {i}"
                log.warning(
                    "GW solve for shape %s did not converge (marginal error %.2e, tolerance "
                    "%.0e, Sinkhorn iterations %s, cap %d)",
                    name,
                    float(sol.marginal_error[j]),
                    self.sinkhorn_tol,
                    max(sol.inner_iters),
                    self.sinkhorn_max_iter,
                )
        if fps is None:
            return
        a = sol.row_marginal
        with torch.no_grad():
            for j, i in enumerate(idx):
                cols = valid[i]
                T = sol.plan[j][:, cols]  # (M,n)
                gamma = T / (a[j][:, None] * sol.col_marginal[j][cols][None, :])
                self.store.put(shape_ids[i], fps[i], gamma, sol.G[j][cols])

    def _load(self, entries, valid, sel, D) -> WarmStart:
        M, N = self.n_cells, valid.shape[1]
        rows = range(valid.shape[0]) if sel is None else sel.tolist()
        gamma = torch.zeros(len(entries), M, N, dtype=D.dtype, device=D.device)
        G = torch.zeros(len(entries), N, dtype=D.dtype, device=D.device)
        for j, (e, i) in enumerate(zip(entries, rows, strict=True)):
            cols = valid[i]
            g = e.gamma.to(device=D.device, dtype=D.dtype)
            if self.eta != 1.0:
                g = g.clamp_min(torch.finfo(D.dtype).tiny)  # log Γ enters K when η < 1
            gamma[j][:, cols] = g
            G[j][cols] = e.G.to(device=D.device, dtype=D.dtype)
        return WarmStart(gamma=gamma, G=G)

    def solve(
        self,
        D: Tensor,
        mu: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
        fingerprints: Sequence[str] | None = None,
    ) -> Tensor:
        """Γ (B,M,N) for a batch, using and updating the per-shape warm starts."""
        groups = self.solve_plans(D, mu, shape_ids, mask, fingerprints)
        return _scatter(groups, lambda idx, sol: sol.gamma, D.shape[0])

    def forward(
        self,
        D: Tensor,
        mu: Tensor,
        f: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
        fingerprints: Sequence[str] | None = None,
        update_store: bool = True,
    ) -> Tensor:
        """Images (B,K,k,k) from D (B,N,N), μ (B,N), f (B,N,K) (paper §3.2 "Mapped descriptors").

        Args:
            D, mu, f: the batch, padded to N points; μ sums to 1 over each shape's valid points.
            shape_ids: B ids; with them, warm starts are used and updated.
            mask: (B,N) bool, False on padding.
            fingerprints: B strings that identify each shape's problem exactly, e.g. the
                prepared shape's cache key (which covers the file, every preprocessing setting
                and the code version). Default: a hash of each shape's D and μ.
            update_store: False reads warm starts without replacing them (evaluation).
        """
        if f.ndim != 3 or f.shape[:2] != mu.shape:
            raise GWInputError(
                f"f must be (B,N,K) matching mu {tuple(mu.shape)}, got {tuple(f.shape)}"
            )
        groups = self.solve_plans(D, mu, shape_ids, mask, fingerprints, update_store)
        if mask is not None:
            f = torch.where(mask[:, :, None], f, torch.zeros_like(f))  # padding may hold junk

        def cells(idx: list[int], sol: GWSolution) -> Tensor:
            # Γ·diag(μ)·f = diag(1/μ0)·T·f: T's columns already carry μ (0 on padding), so Γ
            # itself is never formed.
            fi = f if len(idx) == f.shape[0] else f[torch.tensor(idx, device=f.device)]
            return torch.bmm(sol.plan, fi) / sol.row_marginal[:, :, None]  # (b,M,K)

        out = _scatter(groups, cells, D.shape[0])
        return images_from_cells(out, self.grid_size)


def _scatter(groups, fn, B: int) -> Tensor:
    """Stack fn(indices, solution) of each group back into batch order (no copy for one group)."""
    if len(groups) == 1:
        return fn(*groups[0])
    parts = [fn(idx, sol) for idx, sol in groups]
    order = [i for idx, _ in groups for i in idx]
    stacked = torch.cat(parts, dim=0)
    inverse = torch.empty(B, dtype=torch.long, device=stacked.device)
    inverse[torch.tensor(order, device=stacked.device)] = torch.arange(B, device=stacked.device)
    return stacked[inverse]
