"""``gwcnn-bench``: speed figures, measured in one run, ours against POT on the same problem.

``gwcnn-bench gw`` solves the paper's problem (N ≈ 1000 shape points, a 32×32 distorted grid,
alpha = 0.005) with our solver and with POT's ``entropic_gromov_wasserstein`` at eps = 4·alpha
(the same iteration, see ``gwcnn_repro.gw._solver``), on the numpy and torch backends, and
prints forward and backward times next to the GEMM-bound estimate (I products D0·T·D).
"""

from __future__ import annotations

import contextlib
import io
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.gw import gw_solve, make_grid_metric
from gwcnn_repro.gw._solver import saved_couplings
from gwcnn_repro.provenance import provenance_block


@dataclass
class Row:
    what: str
    seconds: float
    note: str = ""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Best wall time of ``repeats`` calls after one untimed warm-up call."""
    fn()
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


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


def bench_gw(args) -> str:
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    D_np, mu_np, label = _shape_problem(args)
    D0 = make_grid_metric(args.grid, "distorted", dtype=dtype, device=device)
    M, N = D0.shape[0], D_np.shape[0]
    D = torch.as_tensor(D_np, dtype=dtype, device=device)
    mu = torch.as_tensor(mu_np, dtype=dtype, device=device)
    mu0 = torch.full((M,), 1.0 / M, dtype=dtype, device=device)
    kw = dict(alpha=args.alpha)
    rows: list[Row] = []
    r = args.repeats

    T = (mu0[:, None] * mu[None, :])[None]
    gemm = best_time(lambda: torch.matmul(torch.matmul(D0, T), D), max(r, 5), device)
    rows.append(Row("one product D0·T·D (GEMM bound per iteration)", gemm))

    results: dict[str, float] = {}
    for iters in args.iters:
        fwd = best_time(lambda it=iters: gw_solve(D0, D, mu0, mu, n_iter=it, **kw), r, device)
        sol = gw_solve(D0, D, mu0, mu, n_iter=iters, **kw)
        results[f"ours_{iters}"] = fwd
        rows.append(
            Row(
                f"ours forward, {iters} it, cold",
                fwd,
                f"GEMM bound {iters * gemm:.3f}s; Sinkhorn its {sum(sol.inner_iters)}; "
                f"marginal err {float(sol.marginal_error):.1e}",
            )
        )
        D0g = D0.clone().requires_grad_()
        W = torch.randn(M, N, generator=torch.Generator().manual_seed(0)).to(device, dtype)

        def fwd_bwd(it=iters, D0g=D0g, W=W):
            t0 = time.perf_counter()
            g = gw_solve(D0g, D, mu0, mu, n_iter=it, **kw).gamma
            _sync(device)
            t1 = time.perf_counter()
            (g * W).sum().backward()
            _sync(device)
            D0g.grad = None
            return t1 - t0, time.perf_counter() - t1

        times = [fwd_bwd() for _ in range(r)]
        fwd_g, bwd = min(t[0] for t in times), min(t[1] for t in times)
        results[f"ours_bwd_{iters}"] = bwd
        rows.append(Row(f"ours forward with grad (keeps T^0..T^I), {iters} it", fwd_g))
        rows.append(
            Row(
                f"ours backward (implicit), {iters} it",
                bwd,
                f"{bwd / fwd:.2f}x forward, {bwd / fwd_g:.2f}x forward with grad",
            )
        )
        if iters > args.grad_iters:
            rows += _bench_cold_grad(D0, D, mu0, mu, iters, args, device, W)
        if args.pot:
            rows += _bench_pot(D0, D, mu0, mu, iters, args, sol.coupling(mu0, mu), results)

    # Warm start: 5 outer iterations from a converged map (paper §3.2, 0.2 s in 2017).
    warm = gw_solve(D0, D, mu0, mu, n_iter=max(args.iters), **kw).warm_start()
    t = best_time(lambda: gw_solve(D0, D, mu0, mu, n_iter=5, init=warm, **kw), r, device)
    rows.append(Row("ours forward, 5 it, warm (from previous map)", t))

    if args.batch > 1:
        rows += _bench_batch(D0, D, mu0, mu, args, device, dtype)

    lines = [
        f"Problem: {label}; grid {args.grid}x{args.grid} distorted (M={M}); alpha={args.alpha};"
        f" {args.dtype} on {device}; best of {r}",
        "",
        "| what | seconds | note |",
        "|---|---:|---|",
    ]
    lines += [f"| {row.what} | {row.seconds:.4f} | {row.note} |" for row in rows]
    for iters in args.iters:
        pots = [v for k, v in results.items() if k.startswith("pot_") and k.endswith(f"_{iters}")]
        if pots:
            ratio = results[f"ours_{iters}"] / min(pots)
            lines.append(f"\nForward, {iters} it: ours / POT best = {ratio:.3f}")
    return "\n".join(lines)


def _kept_bytes(t: torch.Tensor) -> int:
    """Bytes of the couplings the GW node keeps for its backward (found in t's graph)."""
    return sum(x.numel() * x.element_size() for x in saved_couplings(t))


def _bench_cold_grad(D0, D, mu0, mu, iters, args, device, W) -> list[Row]:
    """A cold solve differentiated through all its iterations (before issue 6) or through the
    last ``--grad-iters`` only (after; what ``MetricAlignment`` does by default)."""
    rows = []
    for label, n_grad in (("all (before)", None), (f"last {args.grad_iters} (after)",
                                                   args.grad_iters)):
        D0g = D0.clone().requires_grad_()
        best_f = best_b = float("inf")
        kept = 0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            g = gw_solve(D0g, D, mu0, mu, n_iter=iters, n_iter_grad=n_grad, alpha=args.alpha)
            _sync(device)
            t1 = time.perf_counter()
            kept = _kept_bytes(g.plan)
            (g.gamma * W).sum().backward()
            _sync(device)
            best_f, best_b = min(best_f, t1 - t0), min(best_b, time.perf_counter() - t1)
            D0g.grad = None

        # The couplings kept for the backward are the memory that grows with the iterations
        # (process RSS is no measure here: the allocator keeps freed blocks from earlier rows).
        U = D0.shape[0] * D.shape[-1] * D.element_size()
        rows.append(Row(f"cold {iters} it, differentiate {label}: forward with grad", best_f,
                        f"keeps {kept / 2**20:.1f} MiB of couplings = {kept / U:.0f} U "
                        f"(U = M·N·{D.element_size()} B per shape)"))
        rows.append(Row(f"cold {iters} it, differentiate {label}: backward", best_b))
    return rows


def _bench_pot(D0, D, mu0, mu, iters, args, T_ours, results) -> list[Row]:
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

            def run(C1=C1, C2=C2, p=p, q=q, stop=stop):
                with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
                    warnings.simplefilter("ignore")
                    return ot.gromov.entropic_gromov_wasserstein(
                        C1,
                        C2,
                        p,
                        q,
                        loss_fun="square_loss",
                        epsilon=eps,
                        max_iter=iters,
                        tol=0.0,
                        solver="PGD",
                        stopThr=stop,
                    )

            t = best_time(run, max(1, args.pot_repeats), torch.device("cpu"))
            T_pot = np.asarray(run().cpu() if torch.is_tensor(C1) else run(), dtype=np.float64)
            diff = np.abs(T_ours.detach().cpu().double().numpy() - T_pot).max() / T_pot.max()
            key = f"pot_{name}_{stop:g}_{iters}"
            results[key] = t
            rows.append(
                Row(
                    f"POT {name}, stopThr {stop:g}, {iters} it",
                    t,
                    f"max|T_ours−T_POT|/max T = {diff:.1e}; "
                    f"marginal err {_marginal_error(T_pot, p, q):.1e}",
                )
            )
    return rows


def _marginal_error(T: np.ndarray, p, q) -> float:
    """Relative L1 error of the worse of the two marginals of any plan (ours: the rows; POT ends
    on a row update, so for it: the columns)."""
    p, q = (np.asarray(x.cpu() if torch.is_tensor(x) else x, dtype=np.float64) for x in (p, q))
    row = np.abs(T.sum(axis=1) - p).sum() / p.sum()
    col = np.abs(T.sum(axis=0) - q).sum() / q.sum()
    return float(max(row, col))


def _bench_batch(D0, D, mu0, mu, args, device, dtype) -> list[Row]:
    """B copies of the shape with small symmetric noise, so every map differs."""
    B = args.batch
    g = torch.Generator().manual_seed(1)
    noise = (torch.rand(B, *D.shape, generator=g) * 0.02).to(device, dtype)
    Db = D[None] + 0.5 * (noise + noise.transpose(1, 2))
    Db = Db * (1 - torch.eye(D.shape[0], device=device, dtype=dtype))
    Db = Db / Db.amax(dim=(1, 2), keepdim=True)
    mub = mu[None].expand(B, -1).contiguous()
    rows = []
    for iters in args.iters:
        t = best_time(
            lambda it=iters: gw_solve(D0, Db, mu0, mub, n_iter=it, alpha=args.alpha), 1, device
        )
        rows.append(Row(f"ours forward, batch {B}, {iters} it", t, f"{t / B:.4f}s per shape"))
    D0g = D0.clone().requires_grad_()
    sol = gw_solve(D0g, Db, mu0, mub, n_iter=5, alpha=args.alpha)
    _sync(device)
    t0 = time.perf_counter()
    sol.gamma.square().sum().backward()
    _sync(device)
    t = time.perf_counter() - t0
    rows.append(Row(f"ours backward, batch {B}, 5 it", t, f"{t / B:.4f}s per shape"))
    return rows


def add_parser(sub) -> None:
    p = sub.add_parser("gw", help="GW layer: ours vs POT, forward and backward")
    p.add_argument("--n", type=int, default=1000, help="shape points N")
    p.add_argument("--grid", type=int, default=32, help="grid side k (M = k*k)")
    p.add_argument("--alpha", type=float, default=0.005)
    p.add_argument("--iters", type=int, nargs="+", default=[5, 50])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--pot-repeats", type=int, default=1)
    p.add_argument("--no-pot", dest="pot", action="store_false")
    p.add_argument("--batch", type=int, default=1, help="also time a batch of this many shapes")
    p.add_argument("--grad-iters", type=int, default=5,
                   help="iterations a cold solve differentiates (the 'after' rows)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--shape", default=None, help="mesh file (default: first SHREC'11 mesh)")
    p.add_argument("--report", default=None, help="also write the table to this markdown file")
    p.set_defaults(run=run)


def run(args) -> int:
    table = bench_gw(args)
    print(table)
    if args.report:
        out = Path(args.report)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            "# GW layer benchmark\n\nGenerated by `gwcnn-bench gw`; do not edit by hand.\n\n"
            + provenance_block(args.device)
            + "\n"
            + table
            + "\n"
        )
        print(f"\nwrote {out}")
    return 0
