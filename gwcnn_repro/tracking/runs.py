"""Parent runs (one per table of a sweep), child runs (one per cell x seed), and resume.

Tags:
    parent: ``kind=parent``, ``table`` (1-4, or the sweep's name when it has no table),
        ``sweep_group`` (the sweep directory: the parents of one sweep), ``command``,
        ``git_commit``, ``profile``, ``experiment``.
    child: ``kind=cell``, ``cell``, ``tables`` ("1,2,3" for a shared cell), ``seed``,
        ``profile``, ``config_hash``, ``settings_hash``, ``command``, ``git_commit``,
        ``sweep_group``, ``process`` (host:pid:start of the process running it),
        ``mlflow.parentRunId``. A figure's child has ``kind=figure`` and ``figure`` (its name)
        instead, and ``fig.*`` tags (what it drew).

Resume: a hash with a FINISHED child is skipped. A RUNNING child of that hash whose process is
gone (same host, that pid no longer alive with the same start time) is marked KILLED and the
cell is redone; one whose process is alive is being run right now, and is left alone. FAILED
and KILLED runs are redone. So a rerun after a crash redoes exactly the unfinished cells.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterable, Iterator, Sequence

KIND_PARENT = "parent"
KIND_CELL = "cell"
#: A figure cell of ``experiment=figures``: a child like a cell's, which the table reports skip.
KIND_FIGURE = "figure"


def search_all(client, experiment_id: str, filter_string: str) -> list:
    """Every run of the experiment that matches (all pages)."""
    runs, token = [], None
    while True:
        page = client.search_runs([experiment_id], filter_string=filter_string,
                                  max_results=1000, page_token=token)
        runs.extend(page)
        token = page.token
        if not token:
            return runs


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


def ensure_parents(uri: str, experiment_id: str, group: str, keys: Iterable[str],
                   tags: dict[str, str]) -> dict[str, tuple[str, bool]]:
    """The parent run of each table key in ``group``, created if missing (under the store
    lock, so parallel jobs never create two); a FINISHED one of the same group is reopened.

    Returns:
        key -> (run id, created by this call).
    """
    from mlflow import MlflowClient
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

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
            name = f"table{key}" if key.isdigit() else key
            run = client.create_run(experiment_id, tags={
                **tags, "kind": KIND_PARENT, "table": key, "sweep_group": group,
                MLFLOW_RUN_NAME: name,
            })
            out[key] = (run.info.run_id, True)
    return out


def close_parents(uri: str, experiment_id: str, group: str, status: str = "FINISHED",
                  run_ids: Iterable[str] | None = None) -> list[str]:
    """End the RUNNING parents of ``group`` (or just ``run_ids``) with ``status``."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    found = search_all(client, experiment_id,
                       f"tags.kind = '{KIND_PARENT}' and tags.sweep_group = '{_q(group)}' "
                       f"and attributes.status = 'RUNNING'")
    wanted = None if run_ids is None else set(run_ids)
    closed = []
    for run in found:
        if wanted is None or run.info.run_id in wanted:
            client.set_terminated(run.info.run_id, status=status)
            closed.append(run.info.run_id)
    return closed


# --- children and resume ------------------------------------------------------------------------


def finished_runs(client, experiment_id: str, config_hash: str) -> list:
    """FINISHED child runs of this hash."""
    return search_all(client, experiment_id,
                      f"tags.config_hash = '{_q(config_hash)}' and attributes.status = 'FINISHED'")


def resume_state(client, experiment_id: str, config_hash: str) -> tuple[str, str | None]:
    """What to do with a cell x seed: ("done", run id), ("running", run id) or ("run", None).

    A RUNNING child whose process is gone is marked KILLED on the way (tag ``killed_by``:
    the process that found it dead).
    """
    done = finished_runs(client, experiment_id, config_hash)
    if done:
        return "done", done[0].info.run_id
    running = search_all(client, experiment_id,
                         f"tags.config_hash = '{_q(config_hash)}' "
                         f"and attributes.status = 'RUNNING'")
    for run in running:
        alive = process_alive(run.data.tags.get("process"))
        if alive:
            return "running", run.info.run_id
        # Dead here, or another host's: a rerun was asked for, so it is redone.
        client.set_tag(run.info.run_id, "killed_by", process_tag())
        client.set_terminated(run.info.run_id, status="KILLED")
    return "run", None


# --- a child run as a context ----------------------------------------------------------------

#: The tag a FAILED run carries: the error's one-line message.
ERROR_TAG = "error"


@contextlib.contextmanager
def child_run(client, experiment_id: str, tags: dict[str, str],
              close_parent: str | None = None) -> Iterator[str]:
    """Open a child run with ``tags``; yield its id; end it FINISHED when the block returns,
    KILLED on Ctrl-C or SIGTERM (``KeyboardInterrupt``/``SystemExit``), FAILED on any other
    error, whose one-line message is then tagged ``error``. ``close_parent``: a parent run id to
    end with the same status (a single run that created its own parent).
    """
    run = client.create_run(experiment_id, tags={**tags, "process": process_tag()})
    run_id = run.info.run_id
    status = "FAILED"
    try:
        yield run_id
        status = "FINISHED"
    except (KeyboardInterrupt, SystemExit):
        status = "KILLED"
        raise
    except BaseException as e:
        first = (str(e).strip().splitlines() or [""])[0]
        client.set_tag(run_id, ERROR_TAG, f"{type(e).__name__}: {first}"[:5000])
        raise
    finally:
        client.set_terminated(run_id, status=status)
        if close_parent:
            client.set_terminated(close_parent, status=status)
