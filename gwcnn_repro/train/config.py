"""The typed config of one cell: one dataclass per Hydra group, with the group's keys.

    conf/data/*.yaml            -> DataConfig (synthetic: SyntheticConfig)
    conf/features/*.yaml        -> FeaturesConfig
    conf/distance/*.yaml        -> DistanceConfig
    conf/grid/*.yaml            -> GridConfig
    conf/solver/*.yaml          -> gwcnn_repro.gw.GWSettings
    conf/metric_learning/*.yaml -> MetricLearningConfig
    conf/model/*.yaml           -> ModelConfig
    conf/trainer/*.yaml         -> TrainerConfig
    conf/resources/*.yaml       -> ResourcesConfig
    conf/paths/*.yaml           -> PathsConfig

:class:`CellConfig` holds them and the seed: everything that defines one result (a cell x seed
of a table), and :meth:`CellConfig.result_dict` is what the run hash covers: all of it but the
resources and the paths, which cannot change a result (and the Siamese settings unless D0 is
learned). ``CellConfig.from_dict`` builds it from the composed config through
:func:`gwcnn_repro.config.from_dict`, which refuses unknown keys by name; :meth:`validate`
checks every field before any work and names the first bad one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from gwcnn_repro.config import from_dict, to_dict
from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw.settings import GWSettings

DATASETS = ("shrec", "modelnet", "synthetic", "folder")
SHREC_SPLITS = ("16", "10")
LAYOUTS = ("shrec", "modelnet", "modelnet_points")
DISTANCES = ("geodesic", "euclidean")
NORMALIZE = ("quantile", "rank", "none")
GRIDS = ("learned", "distorted", "regular")
GRID_INITS = ("distorted", "regular")
#: "gwcnn": the GW map and the CNN; "histogram": no map at all, the no-map baseline of
#: gwcnn_repro.baseline (histograms of the descriptors and of D, logistic regression).
METHODS = ("gwcnn", "histogram")
#: How each Siamese epoch pairs the training shapes (MetricLearningConfig.pairs).
PAIRINGS = ("permutation", "balanced")
#: How the Siamese stage runs and picks its D0 (MetricLearningConfig.protocol): "paper" is §4 as
#: written (warm starts, the smallest training loss), "cold" ours (cold validation maps).
PROTOCOLS = ("paper", "cold")
STORE_BACKINGS = ("memory", "disk")
DEVICES = ("cpu", "cuda")


def _fail(key: str, value: object, allowed: str) -> SettingError:
    return SettingError(f"{key}={value!r} is not allowed: {allowed}")


def _int_at_least(v: object, lo: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo


def _real(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_ints(obj: object, prefix: str, names: tuple[str, ...], lo: int) -> None:
    for name in names:
        v = getattr(obj, name)
        if not _int_at_least(v, lo):
            raise _fail(f"{prefix}.{name}", v, f"an integer >= {lo}")


def _check_choice(key: str, value: object, choices: tuple) -> None:
    if value not in choices:
        raise _fail(key, value, f"one of {list(choices)}")


@dataclass(frozen=True)
class SyntheticConfig:
    """The project's synthetic shapes (``data.synthetic``), the stand-in of the smoke profile.

    Attributes:
        classes, per_class, train: classes, poses per class, training poses per class.
        layout: "shrec" (read by index_shrec), "modelnet" (.off, index_modelnet) or
            "modelnet_points" (.npy point clouds).
    """

    classes: int = 3
    per_class: int = 6
    train: int = 4
    layout: str = "shrec"

    def validate(self, prefix: str = "data.synthetic") -> None:
        _check_ints(self, prefix, ("classes", "per_class", "train"), 1)
        if self.train >= self.per_class:
            raise _fail(f"{prefix}.train", self.train, f"fewer than per_class={self.per_class}")
        _check_choice(f"{prefix}.layout", self.layout, LAYOUTS)


@dataclass(frozen=True)
class DataConfig:
    """Which shapes, split how (``conf/data/``).

    Attributes:
        name: names the data in the run hash (a different folder needs a different name).
        dataset: "shrec", "modelnet", "synthetic" or "folder".
        root: the dataset folder (None: the dataset's folder under ``paths.data_dir``; never in
            the hash).
        split: SHREC'11 split "16" (the folders) or "10" (a seeded 10/10 draw per class).
        fold: ModelNet only: None trains on the whole official train split; k in [0, n_folds)
            holds out the k-th stratified fold of it, which selects the classifier's epoch.
        n_folds: cross-validation folds.
        n_points: points per shape (paper: about 1000).
        train_fraction: "folder" only: each class's share of training shapes.
        train_per_class, test_per_class: ModelNet only: at most this many shapes of each class
            of the official train / test split (0: all), drawn once with a fixed seed.
        val_fraction: > 0: this share of each class's training shapes (at least one, seeded
            by ``seed``) becomes the "val" split, which selects the classifier's epoch and is
            what a hyper-parameter search scores (conf/hparams_search/); the test split stays
            as it is. 0: no validation split. Not with a ModelNet fold (the fold is its "val").
        synthetic: the synthetic set (dataset "synthetic").
        dense_d: keep each shape's dense D in the shape cache and use it; False: the entries
            hold only D's eigenpairs (0.58 MB instead of 8.6 MB at n = 1000: ModelNet40's
            12,311 shapes need 7 GB, not 106) and whatever needs D (the no-map baseline's
            histogram of D, a figure) gets U·diag(s)·Uᵀ of every stored eigenpair (rank <= 128),
            from any entry, lean or not. A GWCNN cell then needs the factored solve
            (``solver.d_rank`` set).
    """

    name: str = "shrec"
    dataset: str = "shrec"
    root: str | None = None
    split: str = "16"
    fold: int | None = None
    n_folds: int = 5
    n_points: int = 1000
    train_fraction: float = 0.5
    train_per_class: int = 0
    test_per_class: int = 0
    val_fraction: float = 0.0
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    dense_d: bool = True

    def validate(self, prefix: str = "data") -> None:
        _check_choice(f"{prefix}.dataset", self.dataset, DATASETS)
        if self.dataset == "folder" and not self.root:
            raise _fail(f"{prefix}.root", self.root,
                        "the folder of data=folder (<class>/**/*.{obj,off,ply})")
        if self.dataset == "shrec":
            _check_choice(f"{prefix}.split", self.split, SHREC_SPLITS)
        _check_ints(self, prefix, ("n_points",), 3)
        _check_ints(self, prefix, ("n_folds",), 2)
        _check_ints(self, prefix, ("train_per_class", "test_per_class"), 0)
        if self.fold is not None and not (_int_at_least(self.fold, 0)
                                          and self.fold < self.n_folds):
            raise _fail(f"{prefix}.fold", self.fold, f"null or an integer in [0, {self.n_folds})")
        if not _real(self.train_fraction) or not 0.0 < self.train_fraction < 1.0:
            raise _fail(f"{prefix}.train_fraction", self.train_fraction, "a number in (0, 1)")
        if not _real(self.val_fraction) or not 0.0 <= self.val_fraction < 1.0:
            raise _fail(f"{prefix}.val_fraction", self.val_fraction, "a number in [0, 1)")
        if self.val_fraction > 0 and self.fold is not None:
            raise _fail(f"{prefix}.val_fraction", self.val_fraction,
                        f"0 with {prefix}.fold={self.fold} (the held-out fold is the validation "
                        "split)")
        if not isinstance(self.dense_d, bool):
            raise _fail(f"{prefix}.dense_d", self.dense_d, "true or false")
        self.synthetic.validate(f"{prefix}.synthetic")

    @property
    def uses_folds(self) -> bool:
        """ModelNet (or its synthetic layouts): the official split and 5-fold CV of its train."""
        return self.dataset == "modelnet" or (
            self.dataset == "synthetic" and self.synthetic.layout.startswith("modelnet"))


@dataclass(frozen=True)
class FeaturesConfig:
    """Descriptors (``conf/features/``): ``prepare`` is what every shape's preprocessing
    computes (shared by every feature ablation), ``use`` this cell's channels, ``normalize``
    the training-split normaliser's clip mode."""

    prepare: tuple[str, ...] = ("gc", "cf", "wks")
    use: tuple[str, ...] = ("gc", "cf", "wks")
    normalize: str = "quantile"

    def validate(self, prefix: str = "features") -> None:
        from gwcnn_repro.geometry.descriptors import FEATURES

        bad = [f for f in self.prepare if f not in FEATURES]
        if bad or not self.prepare:
            raise _fail(f"{prefix}.prepare", list(self.prepare),
                        f"a non-empty list of {sorted(FEATURES)}")
        unknown = [f for f in self.use if f not in self.prepare]
        if unknown or not self.use:
            raise _fail(f"{prefix}.use", list(self.use),
                        f"a non-empty subset of features.prepare {list(self.prepare)}")
        _check_choice(f"{prefix}.normalize", self.normalize, NORMALIZE)

    @property
    def channels(self) -> list[int]:
        """Indices of ``use`` among the prepared features."""
        return [self.prepare.index(f) for f in self.use]


@dataclass(frozen=True)
class DistanceConfig:
    """The shape metric D (``conf/distance/``): "geodesic" or "euclidean" (Table 3)."""

    kind: str = "geodesic"

    def validate(self, prefix: str = "distance") -> None:
        _check_choice(f"{prefix}.kind", self.kind, DISTANCES)


@dataclass(frozen=True)
class GridConfig:
    """The grid metric D0 (``conf/grid/``).

    Attributes:
        kind: "learned" (the Siamese stage, §4), "distorted" or "regular" (fixed, Table 2).
        size: grid side k (M = k² cells; paper: 32).
        init: the grid a learned D0 starts from.
    """

    kind: str = "learned"
    size: int = 32
    init: str = "distorted"

    def validate(self, prefix: str = "grid") -> None:
        _check_choice(f"{prefix}.kind", self.kind, GRIDS)
        _check_ints(self, prefix, ("size",), 2)
        _check_choice(f"{prefix}.init", self.init, GRID_INITS)

    @property
    def initial(self) -> str:
        """The one rule for the first D0: a fixed grid is itself, a learned one starts at init."""
        return self.init if self.kind == "learned" else self.kind


@dataclass(frozen=True)
class MetricLearningConfig:
    """The Siamese stage (``conf/metric_learning/``; used when ``grid.kind`` is learned).

    Attributes:
        protocol: "cold" (ours): the D0 kept has the smallest loss of ``val_pairs`` fixed
            training pairs on fresh cold maps, the initial D0 competing as epoch 0;
            ``cold_refresh_every`` and ``pairs`` apply. "paper" (§3.2 and §4 as written): every
            epoch warm-starts each shape's Γ from the previous epoch (``cold_refresh_every``
            must be 0), pairs consecutive shapes of a random permutation (``pairs`` must be
            "permutation"), and the D0 kept is the one after the epoch with the smallest
            training loss; no validation pairs are scored (``val_pairs`` is unused and out of
            the run hash). See :mod:`gwcnn_repro.train.metric_learning`.
        epochs: passes over the training pairs (paper: 100 on SHREC'11, 10 on ModelNet).
        margin: m of Eq. (3), a positive number, or "auto": the mean distance between images
            of different classes at the initial D0, on ``margin_shapes`` training shapes (the
            paper: "approximately the average distance between pairs from different classes").
        margin_shapes: training shapes whose cold images estimate the auto margin.
        lr: Adam step size on the metric's parameters.
        pairs_per_step: pairs per optimisation step.
        val_pairs: protocol "cold": fixed training pairs scored on cold maps each epoch (half
            same-class); the D0 kept has the smallest such loss.
        cold_refresh_every: protocol "cold": drop the warm store every k epochs (0: never).
        pairs: "permutation" (§4: consecutive shapes of a random permutation) or "balanced"
            (every second pair's partner replaced by a shape of the first one's class).
        store_backing: "disk" or "memory": where the warm-start store keeps Γ (never changes a
            result; on disk the process holds none of the maps).
    """

    epochs: int = 100
    margin: float | str = "auto"
    margin_shapes: int = 64
    lr: float = 0.01
    pairs_per_step: int = 8
    val_pairs: int = 32
    cold_refresh_every: int = 0
    pairs: str = "permutation"
    store_backing: str = "disk"
    protocol: str = "cold"

    def validate(self, prefix: str = "metric_learning") -> None:
        _check_ints(self, prefix, ("epochs", "margin_shapes", "pairs_per_step", "val_pairs"), 1)
        _check_ints(self, prefix, ("cold_refresh_every",), 0)
        if not (self.margin == "auto" or (_real(self.margin) and self.margin > 0)):
            raise _fail(f"{prefix}.margin", self.margin, "a number > 0 or 'auto'")
        if not _real(self.lr) or not self.lr > 0:
            raise _fail(f"{prefix}.lr", self.lr, "a number > 0")
        _check_choice(f"{prefix}.pairs", self.pairs, PAIRINGS)
        _check_choice(f"{prefix}.store_backing", self.store_backing, STORE_BACKINGS)
        _check_choice(f"{prefix}.protocol", self.protocol, PROTOCOLS)
        if self.protocol == "paper" and self.cold_refresh_every != 0:
            raise _fail(f"{prefix}.cold_refresh_every", self.cold_refresh_every,
                        f"0 with {prefix}.protocol='paper' (§3.2: every epoch warm-starts from "
                        "the previous one)")
        if self.protocol == "paper" and self.pairs != "permutation":
            raise _fail(f"{prefix}.pairs", self.pairs,
                        f"'permutation' with {prefix}.protocol='paper' (§4)")


@dataclass(frozen=True)
class ModelConfig:
    """The classifier (``conf/model/``).

    Attributes:
        kind: "gwcnn" (the CNN of Fig. 6 on the mapped images) or "histogram" (the no-map
            baseline: histograms of the descriptors and of D, logistic regression).
        channels, hidden, dropout: the CNN (see :class:`~gwcnn_repro.nets.GWCNNClassifier`).
        bins, C: the baseline's bins per histogram and inverse L2 strength.
    """

    kind: str = "gwcnn"
    channels: tuple[int, ...] = (16, 32, 64)
    hidden: int = 128
    dropout: float = 0.5
    bins: int = 32
    C: float = 1.0

    def validate(self, prefix: str = "model") -> None:
        _check_choice(f"{prefix}.kind", self.kind, METHODS)
        if not self.channels or not all(_int_at_least(c, 1) for c in self.channels):
            raise _fail(f"{prefix}.channels", list(self.channels),
                        "a non-empty list of integers >= 1")
        _check_ints(self, prefix, ("hidden",), 1)
        _check_ints(self, prefix, ("bins",), 2)
        if not _real(self.dropout) or not 0 <= self.dropout < 1:
            raise _fail(f"{prefix}.dropout", self.dropout, "a number in [0, 1)")
        if not _real(self.C) or not self.C > 0:
            raise _fail(f"{prefix}.C", self.C, "a number > 0")


@dataclass(frozen=True)
class TrainerConfig:
    """The classifier's training with D0 fixed (``conf/trainer/``; paper §5: l1 1e-4, l2 1e-5,
    weight decay 1e-5, 200 epochs; ModelNet l2 1e-3, weight decay 1e-4).

    Attributes:
        epochs: passes over the training images.
        batch_size: images per step.
        lr: Adam step size, cosine-annealed to 0.
        l1, l2: explicit penalties on the conv/linear weights.
        weight_decay: Adam's (coupled) decay on every parameter.
        augment_d4: feed all 8 D4 copies of every training image (Table 2's augmented row).
        finetune_epochs: then train CNN and D0 end to end through the GW layer for this many
            epochs (0: no; the paper found it slow), re-map cold and evaluate on those images.
        finetune_lr: its Adam step size.
    """

    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    l1: float = 1e-4
    l2: float = 1e-5
    weight_decay: float = 1e-5
    augment_d4: bool = False
    finetune_epochs: int = 0
    finetune_lr: float = 1e-4

    def validate(self, prefix: str = "trainer") -> None:
        _check_ints(self, prefix, ("epochs", "batch_size"), 1)
        _check_ints(self, prefix, ("finetune_epochs",), 0)
        for name in ("lr", "finetune_lr"):
            if not _real(getattr(self, name)) or not getattr(self, name) > 0:
                raise _fail(f"{prefix}.{name}", getattr(self, name), "a number > 0")
        for name in ("l1", "l2", "weight_decay"):
            if not _real(getattr(self, name)) or getattr(self, name) < 0:
                raise _fail(f"{prefix}.{name}", getattr(self, name), "a number >= 0")


@dataclass(frozen=True)
class ResourcesConfig:
    """What a job runs on (``conf/resources/``); never part of the run hash.

    Attributes:
        n_jobs: preprocessing workers.
        torch_threads: torch threads of the job (None: torch's default).
        device: "cpu" or "cuda" for the GW solves and the networks.
        progress: tqdm bars.
        checkpoint_every_s: gwcnn-run saves the Siamese stage's and the classifier's state at
            an epoch end once this many seconds passed since the last save (0: every epoch; a
            stage's last epoch after 10 s of unsaved work, a stop always); see
            ``gwcnn_repro/train/checkpoint.py``.
        checkpoint_within_epoch_s: the Siamese stage also saves between two steps of an epoch
            once this many seconds passed since the last save (0: only at epoch ends), so a
            SIGKILL or a machine's end (a session's, without warning) loses at most this much
            of an epoch that takes longer (a ModelNet epoch: 30 min to 2 h on 2 cores).
        keep_checkpoints: keep a run's checkpoints when it FINISHES (default: removed).
    """

    n_jobs: int = 1
    torch_threads: int | None = 1
    device: str = "cpu"
    progress: bool = False
    checkpoint_every_s: float = 60.0
    checkpoint_within_epoch_s: float = 600.0
    keep_checkpoints: bool = False

    def validate(self, prefix: str = "resources") -> None:
        _check_ints(self, prefix, ("n_jobs",), 1)
        if not _real(self.checkpoint_every_s) or self.checkpoint_every_s < 0:
            raise _fail(f"{prefix}.checkpoint_every_s", self.checkpoint_every_s, "a number >= 0")
        if not _real(self.checkpoint_within_epoch_s) or self.checkpoint_within_epoch_s < 0:
            raise _fail(f"{prefix}.checkpoint_within_epoch_s", self.checkpoint_within_epoch_s,
                        "a number >= 0")
        if self.torch_threads is not None and not _int_at_least(self.torch_threads, 1):
            raise _fail(f"{prefix}.torch_threads", self.torch_threads, "null or an integer >= 1")
        if self.device.split(":")[0] not in DEVICES:
            raise _fail(f"{prefix}.device", self.device, "cpu, cuda or cuda:N")


@dataclass(frozen=True)
class PathsConfig:
    """Where data is read and caches and artifacts go (``conf/paths/``); never in the hash.

    Attributes:
        data_dir: root of the read-only datasets (``$GWCNN_DATA``).
        cache_dir: root of the caches (``$GWCNN_CACHE``): shapes, Γ, synthetic sets.
        output_dir: this job's artifacts before they are logged (None: no files).
        figures_dir: figure cells only: where their PNGs and README also go.
        gamma_dir: the Γ cache (None: ``cache_dir/gamma``).
        gamma_readonly: further Γ caches read but never written (figure cells).
        figures_d0_dir: where a figure cell keeps a D0 it learned itself.
    """

    data_dir: str = "data"
    cache_dir: str = ".cache/gwcnn"
    output_dir: str | None = None
    figures_dir: str | None = None
    gamma_dir: str | None = None
    gamma_readonly: tuple[str, ...] = ()
    figures_d0_dir: str | None = None

    @property
    def gamma(self) -> Path:
        return Path(self.gamma_dir) if self.gamma_dir else Path(self.cache_dir) / "gamma"

    @property
    def shapes(self) -> Path:
        """The shape cache (the preprocessing's)."""
        return Path(self.cache_dir) / "shapes"


#: Sections of the result that never change it (the run hash leaves them out).
NOT_RESULT = ("resources", "paths")


@dataclass(frozen=True)
class CellConfig:
    """Everything that defines one result: a cell x seed of a table.

    Attributes:
        data, features, distance, grid, solver, metric_learning, model, trainer, resources,
        paths: one per Hydra group, with its keys.
        seed: the 10/10 or folder split draw, the CV folds, the Siamese pairings and the CNN.
    """

    data: DataConfig = field(default_factory=DataConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    distance: DistanceConfig = field(default_factory=DistanceConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    solver: GWSettings = field(default_factory=GWSettings)
    metric_learning: MetricLearningConfig = field(default_factory=MetricLearningConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    resources: ResourcesConfig = field(default_factory=ResourcesConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    seed: int = 0

    @classmethod
    def from_dict(cls, conf: dict) -> CellConfig:
        """From the composed config's groups (extra top-level sections are the CLI's: cell,
        sweep, profile, tracking, figure); validated."""
        keys = {f for f in cls.__dataclass_fields__}
        cfg = from_dict(cls, {k: v for k, v in conf.items() if k in keys})
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Check every field; raise :class:`SettingError` naming the first bad one."""
        if not _int_at_least(self.seed, 0):
            raise _fail("seed", self.seed, "an integer >= 0")
        for name in ("data", "features", "distance", "grid", "solver", "metric_learning",
                     "model", "trainer", "resources"):
            getattr(self, name).validate(name)
        if not self.data.dense_d and self.model.kind == "gwcnn" and self.solver.d_rank is None:
            raise _fail("data.dense_d", False, "true with the exact solve (solver.d_rank=null "
                        "needs the dense D), or set solver.d_rank")

    # -- what the cell does ------------------------------------------------------------------

    @property
    def eval_split(self) -> str:
        """The split the cell reports on: always the official "test" split."""
        return "test"

    @property
    def select_split(self) -> str | None:
        """"val" for a ModelNet fold or a ``data.val_fraction`` > 0 (the held-out shapes select
        the classifier epoch; the test split is never seen), else None."""
        fold = self.data.uses_folds and self.data.fold is not None
        return "val" if fold or self.data.val_fraction > 0 else None

    @property
    def learned(self) -> bool:
        return self.grid.kind == "learned" and self.model.kind == "gwcnn"

    # -- hashing -----------------------------------------------------------------------------

    def result_dict(self) -> dict:
        """The settings that determine the result, as plain data (what the run hash covers)."""
        d = to_dict(self)
        for k in NOT_RESULT:
            d.pop(k)
        d["data"].pop("root")
        if not self.data.val_fraction:  # as every run made before the setting existed
            d["data"].pop("val_fraction")
        if self.data.dense_d:  # the same
            d["data"].pop("dense_d")
        if self.data.dataset != "synthetic":
            d["data"].pop("synthetic")
        if not self.learned:
            d.pop("metric_learning")
        else:
            self._protocol_keys(d["metric_learning"])
        if self.model.kind == "histogram":
            for k in ("channels", "hidden", "dropout"):
                d["model"].pop(k)
            for k in ("grid", "solver", "metric_learning", "trainer"):
                d.pop(k, None)
        else:
            for k in ("bins", "C"):
                d["model"].pop(k)
        return d

    @staticmethod
    def _protocol_keys(ml: dict) -> None:
        """``metric_learning.protocol`` is hashed only when it is not "cold", the behaviour of
        every run made before the setting existed (whose hashes so stay); a "paper" run scores
        no validation pairs, so ``val_pairs`` cannot change its result."""
        if ml["protocol"] == "cold":
            ml.pop("protocol")
        else:
            ml.pop("val_pairs")
