"""``gwcnn-bench factors``: the Siamese stage with and without what the GW backward keeps between
solves (each shape's Schur factor in the warm-start store, and the forward's T·U), on real
SHREC'11 shapes, in one process.

The GW backward solves one Schur system per differentiated outer iteration; the first of them
used to be factorised by Cholesky at every step, the rest solved by CG preconditioned with that
factor (``gwcnn_repro/gw/_implicit.py``). With ``layer.FACTORS_IN_STORE`` the factor a shape's
backward made is kept with its warm start and preconditions the next epoch's first system too,
so a warm epoch factorises nothing; with ``_solver.KEEP_TU`` the backward takes each coupling's
T·U from the forward instead of forming it again. "off" runs with both switched off (the code
before issue 18's tenth session), "on" with both on. This benchmark runs the cell's own Siamese
stage (``experiment.fit_d0``, protocol ``--protocol``) on ``--shapes`` training shapes, ``--epochs``
epochs (epoch 1 cold, the rest warm), alternately without and with the factors (``off, on, on,
off`` for ``--rounds 2``: the machine's drift falls on both), and prints per run: the cold and the
warm epochs' seconds, the Schur rows solved by CG and directly, and how far each run's learned D0
and training losses are from the first "off" run's.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.bench._args import add_rank_args
from gwcnn_repro.bench._report import table_runner
from gwcnn_repro.bench.train import bench_config, form_solver, subset_root
from gwcnn_repro.train import experiment


@dataclasses.dataclass
class FactorRun:
    """One Siamese stage: with or without the factors in the store."""

    factors: bool
    epoch_s: list[float]
    gw_s: list[float]
    losses: list[float]
    D0: torch.Tensor
    rows_pcg: int
    rows_direct: int
    wall_s: float


def one_run(data, cfg, factors: bool) -> FactorRun:
    from gwcnn_repro.gw import _implicit, _solver, layer

    layer.FACTORS_IN_STORE = factors
    _solver.KEEP_TU = factors
    _implicit.SOLVE_STATS.__init__()
    t0 = time.perf_counter()
    fit = experiment.fit_d0(data, cfg)
    wall = time.perf_counter() - t0
    hist = fit.learned.history
    st = _implicit.SOLVE_STATS
    return FactorRun(factors, [h.seconds for h in hist if h.epoch > 0],
                     [h.gw_seconds for h in hist if h.epoch > 0],
                     [h.train_loss_warm for h in hist if h.epoch > 0],
                     fit.D0.detach().clone(), st.rows_pcg, st.rows_direct, wall)


def bench_factors(args) -> str:
    from gwcnn_repro.gw import _solver, layer
    from gwcnn_repro.settings import data_root

    torch.set_num_threads(args.threads)
    root = Path(args.root) if args.root else data_root() / "shrec_16"
    saved = layer.FACTORS_IN_STORE, _solver.KEEP_TU
    with tempfile.TemporaryDirectory(prefix="gwcnn-bench-factors-") as tmp:
        cfg = bench_config(args, root, args.split)
        records = experiment.index_records(cfg)
        cfg = bench_config(args, subset_root(records, args.shapes, Path(tmp)), "16")
        cfg = dataclasses.replace(
            cfg, solver=form_solver("d", cfg.solver, args),
            metric_learning=dataclasses.replace(cfg.metric_learning, protocol=args.protocol,
                                                val_pairs=args.val_pairs),
            resources=dataclasses.replace(cfg.resources, n_jobs=1, torch_threads=args.threads))
        data = experiment.prepare_cell_data(cfg)
        order = [False, True, True, False] * (args.rounds // 2) + [False, True] * (args.rounds % 2)
        try:
            runs = [one_run(data, cfg, f) for f in order]
        finally:
            layer.FACTORS_IN_STORE, _solver.KEEP_TU = saved
    return _report(args, cfg, len(data.train), runs)


def _report(args, cfg, n_train: int, runs: list[FactorRun]) -> str:
    ref = runs[0]
    scale = float(ref.D0.abs().max())
    lines = [
        f"SHREC'11: {n_train} training shapes (spread over the classes), n = {args.n}, "
        f"{args.grid}x{args.grid} grid, protocol {args.protocol}, {args.epochs} Siamese epochs "
        f"(epoch 1 cold), {args.pairs} pairs a step, solver.d_rank={args.d_rank}, "
        f"{args.threads} torch thread(s); runs in this order, in one process.",
        "",
        "| run | factors in the store, T·U kept | epoch 1 (cold), s | warm epochs, s each | "
        "warm GW, s each | Schur rows by CG / directly | max abs ΔD0 / max D0 vs run 1 | "
        "max abs Δ train loss vs run 1 |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for k, r in enumerate(runs, 1):
        warm = r.epoch_s[1:]
        warm_gw = r.gw_s[1:]
        dD0 = float((r.D0 - ref.D0).abs().max()) / scale
        dloss = max(abs(a - b) for a, b in zip(r.losses, ref.losses, strict=True))
        lines.append(
            f"| {k} | {'on' if r.factors else 'off'} | {r.epoch_s[0]:.1f} | "
            f"{' / '.join(f'{w:.1f}' for w in warm) or '–'} | "
            f"{' / '.join(f'{w:.1f}' for w in warm_gw) or '–'} | "
            f"{r.rows_pcg} / {r.rows_direct} | {dD0:.1e} | {dloss:.1e} |")
    on = [w for r in runs if r.factors for w in r.epoch_s[1:]]
    off = [w for r in runs if not r.factors for w in r.epoch_s[1:]]
    if on and off:
        ratio = np.median(off) / np.median(on)
        lines += ["", f"Warm epoch, median: {np.median(off):.1f} s without (off), "
                  f"{np.median(on):.1f} s with them (on): **{ratio:.2f}x**."]
    return "\n".join(lines)


def add_parser(sub) -> None:
    p = sub.add_parser("factors", help="the Siamese stage with and without the Schur factors "
                       "kept in the warm-start store and the forward's T·U, on SHREC'11")
    p.add_argument("--split", default="10")
    p.add_argument("--root", default=None, help="default: $GWCNN_DATA/shrec_16")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--shapes", type=int, default=32, help="training shapes")
    p.add_argument("--epochs", type=int, default=3, help="Siamese epochs (>= 2: one warm)")
    p.add_argument("--pairs", type=int, default=8, help="pairs per step")
    p.add_argument("--val-pairs", type=int, default=8)
    p.add_argument("--protocol", choices=("paper", "cold"), default="paper")
    p.add_argument("--rounds", type=int, default=2,
                   help="pairs of runs; 2 runs off, on, on, off")
    p.add_argument("--threads", type=int, default=1, help="torch threads (a lane has 1)")
    add_rank_args(p, "solver.d_rank: 'auto' or an int", "solver.d0_rank: 'auto' or an int")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--store", choices=("disk", "memory"), default="disk")
    p.add_argument("--finetune", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--report", default=None)
    p.set_defaults(run=lambda args: run(args))


run = table_runner("Schur factors in the warm-start store", "factors", bench_factors)
