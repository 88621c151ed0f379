"""What ``gwcnn-run`` returns to a hyper-parameter search (``conf/hparams_search/``).

Hydra's sweepers read the return value of the ``@hydra.main`` function. With
``optimized_metric`` set, gwcnn-run returns that metric of the job's run as the store holds it:
the run it just made, or the FINISHED run it skipped (a resumed search scores the trials it
already has without running them again). The search's metric is ``val_loss`` (the
validation cross-entropy at the kept classifier epoch), on the
validation split of ``data.val_fraction``; the test split never enters it.
"""

from __future__ import annotations


def search_value(tracking_uri: str, summary: dict, metric: str) -> float:
    """``metric`` of the run of a job's summary (:func:`gwcnn_repro.cli.run.run`).

    Raises:
        RuntimeError: the run is being run by another process (no value yet).
        KeyError: the run has no such metric (``val_loss`` needs data.val_fraction > 0).
    """
    from mlflow import MlflowClient

    if summary["status"] not in ("finished", "skipped"):
        raise RuntimeError(f"run {summary['run_id']} of {summary['cell']} seed "
                           f"{summary['seed']} is running elsewhere: no {metric} yet")
    metrics = MlflowClient(tracking_uri).get_run(summary["run_id"]).data.metrics
    if metric not in metrics:
        hint = " (a validation split needs data.val_fraction > 0)" if metric.startswith(
            "val_") else ""
        raise KeyError(f"optimized_metric={metric!r}: run {summary['run_id']} has no such "
                       f"metric{hint}; it has {sorted(metrics)}")
    return float(metrics[metric])
