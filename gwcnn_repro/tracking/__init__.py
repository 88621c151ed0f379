"""MLflow tracking of the sweep harness: the store, the config hash, resume, what a run logs.

- :mod:`~gwcnn_repro.tracking.store`: one SQLite (or server) store and experiment, created once
  under a file lock (8 processes creating a fresh SQLite store at once all crash:
  docs/facts.md#mlflow).
- :mod:`~gwcnn_repro.tracking.hashing`: the hash of the settings that change a result.
- :mod:`~gwcnn_repro.tracking.runs`: parent runs per table, child runs per cell x seed (their
  status, heartbeat and job log), liveness of a RUNNING run.
- :mod:`~gwcnn_repro.tracking.claim`: the atomic claim of a cell x seed (skip a FINISHED hash
  or one running elsewhere, resume a KILLED one from its checkpoint into the same run, else a
  new run), under the store lock on SQLite and by a claim read back on a server store.
- :mod:`~gwcnn_repro.tracking.record`: params, metrics (live per-epoch curves ``train/...``,
  ``val/...``, each step once), timings and artifacts of a cell.
- :mod:`~gwcnn_repro.tracking.callback`: the Hydra callback that opens and closes a sweep.

mlflow is imported inside the functions, so importing this package stays cheap (a Hydra job
instantiates the callback before any work).
"""

from gwcnn_repro.tracking.hashing import config_hash, job_hash, result_settings, settings_hash
from gwcnn_repro.tracking.store import ensure_store, sqlite_path, store_lock

__all__ = [
    "config_hash",
    "job_hash",
    "ensure_store",
    "result_settings",
    "settings_hash",
    "sqlite_path",
    "store_lock",
]
