"""The composed Hydra config -> the dataclasses of one cell (one direction only).

Every value ``run_cell`` needs is read here from its group, by name; nothing below this layer
reads the config.
"""

from __future__ import annotations

from gwcnn_repro.train.classifier import ClassifierConfig
from gwcnn_repro.train.experiment import CellConfig
from gwcnn_repro.train.metric_learning import MetricLearningConfig


def _margin(v) -> float | str:
    return v if isinstance(v, str) else float(v)


def build_cell_config(conf: dict, out_dir: str | None = None) -> CellConfig:
    """A :class:`CellConfig` from a resolved config (plain dict), validated.

    Args:
        conf: ``OmegaConf.to_container(cfg, resolve=True)`` of the composed config.
        out_dir: where the cell writes its artifacts (default: ``paths.output_dir``).

    Raises:
        ConfigError: a bad setting (names it).
    """
    data, feat, grid, solver = conf["data"], conf["features"], conf["grid"], conf["solver"]
    ml, model, tr = conf["metric_learning"], conf["model"], conf["trainer"]
    syn = data["synthetic"]
    cnn = ClassifierConfig()
    cfg = CellConfig(
        dataset=data["dataset"],
        root=data["root"],
        split=str(data["split"]),
        fold=data["fold"],
        n_folds=int(data["n_folds"]),
        # Only data=folder has a train_fraction, and data=shrec writes no synthetic.layout (it
        # defaults to shrec): the SHREC cells' run hashes stay those of the runs already tracked.
        train_fraction=float(data.get("train_fraction", 0.5)),
        # ModelNet only (conf/data/modelnet*.yaml): the per-class subset of profile=fast
        train_per_class=int(data.get("train_per_class", 0)),
        test_per_class=int(data.get("test_per_class", 0)),
        seed=int(conf["seed"]),
        n_points=int(data["n_points"]),
        distance=conf["distance"]["kind"],
        prepare_features=tuple(feat["prepare"]),
        features=tuple(feat["use"]),
        normalize=feat["normalize"],
        grid=grid["kind"],
        grid_size=int(grid["size"]),
        alpha=float(solver["alpha"]),
        n_iter_cold=int(solver["n_iter_cold"]),
        metric_learning=MetricLearningConfig(
            epochs=int(ml["epochs"]), margin=_margin(ml["margin"]),
            margin_shapes=int(ml["margin_shapes"]), lr=float(ml["lr"]),
            pairs_per_step=int(ml["pairs_per_step"]), val_pairs=int(ml["val_pairs"]),
            cold_refresh_every=int(ml["cold_refresh_every"]), grid=grid["init"],
            # not in conf/metric_learning/siamese.yaml, so that adding it changed no config
            # hash: +metric_learning.pairs=balanced
            pairs=str(ml.get("pairs", "permutation")),
            n_iter=int(solver["n_iter_warm"]), store_dtype=solver["store_dtype"],
        ),
        classifier=ClassifierConfig(
            epochs=int(tr["epochs"]), batch_size=int(tr["batch_size"]), lr=float(tr["lr"]),
            l1=float(tr["l1"]), l2=float(tr["l2"]), weight_decay=float(tr["weight_decay"]),
            # model=histogram (the no-map baseline) has no CNN: the defaults stand in, unused
            channels=tuple(int(c) for c in model.get("channels", cnn.channels)),
            hidden=int(model.get("hidden", cnn.hidden)),
            dropout=float(model.get("dropout", cnn.dropout)), augment_d4=bool(tr["augment_d4"]),
        ),
        finetune_epochs=int(tr["finetune_epochs"]),
        finetune_lr=float(tr["finetune_lr"]),
        synthetic_classes=int(syn["classes"]),
        synthetic_per_class=int(syn["per_class"]),
        synthetic_train=int(syn["train"]),
        synthetic_layout=str(syn.get("layout", "shrec")),
        method=str(model.get("kind", "gwcnn")),
        baseline_bins=int(model.get("bins", 32)),
        baseline_C=float(model.get("C", 1.0)),
        n_jobs=int(tr["n_jobs"]),
        device=tr["device"],
        out_dir=out_dir if out_dir is not None else conf["paths"]["output_dir"],
        progress=bool(tr["progress"]),
    )
    cfg.validate()
    cfg.metric_learning.validate()
    cfg.classifier.validate()
    return cfg

