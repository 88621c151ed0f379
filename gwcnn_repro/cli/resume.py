"""Which jobs of a sweep are left to run: their run hash is not FINISHED in the store.

Used by the ``resume`` sweeper (``hydra_plugins/gwcnn_resume_sweeper``) before it launches a
batch. Each job's config is composed here, in the launching process, as the launcher would
compose it, and hashed from the typed config exactly as the job hashes itself
(:func:`gwcnn_repro.tracking.job_hash`); one query lists the FINISHED hashes of the store.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

#: ``paths.output_dir`` interpolates Hydra's job runtime, which a composed-ahead config has not
#: got yet; it never enters the hash, so any value does.
_NO_OUTPUT = "paths.output_dir=unused"


def job_config(config_loader, sweep_config: DictConfig, overrides: Sequence[str]) -> dict:
    """One job's composed config, resolved, without the ``hydra`` node."""
    cfg = config_loader.load_sweep_config(sweep_config, [*overrides, _NO_OUTPUT])
    conf = OmegaConf.to_container(cfg, resolve=False)
    conf.pop("hydra", None)
    return OmegaConf.to_container(OmegaConf.create(conf), resolve=True)


def finished_hashes(uri: str, experiment: str) -> set[str]:
    """The ``config_hash`` tags of every FINISHED run of the experiment (one query)."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return set()
    runs = search_all(client, exp.experiment_id, "attributes.status = 'FINISHED'")
    return {r.data.tags["config_hash"] for r in runs if "config_hash" in r.data.tags}


def pending_jobs(config_loader, sweep_config: DictConfig,
                 batch: Sequence[Sequence[str]]) -> list[Sequence[str]]:
    """The jobs of ``batch`` whose run hash is not FINISHED (all of them when a job's config
    does not build: the job itself then reports the error)."""
    from gwcnn_repro.errors import SettingError
    from gwcnn_repro.tracking import job_hash
    from gwcnn_repro.train.config import CellConfig

    t0 = time.perf_counter()
    tr = sweep_config.tracking
    done = finished_hashes(str(tr.uri), str(tr.experiment))
    if not done:
        return list(batch)
    left = []
    for overrides in batch:
        try:
            conf = job_config(config_loader, sweep_config, overrides)
            h = job_hash(CellConfig.from_dict(conf), conf.get("figure"))
        except SettingError:
            left.append(overrides)
            continue
        if h not in done:
            left.append(overrides)
    log.info("resume: %d of %d jobs already FINISHED in %s, %d to launch (checked in %.1f s)",
             len(batch) - len(left), len(batch), tr.uri, len(left), time.perf_counter() - t0)
    return left
