"""What a cell's child run holds: params, metrics, timings, per-epoch curves, artifacts.

Metric names: the final figures keep their names (``test_accuracy``, ``test_map``,
``siamese_best_epoch``, ``siamese_val_cold_best``, ... and the timings ``*_s``: the reports read
them, at step 0). The per-epoch curves are ``train/...``, ``val/...`` and ``time/...`` with the
epoch as step, logged live by the stages as each epoch ends
(:class:`~gwcnn_repro.train.checkpoint.CellHooks`) and again, deduplicated, at the end:

    train/siamese_loss_warm     the Siamese epoch's mean Eq. (3) loss on its warm-chain maps
    val/siamese_loss_cold       the fixed validation pairs on fresh cold maps (step 0: the
    val/siamese_loss_warm       initial D0) / on warm maps from the store
    time/siamese_epoch_s, time/siamese_epoch_gw_s
    train/classifier_loss       mean training loss (cross-entropy + penalties), 1-based epochs
    train/classifier_accuracy   accuracy on the training batches (dropout on)
    val/classifier_accuracy     the held-out fold's accuracy (ModelNet folds only)
    time/classifier_epoch_s
    train/finetune_loss         end-to-end fine-tuning (at the end only)
    checkpoint/<stage>_s, checkpoint/<stage>_bytes   each checkpoint's write time and size

:class:`MetricLogger` logs every (key, step) at most once, also across the attempts of a
resumed run (it reads the steps the run already has), so no step appears twice.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

#: Artifact folders by CellResult artifact name.
ARTIFACT_DIRS = {
    "tsne": "plots", "tsne_grid": "plots", "images": "plots", "confusion": "plots",
    "d0": "model", "metrics": "", "predictions": "",
}


def flatten(d: dict, prefix: str = "") -> dict[str, str]:
    """``{"a": {"b": 1}} -> {"a.b": "1"}``; lists become their JSON text."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = json.dumps(v) if isinstance(v, list | tuple) else str(v)
    return out


def portable_tree(obj):
    """``obj`` (a resolved config: dicts, lists, scalars) with every string made portable by
    :func:`~gwcnn_repro.provenance.portable_arg` (``$GWCNN_DATA/...``, repository-relative)."""
    from gwcnn_repro.provenance import portable_arg

    if isinstance(obj, dict):
        return {k: portable_tree(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [portable_tree(v) for v in obj]
    return portable_arg(obj) if isinstance(obj, str) else obj


def config_yaml(conf: dict) -> str:
    """The resolved config as YAML, its paths as the params give them: the same text on every
    machine that runs the job (no ``/home/<user>/...`` in a shared store)."""
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(portable_tree(conf))


def log_config(client, run_id: str, conf: dict, yaml_text: str) -> None:
    """The flattened config as params, the resolved config as ``config.yaml``."""
    from mlflow.entities import Param

    from gwcnn_repro.provenance import portable_arg

    # Paths as $GWCNN_DATA/... or repository-relative: a run reads the same on any machine.
    params = [Param(k, portable_arg(v)[:6000]) for k, v in sorted(flatten(conf).items())]
    client.log_batch(run_id, params=params)  # MLflow splits it into the store's batch limits
    client.log_text(run_id, yaml_text, "config.yaml")


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


#: The per-epoch curves of CellResult.history: history key -> metric name (1-based steps).
CURVES = {"classifier_loss": "train/classifier_loss",
          "classifier_train_accuracy": "train/classifier_accuracy",
          "classifier_val_accuracy": "val/classifier_accuracy",
          "classifier_val_loss": "val/classifier_loss",
          "finetune_loss": "train/finetune_loss"}
SIAMESE_CURVES = {"train_loss_warm": "train/siamese_loss_warm",
                  "val_loss_cold": "val/siamese_loss_cold",
                  "val_loss_warm": "val/siamese_loss_warm",
                  "seconds": "time/siamese_epoch_s", "gw_seconds": "time/siamese_epoch_gw_s"}


def cell_metrics(res) -> list[tuple[str, float, int]]:
    """(key, value, step) of a CellResult: its scalar metrics and timings at step 0, the
    Siamese epochs (epoch 0 = the initial D0) and the classifier epochs (1-based) by step."""
    rows = [(k, float(v), 0) for k, v in res.metrics.items() if _is_number(v)]
    rows += [(k, float(v), 0) for k, v in res.timings.items() if _is_number(v)]
    for h in res.history.get("siamese", []):
        e = int(h["epoch"])
        rows += [(name, float(h[key]), e) for key, name in SIAMESE_CURVES.items()
                 if _is_number(h.get(key))]
    for key, name in CURVES.items():
        for e, v in enumerate(res.history.get(key, []), start=1):
            if _is_number(v):
                rows.append((name, float(v), e))
    return rows


class MetricLogger:
    """Logs (key, value, step) rows to a run, each (key, step) once.

    Args:
        existing: the run's (key, step) pairs already in the store (:meth:`of_run`).
    """

    def __init__(self, client, run_id: str, existing: set[tuple[str, int]] | None = None):
        self.client, self.run_id = client, run_id
        self.logged: set[tuple[str, int]] = set(existing or ())

    @classmethod
    def of_run(cls, client, run_id: str) -> MetricLogger:
        """A logger that knows every step the run has (a resumed run's earlier attempts)."""
        keys = client.get_run(run_id).data.metrics
        existing = {(k, m.step) for k in keys for m in client.get_metric_history(run_id, k)}
        return cls(client, run_id, existing)

    def __call__(self, rows: list[tuple[str, float, int]]) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        new: dict[tuple[str, int], Metric] = {}
        for k, v, step in rows:
            if (k, int(step)) not in self.logged and _is_number(v):
                new.setdefault((k, int(step)), Metric(k, float(v), now, int(step)))
        if new:  # MLflow splits the batch into the store's limits
            self.client.log_batch(self.run_id, metrics=list(new.values()))
            self.logged.update(new)  # only once the store has them


def log_cell_result(client, run_id: str, res, out_dir: str | Path | None,
                    logger: MetricLogger | None = None, inputs=()) -> None:
    """Metrics (``test_accuracy``, ``test_map``, ...), timings (``gw_initial_s``,
    ``gw_step_s``, ``gw_grad_s``, ``preprocess_s``, epoch times), per-epoch curves (those the
    live ``logger`` logged already are not logged twice), the artifacts (tSNE, mapped
    images, confusion matrix, learned D0, metrics.json), and for a GWCNN cell its model: the
    CNN with D0 and its spec as one MLflow model (:func:`~gwcnn_repro.tracking.model.
    log_cell_model`, a LoggedModel at the kept classifier epoch, its split metrics linked
    with the run's ``inputs``: the logged :class:`~gwcnn_repro.tracking.inputs.InputSet`)."""
    (logger or MetricLogger(client, run_id))(cell_metrics(res))
    if res.confusion is not None:
        client.log_dict(run_id, {"class_names": list(res.class_names),
                                 "rows_true_cols_predicted": res.confusion.tolist()},
                        "confusion.json")
    if res.skipped:
        client.log_dict(run_id, {"skipped": [list(s) for s in res.skipped]}, "skipped.json")
    for name, path in res.artifacts.items():
        if name != "model_spec" and Path(path).is_file():  # the spec goes into the model
            client.log_artifact(run_id, str(path), ARTIFACT_DIRS.get(name, "other") or None)
    if "model_spec" in res.artifacts and res.classification is not None:
        from gwcnn_repro.tracking.model import log_cell_model

        log_cell_model(client, run_id, res, res.artifacts["model_spec"], inputs)
    if out_dir is not None:
        overrides = Path(out_dir) / ".hydra" / "overrides.yaml"
        if overrides.is_file():
            client.log_artifact(run_id, str(overrides), "hydra")


def log_figure_result(client, run_id: str, res) -> None:
    """A figure cell's run: its measured numbers as metrics, the PNGs under ``figures/``, the
    caption as ``caption.md`` and the facts it notes (shapes, D0 source) as ``fig.*`` tags."""
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    metrics = [Metric(k, float(v), now, 0) for k, v in res.metrics.items() if _is_number(v)]
    if metrics:
        client.log_batch(run_id, metrics=metrics)
    for path in res.pngs.values():
        client.log_artifact(run_id, str(path), "figures")
    client.log_text(run_id, res.caption, "caption.md")
    for k, v in res.notes.items():
        client.set_tag(run_id, f"fig.{k}", str(v)[:5000])
