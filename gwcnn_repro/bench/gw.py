"""``gwcnn-bench gw``: speed of the GW layer per form of the metrics, against POT, in one run.

``gwcnn-bench gw`` solves the paper's problem (N ≈ 1000 shape points, a 32×32 distorted grid,
alpha = 0.005) with our solver with D and D0 dense, with D factored (D ≈ U·diag(s)·Uᵀ, rank
``--d-rank``), and with both factored (D0's rank ``--d0-rank``), and with POT's
``entropic_gromov_wasserstein`` at eps = 4·alpha (the same iteration, see
``gwcnn_repro.gw._solver``) on the numpy and torch backends. Per form: one product D0·T·D, a
cold ``--cold-iters`` forward, a warm ``--warm-iters`` forward (from the cold map), a warm step
(forward and backward in D0), the Sinkhorn iterations, and the map's relative error against
the exact solve (dense, float64, converged projections); then the ratios to POT's best time.

``gwcnn-bench gw --accuracy 20`` instead measures, on 20 real SHREC'11 shapes, how far the
factored maps (rank auto / 32 / 64 / 128, float64) are from the exact one, and writes
``reports/gw_lowrank_accuracy.md`` (or ``--report``).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.gw import (
    GWSettings,
    LowRankMetric,
    factor_grid_metric,
    factor_metric,
    gw_solve,
    make_grid_metric,
)
from gwcnn_repro.provenance import provenance_block

#: Sinkhorn tolerance of the exact reference solve: float64, far below the benchmark's 1e-6.
EXACT_SINKHORN_TOL = 1e-10


@dataclass
class FormRow:
    """The figures of one form of the metrics (or of POT)."""

    form: str
    product: float | None = None
    cold: float | None = None
    warm: float | None = None
    step: float | None = None
    inner: str = ""
    gamma_error: str = ""
    note: str = ""
    extra: dict = field(default_factory=dict)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Best wall time of ``repeats`` calls after one untimed warm-up call."""
    return timed(fn, repeats, device)[0]


def timed(fn: Callable[[], object], repeats: int, device: torch.device) -> tuple[float, object]:
    """(best wall time of ``repeats`` calls after one untimed warm-up call, the last result)."""
    out = fn()
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best, out


def load_average() -> str:
    """The 1, 5 and 15 minute load averages (other jobs share this machine)."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:  # pragma: no cover - not Linux
        return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _shape_problem(args) -> tuple[np.ndarray, np.ndarray, str]:
    """(D, mu) of a real SHREC'11 mesh when the data is there, else of a random surface."""
    from gwcnn_repro.settings import data_root

    path = Path(args.shape) if args.shape else None
    if path is None:
        candidates = sorted((data_root() / "shrec_16").glob("*/train/*.obj"))
        path = candidates[0] if candidates else None
    if path is not None and path.exists():
        from gwcnn_repro.geometry import prepare_shape

        s = prepare_shape(path, n_points=args.n, distance="geodesic", features=("gc",))
        return s.D, s.mu, f"{path.name}, geodesic, n={args.n}"
    rng = np.random.default_rng(0)
    X = rng.normal(size=(args.n, 3)) * [3.0, 1.0, 0.5]
    D = np.linalg.norm(X[:, None] - X[None], axis=-1)
    return D / D.max(), np.full(args.n, 1.0 / args.n), f"random ellipsoid cloud, n={args.n}"


def _progress(msg: str) -> None:
    print(f"[gwcnn-bench gw] {msg}", file=sys.stderr, flush=True)


def _rank(value: str) -> int | str:
    return value if value == "auto" else int(value)


def _rel_error(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float((x.double() - ref).norm() / ref.norm())


# -- the speed table ---------------------------------------------------------------------


def _time_form(name, D0x, Dx, mu0, mu, args, settings, device, W, exact) -> FormRow:
    """Cold, warm and warm-step times of one form; Γ's error against ``exact``."""
    _progress(f"timing {name}")
    r, ci, wi = args.repeats, args.cold_iters, args.warm_iters
    row = FormRow(name)
    T = (mu0[:, None] * mu[None, :])[None]  # (1,M,N) the product coupling
    row.product = _product_time(D0x, Dx, T, settings, r, device)
    row.cold, cold = timed(lambda: gw_solve(D0x, Dx, mu0, mu, settings, n_iter=ci), r, device)
    init = cold.warm_start()
    row.warm, warm = timed(
        lambda: gw_solve(D0x, Dx, mu0, mu, settings, n_iter=wi, init=init), r, device
    )
    row.inner = f"{sum(cold.inner_iters)} / {sum(warm.inner_iters)}"
    row.gamma_error = f"{_rel_error(cold.gamma, exact):.1e}"
    if not isinstance(D0x, LowRankMetric):  # a factored D0 is a fixed grid: no gradient
        row.step = best_time(_warm_step(D0x, Dx, mu0, mu, settings, wi, init, W), r, device)
    return row


def _product_time(D0x, Dx, T, settings, repeats, device) -> float:
    """One outer iteration's product D0·T·D in the form the solver uses."""
    from gwcnn_repro.gw._products import GWProducts

    D0d, F0 = (None, D0x) if isinstance(D0x, LowRankMetric) else (D0x, None)
    if isinstance(Dx, LowRankMetric):
        Dd, F = None, LowRankMetric(Dx.U[None], Dx.s[None])
    else:
        Dd, F = Dx[None], None
    prod = GWProducts(D0d, F0, Dd, F, settings.eta / settings.alpha)
    prod.prepare(T)
    out = torch.empty_like(T)
    return best_time(lambda: prod.kernel_into(T, None, out), max(repeats, 5), device)


def _pot_rows(D0, D, mu0, mu, args) -> list[FormRow]:
    """POT's entropic GW at eps = 4·alpha, cold (POT has no warm start), on two backends."""
    import ot

    rows = []
    eps = 4 * args.alpha
    variants = [
        ("numpy float64", lambda x: x.detach().cpu().double().numpy()),
        ("torch " + args.dtype, lambda x: x.detach()),
    ]
    for name, conv in variants:
        C1, C2, p, q = map(conv, (D0, D, mu0, mu))
        for stop in (1e-9, 1e-6):  # POT's default inner tolerance, and one as loose as ours
            row = FormRow(f"POT {name}, stopThr {stop:g}")
            _progress(f"timing {row.form}")

            def run(iters, C1=C1, C2=C2, p=p, q=q, stop=stop):
                with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
                    warnings.simplefilter("ignore")
                    return ot.gromov.entropic_gromov_wasserstein(
                        C1, C2, p, q, loss_fun="square_loss", epsilon=eps, max_iter=iters,
                        tol=0.0, solver="PGD", stopThr=stop,
                    )

            cpu = torch.device("cpu")
            row.cold, T = timed(lambda r=run: r(args.cold_iters), args.pot_repeats, cpu)
            row.warm = best_time(lambda r=run: r(args.warm_iters), args.pot_repeats, cpu)
            row.extra["plan"] = np.asarray(T.cpu() if torch.is_tensor(T) else T, np.float64)
            rows.append(row)
    return rows


def _pot_agreement(rows: list[FormRow], T_ours: np.ndarray) -> None:
    for row in rows:
        T_pot = row.extra.pop("plan")
        diff = np.abs(T_ours - T_pot).max() / T_pot.max()
        row.note = f"max|T_ours−T_POT|/max T = {diff:.1e} (cold); warm column: POT cold"


def bench_gw(args) -> str:
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    load_before = load_average()
    D_np, mu_np, label = _shape_problem(args)
    D0 = make_grid_metric(args.grid, "distorted", dtype=dtype, device=device)
    M, N = D0.shape[0], D_np.shape[0]
    D = torch.as_tensor(D_np, dtype=dtype, device=device)
    mu = torch.as_tensor(mu_np, dtype=dtype, device=device)
    mu0 = torch.full((M,), 1.0 / M, dtype=dtype, device=device)
    settings = GWSettings(alpha=args.alpha)
    W = torch.randn(M, N, generator=torch.Generator().manual_seed(0)).to(device, dtype)
    F = factor_metric(D, rank=args.d_rank, tol=args.d_tol)
    F0 = factor_grid_metric(D0, rank=args.d0_rank, tol=args.d_tol)
    d_err = float((F.dense() - D).norm() / D.norm())
    d0_err = float((F0.dense() - D0).norm() / D0.norm())
    exact = _exact_gamma(D0, D, mu0, mu, args)

    rows = [
        _time_form("dense", D0, D, mu0, mu, args, settings, device, W, exact),
        _time_form(f"factored D (r={F.rank})", D0, F, mu0, mu, args, settings, device, W,
                   exact),
        _time_form(f"factored D and D0 (r={F.rank}, q={F0.rank})", F0, F, mu0, mu, args,
                   settings, device, W, exact),
    ]
    if args.pot:
        pot = _pot_rows(D0, D, mu0, mu, args)
        T_ours = gw_solve(D0, D, mu0, mu, settings, n_iter=args.cold_iters).coupling(mu0, mu)
        _pot_agreement(pot, T_ours.detach().cpu().double().numpy())
        rows += pot
    batch = _bench_batch(D0, F, mu0, mu, args, settings, device) if args.batch > 1 else []
    head = [
        f"Problem: {label}; grid {args.grid}x{args.grid} distorted (M={M}); alpha={args.alpha};"
        f" {args.dtype} on {device} ({torch.get_num_threads()} threads); best of {args.repeats}"
        f" (POT: {args.pot_repeats})",
        f"Load average (1, 5, 15 min) before: {load_before}; after: {load_average()}",
        f"Ranks: D r={F.rank} ({args.d_rank}, D rel. Frobenius error {d_err:.1e}); "
        f"D0 q={F0.rank} ({args.d0_rank}, D0 rel. error {d0_err:.1e}); tol {args.d_tol:g}",
        f"Γ error: ‖Γ − Γ_exact‖_F / ‖Γ_exact‖_F after {args.cold_iters} cold iterations, "
        f"Γ_exact dense float64 at Sinkhorn tolerance {EXACT_SINKHORN_TOL:g}",
        "",
    ]
    return "\n".join(head + _table(rows, args) + _ratios(rows, args) + batch)


def _exact_gamma(D0, D, mu0, mu, args) -> torch.Tensor:
    _progress("the exact solve (dense, float64)")
    exact = GWSettings(alpha=args.alpha, sinkhorn_tol=EXACT_SINKHORN_TOL, sinkhorn_max_iter=50_000)
    with torch.no_grad():
        sol = gw_solve(D0.double(), D.double(), mu0.double(), mu.double(), exact,
                       n_iter=args.cold_iters)
    return sol.gamma


def _fmt(x: float | None) -> str:
    if x is None:
        return "—"
    return f"{x:.4f}" if x >= 1e-3 else f"{x:.1e}"


def _table(rows: list[FormRow], args) -> list[str]:
    ci, wi = args.cold_iters, args.warm_iters
    lines = [
        f"| form | one product D0·T·D (s) | forward, {ci} it, cold (s) | forward, {wi} it, warm "
        f"(s) | step, {wi} it, warm, forward + backward in D0 (s) | Sinkhorn its (cold / warm) "
        "| Γ rel. error | note |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.form} | {_fmt(r.product)} | {_fmt(r.cold)} | {_fmt(r.warm)} | "
            f"{_fmt(r.step)} | {r.inner} | {r.gamma_error} | {r.note} |"
        )
    return lines


def _ratios(rows: list[FormRow], args) -> list[str]:
    pot = [r for r in rows if r.form.startswith("POT")]
    if not pot:
        return []
    best_cold, best_warm = min(r.cold for r in pot), min(r.warm for r in pot)
    out = ["", f"POT best: {best_cold:.4f} s ({args.cold_iters} it), {best_warm:.4f} s "
           f"({args.warm_iters} it, cold)", ""]
    for r in rows:
        if r in pot:
            continue
        out.append(f"- {r.form}: ours / POT best = {r.cold / best_cold:.3f} "
                   f"(forward, {args.cold_iters} it, cold); {r.warm / best_warm:.3f} "
                   f"(forward, {args.warm_iters} it, ours warm)")
    return out


def _bench_batch(D0, F, mu0, mu, args, settings, device) -> list[str]:
    """A batch of B shapes (:func:`_batch_shapes`), D factored at the benchmark's rank; the
    cold forward and the warm step (forward and backward in D0) with the CPU projections of
    the batch shape by shape and batched (``_sinkhorn.PER_SHAPE``; the default picks by the
    batch's kernel size, ``PER_SHAPE_MIN_BYTES``)."""
    from gwcnn_repro.gw import _sinkhorn

    B, ci, wi = args.batch, args.cold_iters, args.warm_iters
    g = torch.Generator().manual_seed(1)
    Fb, mub, what = _batch_shapes(args, F, mu, device)
    W = torch.randn(B, D0.shape[0], mu.shape[-1], generator=g).to(device, D0.dtype)
    per_shape = _sinkhorn.projects_per_shape((B, D0.shape[0], mu.shape[-1]), D0.dtype, device)
    default = "shape by shape" if per_shape else "batched"
    lines = ["", f"Batch of {B} {what} (factored D, dense D0), best of {args.repeats}; the "
             "Sinkhorn projections of the batch shape by shape or batched (the default at this "
             f"size: {default}):", "",
             f"| Sinkhorn schedule | forward, {ci} it, cold (s per shape) | step, {wi} it, "
             "warm, forward + backward in D0 (s per shape) | Sinkhorn its (cold / warm) |",
             "|---|---:|---:|---:|"]
    saved = _sinkhorn.PER_SHAPE, _sinkhorn.PER_SHAPE_MIN_BYTES
    try:
        for per_shape in ((True, False) if torch.device(device).type == "cpu" else (False,)):
            _sinkhorn.PER_SHAPE, _sinkhorn.PER_SHAPE_MIN_BYTES = per_shape, 0
            name = "shape by shape" if per_shape else "batched"
            _progress(f"timing the batch of {B}, {name}")
            t_cold, cold = timed(lambda: gw_solve(D0, Fb, mu0, mub, settings, n_iter=ci),
                                 args.repeats, device)
            t_step, warm = timed(_warm_step(D0, Fb, mu0, mub, settings, wi, cold.warm_start(), W),
                                 args.repeats, device)
            lines.append(f"| {name} | {t_cold / B:.4f} | {t_step / B:.4f} | "
                         f"{sum(cold.inner_iters)} / {sum(warm.inner_iters)} |")
    finally:
        _sinkhorn.PER_SHAPE, _sinkhorn.PER_SHAPE_MIN_BYTES = saved
    return lines + ["", "Sinkhorn its: the batch's iterations, the most any of its shapes ran "
                    "(batched, every shape runs that many)."]


def _batch_shapes(args, F, mu, device) -> tuple[LowRankMetric, torch.Tensor, str]:
    """(factors (B,N,r), measures (B,N), a label) of the batch: the first training mesh of B
    SHREC'11 classes when the data is there (real shapes converge at different rates), else B
    copies of the benchmark's shape with noise of 3 % of U's entries (symmetric: D stays
    U·diag(s)·Uᵀ)."""
    from gwcnn_repro.settings import data_root

    B = args.batch
    classes = sorted(p for p in (data_root() / "shrec_16").glob("*") if p.is_dir())
    paths = [next(iter(sorted(c.glob("train/*.obj"))), None) for c in classes[:B]]
    if len(paths) == B and all(paths):
        from gwcnn_repro.geometry import prepare_shape

        Us, ss, mus = [], [], []
        for path in paths:
            _progress(f"batch shape {path.parent.parent.name}/{path.name}")
            sh = prepare_shape(path, n_points=args.n, distance="geodesic", features=("gc",))
            D = torch.as_tensor(sh.D, dtype=F.dtype, device=device)
            f = factor_metric(D, rank=F.rank, tol=args.d_tol)
            Us.append(f.U), ss.append(f.s)
            mus.append(torch.as_tensor(sh.mu, dtype=F.dtype, device=device))
        return (LowRankMetric(torch.stack(Us), torch.stack(ss)), torch.stack(mus),
                f"SHREC'11 shapes ({', '.join(c.name for c in classes[:B])})")
    g = torch.Generator().manual_seed(1)
    scale = 3e-2 * float(F.U.abs().mean())
    noise = (torch.randn(B, *F.U.shape, generator=g) * scale).to(device, F.dtype)
    return (LowRankMetric(F.U[None] + noise, F.s[None].expand(B, -1).contiguous()),
            mu[None].expand(B, -1).contiguous(), "copies of the shape, with noise in U")


def _warm_step(D0, D, mu0, mu, settings, n_iter, init, W):
    """A warm solve differentiated in D0 (a fresh leaf each call), its loss ⟨Γ, W⟩ backward;
    returns the solution."""

    def step():
        D0g = D0.detach().clone().requires_grad_()
        sol = gw_solve(D0g, D, mu0, mu, settings, n_iter=n_iter, init=init)
        (sol.plan * W).sum().backward()
        return sol

    return step


# -- the accuracy table ------------------------------------------------------------------


ACCURACY_RANKS: tuple[int | str, ...] = ("auto", 32, 64, 128)


def bench_accuracy(args) -> str:
    """Γ of factored D against the exact solve on ``args.accuracy`` real SHREC'11 shapes."""
    from gwcnn_repro.geometry import prepare_shape
    from gwcnn_repro.settings import data_root

    paths = sorted((data_root() / "shrec_16").glob("*/*/*.obj"))
    if not paths:
        raise SystemExit(f"no SHREC'11 meshes under {data_root() / 'shrec_16'} (set GWCNN_DATA)")
    step = max(1, len(paths) // args.accuracy)
    paths = paths[::step][: args.accuracy]
    D0 = make_grid_metric(args.grid, "distorted", dtype=torch.float64)
    M = D0.shape[0]
    mu0 = torch.full((M,), 1.0 / M, dtype=torch.float64)
    exact = GWSettings(alpha=args.alpha, sinkhorn_tol=EXACT_SINKHORN_TOL, sinkhorn_max_iter=50_000)
    per_rank: dict[str, list[tuple[int, float, float, float]]] = {str(r): [] for r in
                                                                   ACCURACY_RANKS}
    t0 = time.perf_counter()
    load_before = load_average()
    for k, path in enumerate(paths):
        _progress(f"shape {k + 1}/{len(paths)}: {path.name}")
        s = prepare_shape(path, n_points=args.n, distance="geodesic", features=("gc",))
        D = torch.as_tensor(s.D, dtype=torch.float64)
        mu = torch.as_tensor(s.mu, dtype=torch.float64)
        ref = gw_solve(D0, D, mu0, mu, exact, n_iter=args.cold_iters)
        T_ref = ref.coupling(mu0, mu)
        for rank in ACCURACY_RANKS:
            F = factor_metric(D, rank=rank, tol=args.d_tol)
            sol = gw_solve(D0, F, mu0, mu, exact, n_iter=args.cold_iters)
            tv = 0.5 * float((sol.coupling(mu0, mu) - T_ref).abs().sum())
            per_rank[str(rank)].append((F.rank, _rel_error(F.dense(), D),
                                        _rel_error(sol.gamma, ref.gamma), tv))
    return _accuracy_table(per_rank, paths, args, time.perf_counter() - t0, load_before)


def _accuracy_table(per_rank, paths, args, seconds, load_before) -> str:
    def span(values, fmt="{:.1e}") -> str:
        return f"{fmt.format(min(values))} – {fmt.format(max(values))}"

    lines = [
        f"Shapes: {len(paths)} SHREC'11 meshes ({', '.join(p.name for p in paths)}), geodesic D,"
        f" n={args.n}; grid {args.grid}x{args.grid} distorted; alpha={args.alpha}; "
        f"{args.cold_iters} cold iterations; float64, Sinkhorn tolerance "
        f"{EXACT_SINKHORN_TOL:g}; each factored map against the exact (dense) one.",
        f"'auto': the smallest rank with D rel. Frobenius error <= {args.d_tol:g}. "
        f"Γ error ‖Γ_r − Γ‖_F / ‖Γ‖_F; TV = ½ Σ |T_r − T| (couplings).",
        f"Took {seconds:.0f} s; load average before {load_before}, after {load_average()}.",
        "",
        "| rank | ranks used | D rel. Frobenius error | Γ rel. error (min – max) | Γ rel. error "
        "(median) | coupling total variation |",
        "|---|---|---|---|---:|---|",
    ]
    for rank, vals in per_rank.items():
        ranks = [v[0] for v in vals]
        used = str(ranks[0]) if len(set(ranks)) == 1 else f"{min(ranks)} – {max(ranks)}"
        lines.append(
            f"| {rank} | {used} | {span([v[1] for v in vals])} | {span([v[2] for v in vals])} | "
            f"{float(np.median([v[2] for v in vals])):.1e} | {span([v[3] for v in vals])} |"
        )
    return "\n".join(lines)


# -- the command -------------------------------------------------------------------------


def add_parser(sub) -> None:
    p = sub.add_parser("gw", help="GW layer per form (dense, factored) vs POT; --accuracy")
    p.add_argument("--n", type=int, default=1000, help="shape points N")
    p.add_argument("--grid", type=int, default=32, help="grid side k (M = k*k)")
    p.add_argument("--alpha", type=float, default=0.005)
    p.add_argument("--cold-iters", type=int, default=50, help="outer iterations of a cold map")
    p.add_argument("--warm-iters", type=int, default=5, help="outer iterations of a warm map")
    p.add_argument("--d-rank", type=_rank, default=64, help="rank of D: an int or 'auto'")
    p.add_argument("--d0-rank", type=_rank, default="auto", help="rank of D0: an int or 'auto'")
    p.add_argument("--d-tol", type=float, default=5e-3,
                   help="relative Frobenius error a rank 'auto' allows (D and D0)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--pot-repeats", type=int, default=1)
    p.add_argument("--no-pot", dest="pot", action="store_false")
    p.add_argument("--batch", type=int, default=1, help="also time a batch of this many shapes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--shape", default=None, help="mesh file (default: first SHREC'11 mesh)")
    p.add_argument("--accuracy", type=int, default=0, metavar="S",
                   help="instead: Γ error of factored D (ranks auto/32/64/128) on S real shapes")
    p.add_argument("--report", default=None, help="also write the table to this markdown file "
                   "(--accuracy: default reports/gw_lowrank_accuracy.md)")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.accuracy:
        title = "Low-rank distance factors: the map's error against the exact solve"
        table = bench_accuracy(args)
        report = args.report or "reports/gw_lowrank_accuracy.md"
        command = "gwcnn-bench gw --accuracy"
    else:
        title, table, report, command = "GW layer benchmark", bench_gw(args), args.report, \
            "gwcnn-bench gw"
    print(table)
    if report:
        out = Path(report)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            f"# {title}\n\nGenerated by `{command}`; do not edit by hand.\n\n"
            + provenance_block(args.device)
            + "\n"
            + table
            + "\n"
        )
        print(f"\nwrote {out}")
    return 0
