"""One cell of the paper's tables, end to end: data → D0 → cold maps → CNN → metrics.

Shape legend: S shapes, K channels, k grid side, M = k·k cells, H descriptor width.

:func:`run_cell` is a pure function of a :class:`CellConfig` (plain values, no globals), so a
Hydra app or a script can drive it. The stages:

1. index the dataset and prepare every shape once, through the shared shape cache (every
   feature of the set is computed, and a cell's channel subset is taken afterwards, so the
   feature ablation of Table 3 shares one preprocessing);
2. fit the descriptor normaliser on the training split;
3. D0: a fixed grid ("distorted", "regular"), or learned by the Siamese stage ("learned");
4. cold maps of *every* shape at that D0 through the Γ cache (train and test alike);
5. the classifier on the training images (optionally all 8 D4 copies of each), fixed D0;
6. test accuracy, confusion matrix, retrieval mAP on the penultimate descriptors, and tSNEs of
   the mapped descriptors.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gwcnn_repro.data import (
    index_folder,
    index_modelnet,
    index_shrec,
    make_synthetic_dataset,
    prepare_lazy_dataset,
)
from gwcnn_repro.data.dataset import ShapeDataset, ShapeItem
from gwcnn_repro.data.modelnet import mark_fold
from gwcnn_repro.data.records import ShapeRecord, class_names_of
from gwcnn_repro.data.synthetic import LAYOUTS
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.gw import make_grid_metric
from gwcnn_repro.settings import cache_root, data_root
from gwcnn_repro.train.classifier import ClassifierConfig, predict, train_classifier
from gwcnn_repro.train.mapping import MapSettings, map_images
from gwcnn_repro.train.metric_learning import (
    ConfigError,
    MetricLearningConfig,
    learn_metric,
)

log = logging.getLogger(__name__)

GRIDS = ("learned", "distorted", "regular")
#: "gwcnn": the GW map and the CNN; "histogram": no map at all, the no-map baseline of
#: gwcnn_repro.baseline (histograms of the descriptors and of D, logistic regression).
METHODS = ("gwcnn", "histogram")
DATASETS = ("shrec", "modelnet", "synthetic", "folder")


@dataclass
class CellConfig:
    """Everything that defines one result (one cell × seed of a table).

    Attributes:
        dataset: "shrec" (SHREC'11 under ``root``, default ``$GWCNN_DATA/shrec_16``),
            "modelnet" (``<root>/<class>/{train,test}/*.{off,npy}``: meshes or point clouds,
            default ``$GWCNN_DATA/modelnet10``), "synthetic" (the project's articulated shapes,
            written under the cache in the ``synthetic_layout``) or "folder" (any
            ``<root>/<class>/**/*.{obj,off,ply}`` tree, :func:`gwcnn_repro.data.index_folder`;
            ``root`` is required).
        root: dataset folder; None for the default.
        split: SHREC'11 split "16" (the folders) or "10" (seeded 10/10).
        fold: ModelNet (and the synthetic ModelNet layouts) only: None trains on the whole
            official train split; k in [0, n_folds) holds out the k-th stratified fold of it,
            which selects the classifier's epoch (5-fold cross-validation, §5). Either way the
            cell reports on the official test split, as the compared methods do.
        n_folds: number of cross-validation folds.
        train_fraction: "folder" only: the share of each class drawn as training shapes.
        train_per_class, test_per_class: ModelNet only: keep at most this many shapes of each
            class from the official train / test split (0: all), drawn once with SUBSET_SEED;
            the settings that fit a 2-core machine (``profile=fast``).
        seed: the cell's seed: the 10/10 or folder split draw, the Siamese pairings and the
            CNN.
        n_points: points per shape (paper: about 1000).
        distance: "geodesic" or "euclidean".
        prepare_features: the descriptors computed for every shape (shared cache).
        features: the channels this cell uses, a subset of ``prepare_features``.
        normalize: the normaliser's clip mode ("quantile", "rank", "none").
        grid: "learned", "distorted" or "regular".
        grid_size, alpha, n_iter_cold: the layer (paper: 32, 0.005, 50).
        metric_learning: the Siamese stage (used when ``grid == "learned"``).
        classifier: the CNN stage (``augment_d4`` for Table 2's augmented row).
        finetune_epochs: after the CNN, train CNN and D0 together through the GW layer for this
            many epochs (0: no; the paper found it slow), then re-map every shape cold at the
            fine-tuned D0 and evaluate on those images.
        finetune_lr: its Adam step size.
        synthetic_classes, synthetic_per_class, synthetic_train: the synthetic set's size.
        synthetic_layout: "shrec" (indexed by ``index_shrec``, split "16") or "modelnet"
            (indexed by ``index_modelnet`` with ``fold`` / ``n_folds``), the stand-in for the
            cell's real dataset.
        method: "gwcnn", or "histogram" for the no-map baseline (Table 1's extra rows): the
            grid, Siamese and CNN settings are then unused.
        baseline_bins, baseline_C: the baseline's bins per histogram and the inverse L2
            strength of its logistic regression.
        n_jobs: preprocessing workers.
        device: "cpu" or "cuda" for the GW solves and the networks.
        out_dir: where artifacts go (None: no files).
        progress: tqdm bars.
    """

    dataset: str = "shrec"
    root: str | None = None
    split: str = "10"
    fold: int | None = None
    n_folds: int = 5
    train_fraction: float = 0.5
    train_per_class: int = 0
    test_per_class: int = 0
    seed: int = 0
    n_points: int = 1000
    distance: str = "geodesic"
    prepare_features: tuple[str, ...] = ("gc", "cf", "wks")
    features: tuple[str, ...] = ("gc", "cf", "wks")
    normalize: str = "quantile"
    grid: str = "learned"
    grid_size: int = 32
    alpha: float = 0.005
    n_iter_cold: int = 50
    metric_learning: MetricLearningConfig = field(default_factory=MetricLearningConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    finetune_epochs: int = 0
    finetune_lr: float = 1e-4
    synthetic_classes: int = 5
    synthetic_per_class: int = 10
    synthetic_train: int = 6
    synthetic_layout: str = "shrec"
    method: str = "gwcnn"
    baseline_bins: int = 32
    baseline_C: float = 1.0
    n_jobs: int = 2
    device: str = "cpu"
    out_dir: str | None = None
    progress: bool = True

    def validate(self) -> None:
        if self.dataset not in DATASETS:
            raise ConfigError(f"data.dataset must be one of {DATASETS}, got {self.dataset!r}")
        if self.dataset == "folder" and not self.root:
            raise ConfigError("data.root must name the folder of data=folder (<class>/*.off ...)")
        if not 0.0 < self.train_fraction < 1.0:
            raise ConfigError(f"data.train_fraction must be in (0, 1), got {self.train_fraction}")
        for name in ("train_per_class", "test_per_class"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"data.{name} must be an integer >= 0 (0: all), got {v!r}")
        if self.synthetic_layout not in LAYOUTS:
            raise ConfigError(
                f"data.synthetic.layout must be one of {LAYOUTS}, got {self.synthetic_layout!r}"
            )
        if self.grid not in GRIDS:
            raise ConfigError(f"grid.kind must be one of {GRIDS}, got {self.grid!r}")
        if self.method not in METHODS:
            raise ConfigError(f"model.kind must be one of {METHODS}, got {self.method!r}")
        if self.method == "histogram" and (self.baseline_bins < 2 or not self.baseline_C > 0):
            raise ConfigError(
                f"model.bins must be >= 2 and model.C > 0, got {self.baseline_bins}, "
                f"{self.baseline_C}"
            )
        unknown = [f for f in self.features if f not in self.prepare_features]
        if unknown or not self.features:
            raise ConfigError(
                f"features {list(self.features)} must be a non-empty subset of the prepared "
                f"features {list(self.prepare_features)} (unknown: {unknown})"
            )
        from gwcnn_repro.geometry.descriptors import FEATURES

        bad = [f for f in self.prepare_features if f not in FEATURES]
        if bad:
            raise ConfigError(f"features: unknown feature names {bad}; known: {sorted(FEATURES)}")

    @property
    def uses_folds(self) -> bool:
        """ModelNet (or its synthetic layouts): the official split and 5-fold CV of its train."""
        return self.dataset == "modelnet" or (
            self.dataset == "synthetic" and self.synthetic_layout.startswith("modelnet")
        )

    @property
    def eval_split(self) -> str:
        """The split the cell reports on: always the official "test" split."""
        return "test"

    @property
    def select_split(self) -> str | None:
        """"val" for a ModelNet fold (the held-out fold selects the classifier epoch, §5's
        5-fold cross-validation; the test split is never seen), else None."""
        return "val" if self.uses_folds and self.fold is not None else None


@dataclass
class CellResult:
    """Figures and artifacts of one cell.

    Attributes:
        metrics: test_accuracy, test_map, train_accuracy, n_train, n_test, n_skipped, ...
        timings: seconds: preprocess_s, gw_initial_s (one cold solve per shape), gw_step_s and
            gw_grad_s (one warm Siamese step per shape, forward and backward), maps_s (all the
            cold maps; maps_solve_s per solved shape when some missed the cache), siamese
            epochs, classifier epochs, total_s.
        history: per-epoch curves (Siamese losses, classifier loss and accuracy).
        skipped: (path, reason) of the shapes left out.
        artifacts: name -> path of the files written under ``out_dir``.
        class_names: the classes, by label.
        confusion: (C,C) test confusion matrix (rows true).
    """

    metrics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    artifacts: dict = field(default_factory=dict)
    class_names: list[str] = field(default_factory=list)
    confusion: np.ndarray | None = None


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


def index_records(cfg: CellConfig) -> list[ShapeRecord]:
    """The cell's dataset index (train and test records; "val" for a ModelNet fold)."""
    if cfg.dataset == "shrec":
        root = Path(cfg.root) if cfg.root else data_root() / "shrec_16"
        return index_shrec(root, split=cfg.split, seed=cfg.seed)
    if cfg.dataset == "modelnet":
        root = Path(cfg.root) if cfg.root else data_root() / "modelnet10"
        return _modelnet_records(root, cfg)
    if cfg.dataset == "folder":
        if not cfg.root:
            raise ConfigError("data.root must name the folder of data=folder")
        return index_folder(cfg.root, train_fraction=cfg.train_fraction, seed=cfg.seed)
    root = Path(cfg.root) if cfg.root else cache_root() / "synthetic" / (
        f"{cfg.synthetic_layout}_c{cfg.synthetic_classes}_n{cfg.synthetic_per_class}"
        f"_t{cfg.synthetic_train}"
    )
    records = make_synthetic_dataset(
        root, n_classes=cfg.synthetic_classes, n_per_class=cfg.synthetic_per_class,
        n_train=cfg.synthetic_train, layout=cfg.synthetic_layout,
    )
    if cfg.uses_folds:  # the ModelNet path: official split or a CV fold
        return _modelnet_records(root, cfg)
    return records


#: Seed of the per-class subset draw (``train_per_class`` / ``test_per_class``): fixed, so that
#: every fold, seed and cell of one dataset sees the same shapes (and shares their cache).
SUBSET_SEED = 0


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


def _modelnet_records(root: Path, cfg: CellConfig) -> list[ShapeRecord]:
    """The official split, shrunk per class if asked, then the CV fold marked (ModelNet, §5)."""
    records = index_modelnet(root)
    records = subset_per_class(records, "train", cfg.train_per_class)
    records = subset_per_class(records, "test", cfg.test_per_class)
    if cfg.fold is None:
        return records
    return mark_fold(records, cfg.fold, cfg.n_folds, cfg.seed)


def _gw_timings(ds, D0: torch.Tensor, cfg: CellConfig, n_shapes: int = 4) -> dict:
    """Seconds per shape, at D0, on a batch of ``n_shapes``: a cold ``n_iter_cold`` solve
    (``gw_initial_s``), then a warm step from it (``gw_step_s``) and its backward
    (``gw_grad_s``): the three figures of the paper's timing paragraph (§5)."""
    from gwcnn_repro.data.dataset import collate_shapes
    from gwcnn_repro.gw import MetricAlignment
    from gwcnn_repro.gw.grid import LearnableMetric

    layer = MetricAlignment(
        alpha=cfg.alpha, n_iter_cold=cfg.n_iter_cold, n_iter=cfg.metric_learning.n_iter,
        metric=LearnableMetric(D0.clone()),
    ).to(cfg.device)
    b = collate_shapes([ds[i] for i in range(min(n_shapes, len(ds)))]).to(cfg.device)
    tc = time.perf_counter()
    with torch.no_grad():
        layer(b.D, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask, fingerprints=b.keys)
    t0 = time.perf_counter()
    img = layer(b.D, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask, fingerprints=b.keys)
    t1 = time.perf_counter()
    (img**2).sum().backward()
    t2 = time.perf_counter()
    n = len(b)
    return {"gw_initial_s": (t0 - tc) / n, "gw_step_s": (t1 - t0) / n, "gw_grad_s": (t2 - t1) / n}


def run_cell(cfg: CellConfig) -> CellResult:
    """Run one cell; see the module docstring for the stages.

    Raises:
        ConfigError: a bad setting (names it).
        DatasetError: the dataset is missing or a split is empty.
    """
    from gwcnn_repro.evaluation import confusion_matrix, retrieval_map
    from gwcnn_repro.geometry import FeatureNormalizer

    cfg.validate()
    t_start = time.perf_counter()
    res = CellResult()
    out = Path(cfg.out_dir) if cfg.out_dir else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)

    records = index_records(cfg)
    eval_split = cfg.eval_split
    used_splits = ("train", eval_split) + ((cfg.select_split,) if cfg.select_split else ())
    _check_splits(records, used_splits, "the index")
    t0 = time.perf_counter()
    ds, skipped = prepare_lazy_dataset(
        records, n_points=cfg.n_points, distance=cfg.distance,
        features=cfg.prepare_features, n_jobs=cfg.n_jobs, progress=cfg.progress,
    )
    res.timings["preprocess_s"] = time.perf_counter() - t0
    res.skipped = [(s.path, s.reason) for s in skipped]
    names = class_names_of(records)
    res.class_names = names
    _check_splits(ds.records, used_splits, "the shapes left after skipping bad meshes",
                  names)
    norm = ds.fit_normalizer("train", FeatureNormalizer(clip=cfg.normalize))
    ds = ds.with_normalizer(norm)
    channels = [cfg.prepare_features.index(f) for f in cfg.features]
    data = ChannelSubset(ds, channels)
    train = data.split("train")
    if cfg.method == "histogram":
        return _run_histogram_cell(cfg, res, data, train, names, out, t_start)

    D0_grid = make_grid_metric(cfg.grid_size, "regular" if cfg.grid == "regular" else "distorted")
    if cfg.grid == "learned":
        ml_cfg = dataclasses.replace(
            cfg.metric_learning, grid_size=cfg.grid_size, alpha=cfg.alpha,
            n_iter_cold=cfg.n_iter_cold, seed=cfg.seed, device=cfg.device,
            progress=cfg.progress,
        )
        ml = learn_metric(train, ml_cfg)
        D0 = ml.D0
        res.history["siamese"] = [asdict(h) for h in ml.history]
        res.metrics["siamese_best_epoch"] = ml.best_epoch
        res.metrics["siamese_margin"] = ml.margin
        res.metrics["siamese_val_cold_initial"] = ml.history[0].val_loss_cold
        res.metrics["siamese_val_cold_best"] = ml.history[ml.best_epoch].val_loss_cold
        res.metrics["siamese_train_warm_last"] = ml.history[-1].train_loss_warm
        res.metrics["siamese_val_cold_last"] = ml.history[-1].val_loss_cold
        res.metrics["siamese_val_warm_last"] = ml.history[-1].val_loss_warm
        epochs = [h.seconds for h in ml.history[1:]]
        res.timings["siamese_epoch_s"] = float(np.median(epochs)) if epochs else 0.0
        res.timings["siamese_total_s"] = float(sum(epochs))
        if out is not None:
            res.artifacts["d0"] = str(ml.save(out / "learned_D0.pt"))
    else:
        D0 = D0_grid

    settings = MapSettings(alpha=cfg.alpha, n_iter_cold=cfg.n_iter_cold, device=cfg.device)
    t0 = time.perf_counter()
    images, info = map_images(data, D0, settings, progress=cfg.progress)
    res.timings["maps_s"] = time.perf_counter() - t0
    if info["solved"]:
        res.timings["maps_solve_s"] = info["seconds_per_solve"]  # batched, no grad
    res.metrics["maps_cached"] = info["hits"]
    res.timings.update(_gw_timings(train, D0, cfg))

    split_of = np.array([r.split for r in data.records])
    labels = data.labels
    tr, te = split_of == "train", split_of == eval_split
    cls_cfg = dataclasses.replace(
        cfg.classifier, seed=cfg.seed, device=cfg.device, progress=cfg.progress
    )
    val = None
    if cfg.select_split:
        va = split_of == cfg.select_split
        val = (images[va], labels[va])
    clf = train_classifier(images[tr], labels[tr], len(names), cls_cfg, val=val)
    res.history["classifier_loss"] = clf.losses
    res.history["classifier_train_accuracy"] = clf.train_accuracy
    if val is not None:
        res.history["classifier_val_accuracy"] = clf.val_accuracy
        res.metrics["val_accuracy"] = max(clf.val_accuracy)
        res.metrics["classifier_best_epoch"] = clf.best_epoch
        res.metrics["n_val"] = int(va.sum())
    res.timings["classifier_epoch_s"] = float(np.median(clf.epoch_seconds))
    res.timings["classifier_total_s"] = float(sum(clf.epoch_seconds))
    if cfg.finetune_epochs > 0:
        from gwcnn_repro.gw import MetricAlignment
        from gwcnn_repro.gw.grid import LearnableMetric
        from gwcnn_repro.train.classifier import finetune_end_to_end

        layer = MetricAlignment(
            alpha=cfg.alpha, n_iter_cold=cfg.n_iter_cold, n_iter=cfg.metric_learning.n_iter,
            metric=LearnableMetric(D0.clone()),
        ).to(cfg.device)
        ft = finetune_end_to_end(clf.model, layer, train, epochs=cfg.finetune_epochs,
                                 lr=cfg.finetune_lr, seed=cfg.seed, progress=cfg.progress)
        res.history["finetune_loss"] = ft.losses
        res.timings["finetune_epoch_s"] = float(np.median(ft.epoch_seconds))
        res.timings["finetune_gw_s"] = float(np.median(ft.gw_seconds))
        D0 = layer.metric().detach().cpu()
        images, _ = map_images(data, D0, settings, progress=cfg.progress)
    pred, desc = predict(clf.model, images[te])
    y_te = labels[te]
    pred = pred.numpy()
    res.confusion = confusion_matrix(pred, y_te, len(names))
    res.metrics.update(
        test_accuracy=float((pred == y_te).mean()),
        test_map=float(retrieval_map(desc.numpy(), y_te)),
        train_accuracy=float(
            (predict(clf.model, images[tr])[0].numpy() == labels[tr]).mean()
        ),
        n_train=int(tr.sum()),
        n_test=int(te.sum()),
        n_skipped=len(skipped),
    )
    if out is not None:
        res.artifacts.update(_write_artifacts(out, cfg, res, images, labels, te, D0_grid, D0,
                                              data, settings))
        _write_metrics(out, res)
    res.timings["total_s"] = time.perf_counter() - t_start
    return res


def _write_metrics(out: Path, res: CellResult) -> None:
    """``metrics.json``: the cell's metrics, timings and skipped shapes."""
    (out / "metrics.json").write_text(json.dumps(
        {"metrics": res.metrics, "timings": res.timings, "skipped": res.skipped}, indent=2))
    res.artifacts["metrics"] = str(out / "metrics.json")


def _run_histogram_cell(cfg: CellConfig, res: CellResult, data: ChannelSubset,
                        train: ChannelSubset, names: list[str], out: Path | None,
                        t_start: float) -> CellResult:
    """The no-map baseline on the cell's data: the same shapes, splits and normalised
    descriptors as the GWCNN cells, but no Γ; the standardised histogram vectors stand in for
    the CNN's penultimate layer in the retrieval mAP."""
    from gwcnn_repro.baseline import run_histogram_baseline
    from gwcnn_repro.evaluation import confusion_matrix, plot_confusion

    t0 = time.perf_counter()
    b = run_histogram_baseline(train, data.split(cfg.eval_split),
                               bins=cfg.baseline_bins, C=cfg.baseline_C, seed=cfg.seed,
                               progress=cfg.progress)
    res.timings["baseline_s"] = time.perf_counter() - t0
    res.confusion = confusion_matrix(b.predictions, b.labels, len(names))
    res.metrics.update(
        test_accuracy=float(b.accuracy), test_map=float(b.retrieval_map),
        n_train=int(len(train.labels)), n_test=int(len(b.labels)),
        n_skipped=len(res.skipped), histogram_features=int(b.model.n_features),
    )
    if out is not None:
        res.artifacts["confusion"] = str(plot_confusion(
            res.confusion, names, out / "confusion.png",
            title=f"no-map baseline, split {cfg.split}: accuracy {100 * b.accuracy:.1f} %"))
        _write_metrics(out, res)
    res.timings["total_s"] = time.perf_counter() - t_start
    return res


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


def _write_artifacts(out, cfg, res, images, labels, te, D0_grid, D0, data, settings) -> dict:
    """tSNE of the mapped descriptors (fixed grid and, when learned, the learned metric), a grid
    of mapped images, the confusion matrix."""
    from gwcnn_repro.evaluation import plot_confusion, plot_image_grid, plot_tsne

    arts = {}
    names = res.class_names
    p = out / "confusion.png"
    plot_confusion(res.confusion, names, str(p),
                   title=f"test confusion, accuracy {res.metrics['test_accuracy']:.3f}")
    arts["confusion"] = str(p)
    p = out / "tsne_learned.png" if cfg.grid == "learned" else out / f"tsne_{cfg.grid}.png"
    what = f"{cfg.grid} D0"
    if cfg.grid == "learned":
        best = res.metrics["siamese_best_epoch"]
        what += f" (kept epoch {best}{': the initial grid' if best == 0 else ''})"
    plot_tsne(images.flatten(1).numpy(), labels, names, str(p),
              title=f"tSNE of the mapped descriptors, {what}")
    arts["tsne"] = str(p)
    if cfg.grid == "learned":
        grid_images, _ = map_images(data, D0_grid, settings, progress=False)
        p = out / "tsne_grid.png"
        plot_tsne(grid_images.flatten(1).numpy(), labels, names, str(p),
                  title="tSNE of the mapped descriptors, fixed distorted grid")
        arts["tsne_grid"] = str(p)
    # One test shape per class (up to 8 classes), all channels.
    idx = []
    te_idx = np.flatnonzero(te)
    for c in np.unique(labels[te_idx])[:8]:
        idx.append(int(te_idx[labels[te_idx] == c][0]))
    p = out / "mapped_images.png"
    plot_image_grid(images[idx].numpy(), [names[labels[i]] for i in idx], str(p),
                    channel_names=list(cfg.features))
    arts["images"] = str(p)
    return arts
