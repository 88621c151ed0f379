"""One claim per cell x seed: which job runs a run hash, atomically, on any store (issue 17).

A job that wants to run hash ``h`` claims it. The claim finds, in one step that no other claim
of ``h`` interleaves with:

- a FINISHED run of ``h``: nothing to do ("done");
- a RUNNING run whose process is alive (:func:`~gwcnn_repro.tracking.runs.run_alive`): someone
  runs it right now ("running");
- a dead RUNNING or a KILLED run whose checkpoint is on disk: it is reopened (RUNNING again, the
  same run id, ``resume_count`` + 1, ``resumed_from`` the checkpoint's label) and goes on from
  the checkpoint ("resume"); dead RUNNING runs are marked KILLED on the way;
- otherwise a new run is created ("run"); the old runs stay KILLED.

How the step is made atomic depends on the store:

- SQLite: the whole of it runs under :func:`~gwcnn_repro.tracking.store.store_lock` (an
  ``fcntl`` lock beside the database file), so claims of every process on the machine (or on a
  filesystem with working ``flock``) are serialised.
- Server stores (``postgresql://``, ``mysql://``, ``http://``, ...), which a file lock cannot
  cover: a claim that is read back, the earliest claim winning. The job first creates its run,
  RUNNING, tagged ``claim`` = ``<time_ns:020d>-<uuid4>``; waits ``settle_s``; then lists the
  RUNNING runs of ``h``. Of the live claims among them, the smallest ``claim`` wins: a loser
  ends its run KILLED and deletes it, and reports "running". Any two claims of ``h`` are each
  written before the later one reads, so the later reader always sees both and defers to the
  earlier; the earlier one defers only to a claim earlier still. This needs clocks agreeing to
  well under ``settle_s`` (NTP) and a store whose search sees a finished write (MLflow's SQL
  stores do). The winner then reopens a resumable run by moving its own claim onto it before
  deleting its fresh run, so a live, earliest claim is visible at every instant.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

from gwcnn_repro.tracking.context import run_context_tags
from gwcnn_repro.tracking.runs import process_tag, run_alive, search_all
from gwcnn_repro.tracking.store import sqlite_path, store_lock

log = logging.getLogger(__name__)

#: Seconds a server-store claim waits before it reads the claims back.
SETTLE_S = 2.0


@dataclass
class Claim:
    """The outcome of :func:`claim_run`.

    Attributes:
        state: "run" (a new run), "resume" (a reopened one), "done" or "running".
        run_id: the run to go on with ("run", "resume"), or the FINISHED / RUNNING one.
        resumed_from: the checkpoint label a resumed run goes on from.
        resume_count: how many times the run has been resumed (0 for a new run).
        tags: the run's tags.
        close_parent: a parent run to end with the child (a single run's own parent).
    """

    state: str
    run_id: str | None
    resumed_from: str | None = None
    resume_count: int = 0
    tags: dict = field(default_factory=dict)
    close_parent: str | None = None


def claim_tag() -> str:
    return f"{time.time_ns():020d}-{uuid.uuid4().hex}"


def _live_tags() -> dict[str, str]:
    return {"process": process_tag(), "heartbeat": f"{time.time():.0f}", "claim": claim_tag()}


def _q(value: str) -> str:
    return str(value).replace("'", "\\'")


def _runs_of(client, experiment_id: str, config_hash: str) -> list:
    return search_all(client, experiment_id, f"tags.config_hash = '{_q(config_hash)}'")


def _mark_dead(client, runs: list, mine: str | None = None) -> set[str]:
    """RUNNING runs in ``runs`` (not ``mine``) whose process is gone: KILLED (tag
    ``killed_by``). Returns their ids."""
    dead = set()
    for r in runs:
        if r.info.run_id != mine and r.info.status == "RUNNING" and not run_alive(r):
            client.set_tag(r.info.run_id, "killed_by", process_tag())
            client.set_terminated(r.info.run_id, status="KILLED")
            dead.add(r.info.run_id)
    return dead


def _resumable(runs: list, resumable: Callable[[str], str | None], killed: set[str]):
    """(run, label) of a KILLED run (or one in ``killed``) whose checkpoint is on disk, or
    (None, None)."""
    for r in runs:
        if r.info.status == "KILLED" or r.info.run_id in killed:
            label = resumable(r.info.run_id)
            if label:
                return r, label
    return None, None


def _reopen(client, run, label: str, claim: str, reopen_parent: bool = True) -> Claim:
    """RUNNING again, the same id, this process's claim; ``resume_count`` + 1. With
    ``reopen_parent`` (a single run's own parent: no sweep holds it), the parent is reopened if
    it ended and ends with the child, whether the kill ended it or left it RUNNING."""
    rid = run.info.run_id
    count = int(run.data.tags.get("resume_count", "0")) + 1
    tags = {**_live_tags(), "claim": claim, "resume_count": str(count), "resumed_from": label}
    for k, v in tags.items():
        client.set_tag(rid, k, v)
    client.update_run(rid, status="RUNNING")
    try:  # it is running again (the tag may be newer than ``run``)
        client.delete_tag(rid, "killed_by")
    except Exception:
        pass
    parent = run.data.tags.get("mlflow.parentRunId") if reopen_parent else None
    close_parent = None
    if parent:  # a parent no sweep holds open (a single run's own) ends with the child again,
        # also one the kill left RUNNING (its only child's process made it, and is gone)
        try:
            if client.get_run(parent).info.status != "RUNNING":
                client.update_run(parent, status="RUNNING")
            close_parent = parent
        except Exception:  # a deleted parent
            close_parent = None
    log.info("resuming run %s from checkpoint %s (resume %d)", rid, label, count)
    return Claim("resume", rid, label, count, {**run.data.tags, **tags}, close_parent)


def claim_run(client, uri: str, experiment_id: str, config_hash: str,
              new_run: Callable[[], tuple[dict, str | None]],
              resumable: Callable[[str], str | None] = lambda run_id: None,
              server: bool | None = None, settle_s: float = SETTLE_S,
              reopen_parent: bool = True) -> Claim:
    """Claim the cell x seed of ``config_hash`` (module docstring).

    Args:
        new_run: called only when a new run is created: (its tags, a parent to close with it).
        resumable: run id -> the label of its checkpoint on disk, or None.
        server: force the server protocol (True) or the lock (False); default by the URI.
        settle_s: the server protocol's wait before reading the claims back.
        reopen_parent: a resumed run outside a sweep reopens its own ended parent (a sweep's
            parents are the sweep callback's).
    """
    if server is None:
        server = sqlite_path(uri) is None
    if server:
        return _claim_server(client, experiment_id, config_hash, new_run, resumable, settle_s,
                             reopen_parent)
    with store_lock(uri):
        runs = _runs_of(client, experiment_id, config_hash)
        done = [r for r in runs if r.info.status == "FINISHED"]
        if done:
            return Claim("done", done[0].info.run_id, tags=done[0].data.tags)
        live = [r for r in runs if r.info.status == "RUNNING" and run_alive(r)]
        if live:
            return Claim("running", live[0].info.run_id, tags=live[0].data.tags)
        old, label = _resumable(runs, resumable, _mark_dead(client, runs))
        if old is not None:
            return _reopen(client, old, label, claim_tag(), reopen_parent)
        tags, close_parent = new_run()
        tags = {**tags, **_live_tags()}
        run = client.create_run(experiment_id, tags=run_context_tags(tags))
        return Claim("run", run.info.run_id, tags=tags, close_parent=close_parent)


def _claim_server(client, experiment_id: str, config_hash: str, new_run, resumable,
                  settle_s: float, reopen_parent: bool) -> Claim:
    runs = _runs_of(client, experiment_id, config_hash)
    done = [r for r in runs if r.info.status == "FINISHED"]
    if done:
        return Claim("done", done[0].info.run_id, tags=done[0].data.tags)
    tags, close_parent = new_run()
    tags = {**tags, **_live_tags()}
    mine = client.create_run(experiment_id, tags=run_context_tags(tags)).info.run_id
    time.sleep(settle_s)
    runs = _runs_of(client, experiment_id, config_hash)
    done = [r for r in runs if r.info.status == "FINISHED"]
    live = [r for r in runs if r.info.status == "RUNNING"
            and (r.info.run_id == mine or run_alive(r))]
    # a live run without a claim tag (made before claims existed) is earliest of all
    winner = min(live, key=lambda r: (r.data.tags.get("claim", ""), r.info.run_id), default=None)
    if done or winner is None or winner.info.run_id != mine:
        _withdraw(client, mine, close_parent)
        if done:
            return Claim("done", done[0].info.run_id, tags=done[0].data.tags)
        return Claim("running", winner.info.run_id if winner else None,
                     tags=winner.data.tags if winner else {})
    others = [r for r in runs if r.info.run_id != mine]
    old, label = _resumable(others, resumable, _mark_dead(client, others))
    if old is not None:
        claim = _reopen(client, old, label, tags["claim"], reopen_parent)
        _withdraw(client, mine, close_parent)
        return claim
    return Claim("run", mine, tags=tags, close_parent=close_parent)


def _withdraw(client, run_id: str, own_parent: str | None) -> None:
    """A claim that lost (or was moved onto a resumed run): KILLED, then deleted, with the
    parent it created for itself (a single run's)."""
    for rid in (run_id, own_parent):
        if rid:
            client.set_terminated(rid, status="KILLED")
            client.delete_run(rid)
