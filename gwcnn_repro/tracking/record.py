"""What a cell's child run holds: params, metrics, timings, per-epoch curves, artifacts."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

#: Artifact folders by CellResult artifact name.
ARTIFACT_DIRS = {
    "tsne": "plots", "tsne_grid": "plots", "images": "plots", "confusion": "plots",
    "d0": "model", "metrics": "",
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


def _chunks(items: list, n: int) -> Iterator[list]:
    for i in range(0, len(items), n):
        yield items[i:i + n]


def log_config(client, run_id: str, conf: dict, yaml_text: str) -> None:
    """The flattened config as params, the resolved config as ``config.yaml``."""
    from mlflow.entities import Param

    from gwcnn_repro.provenance import portable_arg

    # Paths as $GWCNN_DATA/... or repository-relative: a run reads the same on any machine.
    params = [Param(k, portable_arg(v)[:6000]) for k, v in sorted(flatten(conf).items())]
    for chunk in _chunks(params, 100):
        client.log_batch(run_id, params=chunk)
    client.log_text(run_id, yaml_text, "config.yaml")


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


def cell_metrics(res) -> list[tuple[str, float, int]]:
    """(key, value, step) of a CellResult: its scalar metrics and timings at step 0, the
    Siamese epochs (epoch 0 = the initial D0) and the classifier epochs (1-based) by step."""
    rows = [(k, float(v), 0) for k, v in res.metrics.items() if _is_number(v)]
    rows += [(k, float(v), 0) for k, v in res.timings.items() if _is_number(v)]
    for h in res.history.get("siamese", []):
        e = int(h["epoch"])
        for key in ("train_loss_warm", "val_loss_cold", "val_loss_warm"):
            if _is_number(h.get(key)):
                rows.append((f"siamese_{key}", float(h[key]), e))
        rows.append(("siamese_epoch_time_s", float(h["seconds"]), e))
        rows.append(("siamese_epoch_gw_s", float(h["gw_seconds"]), e))
    for name in ("classifier_loss", "classifier_train_accuracy", "finetune_loss"):
        for e, v in enumerate(res.history.get(name, []), start=1):
            if _is_number(v):
                rows.append((name, float(v), e))
    return rows


def log_cell_result(client, run_id: str, res, out_dir: str | Path | None) -> None:
    """Metrics (``test_accuracy``, ``test_map``, ...), timings (``gw_initial_s``,
    ``gw_step_s``, ``gw_grad_s``, ``preprocess_s``, epoch times), per-epoch losses, and the
    artifacts (tSNE, mapped images, confusion matrix, learned D0, metrics.json)."""
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    metrics = [Metric(k, v, now, s) for k, v, s in cell_metrics(res)]
    for chunk in _chunks(metrics, 1000):
        client.log_batch(run_id, metrics=chunk)
    if res.confusion is not None:
        client.log_dict(run_id, {"class_names": list(res.class_names),
                                 "rows_true_cols_predicted": res.confusion.tolist()},
                        "confusion.json")
    if res.skipped:
        client.log_dict(run_id, {"skipped": [list(s) for s in res.skipped]}, "skipped.json")
    for name, path in res.artifacts.items():
        if Path(path).is_file():
            client.log_artifact(run_id, str(path), ARTIFACT_DIRS.get(name, "other") or None)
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
    for chunk in _chunks(metrics, 1000):
        client.log_batch(run_id, metrics=chunk)
    for path in res.pngs.values():
        client.log_artifact(run_id, str(path), "figures")
    client.log_text(run_id, res.caption, "caption.md")
    for k, v in res.notes.items():
        client.set_tag(run_id, f"fig.{k}", str(v)[:5000])
