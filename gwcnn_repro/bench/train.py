"""``gwcnn-bench train``: a Siamese epoch, a classifier epoch and the peak RSS, on real data.

The Siamese epoch is the paper's (§3.2): every training shape of SHREC'11 split 16 (480 shapes),
5 warm-started GW iterations from the previous epoch's Γ, forward and implicit backward, in
pairs. Epoch 1 is the cold start (50 iterations, the last 5 differentiated); the figure is
epoch 2. The classifier epoch runs on images of the same shape as the real ones (its cost does
not depend on their values).
"""

from __future__ import annotations

import resource
import time

import numpy as np
import torch

from gwcnn_repro.provenance import provenance_block


def bench_train(args) -> str:
    from gwcnn_repro.data import index_shrec, prepare_lazy_dataset
    from gwcnn_repro.geometry import FeatureNormalizer
    from gwcnn_repro.settings import data_root
    from gwcnn_repro.train import MetricLearningConfig, learn_metric
    from gwcnn_repro.train.classifier import ClassifierConfig, train_classifier

    root = data_root() / "shrec_16"
    records = index_shrec(root, split=args.split, seed=0)
    if args.shapes:  # a subset spread over the classes (training shapes only)
        train_recs = [r for r in records if r.split == "train"]
        records = train_recs[:: max(1, len(train_recs) // args.shapes)][: args.shapes]
    t0 = time.perf_counter()
    ds, skipped = prepare_lazy_dataset(records, n_points=args.n, n_jobs=args.jobs)
    t_prep = time.perf_counter() - t0
    ds = ds.with_normalizer(ds.fit_normalizer("train", FeatureNormalizer()))
    train = ds.split("train")
    cfg = MetricLearningConfig(
        epochs=args.epochs, margin=50.0, grid_size=args.grid, pairs_per_step=args.pairs,
        val_pairs=args.val_pairs, device=args.device, store_backing=args.store,
    )
    res = learn_metric(train, cfg)
    rss_siamese = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    h = res.history
    C = int(ds.labels.max()) + 1
    imgs = torch.randn(len(train), 3, args.grid, args.grid)
    clf = train_classifier(imgs, train.labels, C, ClassifierConfig(epochs=3, device=args.device))
    ft_row = None
    if args.finetune:
        from gwcnn_repro.gw import MetricAlignment
        from gwcnn_repro.gw.grid import LearnableMetric
        from gwcnn_repro.train.classifier import finetune_end_to_end

        layer = MetricAlignment(grid_size=args.grid, metric=LearnableMetric(res.D0.clone()))
        layer = layer.to(args.device)
        ft = finetune_end_to_end(clf.model, layer, train, epochs=2, progress=False)
        ft_row = ("end-to-end fine-tuning epoch (CNN + D0 through the layer, warm, epoch 2)",
                  f"{ft.epoch_seconds[-1]:.1f} s",
                  f"GW layer forward+backward {ft.gw_seconds[-1]:.1f} s; epoch 1 (cold) "
                  f"{ft.epoch_seconds[0]:.1f} s; vs a fixed-image classifier epoch "
                  f"{np.median(clf.epoch_seconds):.2f} s")
    timing = _paper_timings(train, res.D0, args, h, float(np.median(clf.epoch_seconds)))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    rows = [
        ("preprocessing (cache hits or misses), all shapes", f"{t_prep:.1f} s",
         f"{len(ds)} shapes, {len(skipped)} skipped"),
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
    rows.append(("classifier epoch (median of 3)", f"{np.median(clf.epoch_seconds):.2f} s",
                 f"{len(train)} images of 3x{args.grid}x{args.grid}"))
    if ft_row:
        rows.append(ft_row)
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


def _paper_timings(train, D0, args, history, clf_epoch_s: float) -> list[tuple]:
    """The five figures of the paper's timing paragraph, measured here."""
    from gwcnn_repro.data import collate_shapes
    from gwcnn_repro.gw import MetricAlignment
    from gwcnn_repro.gw.grid import LearnableMetric

    cold, warm, grad = [], [], []
    for rep in range(3):
        idx = [(rep * 8 + i) % len(train) for i in range(8)]
        layer = MetricAlignment(grid_size=args.grid, metric=LearnableMetric(D0.clone()))
        layer = layer.to(args.device)
        b = collate_shapes([train[i] for i in idx]).to(args.device)
        kw = dict(shape_ids=b.shape_ids, mask=b.mask, fingerprints=b.keys)
        t0 = time.perf_counter()
        with torch.no_grad():
            layer(b.D, b.mu, b.features, **kw)
        _sync(args.device)
        t1 = time.perf_counter()
        img = layer(b.D, b.mu, b.features, **kw)
        _sync(args.device)
        t2 = time.perf_counter()
        (img**2).sum().backward()
        _sync(args.device)
        t3 = time.perf_counter()
        cold.append((t1 - t0) / 8)
        warm.append((t2 - t1) / 8)
        grad.append((t3 - t2) / 8)
    cold_epoch = history[1].seconds
    warm_epoch = float(np.median([r.seconds for r in history[2:]]))
    siamese_100 = cold_epoch + 99 * warm_epoch
    n = len(train)
    return [
        ("Γ, 50 iterations from a cold start, per shape", "1 s", f"{np.median(cold):.2f} s",
         f"n = {args.n}, {args.grid}x{args.grid} grid, no gradient"),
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


def _sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="Siamese and classifier epochs on SHREC'11, peak RSS")
    p.add_argument("--split", default="16")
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
    p.set_defaults(run=run)


def write_report(args, table: str) -> None:
    from pathlib import Path

    out = Path(args.report)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("# Training benchmark\n\nGenerated by `gwcnn-bench train`; do not edit by hand."
                   "\n\n" + provenance_block(args.device) + "\n" + table + "\n")
    print(f"\nwrote {out}")


def run(args) -> int:
    table = bench_train(args)
    print(table)
    if args.report:
        write_report(args, table)
    return 0
