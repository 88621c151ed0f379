"""One cell of the paper's tables, as five stages with typed inputs and outputs.

Shape legend: S shapes, K channels, k grid side, M = k·k cells, H descriptor width.

    prepare_cell_data(cfg)            -> CellData      index, preprocess (shared shape cache),
                                                       normalise, channel subset, initial D0
    fit_d0(data, cfg)                 -> D0Fit         the fixed grid, or the Siamese stage (§4)
    map_shapes(data, D0, cfg)         -> MappedShapes  cold maps of every shape (Γ cache)
    classify(data, maps, cfg)         -> Classification  the CNN on the training images (§5)
    evaluate(data, clf, cfg)          -> Evaluation    accuracy, confusion, retrieval mAP

:func:`run_cell` only chains them (the no-map baseline replaces the last four by
:func:`classify_histogram`). Figures, ``scripts/prepare_cells.py`` and the benchmarks call the
same stages. Every stage is a pure function of its inputs and the :class:`CellConfig`: the data
and cache roots come from ``cfg.paths``, never from the environment.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from gwcnn_repro.data import (
    index_folder,
    index_modelnet,
    index_shrec,
    make_synthetic_dataset,
    prepare_lazy_dataset,
    shape_repairs,
)
from gwcnn_repro.data.dataset import ShapeDataset, ShapeItem
from gwcnn_repro.data.modelnet import mark_fold
from gwcnn_repro.data.records import ShapeRecord, class_names_of
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.gw import make_grid_metric
from gwcnn_repro.train.classifier import (
    ClassifierResult,
    FinetuneResult,
    predict,
    train_classifier,
)
from gwcnn_repro.train.config import CellConfig
from gwcnn_repro.train.mapping import map_images
from gwcnn_repro.train.metric_learning import MetricLearningResult, learn_metric

log = logging.getLogger(__name__)

#: Default folder of each dataset under ``paths.data_dir``.
DATA_FOLDERS = {"shrec": "shrec_16", "modelnet": "modelnet10"}
#: Seed of the per-class subset draw (``train_per_class`` / ``test_per_class``): fixed, so that
#: every fold, seed and cell of one dataset sees the same shapes (and shares their cache).
SUBSET_SEED = 0


class ChannelSubset(Dataset):
    """A :class:`ShapeDataset` whose items carry only some feature channels."""

    def __init__(self, ds: ShapeDataset, channels: Sequence[int]):
        self.ds = ds
        self.channels = list(channels)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> ShapeItem:
        item = self.ds[i]
        return dataclasses.replace(item, features=item.features[:, self.channels])

    @property
    def labels(self) -> np.ndarray:
        return self.ds.labels

    @property
    def records(self) -> list[ShapeRecord]:
        return self.ds.records

    def split(self, name: str) -> ChannelSubset:
        return ChannelSubset(self.ds.split(name), self.channels)


# --- stage results ------------------------------------------------------------------------------


@dataclass
class CellData:
    """The prepared shapes of a cell (stage 1).

    Attributes:
        data: every shape, normalised on the training split, with the cell's channels.
        class_names: the classes, by label.
        skipped: (path, reason) of the shapes left out.
        D0_init: (M,M) the initial grid metric (a fixed cell's D0; a learned one's start).
        preprocess_s: wall time of the preprocessing (cache reads when warm).
        n_prepared: the shapes this job prepared (not read from the shape cache).
        repaired: (path, repairs) of the meshes repaired on loading (duplicate vertices merged,
            degenerate faces dropped: ``geometry.validate``), from their cache entries.
        n_repairs_unrecorded: shapes whose entry predates the repair record (unknown).
    """

    data: ChannelSubset
    class_names: list[str]
    skipped: list[tuple[str, str]]
    D0_init: Tensor
    preprocess_s: float
    n_prepared: int = 0
    repaired: list[tuple[str, list[str]]] = field(default_factory=list)
    n_repairs_unrecorded: int = 0

    @property
    def labels(self) -> np.ndarray:
        return self.data.labels

    @property
    def splits(self) -> np.ndarray:
        return np.array([r.split for r in self.data.records])

    def mask(self, split: str) -> np.ndarray:
        return self.splits == split

    @property
    def train(self) -> ChannelSubset:
        return self.data.split("train")

    def restrict(self, idx: Sequence[int]) -> CellData:
        """The same cell data with only shapes ``idx`` (same normaliser, channels, D0_init, and
        the dataset's factors and ``dense_d``: a ModelNet cell's entries are lean)."""
        sub = self.data.ds.subset(idx)
        return dataclasses.replace(self, data=ChannelSubset(sub, self.data.channels))


@dataclass
class D0Fit:
    """The D0 a cell maps with (stage 2): the fixed grid, or the Siamese stage's pick."""

    D0: Tensor
    learned: MetricLearningResult | None = None


@dataclass
class MappedShapes:
    """Cold images of every shape at one D0 (stage 3).

    Attributes:
        images: (S,K,k,k) in dataset order.
        D0: (M,M) the metric they were mapped at.
        hits, solved: Γ cache hits and fresh solves.
        seconds: wall time; seconds_per_solve: per fresh solve (batched, no grad).
        gw_timings: the paper's timing paragraph per shape (gw_initial_s, gw_step_s, gw_grad_s).
    """

    images: Tensor
    D0: Tensor
    hits: int
    solved: int
    seconds: float
    seconds_per_solve: float
    gw_timings: dict = field(default_factory=dict)


@dataclass
class Classification:
    """The trained CNN (stage 4), and the maps it is evaluated on (re-mapped after an end-to-end
    fine-tuning, else the stage-3 maps)."""

    result: ClassifierResult
    maps: MappedShapes
    finetune: FinetuneResult | None = None


@dataclass
class PerShape:
    """Each evaluation shape's outcome (the rows of ``predictions.csv``; S shapes).

    Attributes:
        shape_ids: (S,) the shapes' dataset ids, in the evaluation split's order.
        labels, predictions: (S,) true and predicted class indices.
        ap: (S,) each shape's average precision as a retrieval query (NaN where its class has
            no other evaluation shape); their mean is the mAP.
    """

    shape_ids: list[str]
    labels: np.ndarray
    predictions: np.ndarray
    ap: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.shape_ids)
        if not (len(self.labels) == len(self.predictions) == len(self.ap) == n):
            raise ValueError(f"per-shape arrays of different lengths: {n} ids, "
                             f"{len(self.labels)} labels, {len(self.predictions)} predictions, "
                             f"{len(self.ap)} APs")


@dataclass
class Evaluation:
    """Test figures (stage 5).

    Attributes:
        test_accuracy, test_map: accuracy and retrieval mAP on the evaluation split.
        train_accuracy: accuracy on the training images (eval mode); None for the baseline.
        confusion: (C,C) test confusion matrix (rows true).
        n_train, n_test: shape counts.
        extra: further scalars of the method (the baseline's feature count).
        per_shape: each evaluation shape's prediction and query AP (None: not recorded).
    """

    test_accuracy: float
    test_map: float
    train_accuracy: float | None
    confusion: np.ndarray
    n_train: int
    n_test: int
    extra: dict = field(default_factory=dict)
    per_shape: PerShape | None = None


@dataclass
class CellResult:
    """The stages' results, and the files written. ``metrics``, ``timings`` and ``history``
    are the flat views that tracking and the reports read (one name per figure)."""

    data: CellData
    evaluation: Evaluation
    d0: D0Fit | None = None
    classification: Classification | None = None
    baseline_s: float | None = None
    total_s: float = 0.0
    artifacts: dict = field(default_factory=dict)

    @property
    def class_names(self) -> list[str]:
        return self.data.class_names

    @property
    def skipped(self) -> list[tuple[str, str]]:
        return self.data.skipped

    @property
    def confusion(self) -> np.ndarray:
        return self.evaluation.confusion

    @property
    def metrics(self) -> dict:
        ev = self.evaluation
        m = {"test_accuracy": ev.test_accuracy, "test_map": ev.test_map, "n_train": ev.n_train,
             "n_test": ev.n_test, "n_skipped": len(self.data.skipped),
             "n_repaired": len(self.data.repaired),
             "n_repairs_unrecorded": self.data.n_repairs_unrecorded, **ev.extra}
        if ev.train_accuracy is not None:
            m["train_accuracy"] = ev.train_accuracy
        if self.d0 is not None and self.d0.learned is not None:
            ml = self.d0.learned
            m.update(siamese_best_epoch=ml.best_epoch, siamese_margin=ml.margin,
                     siamese_val_cold_initial=ml.history[0].val_loss_cold,
                     siamese_val_cold_best=ml.history[ml.best_epoch].val_loss_cold,
                     siamese_train_warm_last=ml.history[-1].train_loss_warm,
                     siamese_val_cold_last=ml.history[-1].val_loss_cold,
                     siamese_val_warm_last=ml.history[-1].val_loss_warm)
        if self.classification is not None:
            m["maps_cached"] = self._first_maps.hits
            clf = self.classification.result
            if clf.val_accuracy:
                m.update(val_accuracy=max(clf.val_accuracy), classifier_best_epoch=clf.best_epoch,
                         n_val=self._n_val)
                if clf.val_loss:  # at the kept epoch: what a search minimises
                    m["val_loss"] = clf.val_loss[clf.best_epoch - 1]
        return m

    @property
    def timings(self) -> dict:
        t = {"preprocess_s": self.data.preprocess_s,
             "preprocess_prepared": float(self.data.n_prepared)}
        if self.baseline_s is not None:
            t["baseline_s"] = self.baseline_s
        if self.d0 is not None and self.d0.learned is not None:
            epochs = [h.seconds for h in self.d0.learned.history[1:]]
            t["siamese_epoch_s"] = float(np.median(epochs)) if epochs else 0.0
            t["siamese_total_s"] = float(sum(epochs))
        if self.classification is not None:
            maps = self._first_maps
            t["maps_s"] = maps.seconds
            if maps.solved:
                t["maps_solve_s"] = maps.seconds_per_solve
            t.update(maps.gw_timings)
            clf = self.classification.result
            t["classifier_epoch_s"] = float(np.median(clf.epoch_seconds))
            t["classifier_total_s"] = float(sum(clf.epoch_seconds))
            ft = self.classification.finetune
            if ft is not None:
                t["finetune_epoch_s"] = float(np.median(ft.epoch_seconds))
                t["finetune_gw_s"] = float(np.median(ft.gw_seconds))
        t["total_s"] = self.total_s
        return t

    @property
    def history(self) -> dict:
        h: dict = {}
        if self.d0 is not None and self.d0.learned is not None:
            h["siamese"] = [asdict(r) for r in self.d0.learned.history]
        if self.classification is not None:
            clf = self.classification.result
            h["classifier_loss"] = clf.losses
            h["classifier_train_accuracy"] = clf.train_accuracy
            if clf.val_accuracy:
                h["classifier_val_accuracy"] = clf.val_accuracy
                h["classifier_val_loss"] = clf.val_loss
            if self.classification.finetune is not None:
                h["finetune_loss"] = self.classification.finetune.losses
        return h

    # the stage-3 maps (before any fine-tuning), which the timings and cache figures describe
    _first_maps: MappedShapes = field(default=None, repr=False)  # type: ignore[assignment]
    _n_val: int = 0


# --- stage 1: data ------------------------------------------------------------------------------


def data_root(cfg: CellConfig) -> Path:
    """The folder the cell's shapes are read from: ``data.root``, else the dataset's folder
    under ``paths.data_dir`` (the synthetic set's under the cache)."""
    d = cfg.data
    if d.dataset == "synthetic":
        return synthetic_root(cfg)
    if d.root:
        return Path(d.root)
    return Path(cfg.paths.data_dir) / DATA_FOLDERS[d.dataset]


def index_records(cfg: CellConfig) -> list[ShapeRecord]:
    """The cell's dataset index (train and test records; "val" for a ModelNet fold or a
    ``data.val_fraction`` > 0, taken from the training records)."""
    records = _index_splits(cfg)
    if cfg.data.val_fraction > 0:
        records = mark_validation(records, cfg.data.val_fraction, cfg.seed)
    return records


def _index_splits(cfg: CellConfig) -> list[ShapeRecord]:
    d = cfg.data
    root = data_root(cfg)
    if d.dataset == "shrec":
        return index_shrec(root, split=d.split, seed=cfg.seed)
    if d.dataset == "modelnet":
        return _modelnet_records(root, cfg)
    if d.dataset == "folder":
        return index_folder(root, train_fraction=d.train_fraction, seed=cfg.seed)
    s = d.synthetic
    records = make_synthetic_dataset(root, n_classes=s.classes, n_per_class=s.per_class,
                                     n_train=s.train, layout=s.layout)
    if d.uses_folds:  # the ModelNet path: official split or a CV fold
        return _modelnet_records(root, cfg)
    return records


def synthetic_root(cfg: CellConfig) -> Path:
    """Where the synthetic set of ``data.synthetic`` is written (once) under the cache, or
    ``data.root`` when given (an existing synthetic set elsewhere)."""
    if cfg.data.root:
        return Path(cfg.data.root)
    s = cfg.data.synthetic
    return Path(cfg.paths.cache_dir) / "synthetic" / (
        f"{s.layout}_c{s.classes}_n{s.per_class}_t{s.train}")


def subset_per_class(records: list[ShapeRecord], split: str, k: int) -> list[ShapeRecord]:
    """Keep at most ``k`` records of each class in ``split`` (0: all), drawn with SUBSET_SEED;
    the other splits are untouched and the order is kept."""
    if k <= 0:
        return records
    rng = np.random.default_rng(SUBSET_SEED)
    keep: set[int] = set()
    for c in sorted({r.label for r in records}):
        pos = [i for i, r in enumerate(records) if r.label == c and r.split == split]
        keep.update(pos if len(pos) <= k else rng.choice(pos, size=k, replace=False).tolist())
    return [r for i, r in enumerate(records) if r.split != split or i in keep]


def mark_validation(records: list[ShapeRecord], fraction: float, seed: int
                    ) -> list[ShapeRecord]:
    """A stratified, seeded share of the train records becomes "val": of each class's ``n``
    training records, ``round(fraction * n)`` clipped to [1, n - 1] (every class keeps shapes
    on both sides). The test records and the order are kept.

    Raises:
        DatasetError: a class has fewer than 2 training records.
    """
    rng = np.random.default_rng(seed)
    val: set[int] = set()
    for c in sorted({r.label for r in records}):
        pos = [i for i, r in enumerate(records) if r.label == c and r.split == "train"]
        if len(pos) < 2:
            raise DatasetError(f"data.val_fraction: class {c} has {len(pos)} training shapes; "
                               "a validation split needs at least 2")
        k = min(max(1, round(fraction * len(pos))), len(pos) - 1)
        val.update(rng.choice(pos, size=k, replace=False).tolist())
    return [dataclasses.replace(r, split="val") if i in val else r
            for i, r in enumerate(records)]


def _modelnet_records(root: Path, cfg: CellConfig) -> list[ShapeRecord]:
    """The official split, shrunk per class if asked, then the CV fold marked (ModelNet, §5)."""
    d = cfg.data
    records = index_modelnet(root)
    records = subset_per_class(records, "train", d.train_per_class)
    records = subset_per_class(records, "test", d.test_per_class)
    if d.fold is None:
        return records
    return mark_fold(records, d.fold, d.n_folds, cfg.seed)


def _used_splits(cfg: CellConfig) -> tuple[str, ...]:
    return ("train", cfg.eval_split) + ((cfg.select_split,) if cfg.select_split else ())


def shape_settings(cfg: CellConfig) -> dict:
    """The shape cache's settings of a cell (its entries' keys): those of
    :func:`prepare_cell_data` and :func:`~gwcnn_repro.data.shapes_to_prepare` alike."""
    return {"n_points": cfg.data.n_points, "distance": cfg.distance.kind,
            "features": tuple(cfg.features.prepare), "cache_dir": cfg.paths.shapes}


def prepare_cell_data(cfg: CellConfig, hooks=None) -> CellData:
    """Stage 1: index the dataset, prepare every shape once through the shared shape cache
    (every feature of the set, so Table 3's ablation shares one preprocessing), fit the
    normaliser on the training split, take the cell's channels, and the initial D0.
    ``hooks``: progress lines while shapes are prepared (``CellHooks.within``; a ModelNet40
    cold cache is hours of it).

    Raises:
        SettingError: a bad setting; DatasetError: the dataset is missing or a split is empty.
    """
    from gwcnn_repro.geometry import FeatureNormalizer

    cfg.validate()
    res = cfg.resources
    records = index_records(cfg)
    _check_splits(records, _used_splits(cfg), "the index")
    t0 = time.perf_counter()
    prepared = None if hooks is None else (
        lambda k, n: hooks.within("preprocess", k, n, "shape"))
    ds, skipped = prepare_lazy_dataset(
        records, **shape_settings(cfg), n_jobs=res.n_jobs, progress=res.progress,
        dense_d=cfg.data.dense_d, on_prepared=prepared,
    )
    seconds = time.perf_counter() - t0
    n_prepared = ds.n_prepared
    repaired, unrecorded = shape_repairs(ds)
    if repaired:
        log.info("%d of %d meshes were repaired on loading (metrics.json: repaired)",
                 len(repaired), len(ds))
    names = class_names_of(records)
    _check_splits(ds.records, _used_splits(cfg), "the shapes left after skipping bad meshes",
                  names)
    ds = ds.with_normalizer(ds.fit_normalizer("train",
                                              FeatureNormalizer(clip=cfg.features.normalize)))
    if cfg.solver.d_rank is not None and cfg.model.kind == "gwcnn":
        # D in factored form from the cache's eigenpairs (solver.d_rank); batches then carry
        # both, and the layer is handed the factors (ShapeBatch.metric).
        # Without the dense D (data.dense_d false) the items carry the factors alone.
        ds = ds.with_factors(cfg.solver.d_rank, cfg.solver.d_rank_tol, keep_D=cfg.data.dense_d)
    return CellData(
        data=ChannelSubset(ds, cfg.features.channels), class_names=names,
        skipped=[(s.path, s.reason) for s in skipped],
        D0_init=make_grid_metric(cfg.grid.size, cfg.grid.initial), preprocess_s=seconds,
        n_prepared=n_prepared, repaired=repaired, n_repairs_unrecorded=unrecorded,
    )


def _check_splits(records, splits, what: str, names: list[str] | None = None) -> None:
    """Every class must have shapes in every split we train or evaluate on."""
    names = names or class_names_of(records)
    for split in splits:
        present = {r.label for r in records if r.split == split}
        missing = [names[c] for c in range(len(names)) if c not in present]
        if missing:
            raise DatasetError(
                f"data.split: split {split!r} of {what} has no shapes of classes {missing}"
            )


def check_retrieval(data: CellData, split: str) -> None:
    """The evaluation split must have a class with two shapes, or its retrieval mAP has no
    query: :func:`~gwcnn_repro.evaluation.retrieval_map` would fail at the end of the cell,
    after hours of training, instead of before it. (A benchmark that stops before the
    evaluation does not call this.)"""
    counts = np.bincount(data.labels[data.mask(split)].astype(np.int64))
    if counts.size and counts.max() < 2:
        raise DatasetError(
            f"data: the {split!r} split has at most one shape per class "
            f"({int((counts > 0).sum())} classes), so its retrieval mAP has no query; keep at "
            "least 2 shapes of some class (data.test_per_class)")


# --- stage 2: D0 --------------------------------------------------------------------------------


def fit_d0(data: CellData, cfg: CellConfig, out_dir: Path | None = None,
           hooks=None) -> D0Fit:
    """Stage 2: the initial grid for a fixed cell; for a learned one, the Siamese stage on the
    training split (D0 selected on cold validation maps), saved under ``out_dir``. ``hooks``
    (:class:`~gwcnn_repro.train.checkpoint.CellHooks`): live metrics, checkpoints, stops."""
    if cfg.grid.kind != "learned":
        return D0Fit(D0=data.D0_init)
    r = cfg.resources
    ml = learn_metric(data.train, cfg.metric_learning, cfg.solver, data.D0_init, seed=cfg.seed,
                      device=r.device, progress=r.progress, hooks=hooks)
    return D0Fit(D0=ml.D0, learned=ml)


# --- stage 3: maps ------------------------------------------------------------------------------


def map_shapes(data: CellData, D0: Tensor, cfg: CellConfig, timings: bool = True,
               hooks=None, gamma_dir: str | Path | None = None) -> MappedShapes:
    """Stage 3: cold maps of every shape (train and test alike) at D0, through the Γ cache
    (``gamma_dir``: the run's own folder, which keeps only the images; default the shared
    ``paths.gamma``, which keeps each Γ); with ``timings``, also the paper's three
    per-shape GW timings on a few training shapes. With ``hooks``, every shape read is a safe
    point: a stop there loses nothing (each solved Γ is in the cache already)."""
    r = cfg.resources
    t0 = time.perf_counter()
    ds = data.data
    if hooks is not None:
        ds = _Watched(ds, lambda k: hooks.safe_point("maps", 0, f"item{k}"))
    solved = None if hooks is None else (lambda k, n: hooks.within("maps", k, n, "map"))
    with hooks.guarded("maps") if hooks is not None else contextlib.nullcontext():
        images, info = map_images(ds, D0, cfg.solver, device=r.device,
                                  cache_dir=gamma_dir or cfg.paths.gamma, progress=r.progress,
                                  keep="gamma" if gamma_dir is None else "images",
                                  on_solved=solved)
    maps = MappedShapes(images=images, D0=D0, hits=info["hits"], solved=info["solved"],
                        seconds=time.perf_counter() - t0,
                        seconds_per_solve=info["seconds_per_solve"])
    if timings:
        maps.gw_timings = gw_timings(data.train, D0, cfg)
    return maps


def run_gamma_dir(d0: D0Fit, hooks) -> Path | None:
    """Where a run keeps its maps: a learned D0 is the run's own (no other run has it), so with
    a checkpoint folder its maps' images stay there (12 KB a shape), a resume reads them, and
    they go when the run FINISHES with the folder; None (the shared Γ cache) for a fixed grid,
    which every seed and cell on it shares. At paper size the shared cache would otherwise keep
    a 2 MB Γ a shape per learned run for good: 25 GB per ModelNet40 fold."""
    if d0.learned is None or hooks is None:
        return None
    return hooks.scratch_dir("gamma")


class _Watched:
    """A dataset whose every item read first calls ``at(k)`` (k: the reads so far)."""

    def __init__(self, ds, at):
        self.ds, self.at, self.reads = ds, at, 0

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int):
        self.at(self.reads)
        self.reads += 1
        return self.ds[i]

    def __getattr__(self, name: str):
        return getattr(self.ds, name)


def gw_timings(ds, D0: Tensor, cfg: CellConfig, n_shapes: int = 4) -> dict:
    """Seconds per shape, at D0, on a batch of ``n_shapes``: a cold solve (``gw_initial_s``),
    then a warm step from it (``gw_step_s``) and its backward (``gw_grad_s``): the three figures
    of the paper's timing paragraph (§5)."""
    from gwcnn_repro.data.dataset import collate_shapes
    from gwcnn_repro.gw import LearnableMetric, MetricAlignment

    device = cfg.resources.device
    layer = MetricAlignment(cfg.solver, metric=LearnableMetric(D0.clone())).to(device)
    b = collate_shapes([ds[i] for i in range(min(n_shapes, len(ds)))]).to(device)

    def now() -> float:  # CUDA runs asynchronously: wait for the work before reading the clock
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter()

    # A fixed D0's factors (solver.d0_rank) are made once per D0 for every shape it maps: made
    # here, before the clock (a dense D0 only moves to the device).
    with torch.no_grad():
        layer._grid_metric(b.mu.dtype, b.mu.device)
    tc = now()
    with torch.no_grad():
        layer(b.metric, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask,
              fingerprints=b.keys)
    t0 = now()
    img = layer(b.metric, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask,
                fingerprints=b.keys)
    t1 = now()
    (img**2).sum().backward()
    t2 = now()
    n = len(b)
    return {"gw_initial_s": (t0 - tc) / n, "gw_step_s": (t1 - t0) / n, "gw_grad_s": (t2 - t1) / n}


# --- stage 4: classifier ------------------------------------------------------------------------


def classify(data: CellData, maps: MappedShapes, cfg: CellConfig,
             hooks=None) -> Classification:
    """Stage 4: the CNN on the training images at a fixed D0 (the held-out ModelNet fold
    selects its epoch); then, if asked, CNN and D0 end to end and cold maps at the new D0.
    ``hooks``: the CNN's live metrics, checkpoints and stops (not the fine-tuning's)."""
    r = cfg.resources
    labels, tr = data.labels, data.mask("train")
    val = None
    if cfg.select_split:
        va = data.mask(cfg.select_split)
        val = (maps.images[va], labels[va])
    clf = train_classifier(maps.images[tr], labels[tr], len(data.class_names), cfg.trainer,
                           cfg.model, seed=cfg.seed, device=r.device, progress=r.progress,
                           val=val, hooks=hooks)
    if cfg.trainer.finetune_epochs == 0:
        return Classification(result=clf, maps=maps)
    from gwcnn_repro.gw import LearnableMetric, MetricAlignment
    from gwcnn_repro.train.classifier import finetune_end_to_end

    layer = MetricAlignment(cfg.solver, metric=LearnableMetric(maps.D0.clone())).to(r.device)
    ft = finetune_end_to_end(clf.model, layer, data.train, cfg.trainer,
                             epochs=cfg.trainer.finetune_epochs, lr=cfg.trainer.finetune_lr,
                             seed=cfg.seed, progress=r.progress)
    D0 = layer.metric().detach().cpu()
    return Classification(result=clf, maps=map_shapes(data, D0, cfg, timings=False), finetune=ft)


# --- stage 5: evaluation ------------------------------------------------------------------------


def evaluate(data: CellData, clf: Classification, cfg: CellConfig) -> Evaluation:
    """Stage 5: accuracy and confusion on the evaluation split, retrieval mAP on the CNN's
    penultimate descriptors, and the training accuracy (eval mode)."""
    from gwcnn_repro.evaluation import confusion_matrix, mean_ap, retrieval_ap

    images, labels = clf.maps.images, data.labels
    tr, te = data.mask("train"), data.mask(cfg.eval_split)
    pred, desc = predict(clf.result.model, images[te])
    pred, y_te = pred.numpy(), labels[te]
    ap = retrieval_ap(desc.numpy(), y_te)
    return Evaluation(
        test_accuracy=float((pred == y_te).mean()),
        test_map=mean_ap(ap),
        train_accuracy=float((predict(clf.result.model, images[tr])[0].numpy()
                              == labels[tr]).mean()),
        confusion=confusion_matrix(pred, y_te, len(data.class_names)),
        n_train=int(tr.sum()), n_test=int(te.sum()),
        per_shape=PerShape([r.shape_id for r, t in zip(data.data.records, te, strict=True)
                            if t], y_te, pred, ap),
    )


def classify_histogram(data: CellData, cfg: CellConfig) -> tuple[Evaluation, float]:
    """The no-map baseline on the cell's data (stages 2-5 at once): the same shapes, splits and
    normalised descriptors as the GWCNN cells, but no Γ; the standardised histogram vectors
    stand in for the CNN's penultimate layer in the retrieval mAP. Returns the evaluation and
    its wall time."""
    from gwcnn_repro.baseline import run_histogram_baseline
    from gwcnn_repro.evaluation import confusion_matrix

    t0 = time.perf_counter()
    train = data.train
    test = data.data.split(cfg.eval_split)
    b = run_histogram_baseline(train, test, bins=cfg.model.bins,
                               C=cfg.model.C, seed=cfg.seed, progress=cfg.resources.progress)
    ev = Evaluation(
        test_accuracy=float(b.accuracy), test_map=float(b.retrieval_map), train_accuracy=None,
        confusion=confusion_matrix(b.predictions, b.labels, len(data.class_names)),
        n_train=int(len(train.labels)), n_test=int(len(b.labels)),
        extra={"histogram_features": int(b.model.n_features)},
        per_shape=PerShape([r.shape_id for r in test.records], b.labels, b.predictions,
                           b.query_ap),
    )
    return ev, time.perf_counter() - t0


# --- the chain ----------------------------------------------------------------------------------


def run_cell(cfg: CellConfig, hooks=None) -> CellResult:
    """Run one cell: the five stages, then the artifacts under ``cfg.paths.output_dir``.

    Args:
        hooks: a :class:`~gwcnn_repro.train.checkpoint.CellHooks` (the CLI's): every epoch's
            metrics as it ends, checkpoints of the Siamese stage and the classifier (a cell
            with some resumes from them), stops at safe points. None: none of that.

    Raises:
        SettingError: a bad setting (names it).
        DatasetError: the dataset is missing, a split is empty, or the evaluation split has
            no class with two shapes (:func:`check_retrieval`).
        Preempted: a signal stopped it at a safe point (its state is checkpointed).
    """
    t_start = time.perf_counter()
    out = Path(cfg.paths.output_dir) if cfg.paths.output_dir else None
    data = prepare_cell_data(cfg, hooks=hooks)
    check_retrieval(data, cfg.eval_split)
    if cfg.model.kind == "histogram":
        ev, seconds = classify_histogram(data, cfg)
        res = CellResult(data=data, evaluation=ev, baseline_s=seconds)
    else:
        d0 = fit_d0(data, cfg, hooks=hooks)
        maps = map_shapes(data, d0.D0, cfg, hooks=hooks, gamma_dir=run_gamma_dir(d0, hooks))
        clf = classify(data, maps, cfg, hooks=hooks)
        res = CellResult(data=data, evaluation=evaluate(data, clf, cfg), d0=d0,
                         classification=clf, _first_maps=maps,
                         _n_val=int(data.mask(cfg.select_split).sum()) if cfg.select_split
                         else 0)
    if out is not None:
        from gwcnn_repro.train.artifacts import write_artifacts

        out.mkdir(parents=True, exist_ok=True)
        res.artifacts.update(write_artifacts(out, cfg, res))
    res.total_s = time.perf_counter() - t_start
    if out is not None:
        write_metrics(out, res)
    return res


def write_metrics(out: Path, res: CellResult) -> None:
    """``metrics.json``: the cell's metrics, timings, skipped shapes and repaired meshes."""
    (out / "metrics.json").write_text(json.dumps(
        {"metrics": res.metrics, "timings": res.timings, "skipped": res.skipped,
         "repaired": res.data.repaired}, indent=2))
    res.artifacts["metrics"] = str(out / "metrics.json")
