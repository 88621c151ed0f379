"""``gwcnn-bench train``: a Siamese epoch, a classifier epoch and the peak RSS, on real data.

The Siamese epoch is the paper's (§3.2): every training shape of SHREC'11 split 16 (480 shapes),
5 warm-started GW iterations from the previous epoch's Γ, forward and implicit backward, in
pairs. Epoch 1 is the cold start (50 iterations, the last 5 differentiated); the figure is
epoch 2. The classifier epoch runs on images of the same shape as the real ones (its cost does
not depend on their values).

Everything runs through a cell's own stages (:mod:`gwcnn_repro.train.experiment`), on a
:class:`~gwcnn_repro.train.config.CellConfig` built from the options: ``prepare_cell_data``,
``fit_d0`` (the Siamese stage), ``classify`` (and, with ``--finetune``, its end-to-end
fine-tuning and the cold maps after it) and ``gw_timings`` for the paper's per-shape figures.
``--shapes k`` keeps k training shapes spread over the classes and one test shape of each of
their classes (the stage checks every class has both), linked into a SHREC folder of their own.
"""

from __future__ import annotations

import dataclasses
import resource
import tempfile
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.bench._report import table_runner
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig


def bench_config(args, root: Path, split: str) -> CellConfig:
    """The cell the benchmark runs: the defaults (paper settings) with the options replaced."""
    from gwcnn_repro.settings import cache_root, data_root

    d = CellConfig()
    rep = dataclasses.replace
    return rep(
        d,
        data=rep(d.data, name="shrec", dataset="shrec", root=str(root), split=split,
                 n_points=args.n),
        grid=rep(d.grid, kind="learned", size=args.grid),
        metric_learning=rep(d.metric_learning, epochs=args.epochs, margin=50.0,
                            pairs_per_step=args.pairs, val_pairs=args.val_pairs,
                            store_backing=args.store),
        trainer=rep(d.trainer, epochs=3, finetune_epochs=2 if args.finetune else 0),
        resources=rep(d.resources, n_jobs=args.jobs, device=args.device, torch_threads=None),
        paths=rep(d.paths, data_dir=str(data_root()), cache_dir=str(cache_root())),
    )


def subset_root(records, n_train: int, out: Path) -> Path:
    """A SHREC folder (``<class>/{train,test}/``, symlinks) of ``n_train`` training records spread
    over the classes, plus the first test record of each of their classes. Files keep their
    bytes, so the shape cache (keyed by content) is shared with the full set."""
    train = [r for r in records if r.split == "train"]
    keep = train[:: max(1, len(train) // n_train)][:n_train]
    classes = {r.class_name for r in keep}
    for c in sorted(classes):
        keep += [r for r in records if r.split == "test" and r.class_name == c][:1]
    for r in keep:
        dst = out / r.class_name / r.split / Path(r.path).name
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.symlink_to(Path(r.path).resolve())
    return out


def bench_train(args) -> str:
    from gwcnn_repro.settings import data_root

    root = Path(args.root) if args.root else data_root() / "shrec_16"
    with tempfile.TemporaryDirectory(prefix="gwcnn-bench-train-") as tmp:
        cfg = bench_config(args, root, args.split)
        if args.shapes:  # the split is drawn on the whole set, then kept in the folders
            records = experiment.index_records(cfg)
            cfg = bench_config(args, subset_root(records, args.shapes, Path(tmp)), "16")
        data = experiment.prepare_cell_data(cfg)
        d0 = experiment.fit_d0(data, cfg)
        rss_siamese = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        clf = experiment.classify(data, _stand_in_maps(data, d0.D0, cfg), cfg)
        timing = _paper_timings(data.train, d0.D0, cfg, d0.learned.history,
                                float(np.median(clf.result.epoch_seconds)))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return _report(args, data, d0.learned.history, clf, timing, rss_siamese, rss)


def _stand_in_maps(data, D0: torch.Tensor, cfg: CellConfig) -> experiment.MappedShapes:
    """Random images of the real ones' shape (S,K,k,k): a classifier epoch costs the same."""
    k = cfg.grid.size
    images = torch.randn(len(data.data), len(cfg.features.use), k, k,
                         generator=torch.Generator().manual_seed(cfg.seed))
    return experiment.MappedShapes(images=images, D0=D0, hits=0, solved=0, seconds=0.0,
                                   seconds_per_solve=0.0)


def _report(args, data, h, clf, timing, rss_siamese: float, rss: float) -> str:
    """The report's table, the paper's figures and the timing section."""
    train = data.train
    n_test = int(data.mask("test").sum())
    clf_epoch = float(np.median(clf.result.epoch_seconds))
    rows = [
        ("preprocessing (cache hits or misses), all shapes", f"{data.preprocess_s:.1f} s",
         f"{len(data.data)} shapes ({len(train)} train, {n_test} test), "
         f"{len(data.skipped)} skipped"),
        ("Siamese epoch 1 (cold: 50 it, last 5 differentiated)", f"{h[1].seconds:.1f} s",
         f"GW part {h[1].gw_seconds:.1f} s; {h[1].n_cold} cold / {h[1].n_warm} warm solves"),
    ]
    for r in h[2:]:
        per_shape = r.gw_seconds / max(r.n_warm + r.n_cold, 1)
        rows.append((f"Siamese epoch {r.epoch} (warm: 5 it from the previous epoch)",
                     f"{r.seconds:.1f} s",
                     f"GW part {r.gw_seconds:.1f} s ({per_shape:.3f} s/shape); {r.n_cold} cold /"
                     f" {r.n_warm} warm; cold validation of <= {2 * args.val_pairs} shapes in "
                     "the rest"))
    rows.append(("classifier epoch (median of 3)", f"{clf_epoch:.2f} s",
                 f"{len(train)} images of {len(data.data.channels)}x{args.grid}x{args.grid}"))
    ft = clf.finetune
    if ft is not None:
        rows.append(("end-to-end fine-tuning epoch (CNN + D0 through the layer, warm, epoch 2)",
                     f"{ft.epoch_seconds[-1]:.1f} s",
                     f"GW layer forward+backward {ft.gw_seconds[-1]:.1f} s; epoch 1 (cold) "
                     f"{ft.epoch_seconds[0]:.1f} s; vs a fixed-image classifier epoch "
                     f"{clf_epoch:.2f} s"))
        rows.append(("cold maps of every shape at the fine-tuned D0", f"{clf.maps.seconds:.1f} s",
                     f"{clf.maps.solved} solved, {clf.maps.hits} from the Γ cache"))
    store_mb = len(train) * args.grid**2 * args.n * 2 / 2**20  # float16 Γ, (M,n) each
    rows.append(("peak RSS after the Siamese stage", f"{rss_siamese:.0f} MiB",
                 f"warm-start store on {args.store}: {len(train)} float16 maps of "
                 f"{args.grid**2}x{args.n}, {store_mb:.0f} MiB in all"))
    rows.append(("peak RSS of the whole run", f"{rss:.0f} MiB", ""))
    lines = [
        f"SHREC'11 split {args.split}: {len(train)} training shapes, n={args.n}, "
        f"{args.grid}x{args.grid} grid, pairs of {args.pairs}, {args.device}",
        "",
        "| what | value | note |",
        "|---|---:|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    lines.append("")
    lines.append("Paper (2017 GPU): about 430 s per Siamese epoch (12 h for 100), classifier 6 min "
                 "for 200 epochs (1.8 s per epoch).")
    lines += ["", "## The paper's timing section (§5), beside ours", "",
              "Per-shape figures are medians over batches of 8 shapes (one batched solve divided "
              "by 8); the totals scale our measured epochs to the paper's 100 Siamese and 200 "
              "classifier epochs (one cold epoch, then warm ones).", "",
              "| what | paper (2017 GPU) | ours | note |", "|---|---:|---:|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in timing]
    return "\n".join(lines)


def _paper_timings(train, D0, cfg: CellConfig, history, clf_epoch_s: float) -> list[tuple]:
    """The five figures of the paper's timing paragraph, measured here: the cell's
    ``gw_timings`` on three batches of 8 training shapes (medians)."""
    from torch.utils.data import Subset

    runs = [experiment.gw_timings(Subset(train, [(rep * 8 + i) % len(train) for i in range(8)]),
                                  D0, cfg, n_shapes=8) for rep in range(3)]
    cold, warm, grad = ([r[k] for r in runs] for k in ("gw_initial_s", "gw_step_s", "gw_grad_s"))
    cold_epoch = history[1].seconds
    warm_epoch = float(np.median([r.seconds for r in history[2:]]))
    siamese_100 = cold_epoch + 99 * warm_epoch
    n, n_pts, k = len(train), cfg.data.n_points, cfg.grid.size
    return [
        ("Γ, 50 iterations from a cold start, per shape", "1 s", f"{np.median(cold):.2f} s",
         f"n = {n_pts}, {k}x{k} grid, no gradient"),
        ("Γ, 5 iterations warm-started, per shape", "0.2 s", f"{np.median(warm):.2f} s",
         "from the cold Γ, with the graph for the backward"),
        ("gradient of Γ with respect to D0, per shape", "1 s", f"{np.median(grad):.2f} s",
         "implicit backward through the 5 warm iterations"),
        ("Siamese metric learning, 100 epochs", "12 h", f"{siamese_100 / 3600:.1f} h",
         f"1 cold epoch {cold_epoch:.0f} s + 99 warm epochs x {warm_epoch:.0f} s, "
         f"{n} training shapes"),
        ("classifier, 200 epochs", "6 min", f"{200 * clf_epoch_s / 60:.1f} min",
         f"200 x {clf_epoch_s:.2f} s, {n} images"),
    ]


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="Siamese and classifier epochs on SHREC'11, peak RSS")
    p.add_argument("--split", default="16")
    p.add_argument("--root", default=None, help="default: $GWCNN_DATA/shrec_16")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--epochs", type=int, default=2, help="Siamese epochs (>= 2: one warm)")
    p.add_argument("--pairs", type=int, default=8, help="pairs per step")
    p.add_argument("--val-pairs", type=int, default=8)
    p.add_argument("--shapes", type=int, default=0, help="use only this many training shapes")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--finetune", action="store_true",
                   help="also time end-to-end fine-tuning of the CNN and D0 through the layer")
    p.add_argument("--store", choices=("disk", "memory"), default="disk",
                   help="where the warm-start store keeps Γ (metric_learning.store_backing)")
    p.add_argument("--report", default=None)
    p.set_defaults(run=lambda args: run(args))  # run is defined below


run = table_runner("Training benchmark", "train", bench_train)
