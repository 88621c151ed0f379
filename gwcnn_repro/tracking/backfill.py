"""``gwcnn-store backfill``: the ``predictions.csv`` of FINISHED GWCNN runs made before cells
logged it, recomputed from each run's own logged model and checked against its metrics.

A run made before ``predictions.csv`` existed logged its accuracy, mAP and confusion matrix
but not which test shape it got right, nor each query's AP; the claims report needs those to
resample the test shapes of a single-run cell (:mod:`gwcnn_repro.report.claims`). For each such
run this:

1. rebuilds the cell's data from the run's ``config.yaml`` (``prepare_cell_data``: the shape
   cache, the training split's normaliser, the cell's channels);
2. loads the run's logged model (``runs:/<id>/gwcnn``: the CNN at the kept epoch and its D0,
   :func:`gwcnn_repro.predict.load_model`): the store the run was made in, or one imported
   from a run archive that carries the model (:mod:`gwcnn_repro.tracking.archive`);
3. maps the evaluation split's shapes cold at that D0 (``map_images`` as stage 3 does; a fixed
   grid through the shared Γ cache, a learned D0 through a temporary one), at the run's torch
   threads, and runs the CNN on them (the predictions and the penultimate descriptors);
4. **checks** the result against the run: the same number of test shapes, the same confusion
   matrix (so the same accuracy) and the mAP within MAP_ATOL of the logged ``test_map``. Only
   then is ``predictions.csv`` logged to the run; a run whose figures do not come back is
   reported and left as it is (:class:`BackfillError`).

Runs without a logged model are skipped and named: the no-map baseline (no CNN), and runs
imported from an archive written before archives carried models.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gwcnn_repro.errors import GWCNNError

log = logging.getLogger(__name__)

#: How far the recomputed mAP may be from the logged one. The same code, D0, CNN weights and
#: thread count give the same float32 descriptors, hence the same mAP to float64 rounding of its
#: sum (~1e-15); a different BLAS blocking could move a descriptor in its last bits and swap two
#: nearly tied distances, which moves one query's AP by at most ~1/P: 1e-6 allows rounding,
#: not a changed ranking at SHREC'11's or ModelNet's sizes (a swap moves the mAP by ~1e-4).
MAP_ATOL = 1e-6


class BackfillError(GWCNNError):
    """A run's predictions cannot be recomputed, or do not give back its logged figures."""


@dataclass
class BackfillSummary:
    """What a backfill did, run by run (``<cell>/seed<s>[/fold<f>] <run id>`` and why)."""

    logged: list[str] = field(default_factory=list)
    had: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)


def _label(run) -> str:
    t = run.data.tags
    fold = f"/fold{t['fold']}" if t.get("fold") not in (None, "", "-1") else ""
    return f"{t.get('cell', '?')}/seed{t.get('seed', '?')}{fold} {run.info.run_id[:8]}"


def run_config(client, run_id: str, cache_dir: str | Path):
    """The run's :class:`~gwcnn_repro.train.config.CellConfig` from its ``config.yaml``, with
    the caches under ``cache_dir`` and no output folder."""
    import yaml

    from gwcnn_repro.train.config import CellConfig

    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run_id, "config.yaml", tmp)
        except Exception as e:  # noqa: BLE001 - MLflow raises several types for a missing file
            raise BackfillError(f"run {run_id}: no config.yaml artifact ({e})") from None
        conf = _local(yaml.safe_load(Path(path).read_text()))
    cfg = CellConfig.from_dict(conf)
    paths = dataclasses.replace(cfg.paths, cache_dir=str(cache_dir), output_dir=None,
                                gamma_dir=None)
    return dataclasses.replace(cfg, paths=paths)


def _local(tree):
    """A logged config's portable paths (``$GWCNN_DATA/...``: :func:`~gwcnn_repro.provenance.
    portable_path`) under this machine's data root."""
    from gwcnn_repro.settings import data_root

    if isinstance(tree, dict):
        return {k: _local(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_local(v) for v in tree]
    if isinstance(tree, str) and (tree == "$GWCNN_DATA" or tree.startswith("$GWCNN_DATA/")):
        return str(data_root()) + tree[len("$GWCNN_DATA"):]
    return tree


def recompute(client, run, cache_dir: str | Path, tracking_uri: str):
    """The run's :class:`~gwcnn_repro.train.experiment.PerShape` and class names, recomputed
    (steps 1-3 of the module docstring) and checked (step 4).

    Raises:
        BackfillError: no model or config, or the recomputed figures differ from the logged.
    """
    import torch

    from gwcnn_repro.evaluation import mean_ap, retrieval_ap
    from gwcnn_repro.predict import load_model
    from gwcnn_repro.train.classifier import predict
    from gwcnn_repro.train.experiment import PerShape, prepare_cell_data
    from gwcnn_repro.train.mapping import map_images

    rid = run.info.run_id
    cfg = run_config(client, rid, cache_dir)
    model = load_model(f"runs:/{rid}/gwcnn", tracking_uri=tracking_uri)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(int(cfg.resources.torch_threads or threads))
        data = prepare_cell_data(cfg)
        test = data.data.split(cfg.eval_split)
        with tempfile.TemporaryDirectory(prefix="gwcnn-backfill-") as tmp:
            fixed = cfg.grid.kind != "learned"  # a fixed grid's Γ are the shared cache's
            images, _ = map_images(test, model.D0, cfg.solver, device=cfg.resources.device,
                                   cache_dir=cfg.paths.gamma if fixed else Path(tmp) / "g",
                                   progress=cfg.resources.progress,
                                   keep="gamma" if fixed else "images")
        pred, desc = predict(model.cnn, images)
    finally:
        torch.set_num_threads(threads)
    labels = np.array([r.label for r in test.records], dtype=np.int64)
    pred = pred.numpy()
    ap = retrieval_ap(desc.numpy(), labels)
    _check(client, run, data.class_names, labels, pred, mean_ap(ap))
    return PerShape([r.shape_id for r in test.records], labels, pred, ap), data.class_names


def _check(client, run, class_names, labels, pred, map_value) -> None:
    """Step 4: the recomputed test set, confusion matrix and mAP are the run's."""
    from gwcnn_repro.evaluation import confusion_matrix

    rid, m = run.info.run_id, run.data.metrics
    if int(round(m.get("n_test", -1))) != len(labels):
        raise BackfillError(f"run {rid}: {len(labels)} test shapes now, "
                            f"{m.get('n_test')} when it ran")
    cm = confusion_matrix(pred, labels, len(class_names))
    logged = _logged_confusion(client, run)
    if logged is not None and not np.array_equal(cm, logged):
        raise BackfillError(f"run {rid}: the recomputed confusion matrix differs from the "
                            f"logged one in {int((cm != logged).sum())} cells")
    acc = float((pred == labels).mean())
    if abs(acc - m["test_accuracy"]) > 1e-12:
        raise BackfillError(f"run {rid}: accuracy {acc:.6f} recomputed, "
                            f"{m['test_accuracy']:.6f} logged")
    log.info("backfill: run %s: %d test shapes, confusion matrix %s, accuracy %.4f, mAP "
             "%.8f (logged %.8f)", rid, len(labels), "as logged" if logged is not None
             else "not logged", acc, map_value, m["test_map"])
    if abs(map_value - m["test_map"]) > MAP_ATOL:
        raise BackfillError(f"run {rid}: mAP {map_value:.8f} recomputed, "
                            f"{m['test_map']:.8f} logged (tolerance {MAP_ATOL:g})")


def _logged_confusion(client, run):
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run.info.run_id, "confusion.json", tmp)
        except Exception:  # noqa: BLE001 - no confusion.json: the accuracy check stands alone
            return None
        return np.array(json.loads(Path(path).read_text())["rows_true_cols_predicted"])


def _has_model(client, run_id: str) -> bool:
    from gwcnn_repro.tracking.model import run_model

    return run_model(client, run_id) is not None


def backfill(tracking_uri: str, cache_dir: str | Path, experiment: str = "gwcnn",
             cells: list[str] | None = None, run_ids: list[str] | None = None,
             dry_run: bool = False) -> BackfillSummary:
    """Log ``predictions.csv`` on every FINISHED cell run of the store (or of ``cells``, or the
    runs ``run_ids``) that lacks it and has a logged model (module docstring); ``dry_run``:
    recompute and check, log nothing (``logged`` then lists the runs that passed)."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import KIND_CELL, search_all
    from gwcnn_repro.train.artifacts import PREDICTIONS_FILE, has_predictions, write_predictions

    client = MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    summary = BackfillSummary()
    if exp is None:
        return summary
    flt = f"tags.kind = '{KIND_CELL}' and attributes.status = 'FINISHED'"
    for run in search_all(client, exp.experiment_id, flt):
        rid, what = run.info.run_id, _label(run)
        if run_ids and rid not in run_ids:
            continue
        if cells and run.data.tags.get("cell") not in cells:
            continue
        if has_predictions(client, rid):
            summary.had.append(what)
            continue
        if run.data.params.get("model.kind") == "histogram":
            summary.skipped.append(f"{what} (the no-map baseline: no model to recompute from)")
            continue
        if "test_accuracy" not in run.data.metrics or not _has_model(client, rid):
            from gwcnn_repro.tracking.archive import ARCHIVE_TAG

            why = ("imported from an archive that did not carry it (written before "
                   "archives carried models, or the model was lost before)"
                   if ARCHIVE_TAG in run.data.tags else "none was logged")
            summary.skipped.append(f"{what} (no logged model: {why})")
            continue
        log.info("backfill: %s: recomputing its test predictions", what)
        try:
            per_shape, names = recompute(client, run, cache_dir, tracking_uri)
        except GWCNNError as e:
            summary.failed.append(f"{what}: {e}")
            log.warning("backfill: %s", e)
            continue
        if dry_run:
            summary.logged.append(f"{what} (dry run: checked, not logged)")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            path = write_predictions(Path(tmp) / PREDICTIONS_FILE, per_shape, names)
            client.log_artifact(rid, str(path))
        client.set_tag(rid, "gwcnn.predictions", "backfilled")
        summary.logged.append(what)
    return summary
