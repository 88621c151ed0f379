"""The metric alignment layer (paper §3, Fig. 5): descriptors on a shape -> images on the grid.

Shape legend: B batch, N points (padded), K descriptor channels, k grid side, M = k·k cells.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import Counter
from collections.abc import Hashable, Sequence

import torch
from torch import Tensor, nn

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw._implicit import SchurFactor, assemble_factor
from gwcnn_repro.gw._solver import Backward, GWSolution, Metric, WarmStart, gw_solve
from gwcnn_repro.gw.grid import LearnableMetric, images_from_cells, make_grid_metric
from gwcnn_repro.gw.lowrank import (
    LowRankMetric,
    factor_grid_metric,
    factor_metric,
    randomized_factor,
)
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.gw.warm_store import make_store, tensor_fingerprint

log = logging.getLogger(__name__)

#: Keep each shape's Schur factor in the warm-start store and precondition the next epoch's
#: backward with it (``gwcnn_repro/gw/_implicit.py``, :mod:`gwcnn_repro.gw.warm_store`). A switch
#: for benchmarks (``gwcnn-bench factors``, its A/B); the gradients agree to the CG tolerance.
FACTORS_IN_STORE = True


class MetricAlignment(nn.Module):
    """Maps per-point descriptors f (B,N,K) to images f0 = Γ·diag(μ)·f, reshaped (B,K,k,k).

    Γ is the entropic GW map between the shape (D, μ) and the grid (D0, μ0 uniform), with D0 a
    :class:`LearnableMetric`. With ``shape_ids``, each shape's Γ and potentials are kept in a
    :class:`WarmStartStore` and the next call on the *same problem* starts from them with
    ``settings.n_iter_warm`` outer iterations (paper §3.2: 5 iterations from the previous
    epoch's Γ); shapes seen for the first time, or whose fingerprint changed, get
    ``settings.n_iter_cold`` (paper: 50). Each solve differentiates its last
    ``settings.grad_iters_for(n_iter)`` iterations (by default the warm count: a cold solve's
    first iterations run without a graph, at a ninth of the memory and backward time of all).

    The store lives on the layer's device (it moves with ``.to()``) and is part of
    ``state_dict()``, so a checkpoint resumes warm.

    Args:
        settings: the solver's settings (None: ``GWSettings()``, the paper's); the store dtype
            is ``settings.store_dtype`` (float16 by default: see :class:`WarmStartStore`).
        grid_size: k (paper: 32).
        grid: "distorted" (paper §4) or "regular".
        distortion: (sx, sy) factors of the distorted grid (paper: 1.1, 1.2).
        learn_metric: whether D0 is a trainable parameter.
        warm_start: keep per-shape state between calls (requires ``shape_ids`` in forward).
        metric: share this :class:`LearnableMetric` (and then grid_size is taken from it; see
            :meth:`twin`).
        store_backing: "memory" (default) keeps the stored Γ in RAM; "disk" writes each to a
            file (:class:`~gwcnn_repro.gw.warm_store.DiskWarmStartStore`), so a long training
            run holds O(batch) maps. Identical values either way.
        store_dir: parent folder of a disk store's temporary files (default: ``$TMPDIR``).
        backward: passed to :func:`gw_solve`.

    Attributes:
        settings: the :class:`GWSettings` every solve uses.
        stats: counts since construction (or :meth:`reset_stats`): ``solves`` (shapes solved),
            ``cold``, ``warm``, ``stale`` (cold because the stored fingerprint differed) and
            ``not_converged`` (shapes whose Sinkhorn projections missed the tolerance; each is
            also logged as a warning with its shape id), ``factored_prefix`` (cold solves of
            a learned D0 whose undifferentiated iterations ran on its factors),
            ``factors_in`` (differentiated solves given a stored Schur factor) and
            ``factors_kept`` (factors the backward made and the store kept).
    """

    def __init__(
        self,
        settings: GWSettings | None = None,
        *,
        grid_size: int = 32,
        grid: str = "distorted",
        distortion: tuple[float, float] = (1.1, 1.2),
        learn_metric: bool = True,
        warm_start: bool = True,
        metric: LearnableMetric | None = None,
        store_backing: str = "memory",
        store_dir: str | None = None,
        backward: Backward = "implicit",
    ):
        super().__init__()
        if settings is None:
            settings = GWSettings()
        if not isinstance(settings, GWSettings):
            raise GWInputError(f"settings must be a GWSettings, got {type(settings).__name__}")
        if metric is None:
            D0 = make_grid_metric(grid_size, grid, distortion=distortion)
            metric = LearnableMetric(D0, learnable=learn_metric)
        else:
            k = int(round(metric.size**0.5))
            if k * k != metric.size:
                raise GWInputError(f"shared metric has {metric.size} cells, not a square grid")
            grid_size = k
        self.grid_size = grid_size
        self.metric = metric
        self.settings = settings
        self.warm_start = warm_start
        self.backward_mode: Backward = backward
        # What defines Γ for a given shape: part of every warm-start fingerprint, so a store
        # loaded into a layer with another grid or solver setting is never used.
        self._settings_tag = problem_tag(settings, grid_size, grid, distortion)
        self.store = make_store(
            store_backing, settings.store_torch_dtype, metric.W.device, store_dir
        )
        self._owns_store = True
        self._d0_factors: tuple | None = None  # (key of the metric's state, factors)
        self._prefix_factors: tuple | None = None  # the same, for cold solves of a learned D0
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

    def _solve(self, D0, D, mu0, mu, mask, n_iter, init, precond=None,
               on_factor=None) -> GWSolution:
        n_grad = self.settings.grad_iters_for(n_iter)
        if init is None and n_iter > n_grad:
            prefix_D0 = self._prefix_grid_metric(D0)
            if prefix_D0 is not None:
                # A cold solve of a learned D0: the first n_iter − n_grad iterations are not
                # differentiated (the truncated backward starts from their coupling either
                # way), so they run on D0's factors; the last n_grad on D0 itself.
                with torch.no_grad():
                    pre = gw_solve(prefix_D0, D, mu0, mu, self.settings, n_iter=n_iter - n_grad,
                                   n_iter_grad=1, init=None, mask=mask)
                self.stats["factored_prefix"] += mu.shape[0]
                init, n_iter = pre.warm_start(), n_grad
        return gw_solve(
            D0,
            D,
            mu0,
            mu,
            self.settings,
            n_iter=n_iter,
            n_iter_grad=n_grad,
            init=init,
            mask=mask,
            backward=self.backward_mode,
            precond=precond,
            on_factor=on_factor,
        )

    def _prefix_grid_metric(self, D0) -> LowRankMetric | None:
        """Factors of a learned (dense, differentiated) D0 for a cold solve's undifferentiated
        iterations: ``settings.d0_rank`` set, D0 requiring grad and no gradient mode off. The
        factors are made by :func:`randomized_factor` (D0 changes every optimiser step, and a
        full eigendecomposition of a 1024×1024 D0 costs more than it saves) at the error
        ``settings.d_rank_tol``, once per D0 version; None (dense) when no rank meets it."""
        if (self.settings.d0_rank is None or isinstance(D0, LowRankMetric)
                or not D0.requires_grad or not torch.is_grad_enabled()):
            return None
        def make():
            F0 = randomized_factor(D0.detach(), self.settings.d_rank_tol)
            cap = self.settings.d0_rank
            return None if F0 is not None and isinstance(cap, int) and F0.rank > cap else F0

        return self._per_d0_version("_prefix_factors", D0.dtype, D0.device, make)

    def _fingerprints(self, D: Metric, mu: Tensor, valid: Tensor, fingerprints) -> list[str]:
        B = mu.shape[0]
        if fingerprints is not None:
            if len(fingerprints) != B:
                raise GWInputError(f"got {len(fingerprints)} fingerprints for a batch of {B}")
            base = [str(fp) for fp in fingerprints]
        else:
            base = [_shape_fingerprint(D, mu, valid, i) for i in range(B)]
        return [f"{b}|{self._settings_tag}" for b in base]

    def _grid_metric(self, dtype: torch.dtype, device: torch.device) -> Metric:
        """D0 as the products take it: dense, or factored once (``settings.d0_rank``) when the
        metric is fixed (a learned D0 stays dense: its gradient needs every entry)."""
        D0 = self.metric()
        if self.settings.d0_rank is None or D0.requires_grad:
            return D0.to(dtype=dtype, device=device)
        return self._per_d0_version("_d0_factors", dtype, device, lambda: factor_grid_metric(
            D0.detach(), self.settings.d0_rank, self.settings.d_rank_tol
        ).to(dtype=dtype, device=device))

    def _per_d0_version(self, slot: str, dtype, device, make):
        """``make()`` once per state of the metric's parameter (and dtype, device), cached in
        the attribute ``slot`` as (key, value)."""
        W = self.metric.W
        key = (W.data_ptr(), W._version, dtype, device)
        cached = getattr(self, slot)
        if cached is None or cached[0] != key:
            cached = (key, make())
            setattr(self, slot, cached)
        return cached[1]

    def _shape_metric(self, D: Metric, mask: Tensor | None) -> Metric:
        """D as the products take it: factors pass through; a dense D is factored when
        ``settings.d_rank`` asks for it (an eigendecomposition per shape and call, about 0.2 s
        at n = 1000: a data pipeline should pass the factors it cached instead)."""
        if isinstance(D, LowRankMetric) or self.settings.d_rank is None:
            return D
        return factor_metric(D, self.settings.d_rank, self.settings.d_rank_tol, mask)

    def solve_plans(
        self,
        D: Metric,
        mu: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
        fingerprints: Sequence[str] | None = None,
        update_store: bool = True,
    ) -> list[tuple[list[int], GWSolution]]:
        """Solve a batch in (at most) two groups, cold and warm; returns (batch indices, solution)
        per group, and updates the store. See :meth:`forward` for the arguments."""
        if D.ndim != 3 or mu.ndim != 2:
            what = "factors U (B,N,r)" if isinstance(D, LowRankMetric) else "D (B,N,N)"
            got = tuple((D.U if isinstance(D, LowRankMetric) else D).shape)
            raise GWInputError(
                f"MetricAlignment expects {what} and mu (B,N); got {got}, {tuple(mu.shape)}"
            )
        B, N = mu.shape
        if shape_ids is not None and len(shape_ids) != B:
            raise GWInputError(f"got {len(shape_ids)} shape ids for a batch of {B}")
        D0 = self._grid_metric(mu.dtype, mu.device)
        mu0 = torch.full((self.n_cells,), 1.0 / self.n_cells, dtype=mu.dtype, device=mu.device)
        valid = mask if mask is not None else torch.ones(B, N, dtype=torch.bool, device=mu.device)
        use_store = self.warm_start and shape_ids is not None
        n_valid = valid.sum(dim=1).tolist()
        fps = self._fingerprints(D, mu, valid, fingerprints) if use_store else None
        D = self._shape_metric(D, mask)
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
        # Schur factors travel with the store only for solves that will be differentiated
        keep_factors = (FACTORS_IN_STORE and use_store and update_store
                        and self.backward_mode == "implicit" and torch.is_grad_enabled()
                        and isinstance(D0, Tensor) and D0.requires_grad)
        groups: list[tuple[list[int], GWSolution]] = []
        self.last_solutions = []
        for idx, n_iter in ((cold, self.settings.n_iter_cold), (warm, self.settings.n_iter_warm)):
            if not idx:
                continue
            whole = len(idx) == B  # the common case: no gather copies of D, μ, mask
            sel = None if whole else torch.tensor(idx, device=mu.device)
            init = self._load([entries[i] for i in idx], valid, sel, mu) if idx is warm else None
            precond, on_factor = (self._factors(idx, shape_ids, fps, valid, mu)
                                  if keep_factors else (None, None))
            sol = self._solve(
                D0,
                D if whole else _take(D, sel),
                mu0,
                mu if whole else mu[sel],
                mask if (mask is None or whole) else mask[sel],
                n_iter,
                init,
                precond,
                on_factor,
            )
            self.last_solutions.append(sol)
            groups.append((idx, sol))
            self._record(idx, sol, valid, shape_ids, fps if update_store else None, idx is cold)
        return groups

    def _factors(self, idx, shape_ids, fps, valid, like: Tensor):
        """(the stored Schur factors of the group ``idx`` as one preconditioner, or None; the
        callback through which the backward hands back the factors it makes). Only unpadded
        rows take part: a padded row's system has the batch's width, not the shape's."""
        M, N = self.n_cells, valid.shape[1]
        side, n = ("N", N) if N <= M else ("M", M)
        full = valid[idx].all(dim=1).tolist()
        got = [self.store.factor(shape_ids[i], fps[i], side, n) if full[j] else None
               for j, i in enumerate(idx)]
        precond = assemble_factor(got, n, side, like.dtype, like.device)
        self.stats["factors_in"] += sum(f is not None for f in got)
        store, stats = self.store, self.stats

        def on_factor(factor: SchurFactor) -> None:
            for j in factor.fresh.nonzero()[:, 0].tolist():
                if full[j] and store.put_factor(shape_ids[idx[j]], fps[idx[j]], side,
                                                factor.L[j]):
                    stats["factors_kept"] += 1

        return precond, on_factor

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
                    self.settings.sinkhorn_tol,
                    max(sol.inner_iters),
                    self.settings.sinkhorn_max_iter,
                )
        if fps is None:
            return
        a = sol.row_marginal
        with torch.no_grad():
            for j, i in enumerate(idx):
                cols = valid[i]
                T = sol.plan[j][:, cols]  # (M,n)
                gamma = T / (a[j][:, None] * sol.col_marginal[j][cols][None, :])
                self.store.put(shape_ids[i], fps[i], gamma, sol.potentials[j][cols])

    def _load(self, entries, valid, sel, like: Tensor) -> WarmStart:
        M, N = self.n_cells, valid.shape[1]
        dtype, device = like.dtype, like.device
        rows = range(valid.shape[0]) if sel is None else sel.tolist()
        gamma = torch.zeros(len(entries), M, N, dtype=dtype, device=device)
        G = torch.zeros(len(entries), N, dtype=dtype, device=device)
        for j, (e, i) in enumerate(zip(entries, rows, strict=True)):
            cols = valid[i]
            g = e.gamma.to(device=device, dtype=dtype)
            if self.settings.eta != 1.0:
                g = g.clamp_min(torch.finfo(dtype).tiny)  # log Γ enters K when η < 1
            gamma[j][:, cols] = g
            G[j][cols] = e.potentials.to(device=device, dtype=dtype)
        return WarmStart(gamma=gamma, potentials=G)

    def solve(
        self,
        D: Metric,
        mu: Tensor,
        shape_ids: Sequence[Hashable] | None = None,
        mask: Tensor | None = None,
        fingerprints: Sequence[str] | None = None,
    ) -> Tensor:
        """Γ (B,M,N) for a batch, using and updating the per-shape warm starts."""
        groups = self.solve_plans(D, mu, shape_ids, mask, fingerprints)
        return _scatter(groups, lambda idx, sol: sol.gamma, mu.shape[0])

    def forward(
        self,
        D: Metric,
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
                D may come factored, a :class:`LowRankMetric` with U (B,N,r) and s (B,r) (zero
                rows on padding): the GW products then cost O(M·N·r), and dense D is never
                needed when ``fingerprints`` are given (without them, the factors are hashed).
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

        out = _scatter(groups, cells, mu.shape[0])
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


def problem_tag(
    settings: GWSettings, grid_size: int, grid: str, distortion: tuple[float, float]
) -> str:
    """16 hex digits naming everything besides the shape that defines Γ: the solver's
    :meth:`GWSettings.key` and the grid (size, kind, distortion; a regular grid has none)."""
    sx, sy = (1.0, 1.0) if grid == "regular" else (float(distortion[0]), float(distortion[1]))
    text = json.dumps(
        {"solver": settings.key(), "grid_size": int(grid_size), "grid": grid,
         "distortion": [sx, sy]},
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _take(D: Metric, sel: Tensor) -> Metric:
    """The shapes ``sel`` of a batch of metrics, dense or factored."""
    return D.select(sel) if isinstance(D, LowRankMetric) else D[sel]


def _shape_fingerprint(D: Metric, mu: Tensor, valid: Tensor, i: int) -> str:
    """Hash of shape i's problem: its valid block of D (or its factors, without the columns
    a mixed-rank batch pads with s = 0) and μ."""
    cols = valid[i]
    if not isinstance(D, LowRankMetric):
        return tensor_fingerprint(D[i][cols][:, cols], mu[i][cols])
    s = D.s[i]
    nz = torch.nonzero(s).flatten()
    r = int(nz[-1]) + 1 if len(nz) else 0
    return "lowrank:" + tensor_fingerprint(D.U[i][cols][:, :r], s[:r], mu[i][cols])
