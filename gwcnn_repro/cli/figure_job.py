"""One figure cell of ``experiment=figures``: the composed config -> a figure, logged to MLflow.

``gwcnn-run`` (cli/run.py) hands a job whose config has a ``figure`` section here instead of to
``run_cell``. The figure's settings are ``figure.*`` (conf/figure/<name>.yaml) minus the job
keys below; the data, solver and training settings are the cell's (the :class:`CellConfig`
``cli/run.py`` built), and the figure goes through the cell's own stages
(:mod:`gwcnn_repro.train.experiment`: ``prepare_cell_data``, ``map_shapes``, ``fit_d0``,
``classify``, ``evaluate``), so it is drawn from exactly the shapes and maps its table cell uses.

Where Figs. 7-9 get their learned D0 (``figure.d0``):

- ``auto``: the learned D0 of the table cell with the same settings (the config without
  ``figure``: same config hash), FINISHED in the store ``tracking.d0_uri`` (default
  ``tracking.uri``); failing that, the
  newest FINISHED run tagged with the same cell, profile and seed; failing that, ``learn``;
- ``learn``: run the Siamese stage here (stage 2, ``fit_d0``; ``figure.learn_epochs`` epochs;
  null: the cell's);
- ``grid``: the cell's initial grid ``D0_init`` (``grid.initial``; Fig. 9 on the grid; Figs. 7/8
  then show twice the same);
- ``runs:/<run id>/model/learned_D0.pt`` (any MLflow artifact URI), or a file path written by
  ``MetricLearningResult.save`` (or holding a bare (M,M) tensor).

Fig. 9 draws a trained CNN. Under ``auto``, when that table cell run logged its model
(:mod:`gwcnn_repro.tracking.model`) with the figure's classes and image shape, the figure
loads it and its D0 (:func:`cell_model`) instead of training a CNN; otherwise it trains one at
the D0 above. Its ``classifier`` and ``d0_source`` notes say which.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import time
from pathlib import Path

import torch

from gwcnn_repro.figures import (
    FIGURES,
    MODEL_FIGURES,
    load_cell_data,
    make_figure,
    write_readme,
    write_sidecar,
)
from gwcnn_repro.figures.shapes import FigureData
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig

log = logging.getLogger(__name__)

#: Keys of ``figure`` that steer the job, not the figure function.
JOB_KEYS = ("name", "version", "d0", "learn_epochs")
D0_ARTIFACT = "model/learned_D0.pt"


def _load_d0_file(path: str | Path) -> tuple[torch.Tensor, str]:
    from gwcnn_repro.train.metric_learning import MetricLearningResult

    try:
        r = MetricLearningResult.load(path)
    except (KeyError, TypeError, IndexError):  # not a MetricLearningResult: a bare tensor
        return torch.as_tensor(torch.load(path, weights_only=True)).float(), "learned D0"
    n = len(r.history) - 1
    if r.best_epoch == 0:
        return r.D0.float(), f"learned D0 (kept epoch 0 of {n}: the initial grid)"
    return r.D0.float(), f"learned D0 (Siamese epoch {r.best_epoch} of {n})"


def learning_config(cfg: CellConfig, epochs: int | None = None) -> CellConfig:
    """The cell's settings with D0 learned (from ``cfg.grid.initial``) for ``epochs`` Siamese
    epochs (None: the cell's): what stage 2 (``fit_d0``) runs for a figure's own D0."""
    ml = cfg.metric_learning
    if epochs is not None:
        ml = dataclasses.replace(ml, epochs=int(epochs))
    grid = dataclasses.replace(cfg.grid, kind="learned", init=cfg.grid.initial)
    return dataclasses.replace(cfg, grid=grid, metric_learning=ml)


def _learn_here(data: FigureData, epochs: int | None) -> tuple[torch.Tensor, str, str]:
    """Learn D0 as the table cell would (stage 2, ``fit_d0``, with its Siamese settings;
    ``epochs`` if given), once per settings: the result is kept under ``paths.figures_d0_dir``
    (keyed by the config hash of those settings and the epochs) and reused, under a lock, by the
    other figure jobs."""
    from gwcnn_repro.tracking import config_hash
    from gwcnn_repro.tracking.store import file_lock

    cfg = learning_config(data.cfg, epochs)
    n = cfg.metric_learning.epochs
    paths = cfg.paths
    d0_dir = Path(paths.figures_d0_dir or Path(paths.output_dir or ".") / "figures")
    d0_dir.mkdir(parents=True, exist_ok=True)
    path = d0_dir / f"{config_hash(cfg)}_epochs{n}.pt"
    with file_lock(path.with_suffix(".lock")):
        if not path.is_file():
            log.info("learning D0 (%d Siamese epochs) into %s", n, path)
            experiment.fit_d0(data, cfg).learned.save(path)
            how = f"learned by this job ({n} epochs), kept as {path}"
        else:
            how = f"learned by an earlier figure job ({n} epochs), {path}"
    D0, label = _load_d0_file(path)
    return D0, label, how


def _from_store(uri: str, conf: dict, cfg: CellConfig) -> tuple[str, str] | None:
    """(run id, how it was found) of the table cell's FINISHED run in the store, or None: the
    run with the cell's config hash (``cfg`` has no figure section), else the newest FINISHED
    run tagged with the same cell, profile and seed."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import config_hash
    from gwcnn_repro.tracking.runs import KIND_CELL, finished_runs, search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(str(conf["tracking"]["experiment"]))
    if exp is None:
        return None
    h = config_hash(cfg)
    runs = [r for r in finished_runs(client, exp.experiment_id, h)
            if r.data.tags.get("kind") == KIND_CELL]
    if runs:
        return runs[0].info.run_id, f"table cell run with config hash {h}"
    cell, profile = conf["cell"]["name"], conf["profile"]["name"]
    runs = search_all(client, exp.experiment_id,
                      f"tags.kind = '{KIND_CELL}' and tags.cell = '{cell}' and "
                      f"tags.profile = '{profile}' and tags.seed = '{cfg.seed}' and "
                      "attributes.status = 'FINISHED'")
    runs.sort(key=lambda r: r.info.end_time or 0, reverse=True)
    if runs:
        return runs[0].info.run_id, (f"newest FINISHED {cell}/{profile}/seed {cfg.seed} "
                                     f"run (config hash {h} not found)")
    return None


def resolve_d0(spec: str, conf: dict, data: FigureData, out_dir: Path,
               learn_epochs: int | None = None) -> tuple[torch.Tensor, str, str]:
    """(D0, its label for captions, where it came from) for ``figure.d0`` = ``spec``."""
    import mlflow

    spec = str(spec)
    if spec == "grid":
        return data.D0_init, data.D0_label, "grid"
    if spec == "learn":
        D0, label, how = _learn_here(data, learn_epochs)
        return _snap(D0, label, data), label, how
    uri = str(conf["tracking"].get("d0_uri") or conf["tracking"]["uri"])
    if spec == "auto":
        found = _from_store(uri, conf, data.cfg)
        if found is None:
            log.warning("no FINISHED %s run in %s: learning D0 here", conf["cell"]["name"], uri)
            D0, label, how = _learn_here(data, learn_epochs)
            return _snap(D0, label, data), label, f"{how}; no table run in {uri}"
        run_id, how = found
        spec = f"runs:/{run_id}/{D0_ARTIFACT}"
        source = f"{spec} in {uri} ({how})"
    else:
        source = spec
    if spec.startswith(("runs:/", "mlflow-artifacts:/", "models:/")):
        tmp = Path(tempfile.mkdtemp(prefix="d0-", dir=out_dir))
        path = mlflow.artifacts.download_artifacts(artifact_uri=spec, dst_path=str(tmp),
                                                   tracking_uri=uri)
    else:
        path = spec
    D0, label = _load_d0_file(path)
    return _snap(D0, label, data), label, source


def _snap(D0: torch.Tensor, label: str, data: FigureData) -> torch.Tensor:
    """The grid itself when learning kept the initial grid: the stored D0 went through
    LearnableMetric's softplus and back, so it differs in the last bits, which would move a
    tSNE and miss the grid's cached maps."""
    if "kept epoch 0" in label or (D0.shape == data.D0_init.shape
                                   and torch.allclose(D0, data.D0_init, atol=1e-6)):
        return data.D0_init
    return D0


def cell_model(conf: dict, data: FigureData):
    """(the logged model, where it came from) of the table cell's FINISHED run that ``auto``
    finds (:func:`_from_store`), when that run logged one that fits ``data`` (classes, image
    shape); else (None, "")."""
    from mlflow import MlflowClient

    from gwcnn_repro.figures.fig9 import model_matches
    from gwcnn_repro.predict import load_model
    from gwcnn_repro.tracking.model import run_model

    uri = str(conf["tracking"].get("d0_uri") or conf["tracking"]["uri"])
    found = _from_store(uri, conf, data.cfg)
    if found is None:
        return None, ""
    run_id, how = found
    logged = run_model(MlflowClient(tracking_uri=uri), run_id)
    if logged is None:
        log.info("run %s logged no model: the figure trains its classifier", run_id)
        return None, ""
    model_uri = f"models:/{logged.model_id}"
    model = load_model(model_uri, tracking_uri=uri)
    if not model_matches(model, data):
        log.warning("%s (run %s) has other classes or image shape than the figure's data: "
                    "the figure trains its classifier", model_uri, run_id)
        return None, ""
    return model, f"{model_uri}, the model of run {run_id} in {uri} ({how})"


def run_figure_job(client, run_id: str, conf: dict, cell_cfg: CellConfig,
                   provenance: dict[str, str]) -> dict[str, float]:
    """Draw the figure of ``conf["figure"]`` from the data of the cell ``cell_cfg`` (stage 1),
    into ``cell_cfg.paths.output_dir``/figures, log it to the run, copy it to
    ``cell_cfg.paths.figures_dir`` (when set) and rebuild that folder's README.

    Returns:
        The measured numbers.
    """
    from gwcnn_repro.tracking.record import log_figure_result

    t0 = time.perf_counter()
    fig = conf["figure"]
    name = str(fig["name"])
    if name not in FIGURES:
        raise ValueError(f"figure.name must be one of {sorted(FIGURES)}, got {name!r}")
    settings = {k: v for k, v in fig.items() if k not in JOB_KEYS}
    paths = cell_cfg.paths
    out = Path(paths.output_dir or ".") / "figures"
    out.mkdir(parents=True, exist_ok=True)
    data = load_cell_data(cell_cfg)
    D0, label, source, model = None, "", "", None
    if name in MODEL_FIGURES and str(fig.get("d0", "auto")) == "auto":
        model, source = cell_model(conf, data)
    if model is not None:
        grid = model.spec.grid
        label = "learned D0 of the logged model" if grid == "learned" else f"{grid} grid"
        log.info("%s: the classifier and D0 of %s", name, source)
    elif FIGURES[name].needs_d0:
        D0, label, source = resolve_d0(fig.get("d0", "auto"), conf, data, out,
                                       fig.get("learn_epochs"))
        log.info("%s: D0 from %s (%s)", name, source, label)
    res = make_figure(name, data, settings, out, D0=D0, d0_label=label or "learned D0",
                      model=model)
    wall = time.perf_counter() - t0
    res.metrics["wall_s"] = round(wall, 1)
    if source:
        res.notes["d0_source"] = source
    log_figure_result(client, run_id, res)
    target = paths.figures_dir
    if target:
        target = Path(target)
        target.mkdir(parents=True, exist_ok=True)
        for p in res.pngs.values():
            shutil.copyfile(p, target / Path(p).name)
        write_sidecar(res, target, provenance)
        write_readme(target)
    return res.metrics
