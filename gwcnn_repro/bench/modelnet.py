"""``gwcnn-bench modelnet``: what Table 4 costs here, stage by stage, and the peak RSS.

On a per-class subset of the real ModelNet10 meshes or ModelNet40 point clouds (the official
splits), with the cell's own pipeline: preprocessing through the shape cache (rigid features),
the Siamese epochs (one cold, then warm; the warm-start store on disk), the cold maps of every
shape at the kept D0 through a fresh Γ cache, and classifier epochs. Every stage's wall time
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

import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.provenance import provenance_block

#: Official split sizes (Wu et al. 2015): what a paper-size run processes.
FULL_SIZES = {"modelnet10": (3991, 908), "modelnet40": (9843, 2468)}
#: Folders under $GWCNN_DATA.
ROOTS = {"modelnet10": "modelnet10", "modelnet40": "modelnet40_points"}


def _hwm_mib() -> float:
    """Peak resident set of this process so far (VmHWM), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_modelnet(args) -> str:
    from gwcnn_repro.data import index_modelnet, prepare_lazy_dataset
    from gwcnn_repro.geometry import FeatureNormalizer
    from gwcnn_repro.settings import data_root
    from gwcnn_repro.train import MetricLearningConfig, learn_metric
    from gwcnn_repro.train.classifier import ClassifierConfig, train_classifier
    from gwcnn_repro.train.experiment import subset_per_class
    from gwcnn_repro.train.mapping import MapSettings, map_images

    torch.set_num_threads(args.threads)
    root = Path(args.root) if args.root else data_root() / ROOTS[args.dataset]
    records = index_modelnet(root)
    n_all = len(records)
    records = subset_per_class(records, "train", args.train_per_class)
    records = subset_per_class(records, "test", args.test_per_class)
    features = tuple(args.features.split(","))
    rows: list[tuple[str, str, str]] = []
    rss: list[tuple[str, float]] = [("after imports and indexing", _hwm_mib())]

    t0 = time.perf_counter()
    ds, skipped = prepare_lazy_dataset(records, n_points=args.n, distance=args.distance,
                                       features=features, n_jobs=args.jobs)
    t_prep = time.perf_counter() - t0
    n_ok = len(ds)
    rows.append(("preprocessing (shape cache)", f"{t_prep:.1f} s",
                 f"{len(records)} shapes ({n_all} indexed), {len(skipped)} skipped, "
                 f"{args.jobs} workers: {t_prep / max(len(records), 1):.3f} s/shape of wall "
                 "time (cache hits cost only a read)"))
    rss.append(("after preprocessing", _hwm_mib()))
    t0 = time.perf_counter()
    ds = ds.with_normalizer(ds.fit_normalizer("train", FeatureNormalizer()))
    rows.append(("normaliser fit (streamed training features)",
                 f"{time.perf_counter() - t0:.1f} s", ""))
    train = ds.split("train")
    n_train = len(train)

    cfg = MetricLearningConfig(
        epochs=args.epochs, margin="auto", margin_shapes=min(64, n_train), grid_size=args.grid,
        pairs_per_step=args.pairs, val_pairs=args.val_pairs, device=args.device,
        store_backing=args.store, seed=0,
    )
    res = learn_metric(train, cfg)
    h = res.history
    rss.append(("after the Siamese epochs", _hwm_mib()))
    rows.append(("Siamese epoch 1 (cold: 50 it, last 5 differentiated)", f"{h[1].seconds:.1f} s",
                 f"{n_train} shapes; GW part {h[1].gw_seconds:.1f} s "
                 f"({h[1].gw_seconds / n_train:.3f} s/shape); margin auto = {res.margin:.1f}"))
    warm_per_shape = None
    for r in h[2:]:
        warm_per_shape = r.gw_seconds / max(r.n_warm + r.n_cold, 1)
        rows.append((f"Siamese epoch {r.epoch} (warm: 5 it)", f"{r.seconds:.1f} s",
                     f"GW part {r.gw_seconds:.1f} s ({warm_per_shape:.3f} s/shape), "
                     f"cold validation of <= {2 * args.val_pairs} shapes in the rest"))
    settings = MapSettings(device=args.device)
    with tempfile.TemporaryDirectory(prefix="gwcnn-bench-gamma-") as gdir:
        t0 = time.perf_counter()
        images, info = map_images(ds, res.D0, settings, cache_dir=gdir)
        t_maps = time.perf_counter() - t0
        gamma_bytes = sum(p.stat().st_size for p in Path(gdir).rglob("*.npy"))
    rss.append(("after the cold maps of every shape", _hwm_mib()))
    rows.append(("cold maps at the kept D0 (50 it, batched, no grad)", f"{t_maps:.1f} s",
                 f"{n_ok} shapes: {t_maps / n_ok:.3f} s/shape; Γ cache "
                 f"{gamma_bytes / n_ok / 2**20:.2f} MiB a shape on disk"))
    split = np.array([r.split for r in ds.records])
    tr = split == "train"
    C = int(ds.labels.max()) + 1
    clf = train_classifier(images[tr], ds.labels[tr], C,
                           ClassifierConfig(epochs=3, l2=1e-3, weight_decay=1e-4,
                                            device=args.device, progress=False))
    clf_epoch = float(np.median(clf.epoch_seconds))
    rss.append(("after the classifier epochs (peak of the run)", _hwm_mib()))
    rows.append(("classifier epoch (median of 3)", f"{clf_epoch:.2f} s",
                 f"{int(tr.sum())} images of {images.shape[1]}x{args.grid}x{args.grid}: "
                 f"{clf_epoch / tr.sum() * 1e3:.2f} ms/image"))

    img_bytes = images[0].numel() * images.element_size()
    peak = rss[-1][1]
    n_train_full, n_test_full = FULL_SIZES[args.dataset]
    n_full = n_train_full + n_test_full
    grow_mib = (n_full - n_ok) * img_bytes / 2**20
    lines = [
        f"{args.dataset} ({root}): {n_ok} shapes ({n_train} train, {n_ok - n_train} test; "
        f"{args.train_per_class or 'all'} / {args.test_per_class or 'all'} per class), "
        f"n = {args.n}, {args.distance} D, features {','.join(features)}, "
        f"{args.grid}x{args.grid} grid, {args.epochs} Siamese epochs, pairs of {args.pairs}, "
        f"warm-start store on {args.store}, {args.device}, {args.threads} torch threads",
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
    # Paper-size cost: every shape at these settings' per-shape times, 10 Siamese epochs
    # (one cold), 200 classifier epochs, 5 folds (each fold learns its own D0 on 4/5 of train).
    if warm_per_shape is not None:
        cold_s = h[1].seconds / n_train
        warm_s = float(np.median([r.seconds for r in h[2:]])) / n_train
        prep_s = t_prep / max(len(records), 1)
        fold_train = 0.8 * n_train_full
        siamese = cold_s * fold_train + 9 * warm_s * fold_train
        maps = t_maps / n_ok * n_full
        clf200 = 200 * clf_epoch / tr.sum() * fold_train
        per_fold = siamese + maps + clf200
        total = prep_s * n_full + 5 * per_fold
        lines += ["", f"## The paper-size run here (all {n_full} shapes, n = {args.n}, 10 "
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
    return "\n".join(lines)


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
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--report", default=None)
    p.set_defaults(run=run)


def write_report(args, table: str) -> None:
    out = Path(args.report)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("# ModelNet benchmark (Table 4's stages)\n\nGenerated by `gwcnn-bench "
                   "modelnet`; do not edit by hand.\n\n" + provenance_block(args.device) + "\n"
                   + table + "\n")
    print(f"\nwrote {out}")


def run(args) -> int:
    table = bench_modelnet(args)
    print(table)
    if args.report:
        write_report(args, table)
    return 0
