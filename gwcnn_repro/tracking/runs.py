"""Parent runs (one per table of a sweep), child runs (one per cell x seed), and resume.

Tags:
    parent: ``kind=parent``, ``table`` (1-4, or the sweep's name when it has no table),
        ``sweep_group`` (the sweep directory: the parents of one sweep), ``command``,
        ``profile``, ``experiment``, ``dataset`` (the data its cells read), and
        the description ``mlflow.note.content``. Its name: :func:`parent_run_name`, e.g.
        ``table1 · fast · 3f9a``, ``table2 · fast · folder:mymeshes · 3f9a``. When the sweep
        ends, :func:`close_parents` has it summarise its cells (the report's aggregates and
        table: :func:`gwcnn_repro.report.tables.summarise_parent`).
    child: ``kind=cell``, ``cell``, ``tables`` ("1,2,3" for a shared cell), ``seed``,
        ``profile``, ``config_hash``, ``settings_hash``, ``command``, ``sweep_group``,
        ``process`` (host:pid:start of the process running it), ``mlflow.parentRunId``. A
        figure's child has ``kind=figure`` and ``figure`` (its name) instead, and ``fig.*``
        tags (what it drew).

        A running child also has ``heartbeat`` (unix seconds, renewed every HEARTBEAT_S by its
        process) and ``claim``; a resumed one ``resume_count`` and ``resumed_from``.

    Both: MLflow's run-context tags (source, git commit / branch / repo URL, user) and
    ``git_dirty`` when the tree differed (:mod:`~gwcnn_repro.tracking.context`); runs made
    before those carry ``git_commit`` instead (:func:`~gwcnn_repro.tracking.context.run_commit`
    reads either).

Resume: a hash with a FINISHED child is skipped. A RUNNING child of that hash whose process is
gone (same host, that pid no longer alive with the same start time; another host's: no
heartbeat for STALE_S) is marked KILLED; one whose process is alive is being run right now, and
is left alone. A KILLED child with a checkpoint is reopened and goes on from it; other FAILED
and KILLED runs are redone as new runs. So a rerun after a crash redoes exactly the unfinished
cells, from their last checkpoints. The claim of a cell x seed is atomic:
:mod:`~gwcnn_repro.tracking.claim`.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path

log = logging.getLogger(__name__)

KIND_PARENT = "parent"
KIND_CELL = "cell"
#: A figure cell of ``experiment=figures``: a child like a cell's, which the table reports skip.
KIND_FIGURE = "figure"
#: Seconds between two ``heartbeat`` tags of a running child; after STALE_S without one, a
#: RUNNING child of another host counts as dead.
HEARTBEAT_S = 60.0
STALE_S = 300.0
#: Runs per page of a search (MLflow's SQL store allows up to 50,000).
SEARCH_PAGE = 1000


def search_all(client, experiment_id: str, filter_string: str) -> list:
    """Every run of the experiment that matches, all pages (MLflow's own pager)."""
    from mlflow.utils import get_results_from_paginated_fn

    def page(max_results: int, token: str | None):
        return client.search_runs([experiment_id], filter_string=filter_string,
                                  max_results=max_results, page_token=token)

    return get_results_from_paginated_fn(page, SEARCH_PAGE)


def _q(value: str) -> str:
    return str(value).replace("'", "\\'")


# --- which process runs a run ------------------------------------------------------------------


def _proc_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (field 22 of /proc/PID/stat)."""
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def process_tag(pid: int | None = None) -> str:
    """``host:pid:start`` of this (or another local) process."""
    pid = os.getpid() if pid is None else pid
    return f"{socket.gethostname()}:{pid}:{_proc_start(pid)}"


def process_alive(tag: str | None) -> bool | None:
    """True/False when ``tag`` names a process on this host; None when it is another host's
    (or malformed), so we cannot tell."""
    if not tag:
        return None
    host, _, rest = tag.partition(":")
    pid, _, start = rest.partition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return None
    return _proc_start(int(pid)) == start


def run_alive(run, now: float | None = None) -> bool:
    """Whether a RUNNING run's process still runs: this host's by its pid and start time,
    another host's by a ``heartbeat`` tag newer than STALE_S (without one: dead, as a rerun was
    asked for)."""
    tags = run.data.tags
    alive = process_alive(tags.get("process"))
    if alive is not None:
        return alive
    try:
        beat = float(tags["heartbeat"])
    except (KeyError, ValueError):
        return False
    return (time.time() if now is None else now) - beat < STALE_S


# --- parents ------------------------------------------------------------------------------------


def parent_key(cell_tables: Sequence[int], sweep_tables: Sequence[int], sweep_name: str) -> str:
    """The parent a cell's run hangs under: its first table among the sweep's tables; in a sweep
    without tables (``figures``) the sweep's own parent; outside a sweep its first table."""
    inside = [t for t in cell_tables if t in set(sweep_tables)]
    if inside:
        return str(inside[0])
    if (not sweep_tables and sweep_name not in ("", "single")) or not cell_tables:
        return sweep_name or "single"
    return str(cell_tables[0])


def sweep_parent_keys(sweep_tables: Sequence[int], sweep_name: str) -> list[str]:
    """The parents a sweep opens before its jobs start."""
    if sweep_tables:
        return [str(t) for t in sweep_tables]
    return [] if sweep_name in ("", "single") else [sweep_name]


def short_id(group: str) -> str:
    """A few hex digits of the sweep group's hash: what tells two sweeps' parents apart."""
    return hashlib.sha256(group.encode()).hexdigest()[:4]


def parent_run_name(key: str, profile: str, group: str, dataset: str | None = None) -> str:
    """``table<key> · <profile> · [<dataset> · ]<short id>``: ``dataset`` only when the sweep
    is not on the paper's data (a sweep without tables is named by its key)."""
    what = f"table{key}" if key.isdigit() else key
    return " · ".join([what, profile, *([dataset] if dataset else []), short_id(group)])


def ensure_parents(uri: str, experiment_id: str, group: str, keys: Iterable[str],
                   tags: dict[str, str], per_key: Mapping[str, Mapping[str, str]] | None = None
                   ) -> dict[str, tuple[str, bool]]:
    """The parent run of each table key in ``group``, created if missing (under the store
    lock, so parallel jobs never create two); a FINISHED one of the same group is reopened.

    Args:
        tags: the tags of every parent created.
        per_key: more tags of one key's parent (its name ``mlflow.runName``, ``dataset``, its
            description); without a name, :func:`parent_run_name` of ``tags["profile"]``.

    Returns:
        key -> (run id, created by this call).
    """
    from mlflow import MlflowClient
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

    from gwcnn_repro.tracking.context import run_context_tags
    from gwcnn_repro.tracking.store import store_lock

    client = MlflowClient(tracking_uri=uri)
    out: dict[str, tuple[str, bool]] = {}
    with store_lock(uri):
        for key in keys:
            found = search_all(client, experiment_id,
                               f"tags.kind = '{KIND_PARENT}' and tags.sweep_group = '{_q(group)}' "
                               f"and tags.table = '{_q(key)}'")
            if found:
                run = found[0]
                if run.info.status != "RUNNING":
                    client.update_run(run.info.run_id, status="RUNNING")
                out[key] = (run.info.run_id, False)
                continue
            own = dict((per_key or {}).get(key, {}))
            own.setdefault(MLFLOW_RUN_NAME,
                           parent_run_name(key, tags.get("profile", "?"), group))
            run = client.create_run(experiment_id, tags=run_context_tags({
                **tags, **own, "kind": KIND_PARENT, "table": key, "sweep_group": group}))
            out[key] = (run.info.run_id, True)
    return out


#: What a closing parent logs before it ends: ``summarise(client, parent_run)``.
Summariser = Callable[[object, object], None]


def close_parents(uri: str, experiment_id: str, group: str, status: str = "FINISHED",
                  run_ids: Iterable[str] | None = None,
                  summarise: Summariser | None = None) -> list[str]:
    """End the RUNNING parents of ``group`` (or just ``run_ids``) with ``status``, each after
    ``summarise`` logged its summary (a summary that fails is logged as a warning: the
    parent still ends)."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    found = search_all(client, experiment_id,
                       f"tags.kind = '{KIND_PARENT}' and tags.sweep_group = '{_q(group)}' "
                       f"and attributes.status = 'RUNNING'")
    wanted = None if run_ids is None else set(run_ids)
    closed = []
    for run in found:
        if wanted is None or run.info.run_id in wanted:
            if summarise is not None:
                try:
                    summarise(client, run)
                except Exception as e:  # the parent's status matters more than its summary
                    log.warning("could not summarise parent %s: %s", run.info.run_id, e)
            client.set_terminated(run.info.run_id, status=status)
            closed.append(run.info.run_id)
    return closed


# --- children and resume ------------------------------------------------------------------------


def finished_runs(client, experiment_id: str, config_hash: str) -> list:
    """FINISHED child runs of this hash."""
    return search_all(client, experiment_id,
                      f"tags.config_hash = '{_q(config_hash)}' and attributes.status = 'FINISHED'")


# --- a child run as a context ----------------------------------------------------------------

#: The tag a FAILED run carries: the error's one-line message.
ERROR_TAG = "error"


def job_log_file() -> Path | None:
    """The file the root logger writes to (Hydra's ``<job>.log``), if any."""
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler) and Path(h.baseFilename).is_file():
            return Path(h.baseFilename)
    return None


def _upload_log(client, run_id: str, suffix: str, error: str | None) -> None:
    """The job's log (and the traceback of a failure) under ``logs/``."""
    try:
        if error is not None:
            client.log_text(run_id, error, f"logs/traceback{suffix}.txt")
        path = job_log_file()
        if path is None:
            return
        for h in logging.getLogger().handlers:
            h.flush()
        with tempfile.TemporaryDirectory() as tmp:
            named = Path(tmp) / f"{path.stem}{suffix}{path.suffix}"
            shutil.copyfile(path, named)
            client.log_artifact(run_id, str(named), "logs")
    except Exception as e:  # the run's status matters more than its log
        log.warning("could not upload the job log to run %s: %s", run_id, e)


class PeriodicTag(threading.Thread):
    """Sets a run's tag ``key`` to ``value()`` every ``every_s`` seconds until :meth:`stop`
    (which, with ``final``, sets it once more; with ``initial``, :meth:`start` sets it first,
    before the thread runs); a store hiccup skips a beat."""

    def __init__(self, client, run_id: str, key: str, value: Callable[[], str],
                 every_s: float = HEARTBEAT_S, final: bool = False, initial: bool = False):
        super().__init__(name=f"{key}-{run_id[:8]}", daemon=True)
        self.client, self.run_id, self.key, self.value = client, run_id, key, value
        self.every_s, self.final, self.done = every_s, final, threading.Event()
        self.initial = initial

    def start(self) -> None:
        if self.initial:
            self.beat()
        super().start()

    def beat(self) -> None:
        try:
            self.client.set_tag(self.run_id, self.key, self.value())
        except Exception as e:  # the next beat may get through
            log.debug("%s of %s: %s", self.key, self.run_id, e)

    def run(self) -> None:
        while not self.done.wait(self.every_s):
            self.beat()

    def stop(self) -> None:
        self.done.set()
        if self.final:
            self.beat()


def _heartbeat(client, run_id: str) -> PeriodicTag:
    """Renews the run's ``heartbeat`` tag (unix seconds) every HEARTBEAT_S."""
    return PeriodicTag(client, run_id, "heartbeat", lambda: f"{time.time():.0f}")


def _killed(e: BaseException) -> bool:
    """A stop from outside (Ctrl-C, a signal, submitit's requeue), not an error of the run."""
    from gwcnn_repro.train.checkpoint import Preempted

    return isinstance(e, KeyboardInterrupt | SystemExit | Preempted)


@contextlib.contextmanager
def tracked_run(client, run_id: str, close_parent: str | None = None,
                attempt: int = 0, system_metrics: bool = True) -> Iterator[str]:
    """Run a claimed child ``run_id`` as MLflow's active run
    (``mlflow.start_run(run_id=..., log_system_metrics=system_metrics)``: psutil's CPU, memory,
    disk and network figures as ``system/*`` metrics while it runs, resumed steps after a
    restart): yield it; end it FINISHED when the block returns, KILLED on a stop from outside
    (Ctrl-C, SIGTERM: ``KeyboardInterrupt``, ``SystemExit``,
    :class:`~gwcnn_repro.train.checkpoint.Preempted`), FAILED on any other error, whose one-line
    message is then tagged ``error`` and whose traceback goes up as ``logs/traceback.txt``. The
    job's log goes up under ``logs/`` in every case (``.resume<n>`` for attempt n). While it
    runs, a thread renews its ``heartbeat`` tag. ``close_parent``: a parent run id to end with
    the same status (a single run that created its own parent)."""
    import mlflow

    status, error = "FAILED", None
    mlflow.set_tracking_uri(client.tracking_uri)
    active = mlflow.start_run(run_id=run_id, nested=True, log_system_metrics=system_metrics)
    beat = _heartbeat(client, run_id)
    beat.start()
    try:
        yield run_id
        status = "FINISHED"
    except BaseException as e:
        if _killed(e):
            status = "KILLED"
        else:
            first = (str(e).strip().splitlines() or [""])[0]
            client.set_tag(run_id, ERROR_TAG, f"{type(e).__name__}: {first}"[:5000])
            error = traceback.format_exc()
        raise
    finally:
        beat.stop()
        _upload_log(client, run_id, f".resume{attempt}" if attempt else "", error)
        run = mlflow.active_run()
        if run is not None and run.info.run_id == active.info.run_id:
            mlflow.end_run(status)  # stops the system metrics monitor, then sets the status
        else:  # the block ended the active run itself
            client.set_terminated(run_id, status=status)
        if close_parent:
            client.set_terminated(close_parent, status=status)


@contextlib.contextmanager
def child_run(client, experiment_id: str, tags: dict[str, str],
              close_parent: str | None = None, system_metrics: bool = True) -> Iterator[str]:
    """Create a child run with ``tags`` (and ``process``, and MLflow's run-context tags:
    :func:`~gwcnn_repro.tracking.context.run_context_tags`) and run it as
    :func:`tracked_run`."""
    from gwcnn_repro.tracking.context import run_context_tags

    run = client.create_run(experiment_id, tags=run_context_tags(
        {**tags, "process": process_tag(), "heartbeat": f"{time.time():.0f}"}))
    with tracked_run(client, run.info.run_id, close_parent=close_parent,
                     system_metrics=system_metrics) as rid:
        yield rid
