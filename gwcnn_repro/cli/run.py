"""``gwcnn-run``: one cell x seed of the paper's tables, tracked in MLflow, skipped when done.

    gwcnn-run cell=split10_distorted profile=smoke                    # one configuration
    gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR   # every table

:func:`main` is the thin Hydra shell; :func:`run` a plain function of the composed config, as
lightning-hydra-template's ``train(cfg)``: build the typed config, claim the run hash in the
store (:mod:`gwcnn_repro.tracking.claim`: done, running elsewhere, resumed from its checkpoint,
or new), run the cell (or the figure) with the checkpointing hooks of
:mod:`gwcnn_repro.train.checkpoint`, log it. A bad setting exits with one line naming the key,
the value and what is allowed (no traceback). SIGTERM / SIGINT checkpoint at the next safe
point, mark the run KILLED and exit 128 + the signal (a sweep's job: a failed job).
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf, open_dict

# These machines reach no outside service: MLflow's usage telemetry stays off unless the
# user turns it on (MLFLOW_DISABLE_TELEMETRY=false). Set before any job imports mlflow.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
REPO_DIR = CONF_DIR.parent

log = logging.getLogger(__name__)


def resolved(cfg: DictConfig) -> dict:
    """The composed config as a plain dict, interpolations resolved, without ``hydra``."""
    conf = OmegaConf.to_container(cfg, resolve=True)
    conf.pop("hydra", None)
    return conf


@dataclass(frozen=True)
class Job:
    """What a job is, besides the cell's settings: its names, tables, sweep and tracking."""

    cell: str
    seed: int
    fold: int | None
    tables: tuple[int, ...]
    figure: str | None
    profile: str
    sweep: str
    sweep_tables: tuple[int, ...]

    @classmethod
    def from_conf(cls, conf: dict) -> Job:
        figure = (conf.get("figure") or {}).get("name")
        return cls(cell=str(conf["cell"]["name"]), seed=int(conf["seed"]),
                   fold=conf["data"].get("fold"),
                   tables=() if figure else tuple(int(t) for t in conf["cell"]["tables"]),
                   figure=figure, profile=str(conf["profile"]["name"]),
                   sweep=str(conf["sweep"]["name"]),
                   sweep_tables=tuple(int(t) for t in conf["sweep"]["tables"]))

    @property
    def what(self) -> str:
        return self.cell if self.fold is None else f"{self.cell} fold {self.fold}"

    @property
    def run_name(self) -> str:
        fold = "" if self.fold is None else f"fold{self.fold}/"
        return f"{self.figure or self.cell}/{fold}seed{self.seed}"


def run(cfg: DictConfig) -> dict:
    """Run one cell x seed unless the store already has it FINISHED or someone runs it now;
    a KILLED run of it with a checkpoint is resumed (the same run, from the checkpoint).

    Returns:
        ``{"status": "finished" | "skipped" | "running", "run_id", "config_hash", "cell",
        "seed", "metrics", "resumed_from"}`` (metrics and resumed_from only when it ran).

    Raises:
        Preempted: SIGTERM or SIGINT stopped it (checkpointed; the run is KILLED).
    """
    from gwcnn_repro.train.config import CellConfig

    conf = resolved(cfg)
    cell_cfg = CellConfig.from_dict(conf)  # every field checked before any work (no torch yet)
    job = Job.from_conf(conf)
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store, job_hash
    from gwcnn_repro.tracking.claim import claim_run
    from gwcnn_repro.tracking.runs import tracked_run
    from gwcnn_repro.train.checkpoint import (
        CellHooks,
        Checkpointer,
        KillPoint,
        checkpoint_dir,
        stop_on_signals,
    )

    h = job_hash(cell_cfg, conf.get("figure"))
    summary = {"cell": job.cell, "seed": job.seed, "config_hash": h,
               **({"figure": job.figure} if job.figure else {})}
    tr = conf["tracking"]
    uri = str(tr["uri"])
    exp_id = ensure_store(uri, str(tr["experiment"]))
    client = MlflowClient(tracking_uri=uri)
    ckpt = Checkpointer(checkpoint_dir(cell_cfg.paths.cache_dir, h))
    claim = claim_run(client, uri, exp_id, h, resumable=ckpt.resume_label,
                      new_run=lambda: _run_tags(conf, cell_cfg, job, h, uri, exp_id),
                      reopen_parent=job.sweep == "single")
    if claim.state in ("done", "running"):
        if claim.state == "done" and ckpt.manifest().get("run_id") == claim.run_id:
            ckpt.clear()  # left by a run killed between FINISHED and its clean-up
        log.info("%s seed %d (%s): %s as run %s", job.what, job.seed, h, claim.state,
                 claim.run_id)
        return {**summary, "status": "skipped" if claim.state == "done" else "running",
                "run_id": claim.run_id}
    if claim.state == "run":
        ckpt.start(claim.run_id, config_hash=h)
    hooks = CellHooks(ckpt, every_s=cell_cfg.resources.checkpoint_every_s,
                      within_epoch_s=cell_cfg.resources.checkpoint_within_epoch_s,
                      attempt=claim.resume_count, kill_at=KillPoint.from_env())
    system_metrics = bool(tr.get("system_metrics", True))
    with tracked_run(client, claim.run_id, close_parent=claim.close_parent,
                     attempt=claim.resume_count, system_metrics=system_metrics) as rid, \
            stop_on_signals(hooks):
        metrics = _execute(client, rid, conf, cell_cfg, job, claim, hooks)
    if not cell_cfg.resources.keep_checkpoints:
        ckpt.clear()
    return {**summary, "status": "finished", "run_id": rid, "metrics": metrics,
            "resumed_from": claim.resumed_from}


def _run_name(conf: dict, job: Job) -> str:
    """``<cell>/seed<k>``; a search's trial adds its number (the sweeper launches trial n as
    Hydra job n), so the trials of one cell are told apart in the UI."""
    if not conf.get("optimized_metric"):
        return job.run_name
    try:
        from hydra.core.hydra_config import HydraConfig

        return f"{job.run_name} · trial {HydraConfig.get().job.num}"
    except (ValueError, AttributeError):  # outside a Hydra job
        return job.run_name


def _run_tags(conf: dict, cell_cfg, job: Job, h: str, uri: str, exp_id: str):
    """The tags of a new child and the parent to close with it (one this call created for a
    single run outside a sweep, else None)."""
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

    from gwcnn_repro.provenance import command_line
    from gwcnn_repro.report.tables import parent_tags
    from gwcnn_repro.tracking import settings_hash
    from gwcnn_repro.tracking.callback import sweep_group
    from gwcnn_repro.tracking.runs import KIND_CELL, KIND_FIGURE, ensure_parents, parent_key

    tr = conf["tracking"]
    group = sweep_group(tr["group"], conf["paths"]["output_dir"])
    key = parent_key(job.tables, job.sweep_tables, job.sweep)
    command = tr["command"] or command_line()
    # the commit and source: MLflow's run-context tags (gwcnn_repro.tracking.context)
    common = {"profile": job.profile, "experiment": job.sweep}
    parents = ensure_parents(uri, exp_id, group, [key], {**common, "command": command},
                             {key: parent_tags(key, conf["data"], job.profile, group)})
    parent_id, created = parents[key]
    tags = {
        **common, "kind": KIND_FIGURE if job.figure else KIND_CELL, "cell": job.cell,
        "tables": ",".join(map(str, job.tables)), "seed": str(job.seed), "config_hash": h,
        "settings_hash": settings_hash(cell_cfg), "command": command, "sweep_group": group,
        MLFLOW_PARENT_RUN_ID: parent_id, MLFLOW_RUN_NAME: _run_name(conf, job),
        **({"figure": job.figure} if job.figure else {}),
        **({"fold": str(job.fold)} if job.fold is not None else {}),
        # a trial of a hyper-parameter search (conf/hparams_search/): what it was scored on
        **({"hparams_search": job.sweep, "optimized_metric": str(conf["optimized_metric"])}
           if conf.get("optimized_metric") else {}),
    }
    return tags, parent_id if created else None


def _execute(client, run_id: str, conf: dict, cell_cfg, job: Job, claim, hooks) -> dict:
    """Log the config, run the cell (or draw the figure), log the result; the headline
    metrics. A resumed run keeps its params (they cannot change) and adds its config as
    ``config.resume<n>.yaml``; its metrics go on from the steps it has."""
    import time

    from gwcnn_repro.tracking.record import MetricLogger, config_yaml, log_cell_result, log_config

    yaml_text = config_yaml(conf)
    if claim.state == "resume":
        client.log_text(run_id, yaml_text, f"config.resume{claim.resume_count}.yaml")
        hooks.log_metrics = MetricLogger.of_run(client, run_id)
    else:
        log_config(client, run_id, conf, yaml_text)
        hooks.log_metrics = MetricLogger(client, run_id)
    if cell_cfg.resources.torch_threads:
        import torch

        torch.set_num_threads(int(cell_cfg.resources.torch_threads))
    _ensure_synthetic(cell_cfg)
    if job.figure:
        from gwcnn_repro.cli.figure_job import run_figure_job
        from gwcnn_repro.provenance import machine_summary
        from gwcnn_repro.tracking.context import run_commit

        data_env = f"GWCNN_DATA={cell_cfg.paths.data_dir} "
        command = claim.tags["command"]
        return run_figure_job(client, run_id, conf, cell_cfg, {
            "command": command if "GWCNN_DATA=" in command else data_env + command,
            "git_commit": run_commit(claim.tags), "profile": job.profile,
            "machine": machine_summary(cell_cfg.resources.device)})
    from gwcnn_repro.tracking.usage import (
        UsageMeter,
        attempts_wall_s,
        earlier_attempts,
        usage_recorder,
    )
    from gwcnn_repro.train.experiment import run_cell

    t0 = time.perf_counter()
    usage = UsageMeter.start()
    recorder = usage_recorder(client, run_id, claim.resume_count, usage)
    recorder.start()
    try:
        res = run_cell(cell_cfg, hooks=hooks)
    finally:  # a stop from outside leaves this attempt's figures for the resume to add
        recorder.stop()
    hooks.flush()
    inputs = _log_inputs(client, run_id, cell_cfg, res.data)  # first: the model links them
    log_cell_result(client, run_id, res, cell_cfg.paths.output_dir, logger=hooks.log_metrics,
                    inputs=inputs)
    # cpu_s, peak_rss_mb, wall_s: this attempt's, plus those its killed attempts left in their
    # tags (wall_s only when every earlier attempt left its wall time)
    cpu0, peak0 = earlier_attempts(claim.tags, claim.resume_count)
    wall0 = attempts_wall_s(claim.tags, claim.resume_count)
    now = usage.metrics()
    figures = [("cpu_s", now["cpu_s"] + cpu0, 0),
               ("peak_rss_mb", max(now["peak_rss_mb"], peak0), 0)]
    if wall0 is not None:
        figures.append(("wall_s", now["wall_s"] + wall0, 0))
    hooks.log_metrics(figures)
    log.info("%s seed %d: accuracy %.3f, mAP %.3f in %.1f s (run %s%s)", job.what, job.seed,
             res.metrics["test_accuracy"], res.metrics["test_map"], time.perf_counter() - t0,
             run_id, f", resumed from {claim.resumed_from}" if claim.resumed_from else "")
    return {k: res.metrics[k] for k in ("test_accuracy", "test_map")}


def _log_inputs(client, run_id: str, cell_cfg, data) -> list:
    """The run's train / val / test sets as MLflow inputs (gwcnn_repro/tracking/inputs.py);
    a store that refuses them costs the run its lineage, not its result. Returns the sets
    logged (none after a refusal)."""
    from gwcnn_repro.tracking.inputs import log_cell_inputs

    try:
        sets = log_cell_inputs(client, run_id, cell_cfg, data)
    except Exception as e:
        log.warning("could not log the inputs of run %s: %s", run_id, e)
        return []
    for s in sets:
        log.debug("input %s (%s, %s): %s", s.name, s.context, s.digest, s.source)
    return sets


def _ensure_synthetic(cell_cfg) -> None:
    """One job writes a synthetic set; the others wait for it and reuse it."""
    if cell_cfg.data.dataset != "synthetic":
        return
    from gwcnn_repro.tracking.store import file_lock
    from gwcnn_repro.train.experiment import index_records

    with file_lock(Path(cell_cfg.paths.cache_dir) / "synthetic.lock"):
        index_records(cell_cfg)


def setting_error_line(err: Exception, cfg: DictConfig | None = None) -> str:
    """The one line a bad setting exits with; names the profile knob a key interpolates."""
    msg = str(err).splitlines()[0]
    key = msg.split("=", 1)[0].split(":", 1)[0].strip()
    if cfg is not None and key:
        node = cfg
        for part in key.split("."):  # the unresolved value: "${profile.grid_size}"?
            node = node._get_node(part) if hasattr(node, "_get_node") else None
            if node is None:
                break
        raw = node._value() if node is not None else None
        if isinstance(raw, str) and raw.startswith("${") and raw.endswith("}"):
            msg += f" (set by {raw[2:-1]})"
    return f"gwcnn-run: error: {msg}"


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> dict | float:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from gwcnn_repro.errors import SettingError
    from gwcnn_repro.train.checkpoint import Preempted

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    with open_dict(cfg):
        if not cfg.tracking.group:
            cfg.tracking.group = str(Path(hc.sweep.dir if multirun else hc.run.dir).absolute())
        if not cfg.tracking.command:
            cfg.tracking.command = " ".join(["gwcnn-run", *hc.overrides.task])
    try:
        out = run(cfg)
        if multirun:  # the next rerun's resume sweeper reads this job's hash without composing
            from gwcnn_repro.cli.resume import remember_job_hash

            remember_job_hash(cfg.paths.cache_dir, hc.runtime.config_sources, hc.overrides.task,
                              out["config_hash"])
        if cfg.get("optimized_metric"):  # a search (conf/hparams_search/) reads one number
            from gwcnn_repro.cli.hparams_search import search_value

            return search_value(str(cfg.tracking.uri), out, str(cfg.optimized_metric))
        return out
    except SettingError as e:
        # SystemExit passes through Hydra's error report: one line, no traceback.
        print(setting_error_line(e, cfg), file=sys.stderr)
        raise SystemExit(2) from None
    except Preempted as e:
        import multiprocessing
        import signal

        in_process = multiprocessing.current_process().name == "MainProcess"
        if multirun and (e.signum not in (signal.SIGTERM, signal.SIGINT) or not in_process):
            # submitit's requeue signal (its handler takes over), or a job in a worker of the
            # launcher's pool: a failed job of the sweep (the sweep exits non-zero)
            raise
        # SIGTERM / SIGINT ask the process to stop: in a sweep that runs its jobs in its own
        # process (the basic launcher, joblib with n_jobs=1, as the campaign's lanes run),
        # Hydra would record the job failed and start the next one, which no signal would
        # then stop. SystemExit is no Exception: it ends the sweep.
        what = "the sweep stops here (rerun it to resume)" if multirun else "rerun to resume"
        print(f"gwcnn-run: {e}; checkpointed, the run is KILLED; {what}", file=sys.stderr)
        raise SystemExit(128 + e.signum) from None


if __name__ == "__main__":
    main()
