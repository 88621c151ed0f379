"""The files a cell writes beside its metrics: confusion matrix, tSNEs, a grid of mapped images,
and the spec of its model (what turns a mesh into the CNN's input, :class:`ModelSpec`).

Shape legend: S shapes, K channels, k grid side.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gwcnn_repro.train.config import CellConfig

#: The spec's file name, in a cell's output folder and among a logged model's extra files.
MODEL_SPEC_FILE = "gwcnn_model.json"
#: Bump when :class:`ModelSpec` changes meaning (older specs are refused by ``from_json``).
MODEL_SPEC_FORMAT = 1
#: The sampling seed of every shape's preprocessing: ``prepare_cell_data`` leaves
#: ``prepare_lazy_dataset`` at its default.
PREPARE_SEED = 0


#: Each evaluation shape's outcome, beside a cell's metrics (:func:`write_predictions`).
PREDICTIONS_FILE = "predictions.csv"
#: Its columns: the shape, its true and predicted class (index and name), 1/0 for a correct or
#: wrong prediction, and its average precision as a retrieval query (empty where its class has
#: no other test shape). The means of ``correct`` and of ``ap`` are the run's ``test_accuracy``
#: and ``test_map``.
PREDICTION_COLUMNS = ("shape_id", "label", "class_name", "predicted", "predicted_class",
                      "correct", "ap")


def write_predictions(path: Path, per_shape, class_names: list[str]) -> Path:
    """``predictions.csv`` of a :class:`~gwcnn_repro.train.experiment.PerShape`."""
    import csv

    path = Path(path)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(PREDICTION_COLUMNS)
        for sid, y, p, ap in zip(per_shape.shape_ids, per_shape.labels, per_shape.predictions,
                                 per_shape.ap, strict=True):
            w.writerow([sid, int(y), class_names[int(y)], int(p), class_names[int(p)],
                        int(y == p), "" if not np.isfinite(ap) else repr(float(ap))])
    return path


def has_predictions(client, run_id: str) -> bool:
    """The MLflow run has its ``predictions.csv`` artifact."""
    return any(f.path == PREDICTIONS_FILE for f in client.list_artifacts(run_id))


def read_predictions(path: str | Path):
    """A ``predictions.csv`` as a pandas DataFrame (``ap`` NaN where empty).

    Raises:
        ArtifactError: the file is missing, not CSV, or lacks one of PREDICTION_COLUMNS.
    """
    import pandas as pd

    from gwcnn_repro.errors import ArtifactError

    path = Path(path)
    try:
        table = pd.read_csv(path, dtype={"shape_id": str})
    except (OSError, ValueError) as e:
        raise ArtifactError(f"{path}: cannot read the per-shape predictions: {e}") from e
    missing = [c for c in PREDICTION_COLUMNS if c not in table.columns]
    if missing:
        raise ArtifactError(f"{path}: not a predictions file, no column {', '.join(missing)}")
    return table


def write_artifacts(out: Path, cfg: CellConfig, res) -> dict[str, str]:
    """PNGs of a finished :class:`~gwcnn_repro.train.experiment.CellResult` under ``out``, and
    its ``predictions.csv``; returns name -> path."""
    from gwcnn_repro.evaluation import plot_confusion

    names = res.class_names
    acc = res.evaluation.test_accuracy
    arts = {}
    if res.evaluation.per_shape is not None:
        arts["predictions"] = str(write_predictions(out / PREDICTIONS_FILE,
                                                    res.evaluation.per_shape, names))
    if res.classification is None:  # the no-map baseline
        split = cfg.data.split
        p = plot_confusion(res.confusion, names, out / "confusion.png",
                           title=f"no-map baseline, split {split}: accuracy {100 * acc:.1f} %")
        return {**arts, "confusion": str(p)}
    arts["model_spec"] = str(write_model_spec(out, cfg, res))
    if res.d0 is not None and res.d0.learned is not None:
        arts["d0"] = str(res.d0.learned.save(out / "learned_D0.pt"))
    p = out / "confusion.png"
    plot_confusion(res.confusion, names, str(p), title=f"test confusion, accuracy {acc:.3f}")
    arts["confusion"] = str(p)
    arts.update(_tsnes(out, cfg, res))
    arts["images"] = str(_image_grid(out, cfg, res))
    return arts


#: At most about this many shapes in a run's tSNE plots: every SHREC'11 shape (600), a per-class
#: sample of ModelNet's (4,827 or 12,311 shapes). A learned cell's second plot maps its shapes at
#: the initial grid for the plot alone, through the shared Γ cache (2 MB a shape at n = 1000,
#: 0.64 s a cold solve): every ModelNet40 shape would be about 2.2 h and 25 GB for one figure;
#: 1,000 are 11 min and 2 GB, once per dataset (the sample is the same in every fold and seed).
TSNE_MAX_SHAPES = 1000


def tsne_sample(labels: np.ndarray, max_shapes: int, seed: int | None = None) -> np.ndarray:
    """Sorted indices of the shapes a tSNE plot shows: all of them when there are at most
    ``max_shapes``, else each class in proportion to its size (largest remainders first, at
    least one shape a class, so up to one more per class than ``max_shapes`` when a class is
    tiny), drawn with ``seed`` (default the fixed per-class subset seed, so every fold, seed and
    cell of a dataset plots, and maps, the same shapes)."""
    from gwcnn_repro.train.experiment import SUBSET_SEED

    labels = np.asarray(labels)
    n = labels.size
    if n <= max_shapes:
        return np.arange(n)
    classes, counts = np.unique(labels, return_counts=True)
    quota = counts * max_shapes / n
    take = np.floor(quota).astype(int)
    for i in np.argsort(-(quota - take), kind="stable")[:max_shapes - int(take.sum())]:
        take[i] += 1
    take = np.clip(take, 1, counts)
    rng = np.random.default_rng(SUBSET_SEED if seed is None else seed)
    picked = [rng.choice(np.flatnonzero(labels == c), size=k, replace=False)
              for c, k in zip(classes, take, strict=True)]
    return np.sort(np.concatenate(picked))


def _tsnes(out: Path, cfg: CellConfig, res) -> dict[str, str]:
    """tSNE of the mapped descriptors at the cell's D0 and, when learned, at the initial grid,
    both of the same shapes (:func:`tsne_sample`)."""
    from gwcnn_repro.evaluation import plot_tsne
    from gwcnn_repro.train.experiment import map_shapes

    images, labels, names = res.classification.maps.images, res.data.labels, res.class_names
    idx = tsne_sample(labels, TSNE_MAX_SHAPES)
    of = "" if idx.size == labels.size else f" ({idx.size} of {labels.size} shapes, by class)"
    learned = cfg.grid.kind == "learned"
    p = out / ("tsne_learned.png" if learned else f"tsne_{cfg.grid.kind}.png")
    what = f"{cfg.grid.kind} D0"
    if learned:
        best = res.d0.learned.best_epoch
        what += f" (kept epoch {best}{': the initial grid' if best == 0 else ''})"
    plot_tsne(images[idx].flatten(1).numpy(), labels[idx], names, str(p),
              title=f"tSNE of the mapped descriptors, {what}{of}")
    arts = {"tsne": str(p)}
    if learned:
        quiet = dataclasses.replace(cfg, resources=dataclasses.replace(cfg.resources,
                                                                        progress=False))
        data = res.data if idx.size == labels.size else res.data.restrict(idx)
        grid = map_shapes(data, res.data.D0_init, quiet, timings=False)
        p = out / "tsne_grid.png"
        plot_tsne(grid.images.flatten(1).numpy(), labels[idx], names, str(p),
                  title=f"tSNE of the mapped descriptors, fixed {cfg.grid.init} grid{of}")
        arts["tsne_grid"] = str(p)
    return arts


def _image_grid(out: Path, cfg: CellConfig, res) -> Path:
    """One test shape per class (up to 8 classes), all channels."""
    from gwcnn_repro.evaluation import plot_image_grid

    images, labels, names = res.classification.maps.images, res.data.labels, res.class_names
    te_idx = np.flatnonzero(res.data.mask(cfg.eval_split))
    idx = [int(te_idx[labels[te_idx] == c][0]) for c in np.unique(labels[te_idx])[:8]]
    p = out / "mapped_images.png"
    plot_image_grid(images[idx].numpy(), [names[labels[i]] for i in idx], str(p),
                    channel_names=list(cfg.features.use))
    return p


@dataclass(frozen=True)
class ModelSpec:
    """How a cell turned a shape into its CNN's input, so that a new mesh gets the same image.

    Attributes:
        class_names: the C classes, by label (the CNN's output order).
        n_points, distance, features, prepare_seed: ``prepare_shape``'s arguments (every
            prepared feature, one channel each).
        normalizer: the training split's ``FeatureNormalizer.to_dict()`` (on ``features``).
        channels: indices into ``features`` of the K channels the CNN sees; ``channel_names``
            their names.
        solver: the :class:`~gwcnn_repro.gw.GWSettings` fields of the cold maps.
        grid_size: k; ``grid``: the cell's grid kind (its D0 is stored beside, not here).
    """

    class_names: tuple[str, ...]
    n_points: int
    distance: str
    features: tuple[str, ...]
    normalizer: dict
    channels: tuple[int, ...]
    channel_names: tuple[str, ...]
    solver: dict
    grid_size: int
    grid: str
    prepare_seed: int = PREPARE_SEED
    format: int = MODEL_SPEC_FORMAT

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(K,k,k), the CNN's input per shape."""
        return (len(self.channels), self.grid_size, self.grid_size)

    def settings(self):
        """The solver settings as a :class:`~gwcnn_repro.gw.GWSettings`."""
        from gwcnn_repro.gw.settings import GWSettings

        return GWSettings(**self.solver)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str, source: str = "model spec") -> ModelSpec:
        """Raises :class:`~gwcnn_repro.errors.SettingError` naming ``source`` on a bad spec."""
        from gwcnn_repro.errors import SettingError

        try:
            d = json.loads(text)
            if d.get("format") != MODEL_SPEC_FORMAT:
                raise ValueError(f"format {d.get('format')!r}, this code reads "
                                 f"{MODEL_SPEC_FORMAT}")
            tuples = ("class_names", "features", "channels", "channel_names")
            return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()})
        except (ValueError, TypeError, AttributeError) as e:
            raise SettingError(f"{source}: not a GWCNN model spec ({e})") from None


def model_spec(cfg: CellConfig, res) -> ModelSpec:
    """The :class:`ModelSpec` of a finished GWCNN cell (``res``: its CellResult)."""
    return ModelSpec(
        class_names=tuple(res.class_names), n_points=cfg.data.n_points,
        distance=cfg.distance.kind, features=tuple(cfg.features.prepare),
        normalizer=res.data.data.ds.normalizer.to_dict(),
        channels=tuple(cfg.features.channels), channel_names=tuple(cfg.features.use),
        solver=asdict(cfg.solver), grid_size=cfg.grid.size, grid=cfg.grid.kind,
    )


def write_model_spec(out: Path, cfg: CellConfig, res) -> Path:
    """``gwcnn_model.json`` under ``out`` (the tracking logs it with the CNN and D0)."""
    p = Path(out) / MODEL_SPEC_FILE
    p.write_text(model_spec(cfg, res).to_json())
    return p
