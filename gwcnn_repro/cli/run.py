"""``gwcnn-run``: one cell x seed of the paper's tables, tracked in MLflow, skipped when done.

    gwcnn-run cell=split10_distorted profile=smoke                    # one configuration
    gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR   # every table

:func:`main` is the thin Hydra shell: it fills in the sweep group and the job's command from
Hydra's runtime and calls :func:`run`, a plain function of the composed config.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf, open_dict

# These machines reach no outside service: MLflow's usage telemetry stays off unless the
# user turns it on (MLFLOW_DISABLE_TELEMETRY=false). Set before any job imports mlflow.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"

log = logging.getLogger(__name__)


def resolved(cfg: DictConfig) -> dict:
    """The composed config as a plain dict, interpolations resolved, without ``hydra``."""
    conf = OmegaConf.to_container(cfg, resolve=True)
    conf.pop("hydra", None)
    return conf


def run(cfg: DictConfig) -> dict:
    """Run one cell x seed unless the store already has it FINISHED.

    Steps: resolve the config, build the :class:`CellConfig`, hash the result settings; create
    the store/experiment if missing (under a lock); skip a FINISHED hash; mark a dead RUNNING run
    of the hash KILLED; find (or create) the parent run; open the child run, log the config,
    run the cell, log metrics and artifacts, end the run FINISHED (FAILED on an error, KILLED
    on Ctrl-C). It exports ``paths.data_dir`` / ``paths.cache_dir`` as ``GWCNN_DATA`` /
    ``GWCNN_CACHE`` for this process, which is where run_cell reads them.

    Returns:
        ``{"status": "finished" | "skipped" | "running", "run_id", "config_hash", "cell",
        "seed", "metrics"}`` (metrics only when it ran).
    """
    from mlflow import MlflowClient
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

    from gwcnn_repro.cli.cell_config import build_cell_config
    from gwcnn_repro.provenance import command_line, git_commit
    from gwcnn_repro.tracking import config_hash, ensure_store, settings_hash
    from gwcnn_repro.tracking.callback import sweep_group
    from gwcnn_repro.tracking.record import log_cell_result, log_config
    from gwcnn_repro.tracking.runs import (
        KIND_CELL,
        KIND_FIGURE,
        ensure_parents,
        parent_key,
        process_tag,
        resume_state,
    )
    from gwcnn_repro.tracking.store import file_lock

    conf = resolved(cfg)
    # run_cell reads the data and cache roots from the environment (gwcnn_repro.settings).
    os.environ["GWCNN_DATA"] = str(conf["paths"]["data_dir"])
    os.environ["GWCNN_CACHE"] = str(conf["paths"]["cache_dir"])
    cell_cfg = build_cell_config(conf)
    h = config_hash(conf)
    cell, seed = conf["cell"]["name"], int(conf["seed"])
    fold = conf["data"].get("fold")  # ModelNet's cross-validation fold, or None
    what = cell if fold is None else f"{cell} fold {fold}"
    # A figure cell (conf/figure/, experiment=figures) draws from the cell's data; it belongs to
    # no table, and its run is a kind=figure child that the table reports skip.
    figure = (conf.get("figure") or {}).get("name")
    tables = [] if figure else [int(t) for t in conf["cell"]["tables"]]
    summary = {"cell": cell, "seed": seed, "config_hash": h, **({"figure": figure} if figure
                                                                 else {})}

    tr = conf["tracking"]
    uri = str(tr["uri"])
    exp_id = ensure_store(uri, str(tr["experiment"]))
    client = MlflowClient(tracking_uri=uri)
    state, run_id = resume_state(client, exp_id, h)
    if state != "run":
        log.info("%s seed %d (%s): %s as run %s", what, seed, h, state, run_id)
        return {**summary, "status": "skipped" if state == "done" else "running",
                "run_id": run_id}

    group = sweep_group(tr["group"], conf["paths"]["output_dir"])
    sweep = conf["sweep"]
    key = parent_key(tables, [int(t) for t in sweep["tables"]], str(sweep["name"]))
    command = tr["command"] or command_line()
    commit = git_commit(cwd=CONF_DIR.parent)
    common = {"git_commit": commit, "profile": str(conf["profile"]["name"]),
              "experiment": str(sweep["name"])}
    parents = ensure_parents(uri, exp_id, group, [key], {**common, "command": command})
    parent_id, parent_created = parents[key]
    run = client.create_run(exp_id, tags={
        **common, "kind": KIND_FIGURE if figure else KIND_CELL, "cell": cell,
        "tables": ",".join(map(str, tables)), "seed": str(seed), "config_hash": h,
        "settings_hash": settings_hash(conf), "command": command, "sweep_group": group,
        "process": process_tag(), MLFLOW_PARENT_RUN_ID: parent_id,
        MLFLOW_RUN_NAME: f"{figure or cell}/{'' if fold is None else f'fold{fold}/'}seed{seed}",
        **({"figure": figure} if figure else {}), **({"fold": str(fold)} if fold is not None
                                                      else {}),
    })
    run_id = run.info.run_id
    status = "FAILED"
    try:
        log_config(client, run_id, conf, OmegaConf.to_yaml(conf))
        threads = conf["trainer"]["torch_threads"]
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        if cell_cfg.dataset == "synthetic":
            # One job writes the synthetic set; the others wait and reuse it.
            from gwcnn_repro.settings import cache_root
            from gwcnn_repro.train.experiment import index_records

            with file_lock(cache_root() / "synthetic.lock"):
                index_records(cell_cfg)
        if figure:
            from gwcnn_repro.cli.figure_job import run_figure_job
            from gwcnn_repro.provenance import machine_summary

            data_env = f"GWCNN_DATA={conf['paths']['data_dir']} "
            metrics = run_figure_job(client, run_id, conf, cell_cfg, {
                "command": command if "GWCNN_DATA=" in command else data_env + command,
                "git_commit": commit, "profile": common["profile"],
                "machine": machine_summary(cell_cfg.device)})
            status = "FINISHED"
            return {**summary, "status": "finished", "run_id": run_id, "metrics": metrics}
        from gwcnn_repro.train.experiment import run_cell

        t0 = time.perf_counter()
        res = run_cell(cell_cfg)
        log_cell_result(client, run_id, res, cell_cfg.out_dir)
        log.info("%s seed %d: accuracy %.3f, mAP %.3f in %.1f s (run %s)", what, seed,
                 res.metrics["test_accuracy"], res.metrics["test_map"],
                 time.perf_counter() - t0, run_id)
        status = "FINISHED"
        return {**summary, "status": "finished", "run_id": run_id,
                "metrics": {k: res.metrics[k] for k in ("test_accuracy", "test_map")}}
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        client.set_terminated(run_id, status=status)
        if parent_created:
            # Nobody else opened this parent (a single run, or run() called directly).
            client.set_terminated(parent_id, status=status)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> dict:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    with open_dict(cfg):
        if not cfg.tracking.group:
            cfg.tracking.group = str(Path(hc.sweep.dir if multirun else hc.run.dir).absolute())
        if not cfg.tracking.command:
            cfg.tracking.command = " ".join(["gwcnn-run", *hc.overrides.task])
    return run(cfg)


if __name__ == "__main__":
    main()
