"""The sweeper of ``gwcnn-run -m``: Hydra's basic sweeper, minus the jobs already FINISHED.

A rerun of a finished sweep used to start every job (a process, imports, the store) only for
the job to find its hash FINISHED and return. Here the jobs' configs are composed in the
launching process, their run hashes taken from the typed config, and the hashes FINISHED in
the store are dropped before the launcher sees them, so a rerun launches only what is left,
on the local joblib pool as on SLURM. The filtering is in :mod:`gwcnn_repro.cli.resume`.
"""

# No ``from __future__ import annotations``: Hydra's plugin scan executes this module before
# it is in sys.modules, where dataclasses look string annotations up.
import logging
from collections.abc import Sequence
from dataclasses import dataclass

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore

log = logging.getLogger(__name__)


@dataclass
class ResumeSweeperConf:
    _target_: str = "hydra_plugins.gwcnn_resume_sweeper.resume_sweeper.ResumeSweeper"
    max_batch_size: int | None = None
    params: dict | None = None


ConfigStore.instance().store(group="hydra/sweeper", name="resume", node=ResumeSweeperConf,
                             provider="gwcnn_repro")


class ResumeSweeper(BasicSweeper):
    """:class:`BasicSweeper` whose batches leave out the jobs whose run is FINISHED."""

    def get_job_batch(self) -> Sequence[Sequence[str]]:
        from gwcnn_repro.cli.resume import pending_jobs

        batch = super().get_job_batch()
        return pending_jobs(self.hydra_context.config_loader, self.config, batch)
