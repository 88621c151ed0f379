"""``gwcnn-bench train``: a Siamese epoch per form of the metrics, a classifier epoch and the
peak RSS, on real data.

The Siamese epoch is the paper's (§3.2): every training shape of SHREC'11 split 16 (480 shapes),
5 warm-started GW iterations from the previous epoch's Γ, forward and implicit backward, in
pairs. Epoch 1 is the cold start (50 iterations, the last 5 differentiated); the figure is
epoch 2. The classifier epoch runs on images of the same shape as the real ones (its cost does
not depend on their values, nor on the form of the metrics: it is measured once).

``--forms`` (issue 16) runs the same Siamese stage once per form of the metrics in the GW
products, in one process, one after the other:

    dense   solver.d_rank = null, solver.d0_rank = null (the exact products)
    d       solver.d_rank = --d-rank (auto): D ≈ U·diag(s)·Uᵀ from the shape cache's eigenpairs
    d+d0    also solver.d0_rank = --d0-rank (auto): D0 factored wherever it is fixed (the no-grad
            solves: cold validation maps, the timings' cold Γ); a solve differentiated in D0
            keeps the learned D0 dense

Each form prepares its own data (``prepare_cell_data`` attaches the factors when d_rank is set;
the shapes come from the shared cache after the first form), runs ``fit_d0`` and then
``gw_timings`` on the form's data (so on its factors) and its D0.

Everything runs through a cell's own stages (:mod:`gwcnn_repro.train.experiment`), on a
:class:`~gwcnn_repro.train.config.CellConfig` built from the options: ``prepare_cell_data``,
``fit_d0`` (the Siamese stage), ``classify`` (and, with ``--finetune``, its end-to-end
fine-tuning and the cold maps after it, at the first form's settings) and ``gw_timings`` for the
paper's per-shape figures. ``--shapes k`` keeps k training shapes spread over the classes and one
test shape of each of their classes (the stage checks every class has both), linked into a SHREC
folder of their own.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gwcnn_repro.bench._args import add_rank_args
from gwcnn_repro.bench._report import table_runner
from gwcnn_repro.gw import GWSettings, factor_grid_metric
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig

#: The forms of the metrics ``--forms`` takes, and their names in the report.
FORMS = {"dense": "dense", "d": "factored D", "d+d0": "factored D and D0"}


def parse_forms(text: str) -> tuple[str, ...]:
    """``--forms``: a comma-separated list of :data:`FORMS` keys, each at most once."""
    forms = tuple(f.strip() for f in text.split(",") if f.strip())
    bad = [f for f in forms if f not in FORMS]
    if bad or not forms:
        raise argparse.ArgumentTypeError(
            f"unknown form(s) {bad or [text]}: give a comma-separated list of "
            f"{', '.join(FORMS)} (e.g. dense,d,d+d0)")
    if len(set(forms)) != len(forms):
        raise argparse.ArgumentTypeError(f"a form is repeated in {text!r}")
    return forms


def form_solver(form: str, solver: GWSettings, args) -> GWSettings:
    """The solver settings of one form: ``solver`` with d_rank / d0_rank (and the tolerance)."""
    return dataclasses.replace(solver, d_rank=None if form == "dense" else args.d_rank,
                               d0_rank=args.d0_rank if form == "d+d0" else None,
                               d_rank_tol=args.d_tol)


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


@dataclass
class FormRun:
    """One form's Siamese stage and per-shape timings.

    Attributes:
        form: a :data:`FORMS` key; cfg: the cell at its solver settings.
        data, fit: its ``prepare_cell_data`` and ``fit_d0`` results.
        timing: medians over 3 batches of 8 of ``gw_timings`` (gw_initial_s, gw_step_s, gw_grad_s).
        rss_mib: the process's peak RSS after this form (ru_maxrss: the peak so far, all forms
            before it included); rss_growth_mib: how much this form raised it.
        d_ranks: the training shapes' D factor ranks ([] for dense D).
        d0_ranks: D0's factor rank at the initial grid and at the kept D0 (None: D0 dense).
        d0_factor_s: seconds to factor the kept D0 once (NaN: D0 dense); ``gw_timings`` makes
            the factors before its clock, as a fixed D0 is factored once for all its maps.
    """

    form: str
    cfg: CellConfig
    data: experiment.CellData
    fit: experiment.D0Fit
    timing: dict
    rss_mib: float
    rss_growth_mib: float
    d_ranks: list[int]
    d0_ranks: tuple[int, int] | None
    d0_factor_s: float = math.nan


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_train(args) -> str:
    from gwcnn_repro.settings import data_root

    root = Path(args.root) if args.root else data_root() / "shrec_16"
    with tempfile.TemporaryDirectory(prefix="gwcnn-bench-train-") as tmp:
        cfg = bench_config(args, root, args.split)
        if args.shapes:  # the split is drawn on the whole set, then kept in the folders
            records = experiment.index_records(cfg)
            cfg = bench_config(args, subset_root(records, args.shapes, Path(tmp)), "16")
        runs = [run_form(form, cfg, args) for form in args.forms]
        first = runs[0]
        clf = experiment.classify(first.data, _stand_in_maps(first.data, first.fit.D0, cfg),
                                  first.cfg)
    return _report(args, runs, clf, _rss_mib())


def run_form(form: str, cfg: CellConfig, args) -> FormRun:
    """The Siamese stage and the paper's per-shape timings at one form's solver settings."""
    cfg = dataclasses.replace(cfg, solver=form_solver(form, cfg.solver, args))
    before = _rss_mib()
    data = experiment.prepare_cell_data(cfg)
    fit = experiment.fit_d0(data, cfg)
    timing = _median_timings(data.train, fit.D0, cfg)
    rss = _rss_mib()
    d0_ranks, d0_factor_s = None, math.nan
    if cfg.solver.d0_rank is not None:
        ranks = []
        for D0 in (data.D0_init, fit.D0.detach()):
            t0 = time.perf_counter()
            ranks.append(factor_grid_metric(D0, cfg.solver.d0_rank, cfg.solver.d_rank_tol).rank)
            d0_factor_s = time.perf_counter() - t0  # the kept D0's, the last
        d0_ranks = (ranks[0], ranks[1])
    return FormRun(form=form, cfg=cfg, data=data, fit=fit, timing=timing, rss_mib=rss,
                   rss_growth_mib=rss - before, d_ranks=_d_ranks(data.train),
                   d0_ranks=d0_ranks, d0_factor_s=d0_factor_s)


def _d_ranks(train) -> list[int]:
    """The factor rank of each training shape's D ([] without factors); reads no dense D."""
    ds = train.ds  # the ShapeDataset under the channel subset
    if ds.factor_rank is None:
        return []
    lean = ds.with_factors(ds.factor_rank, ds.factor_tol, keep_D=False)
    return [int(lean[i].rank) for i in range(len(lean))]


def _median_timings(train, D0, cfg: CellConfig) -> dict:
    """The cell's ``gw_timings`` on three batches of 8 training shapes (medians), on the form's
    data (its factors, when it has them) and settings."""
    from torch.utils.data import Subset

    runs = [experiment.gw_timings(Subset(train, [(rep * 8 + i) % len(train) for i in range(8)]),
                                  D0, cfg, n_shapes=8) for rep in range(3)]
    return {k: float(np.median([r[k] for r in runs]))
            for k in ("gw_initial_s", "gw_step_s", "gw_grad_s")}


def _stand_in_maps(data, D0: torch.Tensor, cfg: CellConfig) -> experiment.MappedShapes:
    """Random images of the real ones' shape (S,K,k,k): a classifier epoch costs the same."""
    k = cfg.grid.size
    images = torch.randn(len(data.data), len(cfg.features.use), k, k,
                         generator=torch.Generator().manual_seed(cfg.seed))
    return experiment.MappedShapes(images=images, D0=D0, hits=0, solved=0, seconds=0.0,
                                   seconds_per_solve=0.0)


# --- the report ---------------------------------------------------------------------------------


def _report(args, runs: list[FormRun], clf, rss: float) -> str:
    """The header, the form-independent table, and the per-form table beside the paper."""
    first = runs[0]
    train = first.data.train
    lines = [
        f"SHREC'11 split {args.split}: {len(train)} training shapes, n={args.n}, "
        f"{args.grid}x{args.grid} grid, pairs of {args.pairs}, {args.device}; forms: "
        + ", ".join(FORMS[r.form] for r in runs) + " (one after the other, in one process)",
        "",
        *_form_lines(runs),
        "",
        "| what | value | note |",
        "|---|---:|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in _shared_rows(args, first, clf, rss)]
    lines += ["", "Paper (2017 GPU): about 430 s per Siamese epoch (12 h for 100), classifier "
              "6 min for 200 epochs (1.8 s per epoch).", ""]
    lines += _form_table(runs)
    return "\n".join(lines)


def _form_lines(runs: list[FormRun]) -> list[str]:
    """What each form sets, and the ranks it used."""
    out = []
    for r in runs:
        s = r.cfg.solver
        text = f"- {FORMS[r.form]}: solver.d_rank={_yaml(s.d_rank)}, d0_rank={_yaml(s.d0_rank)}"
        if s.d_rank is not None:
            text += f", d_rank_tol={s.d_rank_tol:g}"
        if r.d_ranks:
            text += (f"; rank of D over the {len(r.d_ranks)} training shapes: median "
                     f"{np.median(r.d_ranks):g}, min {min(r.d_ranks)}, max {max(r.d_ranks)}")
        if r.d0_ranks is not None:
            text += (f"; rank of D0: {r.d0_ranks[0]} at the initial grid (epoch 1's cold "
                     f"validation maps), {r.d0_ranks[1]} at the kept D0 (the timings' cold Γ)")
        out.append(text)
    return out


def _yaml(v) -> str:
    return "null" if v is None else str(v)


def _shared_rows(args, first: FormRun, clf, rss: float) -> list[tuple[str, str, str]]:
    """The rows that do not depend on the form: preprocessing, classifier, fine-tuning, RSS."""
    data, train = first.data, first.data.train
    n_test = int(data.mask("test").sum())
    clf_epoch = float(np.median(clf.result.epoch_seconds))
    rows = [
        ("preprocessing (cache hits or misses), all shapes, first form",
         f"{data.preprocess_s:.1f} s",
         f"{len(data.data)} shapes ({len(train)} train, {n_test} test), "
         f"{len(data.skipped)} skipped"),
        ("classifier epoch (median of 3)", f"{clf_epoch:.2f} s",
         f"{len(train)} images of {len(data.data.channels)}x{args.grid}x{args.grid}; "
         "the same for every form"),
        ("classifier, 200 epochs", f"{200 * clf_epoch / 60:.1f} min",
         f"paper: 6 min; 200 x {clf_epoch:.2f} s"),
    ]
    ft = clf.finetune
    if ft is not None:
        rows.append(("end-to-end fine-tuning epoch (CNN + D0 through the layer, warm, epoch 2)",
                     f"{ft.epoch_seconds[-1]:.1f} s",
                     f"at the {FORMS[first.form]} form's settings; GW layer forward+backward "
                     f"{ft.gw_seconds[-1]:.1f} s; epoch 1 (cold) {ft.epoch_seconds[0]:.1f} s; "
                     f"vs a fixed-image classifier epoch {clf_epoch:.2f} s"))
        rows.append(("cold maps of every shape at the fine-tuned D0", f"{clf.maps.seconds:.1f} s",
                     f"{clf.maps.solved} solved, {clf.maps.hits} from the Γ cache"))
    store_mb = len(train) * args.grid**2 * args.n * 2 / 2**20  # float16 Γ, (M,n) each
    rows.append(("peak RSS of the whole run", f"{rss:.0f} MiB",
                 f"all forms in one process (per form: the table below); warm-start store on "
                 f"{args.store}: {len(train)} float16 maps of {args.grid**2}x{args.n}, "
                 f"{store_mb:.0f} MiB in all, per form"))
    return rows


def _form_table(runs: list[FormRun]) -> list[str]:
    """The per-form table under the paper's timing heading (``figures.readme`` copies it)."""
    dense = next((r for r in runs if r.form == "dense"), None)
    ratio_of = [r for r in runs if r.form != "dense"] if dense is not None else []
    head = (["what", "paper (2017 GPU)", "issue 16 goal"] + [FORMS[r.form] for r in runs]
            + [f"{FORMS[r.form]} / dense" for r in ratio_of] + ["note"])
    out = ["## The paper's timing section (§5), per form of the metrics, beside ours", "",
           "Per-shape figures are medians over batches of 8 shapes (one batched solve divided "
           "by 8); the totals scale our measured epochs to the paper's 100 Siamese epochs (one "
           "cold epoch, then warm ones). Peak RSS is the process's (ru_maxrss), so a form's "
           "figure includes the forms before it; the growth is what the form added. The first "
           "form's epoch 1 also pays the process's one-time start-up (thread pools, first "
           "allocations): small beside a full-size epoch, not on a few shapes.", "",
           "| " + " | ".join(head) + " |",
           "|---|---:|---:|" + "---:|" * (len(runs) + len(ratio_of)) + "---|"]
    for what, paper, goal, get, unit, note in _form_rows(runs):
        vals = [get(r) for r in runs]
        cells = [_fmt(v, unit) for v in vals]
        if dense is not None and unit in ("s", "h"):
            ratios = [_ratio(get(r), get(dense)) for r in ratio_of]
        else:
            ratios = ["" for _ in ratio_of]
        out.append("| " + " | ".join([what, paper, goal, *cells, *ratios, note]) + " |")
    return out


def _form_rows(runs: list[FormRun]) -> list[tuple]:
    """(what, paper, goal, FormRun -> value, unit, note) of each per-form row."""
    n_epochs = min(len(r.fit.learned.history) for r in runs)

    def h(r: FormRun, e: int):
        return r.fit.learned.history[e]

    rows = [
        ("preprocessing (prepare_cell_data), all shapes", "", "",
         lambda r: r.data.preprocess_s, "t", "the first form pays the cache misses"),
        ("Siamese epoch 1 (cold: 50 it, last 5 differentiated)", "", "", lambda r: h(r, 1).seconds,
         "s", "every training shape, pairs; cold validation of the fixed pairs in the rest"),
        ("Siamese epoch 1: GW part", "", "", lambda r: h(r, 1).gw_seconds, "s", ""),
    ]
    for e in range(2, n_epochs):
        rows += [
            (f"Siamese epoch {e} (warm: 5 it from the previous epoch)", "≈ 430 s",
             "≤ 60 s" if e == 2 else "", lambda r, e=e: h(r, e).seconds, "s",
             "the goal is split 16's (480 shapes)"),
            (f"Siamese epoch {e}: GW part", "", "", lambda r, e=e: h(r, e).gw_seconds, "s", ""),
            (f"Siamese epoch {e}: GW s/shape (5 it warm, with gradient)", "", "",
             lambda r, e=e: h(r, e).gw_seconds / max(h(r, e).n_warm + h(r, e).n_cold, 1), "s",
             ""),
            (f"Siamese epoch {e}: solves (cold / warm)", "", "",
             lambda r, e=e: f"{h(r, e).n_cold} / {h(r, e).n_warm}", "", ""),
        ]
    rows += [
        ("factoring the fixed D0 (once per D0, for all its maps)", "", "",
         lambda r: r.d0_factor_s, "t", "eigendecomposition of the kept D0; not in the rows below"),
        ("Γ, 50 iterations from a cold start, per shape", "1 s", "≤ 0.3 s",
         lambda r: r.timing["gw_initial_s"], "s", "no gradient (D0 factored in d+d0)"),
        ("Γ, 5 iterations warm-started, per shape", "0.2 s", "",
         lambda r: r.timing["gw_step_s"], "s", "from the cold Γ, with the graph for the backward"),
        ("gradient of Γ with respect to D0, per shape", "1 s", "",
         lambda r: r.timing["gw_grad_s"], "s", "implicit backward through the 5 warm iterations"),
        ("warm step with the gradient in D0, per shape", "1.2 s", "≤ 0.1 s",
         lambda r: r.timing["gw_step_s"] + r.timing["gw_grad_s"], "s", "the two rows above"),
        ("Siamese metric learning, 100 epochs", "12 h", "",
         _projected_100, "h", "1 cold epoch + 99 x the median warm epoch"),
        ("peak RSS after this form", "", "", lambda r: r.rss_mib, "MiB",
         "the process's peak after this form's Siamese stage and timings"),
        ("peak RSS growth in this form", "", "", lambda r: r.rss_growth_mib, "MiB",
         "the first form also pays the process's start-up"),
    ]
    return rows


def _projected_100(r: FormRun) -> float:
    """Hours for 100 Siamese epochs: 1 cold + 99 x the median warm epoch (NaN without one)."""
    hist = r.fit.learned.history
    warm = [x.seconds for x in hist[2:]]
    if not warm:
        return math.nan
    return (hist[1].seconds + 99 * float(np.median(warm))) / 3600


def _fmt(v, unit: str) -> str:
    if isinstance(v, str):
        return v
    if not math.isfinite(v):
        return "—"
    if unit == "h":  # hours; under 0.1 h in seconds, so a small projection never reads "0.00 h"
        return f"{v:.2f} h" if v >= 0.1 else _fmt(v * 3600, "s")
    if unit == "MiB":
        return f"{v:.0f} MiB"
    # "s": seconds, with a ratio to dense; "t": seconds, without
    return f"{v:.3f} s" if v < 1 else (f"{v:.1f} s" if v < 100 else f"{v:.0f} s")


def _ratio(v: float, dense: float) -> str:
    if not (math.isfinite(v) and math.isfinite(dense)) or dense <= 0:
        return "—"
    return f"{v / dense:.2f}×"


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="Siamese epochs per form of the metrics (dense, factored D, "
                       "factored D and D0), classifier epoch, peak RSS, on SHREC'11")
    p.add_argument("--split", default="16")
    p.add_argument("--root", default=None, help="default: $GWCNN_DATA/shrec_16")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--epochs", type=int, default=2, help="Siamese epochs (>= 2: one warm)")
    p.add_argument("--pairs", type=int, default=8, help="pairs per step")
    p.add_argument("--val-pairs", type=int, default=8)
    p.add_argument("--shapes", type=int, default=0, help="use only this many training shapes")
    p.add_argument("--forms", type=parse_forms, default=tuple(FORMS),
                   help="forms of the metrics, comma-separated, run in this order: dense "
                   "(d_rank and d0_rank null), d (d_rank --d-rank), d+d0 (also d0_rank "
                   "--d0-rank); default dense,d,d+d0")
    add_rank_args(p, "solver.d_rank of the factored forms: 'auto' or an int",
                  "solver.d0_rank of the d+d0 form: 'auto' or an int")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--finetune", action="store_true",
                   help="also time end-to-end fine-tuning of the CNN and D0 through the layer "
                   "(at the first form's settings)")
    p.add_argument("--store", choices=("disk", "memory"), default="disk",
                   help="where the warm-start store keeps Γ (metric_learning.store_backing)")
    p.add_argument("--report", default=None)
    p.set_defaults(run=lambda args: run(args))  # run is defined below


run = table_runner("Training benchmark", "train", bench_train)
