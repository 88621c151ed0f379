"""The MLflow store and experiment, created once, before parallel jobs touch them.

A fresh SQLite store is created by the first client that opens it (alembic migrations). Eight
processes doing that at once all crashed here (MLflow 3.18, docs/facts.md#mlflow), so
creation, and every
other search-then-create (the experiment, the parent runs, the claim of a cell x seed:
:mod:`~gwcnn_repro.tracking.claim`), runs under an exclusive ``fcntl`` lock on ``<db>.lock``
beside the database. Server stores (``http://``, ``postgresql://``) serialise creation
themselves; their lock is a no-op (a claim there is read back instead).
"""

from __future__ import annotations

import fcntl
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (relative to the working directory when it
    has three slashes, absolute with four), or None for other stores."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri[len("sqlite:///"):]).absolute()


#: Locks held here: (path, thread) -> depth (a nested ``file_lock`` of the same path in the same
#: thread, as a claim that creates its parent runs, must not wait for itself).
_HELD: dict[tuple[str, int], int] = {}
_HELD_LOCK = threading.Lock()


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``fcntl`` lock on ``path`` (created if needed; released on exit, and by
    the kernel if the process dies). Reentrant within a process."""
    key = (str(Path(path).absolute()), threading.get_ident())
    with _HELD_LOCK:
        nested = _HELD.get(key, 0) > 0
        if nested:
            _HELD[key] += 1
    if nested:
        try:
            yield
        finally:
            with _HELD_LOCK:
                _HELD[key] -= 1
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with _HELD_LOCK:
            _HELD[key] = 1
        yield
    finally:
        with _HELD_LOCK:
            _HELD.pop(key, None)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """Hold an exclusive lock for the store of ``uri`` (SQLite only)."""
    db = sqlite_path(uri)
    if db is None:
        yield
        return
    with file_lock(db.with_name(db.name + ".lock")):
        yield


def artifact_location(uri: str) -> str | None:
    """Where a new experiment keeps its artifacts: ``mlartifacts/`` beside a SQLite file (so a
    store and its artifacts move together), the server's default otherwise."""
    db = sqlite_path(uri)
    return (db.parent / "mlartifacts").as_uri() if db is not None else None


#: The experiment tag that records an experiment's kind, and the kind for classic model training
#: (not GenAI). MLflow's kind selector writes this tag. The 3.18 UI picks its view from the
#: sidebar switch instead, so scripts/ui_screenshot.py sets the view in the URL
#: (docs/facts.md#mlflow-ui).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"


def ensure_store(uri: str, experiment: str) -> str:
    """Create the store (if new) and the experiment (if missing), under the store's lock. The
    experiment is tagged as model training (:data:`EXPERIMENT_KIND`); an existing one gets the
    tag if it has none (a kind set by hand is kept).

    Returns:
        The experiment id.
    """
    from mlflow import MlflowClient

    with store_lock(uri):
        client = MlflowClient(tracking_uri=uri)
        exp = client.get_experiment_by_name(experiment)
        if exp is not None:
            if exp.lifecycle_stage == "deleted":
                client.restore_experiment(exp.experiment_id)
            if EXPERIMENT_KIND_TAG not in exp.tags:
                client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            return exp.experiment_id
        return client.create_experiment(experiment, artifact_location=artifact_location(uri),
                                        tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND})


@contextmanager
def quiet_downloads() -> Iterator[None]:
    """No MLflow artifact-download progress bar inside the block (a bar per small file would
    flood a report's or an export's output); the variable is put back as it was."""
    key = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
    before = os.environ.get(key)
    os.environ[key] = "false"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = before
