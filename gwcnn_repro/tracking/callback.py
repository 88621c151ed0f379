"""The Hydra callback that opens a sweep's tracking before its jobs and closes it after.

``on_multirun_start`` runs once in the launching process, before the launcher starts any job:
it creates the store and the experiment (so parallel jobs never race to create a fresh SQLite
store) and the parent run of each table of the sweep, named and described by
:func:`gwcnn_repro.report.tables.parent_tags`. ``on_multirun_end`` has each parent log its
summary (:func:`gwcnn_repro.report.tables.summarise_parent`) and ends it FINISHED. A sweep in
which a job raised never reaches ``on_multirun_end`` (Hydra re-raises the job's error first), so
an ``atexit`` hook ends the parents FAILED then (with the summary of what finished); a sweep
killed outright leaves them RUNNING, and the rerun with the same sweep directory reopens and
reuses them.
"""

from __future__ import annotations

import atexit
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

log = logging.getLogger(__name__)


def sweep_group(group: str | None, directory: str) -> str:
    """The key shared by the parents and children of one sweep: ``tracking.group`` if set,
    else the sweep (or run) directory, relative to the repository when it is inside it (so the
    tag reads the same on every machine), else absolute."""
    from gwcnn_repro.provenance import portable_path

    if group:
        return portable_path(group, beside=False) if Path(str(group)).is_absolute() \
            else str(group)
    return portable_path(Path(str(directory)).absolute(), beside=False)


class TrackingCallback(Callback):
    """Creates the store and the parent runs before a multirun; ends the parents after it."""

    def __init__(self) -> None:
        self._open: tuple[str, str, str] | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from omegaconf import OmegaConf

        from gwcnn_repro.provenance import command_line
        from gwcnn_repro.report.tables import parent_tags
        from gwcnn_repro.tracking.runs import ensure_parents, sweep_parent_keys
        from gwcnn_repro.tracking.store import ensure_store

        uri, name = str(config.tracking.uri), str(config.tracking.experiment)
        group = sweep_group(config.tracking.group, config.hydra.sweep.dir)
        exp_id = ensure_store(uri, name)
        keys = sweep_parent_keys(list(config.sweep.tables), str(config.sweep.name))
        profile = str(config.profile.name)
        tags = {"command": command_line(),  # commit and source: MLflow's run-context tags
                "profile": profile, "experiment": str(config.sweep.name)}
        # The sweep's data: a command-line data=... reaches every job; without one, each
        # cell reads its own paper dataset (parent_tags then names the table's).
        data = OmegaConf.to_container(config.data, resolve=True)
        per_key = {k: parent_tags(k, data, profile, group) for k in keys}
        parents = ensure_parents(uri, exp_id, group, keys, tags, per_key)
        log.info("MLflow store %s, experiment %s (%s), parents %s", uri, name, exp_id,
                 {k: v[0] for k, v in parents.items()})
        self._open = (uri, exp_id, group)
        atexit.register(self._close, "FAILED")

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        atexit.unregister(self._close)
        self._close("FINISHED")

    def _close(self, status: str) -> None:
        from gwcnn_repro.report.tables import summarise_parent
        from gwcnn_repro.tracking.runs import close_parents

        if self._open is None:
            return
        uri, exp_id, group = self._open
        self._open = None
        close_parents(uri, exp_id, group, status, summarise=summarise_parent)
