"""``gwcnn-bench modelnet``: what Table 4 costs here, stage by stage, and the peak RSS.

On a per-class subset of the real ModelNet10 meshes or ModelNet40 point clouds (the official
splits), with the cell's own stages (:mod:`gwcnn_repro.train.experiment`, on a
:class:`~gwcnn_repro.train.config.CellConfig` built from the options): ``prepare_cell_data``
(preprocessing through the shape cache, rigid features), ``fit_d0`` (the Siamese epochs, one
cold, then warm; the warm-start store on disk), ``map_shapes`` (the cold maps of every shape at
the kept D0, through a fresh Γ cache) and ``classify`` (classifier epochs). Every stage's wall time
and the process's resident memory after it (``VmHWM``, the high-water mark) are measured; the
last section scales the measured per-shape costs to the paper-size run (all shapes, n = 1000,
10 Siamese epochs, 200 classifier epochs, 5 folds).

Why the RSS stays flat in the number of shapes: the dataset reads each shape from the cache
when a batch needs it, the warm-start store keeps Γ in files, the Γ cache is on disk, and the
normaliser is fitted from streamed training features. What grows with the shapes is the
images (K·M float32 = 36 KiB a shape at K = 9, M = 1024) and per-shape bookkeeping; the
report gives both the measured peak and that growth, scaled to the full set.
"""

from __future__ import annotations

import dataclasses
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.bench._args import add_rank_args
from gwcnn_repro.bench._report import table_runner
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig

#: Official split sizes (Wu et al. 2015): what a paper-size run processes.
FULL_SIZES = {"modelnet10": (3991, 908), "modelnet40": (9843, 2468)}
#: Folders under $GWCNN_DATA.
ROOTS = {"modelnet10": "modelnet10", "modelnet40": "modelnet40_points"}


def _solver_text(cfg: CellConfig) -> str:
    from gwcnn_repro.report.tables import solver_form

    sv = cfg.solver
    return solver_form({"solver.d_rank": str(sv.d_rank), "solver.d0_rank": str(sv.d0_rank),
                        "solver.d_rank_tol": f"{sv.d_rank_tol:g}"})


def _hwm_mib() -> float:
    """Peak resident set of this process so far (VmHWM), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_config(args, root: Path) -> CellConfig:
    """The cell the benchmark runs: the defaults (paper settings) with the options replaced."""
    from gwcnn_repro.settings import cache_root, data_root

    d = CellConfig()
    rep = dataclasses.replace
    features = tuple(args.features.split(","))
    return rep(
        d,
        data=rep(d.data, name=args.dataset, dataset="modelnet", root=str(root), n_points=args.n,
                 train_per_class=args.train_per_class, test_per_class=args.test_per_class),
        features=rep(d.features, prepare=features, use=features),
        distance=rep(d.distance, kind=args.distance),
        grid=rep(d.grid, kind="learned", size=args.grid),
        metric_learning=rep(d.metric_learning, epochs=args.epochs, margin="auto",
                            margin_shapes=64, pairs_per_step=args.pairs,
                            val_pairs=args.val_pairs, store_backing=args.store),
        solver=rep(d.solver, d_rank=args.d_rank, d0_rank=args.d0_rank, d_rank_tol=args.d_tol),
        trainer=rep(d.trainer, epochs=3, l2=1e-3, weight_decay=1e-4),
        resources=rep(d.resources, n_jobs=args.jobs, torch_threads=args.threads,
                      device=args.device),
        paths=rep(d.paths, data_dir=str(data_root()), cache_dir=str(cache_root())),
    )


def bench_modelnet(args) -> str:
    from gwcnn_repro.settings import data_root

    torch.set_num_threads(args.threads)
    root = Path(args.root) if args.root else data_root() / ROOTS[args.dataset]
    cfg = bench_config(args, root)
    whole = dataclasses.replace(cfg.data, train_per_class=0, test_per_class=0)
    n_all = len(experiment.index_records(dataclasses.replace(cfg, data=whole)))
    rss: list[tuple[str, float]] = [("after imports and indexing", _hwm_mib())]
    t0 = time.perf_counter()
    data = experiment.prepare_cell_data(cfg)
    t_stage1 = time.perf_counter() - t0
    rss.append(("after preprocessing", _hwm_mib()))
    d0 = experiment.fit_d0(data, cfg)
    rss.append(("after the Siamese epochs", _hwm_mib()))
    with tempfile.TemporaryDirectory(prefix="gwcnn-bench-gamma-") as gdir:  # a fresh Γ cache
        mcfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, gamma_dir=gdir))
        maps = experiment.map_shapes(data, d0.D0, mcfg, timings=False)
        gamma_bytes = sum(p.stat().st_size for p in Path(gdir).rglob("*.npy"))
    rss.append(("after the cold maps of every shape", _hwm_mib()))
    clf = experiment.classify(data, maps, cfg)
    rss.append(("after the classifier epochs (peak of the run)", _hwm_mib()))
    run = {"n_all": n_all, "t_stage1": t_stage1, "gamma_bytes": gamma_bytes, "rss": rss}
    return _report(args, root, cfg, data, d0.learned, maps, clf, run)


def _report(args, root: Path, cfg: CellConfig, data, ml, maps, clf, run: dict) -> str:
    """The stage table, the RSS table, the growth note and the paper-size estimate."""
    n_ok, n_train = len(data.data), len(data.train)
    n_records = n_ok + len(data.skipped)
    t_prep, h = data.preprocess_s, ml.history
    features = cfg.features.use
    rows = [
        ("preprocessing (shape cache)", f"{t_prep:.1f} s",
         f"{n_records} shapes ({run['n_all']} indexed), {len(data.skipped)} skipped, "
         f"{args.jobs} workers: {t_prep / max(n_records, 1):.3f} s/shape of wall "
         "time (cache hits cost only a read)"),
        ("index, normaliser fit (streamed training features), channels",
         f"{run['t_stage1'] - t_prep:.1f} s", "the rest of prepare_cell_data"),
        ("Siamese epoch 1 (cold: 50 it, last 5 differentiated)", f"{h[1].seconds:.1f} s",
         f"{n_train} shapes; GW part {h[1].gw_seconds:.1f} s "
         f"({h[1].gw_seconds / n_train:.3f} s/shape); margin auto = {ml.margin:.1f}"),
    ]
    for r in h[2:]:
        rows.append((f"Siamese epoch {r.epoch} (warm: 5 it)", f"{r.seconds:.1f} s",
                     f"GW part {r.gw_seconds:.1f} s "
                     f"({r.gw_seconds / max(r.n_warm + r.n_cold, 1):.3f} s/shape), "
                     f"cold validation of <= {2 * args.val_pairs} shapes in the rest"))
    t_maps = maps.seconds
    rows.append(("cold maps at the kept D0 (50 it, batched, no grad)", f"{t_maps:.1f} s",
                 f"{n_ok} shapes: {t_maps / n_ok:.3f} s/shape; Γ cache "
                 f"{run['gamma_bytes'] / n_ok / 2**20:.2f} MiB a shape on disk"))
    tr = data.mask("train")
    clf_epoch = float(np.median(clf.result.epoch_seconds))
    images = maps.images
    rows.append(("classifier epoch (median of 3)", f"{clf_epoch:.2f} s",
                 f"{int(tr.sum())} images of {images.shape[1]}x{args.grid}x{args.grid}: "
                 f"{clf_epoch / tr.sum() * 1e3:.2f} ms/image"))

    rss = run["rss"]
    img_bytes = images[0].numel() * images.element_size()
    peak = rss[-1][1]
    n_full = sum(FULL_SIZES[args.dataset])
    grow_mib = (n_full - n_ok) * img_bytes / 2**20
    lines = [
        f"{args.dataset} ({root}): {n_ok} shapes ({n_train} train, {n_ok - n_train} test; "
        f"{args.train_per_class or 'all'} / {args.test_per_class or 'all'} per class), "
        f"n = {args.n}, {args.distance} D, features {','.join(features)}, "
        f"{args.grid}x{args.grid} grid, {args.epochs} Siamese epochs, pairs of {args.pairs}, "
        f"warm-start store on {args.store}, {args.device}, {args.threads} torch threads; "
        f"{_solver_text(cfg)}",
        "", "| stage | wall time | note |", "|---|---:|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    lines += ["", "## Peak resident memory (VmHWM) after each stage", "",
              "| after | peak RSS |", "|---|---:|"]
    lines += [f"| {a} | {b:.0f} MiB |" for a, b in rss]
    lines += ["",
              f"What grows with the number of shapes is held in memory: the images, "
              f"{img_bytes / 1024:.0f} KiB a shape. The full {args.dataset} ({n_full} shapes) "
              f"adds {grow_mib:.0f} MiB of them to the measured {peak:.0f} MiB: about "
              f"{(peak + grow_mib) / 1024:.2f} GiB at n = {args.n}."]
    if len(h) > 2:
        lines += _estimate(args, h, n_train, t_prep / max(n_records, 1), t_maps / n_ok,
                           clf_epoch / tr.sum())
    return "\n".join(lines)


def _estimate(args, h, n_train: int, prep_s: float, map_s: float, clf_s: float) -> list[str]:
    """Paper-size cost: every shape at these settings' per-shape times, 10 Siamese epochs (one
    cold), 200 classifier epochs, 5 folds (each fold learns its own D0 on 4/5 of train)."""
    n_train_full, n_test_full = FULL_SIZES[args.dataset]
    n_full = n_train_full + n_test_full
    cold_s = h[1].seconds / n_train
    warm_s = float(np.median([r.seconds for r in h[2:]])) / n_train
    fold_train = 0.8 * n_train_full
    siamese = cold_s * fold_train + 9 * warm_s * fold_train
    maps = map_s * n_full
    clf200 = 200 * clf_s * fold_train
    total = prep_s * n_full + 5 * (siamese + maps + clf200)
    lines = ["", f"## The paper-size run here (all {n_full} shapes, n = {args.n}, 10 "
             "Siamese epochs, 200 classifier epochs, 5 folds)", "",
             "Scaled from the per-shape times above (an estimate, not a measurement).", "",
             "| stage | estimate |", "|---|---:|",
             f"| preprocessing, once (shared by the folds) | {prep_s * n_full / 3600:.1f} h |",
             f"| Siamese, per fold (1 cold + 9 warm epochs of {fold_train:.0f} shapes) | "
             f"{siamese / 3600:.1f} h |",
             f"| cold maps of every shape at the learned D0, per fold | {maps / 3600:.1f} h |",
             f"| classifier, 200 epochs, per fold | {clf200 / 3600:.2f} h |",
             f"| **total, 5 folds** | **{total / 3600:.0f} h** |"]
    if args.dataset == "modelnet40":
        lines.append("\nPaper (2017 GPU): 25 h for the ModelNet40 Siamese network, 20 min "
                     "for the classifier.")
    return lines


def add_parser(sub) -> None:
    p = sub.add_parser("modelnet", help="Table 4's stages on a ModelNet subset, and peak RSS")
    p.add_argument("--dataset", choices=sorted(FULL_SIZES), default="modelnet40")
    p.add_argument("--root", default=None, help="default: $GWCNN_DATA/<the dataset's folder>")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--distance", default="geodesic", choices=["geodesic", "euclidean"])
    p.add_argument("--features", default="dhist,pca,height")
    p.add_argument("--train-per-class", type=int, default=10)
    p.add_argument("--test-per-class", type=int, default=3)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--epochs", type=int, default=2, help="Siamese epochs (>= 2: one warm)")
    p.add_argument("--pairs", type=int, default=8, help="pairs per step")
    p.add_argument("--val-pairs", type=int, default=8)
    p.add_argument("--store", choices=("disk", "memory"), default="disk")
    # the campaign's solver (profile=paper: conf/profile/paper.yaml), not GWSettings' dense
    # default: a benchmark of the dense products prices Table 4 about 4 x too high
    add_rank_args(p, "solver.d_rank: 'auto' (the paper profile's), an int, or 'none' (dense)",
                  "solver.d0_rank (the fixed D0's: the cold maps at a kept grid)",
                  allow_none=True)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--report", default=None)
    p.set_defaults(run=lambda args: run(args))  # run is defined below


run = table_runner("ModelNet benchmark (Table 4's stages)", "modelnet", bench_modelnet)
