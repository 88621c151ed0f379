"""The paper-size campaign (issue 18): its plan, the sweeps that carry it out, how far it has got.

The plan (``scripts/paper_plan.yaml``) lists groups of sweeps, each a set of cells × seeds (×
ModelNet folds) at one profile; ``scripts/paper_runs.sh`` runs them in order
(:func:`sweep_lines`), and ``gwcnn-report --progress FILE`` writes where each planned job stands
(:func:`collect_progress`, :func:`render_progress`): FINISHED (with its test accuracy and mAP),
running (with its stage and epoch), stopped (KILLED, or RUNNING but dead by
:func:`~gwcnn_repro.tracking.runs.run_alive`: the next ``paper_runs.sh`` resumes it from its
checkpoint), failed, or not started.

What is left is an **estimate** in wall-clock seconds at the campaign's own pace, from a cost
model with seven units, each priced by what the store's runs of the plan's profile measured:

- a Siamese shape-epoch (the training pairs' steps, warm): a paper-protocol run's
  ``time/siamese_epoch_s`` over its training shapes (the median of its last ``PACE_WINDOW``
  epochs, once it has ``PACE_EPOCHS``; epoch 0, the initial D0's scoring, and epoch 1, the
  cold first maps, left out);
- a first-epoch shape (epoch 1 of the Siamese stage, whose maps start cold: 50 iterations, not
  5): the Siamese shape-epoch × how much longer a run's epoch 1 took than its next epochs,
  ``NEAR_EPOCHS`` of them (their median; a cold-protocol run's epochs less its validation
  shapes at the pace below, once that is measured). A ratio to epochs run beside it, at the
  same load on the cores, and not epoch 1's seconds themselves: those were measured beside
  whatever else ran then (1570 s against 660 s two epochs later, once). Until a run has
  ``NEAR_EPOCHS_MIN`` such epochs, epoch 1's seconds over its training shapes; priced as a
  cold map until one is measured;
- a validation shape-epoch (protocol ``cold`` only: each epoch also maps the shapes of its fixed
  validation pairs cold and warm, ``n_val`` = 2 × ``metric_learning.val_pairs`` of them at most):
  a cold-protocol run's warm epoch (median, as above) less its training part, over its
  validation shapes. The training part is the epoch's own GW seconds
  (``time/siamese_epoch_gw_s``, the training steps' solves) × a paper-protocol epoch's ratio
  of its seconds to its GW seconds (about 1.03), both measured within an epoch; runs without
  GW seconds: the training shapes at the Siamese shape-epoch pace, which, measured in other
  runs at other times, can be off by the load on the cores then. Priced as a cold map until
  one is measured (a validation shape is a cold map and a warm one);
- a cold map (the final maps of every shape at the kept D0): ``maps_s`` over the maps a
  FINISHED run solved (``n_train + n_test − maps_cached``), or, where every run read its maps
  from the Γ cache, the runs' timed cold solve per shape (``gw_initial_s``); a fixed grid's
  maps are counted once per cell (its seeds share them through the Γ cache);
- a classifier image-epoch: ``classifier_epoch_s`` over the run's training images;
- a no-map shape (the histogram baselines, which train no CNN): a FINISHED no-map run's
  ``total_s`` over its shapes (train and test); until one is measured, such a job is priced as
  its classifier epochs;
- a prepared shape (the shape cache's entry: sampling, D, descriptors): a run's
  ``preprocess_s`` over the shapes it prepared (``preprocess_prepared``, logged since
  2026-12-25); until one is measured, priced as a cold map (the same order at n = 1000). The
  shapes missing from this machine's shape cache (every one on a new machine) are paid by the
  first unfinished job that reads them (:func:`preparing_jobs`).

Each unit is measured twice: over all the plan's runs, and over each dataset's own
(:func:`dataset_paces`); a job is priced by its dataset's paces, the plan's where its dataset's
runs have not measured a unit (a ModelNet10 shape-epoch took 0.55 s, SHREC'11's 0.42, at the
same n and grid), or, for a dataset the plan's ``price_like`` names, first its kin dataset's
(ModelNet40 is priced by ModelNet10's runs until it has its own). A learned cell's grid tSNE
plot maps its sample of the shapes (at most ``train.artifacts.TSNE_MAX_SHAPES``) at the initial
grid: the first learned job of a dataset pays those cold maps (:func:`grid_plot_maps`), later
ones read them from the Γ cache.

A job's Siamese epoch costs n_train × the shape-epoch + n_val × the validation shape-epoch, and
its epoch 1 n_train × the first-epoch shape + n_val × the validation shape-epoch; once a job has
``PACE_EPOCHS`` warm epochs, its own median epoch prices its remaining epochs instead. A unit no
run has measured yet (and with no stand-in above) is priced "unknown" and the job's estimate
says so. Not counted:
the initial D0's scoring, the test maps' share of a learned cell's epochs, and, on a new
machine, the Γ cache's maps the finished runs had made (fixed grids, the grid tSNE plot). The
campaign's remaining time is the lanes' schedule (:meth:`Progress.finish_times`): the
``parallel`` lanes of ``paper_runs.sh`` take the jobs in plan order, each the next one nobody
runs, so the estimate simulates that queue.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from gwcnn_repro.errors import SettingError

#: The plan of issue 18's campaign.
PLAN_FILE = Path(__file__).resolve().parents[2] / "scripts" / "paper_plan.yaml"
#: Siamese epochs a job's own pace is the median of (its latest, epochs >= 2).
PACE_EPOCHS = 5
#: ... and of at most its latest this many: wide enough that half an hour of other work on the
#: cores (a test suite, a preprocessing job: measured 1.5x slower epochs) does not set the pace,
#: recent enough to follow a warm chain that speeds up as it converges (300 -> 200 s an epoch)
PACE_WINDOW = 15
#: The epochs after epoch 1 its cost is a ratio to (epochs 2 .. 1 + NEAR_EPOCHS), and how many
#: of them a run needs for its ratio to count.
NEAR_EPOCHS = 5
NEAR_EPOCHS_MIN = 3
#: Statuses of a planned job, in the order the report sorts them.
STATUSES = ("finished", "running", "stopped", "failed", "not started")


class PlanError(SettingError):
    """The campaign's plan file is unreadable or malformed (the message names the file)."""


# --- the plan -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """One planned cell × seed (× fold): one run of the store once it has started."""

    group: int
    sweep: str
    cell: str
    seed: int
    fold: int | None = None
    optional: bool = False  # its sweep is optional: run if time allows, not needed to finish

    @property
    def key(self) -> tuple[str, int, int]:
        """(cell, seed, fold) as the store tags a run (fold −1 without folds)."""
        return self.cell, self.seed, -1 if self.fold is None else self.fold

    @property
    def label(self) -> str:
        fold = "" if self.fold is None else f"/fold{self.fold}"
        return f"{self.cell}/seed{self.seed}{fold}"

    def overrides(self, profile: str) -> list[str]:
        """The Hydra overrides of this job alone (as ``gwcnn-run`` would be given them)."""
        out = [f"profile={profile}", f"cell={self.cell}", f"seed={self.seed}"]
        return out + ([] if self.fold is None else [f"data.fold={self.fold}"])


@dataclass(frozen=True)
class Sweep:
    """One ``gwcnn-run -m`` of the plan: its cells × seeds × folds."""

    name: str
    group: int
    cells: tuple[str, ...]
    seeds: tuple[int, ...]
    folds: tuple[int, ...] | None = None
    #: run if time allows (the lanes run it in its place): the campaign is complete without it
    optional: bool = False

    def overrides(self) -> list[str]:
        """The sweep's Hydra overrides (the profile and sweep dir are the caller's)."""
        out = [f"cell={','.join(self.cells)}", f"seed={','.join(map(str, self.seeds))}"]
        if self.folds is not None:
            out.append(f"data.fold={','.join(map(str, self.folds))}")
        return out

    def jobs(self) -> list[Job]:
        folds: tuple[int | None, ...] = self.folds if self.folds is not None else (None,)
        return [Job(self.group, self.name, c, s, f, self.optional)
                for c, s, f in itertools.product(self.cells, self.seeds, folds)]


@dataclass(frozen=True)
class Plan:
    """The campaign: its profile, the jobs at a time, its groups of sweeps in order."""

    path: Path
    profile: str
    parallel: int
    groups: dict[int, tuple[Sweep, ...]]
    #: dataset -> the dataset whose runs price its units until its own runs measure them
    price_like: dict[str, str] = field(default_factory=dict)

    def sweeps(self, groups: Iterable[int] | None = None) -> list[Sweep]:
        wanted = list(self.groups) if groups is None else list(groups)
        for g in wanted:
            if g not in self.groups:
                raise PlanError(f"{self.path}: no group {g} (groups: "
                                f"{', '.join(map(str, self.groups))})")
        return [s for g in wanted for s in self.groups[g]]

    def jobs(self) -> list[Job]:
        """Every planned job once, in plan order (a job listed twice keeps its first place)."""
        seen: dict[tuple[str, int, int], Job] = {}
        for s in self.sweeps():
            for j in s.jobs():
                seen.setdefault(j.key, j)
        return list(seen.values())


def _ints(value, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not value or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value):
        raise PlanError(f"{where}: want a non-empty list of integers >= 0, got {value!r}")
    return tuple(value)


def load_plan(path: str | Path = PLAN_FILE) -> Plan:
    """Read and check a plan file.

    Raises:
        PlanError: the file is missing, not YAML, or a field is missing or of the wrong type;
            the message names the file and the field.
    """
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as e:
        raise PlanError(f"{path}: cannot read the plan ({e.strerror})") from e
    except yaml.YAMLError as e:
        raise PlanError(f"{path}: not YAML ({e})") from e
    if not isinstance(raw, dict):
        raise PlanError(f"{path}: want a mapping with profile, parallel and groups")
    missing = [k for k in ("profile", "parallel", "groups") if k not in raw]
    if missing:
        raise PlanError(f"{path}: missing {', '.join(missing)}")
    unknown = sorted(set(raw) - {"profile", "parallel", "groups", "price_like"})
    if unknown:
        raise PlanError(f"{path}: unknown key(s) {', '.join(unknown)}")
    parallel = raw["parallel"]
    if not isinstance(parallel, int) or isinstance(parallel, bool) or parallel < 1:
        raise PlanError(f"{path}: parallel must be an integer >= 1, got {parallel!r}")
    if not isinstance(raw["profile"], str) or not raw["profile"]:
        raise PlanError(f"{path}: profile must be a profile's name, got {raw['profile']!r}")
    if not isinstance(raw["groups"], dict) or not raw["groups"]:
        raise PlanError(f"{path}: groups must map group numbers to lists of sweeps")
    groups: dict[int, tuple[Sweep, ...]] = {}
    names: set[str] = set()
    for g, sweeps in raw["groups"].items():
        if not isinstance(g, int) or isinstance(g, bool):
            raise PlanError(f"{path}: group {g!r} is not a number")
        if not isinstance(sweeps, list) or not sweeps:
            raise PlanError(f"{path}: group {g} must be a non-empty list of sweeps")
        out = []
        for i, s in enumerate(sweeps):
            where = f"{path}: group {g}, sweep {i + 1}"
            if not isinstance(s, dict):
                raise PlanError(f"{where}: want a mapping (name, cells, seeds[, folds])")
            bad = sorted(set(s) - {"name", "cells", "seeds", "folds", "optional"})
            if bad or not {"name", "cells", "seeds"} <= set(s):
                raise PlanError(f"{where}: keys must be name, cells, seeds and optionally "
                                f"folds and optional, got {', '.join(map(str, s))}")
            optional = s.get("optional", False)
            if not isinstance(optional, bool):
                raise PlanError(f"{where}: optional must be true or false, got {optional!r}")
            name = s["name"]
            if not isinstance(name, str) or not name.replace("_", "").isalnum():
                raise PlanError(f"{where}: name must be a word (a sweep folder), got {name!r}")
            if name in names:
                raise PlanError(f"{where}: sweep name {name!r} used twice")
            names.add(name)
            cells = s["cells"]
            if not isinstance(cells, list) or not cells or not all(
                    isinstance(c, str) and c for c in cells):
                raise PlanError(f"{where} ({name}): cells must be a non-empty list of cell "
                                f"names, got {cells!r}")
            folds = _ints(s["folds"], f"{where} ({name}): folds") if "folds" in s else None
            out.append(Sweep(name, g, tuple(cells), _ints(s["seeds"], f"{where} ({name}): "
                                                                      "seeds"), folds, optional))
        groups[g] = tuple(out)
    like = raw.get("price_like") or {}
    if not isinstance(like, dict) or not all(
            isinstance(k, str) and k and isinstance(v, str) and v for k, v in like.items()):
        raise PlanError(f"{path}: price_like must map dataset names to dataset names, "
                        f"got {like!r}")
    for k, v in like.items():
        if k == v or like.get(v) is not None:
            raise PlanError(f"{path}: price_like: {k} -> {v} must name a dataset priced by "
                            f"its own runs (no self or chain)")
    return Plan(path, raw["profile"], parallel, groups, dict(like))


def sweep_lines(plan: Plan, groups: Iterable[int] | None = None) -> list[str]:
    """One tab-separated line per sweep of ``groups`` (default: all), in order: the group, the
    sweep's name, its overrides; what ``scripts/paper_runs.sh`` reads."""
    return ["\t".join([str(s.group), s.name, *s.overrides()]) for s in plan.sweeps(groups)]


# --- the store ----------------------------------------------------------------------------------

@dataclass
class RunState:
    """What a started job's run has logged (its latest run of the plan's profile)."""

    run_id: str
    status: str  # MLflow's: FINISHED, RUNNING, KILLED, FAILED
    start_ms: int
    end_ms: int | None
    heartbeat: float | None
    alive: bool  # RUNNING and its process alive (tracking.runs.run_alive)
    metrics: dict[str, float]
    siamese_epoch_s: dict[int, float] = field(default_factory=dict)  # epoch -> seconds
    #: epoch -> the seconds of its training steps' GW solves (``time/siamese_epoch_gw_s``)
    siamese_gw_s: dict[int, float] = field(default_factory=dict)
    classifier_epochs: int = 0
    params: dict[str, str] = field(default_factory=dict)
    #: the wall seconds its attempts ran so far (their ``usage.attempt<k>`` tags, or its
    #: ``wall_s`` once FINISHED); None where an attempt left none (then end − start is used)
    attempts_wall_s: float | None = None
    resumed: bool = False  # resume_count > 0: more than one attempt


def _attempts_wall(status: str, metrics: Mapping[str, float], tags: Mapping[str, str]
                   ) -> float | None:
    """:attr:`RunState.attempts_wall_s` of a run: a FINISHED run's ``wall_s`` metric; else its
    attempts 0 .. ``resume_count`` from their tags (the last one's is at most a minute old)."""
    from gwcnn_repro.tracking.usage import attempts_wall_s

    if status == "FINISHED":
        return metrics.get("wall_s")
    try:
        return attempts_wall_s(tags, int(tags.get("resume_count", "0") or 0) + 1)
    except ValueError:  # a malformed tag: fall back to end − start
        return None


def _latest(runs: list[RunState]) -> RunState:
    """A FINISHED run if there is one (the latest to end), else the latest to start."""
    done = [r for r in runs if r.status == "FINISHED"]
    if done:
        return max(done, key=lambda r: r.end_ms or 0)
    return max(runs, key=lambda r: r.start_ms)


def read_run_states(uri: str, profile: str, experiment: str = "gwcnn", now: float | None = None
                    ) -> dict[tuple[str, int, int], RunState]:
    """(cell, seed, fold) -> its run of ``profile`` (:func:`_latest`), with the Siamese epochs'
    times and the classifier's epochs. Runs of a validation split (the trials of a search) are
    not the campaign's. ``now``: the clock of the liveness check (tests)."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.tables import is_tuned
    from gwcnn_repro.tracking.runs import KIND_CELL, run_alive, search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return {}
    flt = f"tags.kind = '{KIND_CELL}' and tags.profile = '{profile}'"
    by_key: dict[tuple[str, int, int], list] = {}
    for r in search_all(client, exp.experiment_id, flt):
        t = r.data.tags
        if is_tuned(dict(r.data.params)):
            continue
        key = (t.get("cell", "?"), int(t.get("seed", -1)), int(t.get("fold", -1)))
        by_key.setdefault(key, []).append(r)
    out = {}
    for key, runs in by_key.items():
        best = _latest([RunState(
            run_id=r.info.run_id, status=r.info.status, start_ms=r.info.start_time or 0,
            end_ms=r.info.end_time, heartbeat=_float(r.data.tags.get("heartbeat")),
            alive=r.info.status == "RUNNING" and run_alive(r, now),
            metrics=dict(r.data.metrics), params=dict(r.data.params),
            attempts_wall_s=_attempts_wall(r.info.status, r.data.metrics, r.data.tags),
            resumed=int(r.data.tags.get("resume_count", "0") or 0) > 0) for r in runs])
        # The epochs' times price the cost model's units, a finished run's too.
        best.siamese_epoch_s = {int(m.step): float(m.value) for m in
                                client.get_metric_history(best.run_id, "time/siamese_epoch_s")}
        best.siamese_gw_s = {int(m.step): float(m.value) for m in client.get_metric_history(
            best.run_id, "time/siamese_epoch_gw_s")}
        best.classifier_epochs = max((int(m.step) for m in client.get_metric_history(
            best.run_id, "time/classifier_epoch_s")), default=0)
        out[key] = best
    return out


def where_it_is(state: RunState) -> str:
    """A started, unfinished run in a few words: its status (:func:`_status`) and stage, e.g.
    ``running: Siamese epoch 57 of 100`` (the totals from the run's own settings)."""
    p = state.params
    total = {k: int(p[k]) if str(p.get(k, "")).isdigit() else None
             for k in ("metric_learning.epochs", "trainer.epochs")}
    stage = _stage(max(state.siamese_epoch_s, default=0), total["metric_learning.epochs"],
                   state.classifier_epochs, total["trainer.epochs"],
                   learned=p.get("grid.kind") == "learned")
    return f"{_status(state)}: {stage}"


def _stage(sia_done: int, sia_total: int | None, clf_done: int, clf_total: int | None,
           epoch_s: float = math.nan, learned: bool = False) -> str:
    """What a started run does now, from its epochs done (totals None: unknown, "?");
    ``epoch_s``: its Siamese seconds per epoch, when measured; ``learned``: the run learns D0
    (a learned run with no Siamese epoch logged is in its first, whose maps start cold)."""
    if clf_done:
        return f"classifier epoch {clf_done} of {'?' if clf_total is None else clf_total}"
    if not sia_done:
        if learned and sia_total:
            return f"Siamese epoch 1 of {sia_total} under way (its maps start cold)"
        return "preparing / cold maps"
    if sia_total is not None and sia_done >= sia_total:
        return "cold maps at the kept D0"
    stage = f"Siamese epoch {sia_done} of {'?' if sia_total is None else sia_total}"
    return stage if math.isnan(epoch_s) else f"{stage}, {epoch_s:.0f} s per epoch"


def unfinished_runs(uri: str, profile: str, experiment: str = "gwcnn", now: float | None = None
                    ) -> dict[str, list[str]]:
    """cell -> ``seed S[, fold F] <where_it_is>`` for each (seed, fold) of the profile with a
    started run and none FINISHED: what the tables say beside a cell's finished runs."""
    out: dict[str, list[str]] = {}
    for (cell, seed, fold), st in sorted(read_run_states(uri, profile, experiment, now).items()):
        if st.status == "FINISHED":
            continue
        where = f"seed {seed}" + (f", fold {fold}" if fold >= 0 else "")
        out.setdefault(cell, []).append(f"{where} {where_it_is(st)}")
    return out


def _float(v: str | None) -> float | None:
    try:
        return float(v) if v is not None else None
    except ValueError:
        return None


# --- the cost model -----------------------------------------------------------------------------

@dataclass(frozen=True)
class JobShape:
    """What a job must compute, from its composed config: ``learned`` / ``fixed`` / ``none``
    (no map: a baseline), its Siamese and classifier epochs, its training and test shapes."""

    maps: str
    siamese_epochs: int
    classifier_epochs: int
    n_train: int
    n_test: int
    dataset: str = ""  # data.name: the shapes the job shares the shape cache with
    n_shapes: int = 0  # every indexed shape it prepares (train, val and test)
    n_points: int = 0
    n_cells: int = 0  # the grid's M
    dense_d: bool = True  # data.dense_d: shape-cache entries with the dense D
    #: shapes of the cold validation pairs each Siamese epoch maps (protocol cold; at most
    #: 2 × metric_learning.val_pairs, fewer where pairs share a shape); 0 under "paper"
    n_val: int = 0
    #: the shape-cache entries it reads: jobs with the same set share their preparation
    #: ("" for tests' stand-ins: the started-dataset rule of :func:`preparing_jobs`)
    prepare_set: str = ""


def job_shape(job: Job, profile: str) -> JobShape:
    """Compose the job's config as ``gwcnn-run`` would and count its shapes (the dataset's
    index only: nothing is read or prepared)."""
    from gwcnn_repro.cli.prepare import cell_config
    from gwcnn_repro.train import experiment

    _, cfg = cell_config(job.overrides(profile), jobs=1, threads=1, progress=False)
    records = experiment.index_records(cfg)
    n_train = sum(r.split == "train" for r in records)
    n_test = sum(r.split == "test" for r in records)
    if cfg.model.kind != "gwcnn":
        maps = "none"
    else:
        maps = "learned" if cfg.grid.kind == "learned" else "fixed"
    ml = cfg.metric_learning
    n_val = (min(n_train, 2 * ml.val_pairs)
             if maps == "learned" and ml.protocol == "cold" else 0)
    settings = experiment.shape_settings(cfg)
    prepare_set = json.dumps({"dataset": cfg.data.name, **settings,
                              "features": list(settings["features"])}, sort_keys=True,
                             default=str)
    return JobShape(maps, ml.epochs if maps == "learned" else 0,
                    cfg.trainer.epochs, n_train, n_test, dataset=cfg.data.name,
                    n_shapes=len(records), n_points=cfg.data.n_points,
                    n_cells=cfg.grid.size ** 2, dense_d=cfg.data.dense_d, n_val=n_val,
                    prepare_set=prepare_set)


def job_to_prepare(job: Job, profile: str) -> int:
    """The shapes the job's preprocessing would prepare into this machine's shape cache now
    (:func:`~gwcnn_repro.data.shapes_to_prepare`: its whole set on a new machine, none once a
    job has filled it)."""
    from gwcnn_repro.cli.prepare import cell_config
    from gwcnn_repro.data import shapes_to_prepare
    from gwcnn_repro.train import experiment

    _, cfg = cell_config(job.overrides(profile), jobs=1, threads=1, progress=False)
    return shapes_to_prepare(experiment.index_records(cfg), **experiment.shape_settings(cfg))


#: The paces' names on the page, by field (value, run count).
PACE_NAMES = {("siamese", "n_siamese"): "Siamese shape-epoch",
              ("first_epoch", "n_first"): "first-epoch shape",
              ("validation", "n_validation"): "validation shape-epoch",
              ("cold_map", "n_cold"): "cold map",
              ("classifier", "n_classifier"): "classifier image-epoch",
              ("no_map", "n_no_map"): "no-map shape",
              ("prepare", "n_prepare"): "prepared shape"}


@dataclass(frozen=True)
class Paces:
    """Seconds per unit (NaN: not measured yet): a Siamese shape-epoch, a cold map, a classifier
    image-epoch, a first-epoch shape, a validation shape-epoch (the module docstring); and how
    many runs each is the median of."""

    siamese: float
    cold_map: float
    classifier: float
    n_siamese: int = 0
    n_cold: int = 0
    n_classifier: int = 0
    first_epoch: float = math.nan
    validation: float = math.nan
    n_first: int = 0
    n_validation: int = 0
    no_map: float = math.nan
    n_no_map: int = 0
    prepare: float = math.nan
    n_prepare: int = 0

    def overlay(self, base: Paces) -> Paces:
        """These paces where they are measured, ``base``'s (with their run counts) elsewhere:
        a dataset's own paces over the whole plan's."""
        out = {}
        for value, count in PACE_NAMES:
            src = base if math.isnan(getattr(self, value)) else self
            out[value], out[count] = getattr(src, value), getattr(src, count)
        return Paces(**out)

    @property
    def first_epoch_or_map(self) -> float:
        """The first-epoch shape's price: measured, else a cold map's."""
        return self.cold_map if math.isnan(self.first_epoch) else self.first_epoch

    @property
    def prepare_or_map(self) -> float:
        """A prepared shape's price: measured, else a cold map's (the same order at n = 1000:
        0.93 s against 0.74 s a ModelNet10 shape in ``gwcnn-bench modelnet``)."""
        return self.cold_map if math.isnan(self.prepare) else self.prepare

    @property
    def validation_or_map(self) -> float:
        """The validation shape-epoch's price: measured, else a cold map's."""
        return self.cold_map if math.isnan(self.validation) else self.validation


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan


def run_siamese_pace(state: RunState, n_train: int) -> float:
    """A run's seconds per Siamese shape-epoch: the median of its last PACE_WINDOW warm epochs
    (epoch >= 2) over its training shapes (a cold-protocol run's epochs include its validation
    maps); NaN before it has PACE_EPOCHS of them."""
    warm = _recent_warm(state)
    if len(warm) < PACE_EPOCHS or n_train <= 0:
        return math.nan
    return statistics.median(state.siamese_epoch_s[e] for e in warm) / n_train


def _first_epoch(firsts: list[tuple[float, float, int, int]], pace: float, val: float
                 ) -> list[float]:
    """The first-epoch shape's measurements (module docstring): ``pace`` × each run's epoch 1
    over its next epochs, where runs have those and ``pace`` is known; else epoch 1's seconds
    over the training shapes. A cold-protocol run (n_val > 0) counts once its validation
    pace ``val`` is known, its validation shapes taken off both epochs."""
    ratios, absolute = [], []
    for e1, near, n_train, n_val in firsts:
        off = 0.0
        if n_val:
            if math.isnan(val):
                continue
            off = n_val * val
        absolute.append(max(0.0, e1 - off) / n_train)
        if not math.isnan(near) and near - off > 0:
            ratios.append(max(0.0, e1 - off) / (near - off))
    if ratios and not math.isnan(pace):
        return [r * pace for r in ratios]
    return absolute


def _recent_warm(state: RunState) -> list[int]:
    """The warm epochs (>= 2) a run's pace is the median of: its last PACE_WINDOW."""
    return sorted(e for e in state.siamese_epoch_s if e >= 2)[-PACE_WINDOW:]


def _validation(states: Mapping[Job, RunState], shapes: Mapping[Job, JobShape], pace: float,
                cold_protocol: list[tuple[float, int, int]]) -> list[float]:
    """The validation shape-epoch's measurements (module docstring). Where the runs logged
    their training steps' GW seconds, a cold-protocol epoch's training part is those seconds
    × how much longer a paper-protocol epoch is than its GW seconds (median; about 1.03): a
    ratio within each epoch, whatever else shared the cores then. Else the epoch less its
    training shapes at the paper runs' pace."""
    ratios, cold = [], []
    for job, st in states.items():
        eps = [e for e in _recent_warm(st) if st.siamese_gw_s.get(e, 0.0) > 0]
        if len(eps) < PACE_EPOCHS:
            continue
        if shapes[job].n_val:
            cold.append((st, eps, shapes[job].n_val))
        else:
            ratios.append(statistics.median(st.siamese_epoch_s[e] / st.siamese_gw_s[e]
                                            for e in eps))
    if ratios and cold:
        rho = statistics.median(ratios)
        return [statistics.median(max(0.0, st.siamese_epoch_s[e] - rho * st.siamese_gw_s[e])
                                  for e in eps) / n_val for st, eps, n_val in cold]
    if math.isnan(pace):
        return []
    return [max(0.0, e - n_train * pace) / n_val for e, n_train, n_val in cold_protocol]


def measure_paces(states: Mapping[Job, RunState], shapes: Mapping[Job, JobShape]) -> Paces:
    """The plan's paces: medians over its runs (:class:`Paces`)."""
    siamese, cold, timed, clf, no_map, prepare = [], [], [], [], [], []
    cold_protocol = []  # (warm epoch seconds, n_train, n_val) of the cold-protocol runs
    firsts = []  # (epoch-1 seconds, its next epochs' median or NaN, n_train, n_val)
    for job, st in states.items():
        sh = shapes[job]
        p = run_siamese_pace(st, sh.n_train)
        if not math.isnan(p):
            if sh.n_val:
                cold_protocol.append((p * sh.n_train, sh.n_train, sh.n_val))
            else:
                siamese.append(p)
        if 1 in st.siamese_epoch_s and sh.n_train > 0:
            near = [st.siamese_epoch_s[e] for e in range(2, 2 + NEAR_EPOCHS)
                    if e in st.siamese_epoch_s]
            firsts.append((st.siamese_epoch_s[1], _median(near) if len(near) >= NEAR_EPOCHS_MIN
                           else math.nan, sh.n_train, sh.n_val))
        m = st.metrics
        if st.status == "FINISHED":
            solved = sh.n_train + sh.n_test - m.get("maps_cached", 0.0)
            if sh.maps != "none" and solved > 0 and m.get("maps_s", 0.0) > 0:
                cold.append(m["maps_s"] / solved)
            if m.get("classifier_epoch_s", 0.0) > 0 and sh.n_train > 0:
                clf.append(m["classifier_epoch_s"] / sh.n_train)
            if sh.maps == "none" and m.get("total_s", 0.0) > 0 and sh.n_train + sh.n_test:
                no_map.append(m["total_s"] / (sh.n_train + sh.n_test))
        if m.get("gw_initial_s", 0.0) > 0:
            timed.append(m["gw_initial_s"])
        if m.get("preprocess_prepared", 0.0) > 0 and m.get("preprocess_s", 0.0) > 0:
            prepare.append(m["preprocess_s"] / m["preprocess_prepared"])
    if not cold:  # every map came from the Γ cache: the runs' timed cold solves instead
        cold = timed
    pace = _median(siamese)
    val = _validation(states, shapes, pace, cold_protocol)
    first = _first_epoch(firsts, pace, _median(val))
    return Paces(pace, _median(cold), _median(clf), len(siamese), len(cold), len(clf),
                 first_epoch=_median(first), validation=_median(val), n_first=len(first),
                 n_validation=len(val), no_map=_median(no_map), n_no_map=len(no_map),
                 prepare=_median(prepare), n_prepare=len(prepare))


@dataclass
class JobProgress:
    """A planned job: its status, how far it has got, what is left (estimated)."""

    job: Job
    shape: JobShape
    status: str
    state: RunState | None
    stage: str  # what it does now / did last
    elapsed_s: float  # wall time so far (a finished run's whole)
    remaining_s: float  # NaN: a unit it needs is not measured yet

    @property
    def wall_has_stops(self) -> bool:
        """Its wall time so far is end − start of a resumed run (an attempt left no wall time):
        it includes the time the run lay stopped."""
        st = self.state
        return st is not None and st.attempts_wall_s is None and st.resumed

    @property
    def done_fraction(self) -> float:
        if self.status == "finished":
            return 1.0
        if math.isnan(self.remaining_s) or self.elapsed_s + self.remaining_s <= 0:
            return math.nan
        return self.elapsed_s / (self.elapsed_s + self.remaining_s)


def _status(state: RunState | None) -> str:
    if state is None:
        return "not started"
    if state.status == "FINISHED":
        return "finished"
    if state.status == "FAILED":
        return "failed"
    if state.alive:
        return "running"
    return "stopped"  # KILLED, or RUNNING with its process gone: resumable


def _end_s(state: RunState, status: str, now: float) -> float:
    """Until when a run's wall time counts: now while it runs; its last heartbeat when it died
    RUNNING; else its end (a resumed run's end_time is its earlier attempt's while it runs)."""
    if status == "running":
        return now
    if state.status == "RUNNING":
        return state.heartbeat if state.heartbeat is not None else state.start_ms / 1000
    return (state.end_ms or state.start_ms) / 1000


def estimate(job: Job, shape: JobShape, state: RunState | None, paces: Paces,
             fixed_maps_done: bool, now: float, plot_maps: int = 0,
             prepare_shapes: int = 0) -> JobProgress:
    """One job's progress and its remaining seconds under the cost model (module docstring);
    ``plot_maps``: the cold maps at the initial grid its grid tSNE plot makes (the first
    learned job of a dataset; later ones read them from the Γ cache); ``prepare_shapes``: the
    shapes it prepares into the shape cache (the first job of a dataset no job has started)."""
    status = _status(state)
    if state is None:
        elapsed = 0.0
    elif state.attempts_wall_s is not None:  # the time it ran, not the time it lay stopped
        elapsed = state.attempts_wall_s
    else:
        elapsed = max(0.0, _end_s(state, status, now) - state.start_ms / 1000)
    if status == "finished":
        m = state.metrics
        stage = (f"test accuracy {100 * m.get('test_accuracy', math.nan):.1f} %, "
                 f"mAP {m.get('test_map', math.nan):.3f}")
        return JobProgress(job, shape, status, state, stage, elapsed, 0.0)
    sia_done = max(state.siamese_epoch_s, default=0) if state else 0
    clf_done = state.classifier_epochs if state else 0
    own = run_siamese_pace(state, shape.n_train) if state else math.nan
    left = 0.0
    if shape.maps == "learned":
        val = shape.n_val * paces.validation_or_map
        epoch = own * shape.n_train if not math.isnan(own) else shape.n_train * paces.siamese + val
        warm_left = shape.siamese_epochs - max(sia_done, 1)
        if sia_done == 0 and shape.siamese_epochs > 0:  # epoch 1: the first maps are cold
            left += shape.n_train * paces.first_epoch_or_map + val
        left += max(0, warm_left) * epoch
    maps_pending = shape.maps == "learned" or (shape.maps == "fixed" and not fixed_maps_done)
    if maps_pending and clf_done == 0:
        left += (shape.n_train + shape.n_test) * paces.cold_map
    if plot_maps:
        left += plot_maps * paces.cold_map
    if prepare_shapes:
        left += prepare_shapes * paces.prepare_or_map
    if shape.maps == "none" and not math.isnan(paces.no_map):
        left += (shape.n_train + shape.n_test) * paces.no_map  # a rerun starts it over
    else:
        left += max(0, shape.classifier_epochs - clf_done) * shape.n_train * paces.classifier
    stage = "–" if state is None else _stage(
        sia_done if shape.maps == "learned" else 0, shape.siamese_epochs, clf_done,
        shape.classifier_epochs, own * shape.n_train, learned=shape.maps == "learned")
    return JobProgress(job, shape, status, state, stage, elapsed, left)


@dataclass
class Progress:
    """The whole campaign's progress (:func:`collect_progress`)."""

    plan: Plan
    jobs: list[JobProgress]
    paces: Paces
    now: float
    #: each dataset's paces (:func:`dataset_paces`), which price its jobs
    dataset_paces: dict[str, Paces] = field(default_factory=dict)
    #: shapes missing from this machine's shape cache, by ``JobShape.prepare_set``
    to_prepare: dict[str, int] = field(default_factory=dict)
    #: the jobs that pay them (:func:`preparing_jobs`)
    preparing: dict[Job, int] = field(default_factory=dict)

    def remaining_s(self, jobs: Iterable[JobProgress] | None = None) -> float:
        return sum(j.remaining_s for j in (self.jobs if jobs is None else jobs))

    def by_group(self) -> dict[int, list[JobProgress]]:
        out: dict[int, list[JobProgress]] = {}
        for j in self.jobs:
            out.setdefault(j.job.group, []).append(j)
        return out

    def finish_times(self) -> dict[Job, float]:
        """Seconds of campaign time from now until each unfinished job ends, as
        ``paper_runs.sh``'s lanes would run them (simulated): each running job holds a lane for
        its remaining time; the others (stopped and failed ones are run again) start in plan
        order, each on the lane that frees first. ``inf`` for a job of unknown cost, and for
        every later job on its lane (none is, while the lane's time is unknown)."""
        return {job: end for job, (_, end) in self.schedule().items()}

    def schedule(self) -> dict[Job, tuple[float, float]]:
        """(start, end) in seconds of campaign time from now of each unfinished job, by the
        simulation of :meth:`finish_times` (a running job starts at 0; a job starts exactly
        when the job before it on its lane ends)."""
        import heapq

        out: dict[Job, tuple[float, float]] = {}
        free: list[float] = []
        for j in self.jobs:
            if j.status == "running":
                out[j.job] = (0.0, _known(j.remaining_s))
                free.append(out[j.job][1])
        free += [0.0] * max(0, self.plan.parallel - len(free))
        heapq.heapify(free)
        for j in self.jobs:
            if j.status in ("finished", "running"):
                continue
            start = heapq.heappop(free)
            out[j.job] = (start, start + _known(j.remaining_s))
            heapq.heappush(free, out[j.job][1])
        return out

    def campaign_s(self, required_only: bool = False) -> float:
        """Campaign time from now until the last job ends (:meth:`finish_times`), or with
        ``required_only`` the last job of a sweep that is not optional; 0 when all are
        finished, inf when a cost is unknown."""
        return max((t for j, t in self.finish_times().items()
                    if not (required_only and j.optional)), default=0.0)


def _known(seconds: float) -> float:
    return math.inf if math.isnan(seconds) else seconds


def collect_progress(uri: str, plan: Plan, experiment: str = "gwcnn",
                     shape_of: Callable[[Job, str], JobShape] = job_shape,
                     now: float | None = None,
                     to_prepare_of: Callable[[Job, str], int] = job_to_prepare) -> Progress:
    """Every planned job's progress from the store at ``uri`` (``shape_of``: how a job's work
    is counted, by default from its composed config; ``to_prepare_of``: the shapes it has to
    prepare on this machine, asked once per ``JobShape.prepare_set``; ``now``: the clock, for
    tests)."""
    now = time.time() if now is None else now
    jobs = plan.jobs()
    shapes: dict[Job, JobShape] = {}
    cache: dict[tuple, JobShape] = {}
    for j in jobs:  # seeds of one cell and fold have the same counts
        k = (j.cell, j.fold)
        if k not in cache:
            cache[k] = shape_of(j, plan.profile)
        shapes[j] = cache[k]
    datasets = {sh.dataset for sh in shapes.values()}
    for ds, kin in plan.price_like.items():
        if kin not in datasets:
            raise PlanError(f"{plan.path}: price_like: {ds} -> {kin}: no planned job is on "
                            f"dataset {kin!r} (datasets: {', '.join(sorted(datasets))})")
    found = read_run_states(uri, plan.profile, experiment, now)
    states = {j: found[j.key] for j in jobs if j.key in found}
    paces = measure_paces(states, shapes)
    by_dataset = dataset_paces(states, shapes, paces, plan.price_like)
    fixed_done = {j.cell for j, s in states.items() if s.status == "FINISHED"}
    plots = grid_plot_maps(jobs, shapes, states)
    to_prepare: dict[str, int] = {}
    for j in jobs:
        ps = shapes[j].prepare_set
        if ps and ps not in to_prepare:
            to_prepare[ps] = to_prepare_of(j, plan.profile)
    preps = preparing_jobs(jobs, shapes, states, to_prepare)
    out = [estimate(j, shapes[j], states.get(j), by_dataset.get(shapes[j].dataset, paces),
                    j.cell in fixed_done, now, plots.get(j, 0), preps.get(j, 0))
           for j in jobs]
    return Progress(plan, out, paces, now, by_dataset, to_prepare, preps)


def dataset_paces(states: Mapping[Job, RunState], shapes: Mapping[Job, JobShape],
                  paces: Paces, price_like: Mapping[str, str] | None = None
                  ) -> dict[str, Paces]:
    """Each dataset's paces: what its own runs measured (:func:`measure_paces` over them);
    for a unit they have not measured, its kin's (``price_like[dataset]``, the plan's
    ``price_like``) where the kin's runs measured it, else the whole plan's ``paces``. A
    ModelNet10 Siamese shape-epoch took 0.55 s where SHREC'11's took 0.42 (the same n and
    grid), so a dataset's jobs are priced by its own runs once it has them; and ModelNet40's
    per-shape costs equal ModelNet10's (``gwcnn-bench modelnet``), so before its first run
    ModelNet10's price it better than SHREC'11's."""
    price_like = price_like or {}
    own: dict[str, Paces | None] = {}  # None: no run of the dataset
    for ds in sorted({sh.dataset for sh in shapes.values()}):
        mine = {j: st for j, st in states.items() if shapes[j].dataset == ds}
        own[ds] = measure_paces(mine, shapes) if mine else None
    out = {}
    for ds, mine in own.items():
        kin = own.get(price_like.get(ds, ""))
        under = kin.overlay(paces) if kin is not None else paces
        out[ds] = mine.overlay(under) if mine is not None else under
    return out


def preparing_jobs(jobs: Iterable[Job], shapes: Mapping[Job, JobShape],
                   states: Mapping[Job, RunState],
                   to_prepare: Mapping[str, int] | None = None) -> dict[Job, int]:
    """The shapes each job prepares into the shared shape cache.

    Where ``to_prepare`` counts a job's ``prepare_set`` (the entries missing from this
    machine's cache, :func:`job_to_prepare`), the first job of the set in plan order that has
    not FINISHED prepares them all (the lanes share the work; the first to start pays it in
    the schedule): a new machine's resume, a stopped first job's remainder and a Euclidean
    cell's own entries are priced. Otherwise (tests' stand-ins), a dataset's whole set, by
    its first job in plan order, when no job of the dataset has a run yet (a started dataset
    counts as cached). Jobs whose shapes have no dataset name prepare nothing."""
    to_prepare = to_prepare or {}
    started = {shapes[j].dataset for j in states}
    seen: set[str] = set()
    out = {}
    for j in jobs:
        sh = shapes[j]
        if sh.prepare_set in to_prepare:
            st = states.get(j)
            if sh.prepare_set in seen or (st is not None and st.status == "FINISHED"):
                continue
            seen.add(sh.prepare_set)
            if to_prepare[sh.prepare_set]:
                out[j] = to_prepare[sh.prepare_set]
        elif sh.dataset and sh.dataset not in started and sh.n_shapes:
            out[j] = sh.n_shapes
            started.add(sh.dataset)
    return out


def grid_plot_maps(jobs: Iterable[Job], shapes: Mapping[Job, JobShape],
                   states: Mapping[Job, RunState]) -> dict[Job, int]:
    """The cold maps a learned job's grid tSNE plot makes at the initial grid: its sample of
    the dataset's shapes (``train.artifacts.TSNE_MAX_SHAPES``), made by the first learned job
    of the dataset in plan order that has not FINISHED, when none of the dataset has
    (after one, the Γ cache has them). Cells of one dataset that map other distances (a
    Euclidean D) make their own; the rule counts them once per dataset."""
    plotted = {shapes[j].dataset for j, st in states.items()
               if st.status == "FINISHED" and shapes[j].maps == "learned"}
    out = {}
    for j in jobs:
        sh = shapes[j]
        if sh.maps == "learned" and sh.dataset not in plotted:
            out[j] = plot_shapes(sh)
            plotted.add(sh.dataset)
    return out


# --- the report ---------------------------------------------------------------------------------

def _to_prepare_lines(p: Progress) -> list[str]:
    """Each shape set's entries missing from this machine's shape cache, by the job that pays
    them (:func:`preparing_jobs`)."""
    if not p.to_prepare:
        return []
    lines = ["", "Shape cache of this machine (its sets of entries, each shared by the jobs "
             "that read it):", ""]
    for ps, n in p.to_prepare.items():
        d = json.loads(ps)
        what = (f"`{d['dataset']}` ({d['distance']}, n = {d['n_points']}, "
                f"{'+'.join(d['features'])})")
        payer = next((j.job.label for j in p.jobs
                      if j.job in p.preparing and j.shape.prepare_set == ps), None)
        if n:
            lines.append(f"- {what}: {n} shapes to prepare"
                         + (f", priced in `{payer}`" if payer else " (its jobs are finished)"))
        else:
            lines.append(f"- {what}: all in the cache")
    return lines


def _hours(s: float) -> str:
    if math.isnan(s) or math.isinf(s):
        return "unknown"
    return f"{s / 3600:.1f}"


def _pace_line(name: str, value: float, n: int, unit: str, stand_in: str = "") -> str:
    if math.isnan(value):
        return f"- {name}: not measured yet" + (f" (priced as {stand_in})" if stand_in else "")
    return f"- {name}: {value:.3g} {unit} (median of {n} run{'s' * (n != 1)})"


def _dataset_pace_lines(p: Progress) -> list[str]:
    """A line per dataset whose own runs set a pace other than the plan's (its jobs' price)."""
    lines = []
    for ds, own in p.dataset_paces.items():
        parts = []
        for (value, count), name in PACE_NAMES.items():
            v, base = getattr(own, value), getattr(p.paces, value)
            if not math.isnan(v) and v != base:
                n = getattr(own, count)
                parts.append(f"{name} {v:.3g} s ({n} run{'s' * (n != 1)})")
        kin = p.plan.price_like.get(ds)
        if parts:
            by = (f"by its own runs, or by `{kin}`'s where its own have not measured a unit"
                  if kin else "by its own runs")
            lines.append(f"- `{ds}`'s jobs, {by}: " + ", ".join(parts))
    if lines:
        lines[:0] = ["", "A dataset's jobs are priced by its own runs where they measured a "
                         "unit (the plan's median above elsewhere):", ""]
    return lines


def render_progress(p: Progress, provenance: str = "", resume: str = "",
                    cache_dir: str | Path | None = None) -> str:
    """The markdown page: the totals, a row per planned job by group, the paces used."""
    counts = {s: sum(j.status == s for j in p.jobs) for s in STATUSES}
    left = p.remaining_s()
    ends = p.finish_times()
    lanes = p.plan.parallel
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(p.now))
    lines = [
        f"# Progress of the {p.plan.profile}-profile campaign (issue 18)",
        "",
        f"- plan: `{_rel(p.plan.path)}`, {len(p.jobs)} jobs in {len(p.plan.groups)} groups, "
        f"{p.plan.parallel} at a time",
        f"- as of {stamp}: " + ", ".join(f"{counts[s]} {s}" for s in STATUSES if counts[s]),
        f"- left, estimated: **{_hours(left)} job-hours**, **{_hours(p.campaign_s())} h of "
        f"campaign time** on {lanes} lane{'s' * (lanes != 1)} (the plan's order as the lanes "
        "run it, simulated: `ends in` below; campaign time is time the lanes run, which they "
        "do only while a session lasts)",
    ]
    optional = [s.name for s in p.plan.sweeps() if s.optional]
    if optional:
        lines.append(f"- without the optional sweep{'s' * (len(optional) > 1)} ("
                     + ", ".join(f"`{n}`" for n in optional) + f"; run if time allows): "
                     f"**{_hours(p.campaign_s(required_only=True))} h of campaign time**")
    if provenance:
        lines.append(provenance.rstrip("\n"))
    if resume:
        lines.append(f"- resume (skips what is FINISHED, resumes what stopped, on this machine or "
                     f"a new one, from the run archive `reports/{p.plan.profile}_store`): "
                     f"`{resume}`")
    lines += ["", "The estimate prices seven units by what this store's runs measured (the "
              "module docstring of `gwcnn_repro/report/progress.py` says how); the initial "
              "D0's scoring is not counted. Wall time so far: the time a job's "
              "attempts ran (their `usage.attempt<k>` tags); where an attempt left none (runs "
              "begun before the tags kept it), the run's end − start, which for a resumed run "
              "(marked *) includes the time it lay stopped between sessions.", "", "Paces:",
              _pace_line("Siamese shape-epoch", p.paces.siamese, p.paces.n_siamese, "s"),
              _pace_line("first-epoch shape (its maps start cold)", p.paces.first_epoch,
                         p.paces.n_first, "s", "a cold map's")
              + (f"; {p.paces.first_epoch / p.paces.siamese:.2f} × a Siamese shape-epoch"
                 if p.paces.siamese > 0 and not math.isnan(p.paces.first_epoch) else ""),
              _pace_line("validation shape-epoch (protocol cold)", p.paces.validation,
                         p.paces.n_validation, "s", "a cold map's"),
              _pace_line("cold map", p.paces.cold_map, p.paces.n_cold, "s"),
              _pace_line("classifier image-epoch", p.paces.classifier, p.paces.n_classifier,
                         "s"),
              _pace_line("no-map shape (a baseline job)", p.paces.no_map, p.paces.n_no_map, "s",
                         "its classifier epochs"),
              _pace_line("prepared shape (the shapes missing from this machine's shape "
                         "cache)", p.paces.prepare, p.paces.n_prepare, "s", "a cold map"),
              *_dataset_pace_lines(p), *_to_prepare_lines(p), ""]
    for g, jobs in p.by_group().items():
        gl = p.remaining_s(jobs)
        done = sum(j.status == "finished" for j in jobs)
        group_end = max((ends[j.job] for j in jobs if j.job in ends), default=0.0)
        when = f", done in {_hours(group_end)} h of campaign time" if group_end else ""
        lines += [f"## Group {g}: {done} of {len(jobs)} finished, {_hours(gl)} job-hours "
                  f"left{when}", "",
                  "| job | sweep | status | where it is | train / test shapes | "
                  "wall so far, h | left, h | ends in, h |", "|---|---|---|---|---|---|---|---|"]
        for j in jobs:
            s = j.shape
            end = _hours(ends[j.job]) if j.job in ends else "–"
            sweep = f"{j.job.sweep} (optional)" if j.job.optional else j.job.sweep
            lines.append(f"| `{j.job.label}` | {sweep} | {j.status} | {j.stage} | "
                         f"{s.n_train} / {s.n_test} | {_hours(j.elapsed_s)}"
                         f"{' *' if j.wall_has_stops else ''} | "
                         f"{_hours(j.remaining_s)} | {end} |")
        lines.append("")
    if cache_dir is not None:
        lines += disk_lines(p, cache_dir)
    return "\n".join(lines)


@dataclass(frozen=True)
class DiskPeak:
    """The most disk the lanes' schedule needs at once beyond what is written now.

    Attributes:
        nbytes: shape caches of the datasets no job has started, from the start of their first
            job, plus the warm-start stores of the learned jobs running then that have not
            started now, less the stores of the jobs running now that have ended by then.
        job: the job whose start sets the peak (None when nothing new is written).
        beside: the other jobs with a new warm-start store on disk then.
    """

    nbytes: float
    job: Job | None
    beside: tuple[Job, ...]


def _store_bytes(s: JobShape) -> float:
    """A learned job's warm-start store (a Γ and a Schur factor per training shape, in its
    checkpoint folder, gone when it FINISHES); 0 for a fixed grid or no map (their maps go to
    the shared Γ cache)."""
    from gwcnn_repro.diskspace import warm_entry_bytes

    return s.n_train * warm_entry_bytes(s.n_cells, s.n_points) if s.maps == "learned" else 0.0


def _plot_maps_bytes(s: JobShape) -> float:
    """The Γ a learned job's grid tSNE plot leaves in the shared Γ cache, once per dataset:
    its sample's shapes (``train.artifacts.TSNE_MAX_SHAPES``) mapped at the initial grid."""
    from gwcnn_repro.diskspace import gamma_bytes

    if s.maps != "learned":
        return 0.0
    return plot_shapes(s) * gamma_bytes(s.n_cells, s.n_points)


def plot_shapes(s: JobShape) -> int:
    """The shapes a learned job's tSNE plots show (and its grid plot maps)."""
    from gwcnn_repro.train.artifacts import TSNE_MAX_SHAPES

    return min(s.n_shapes or s.n_train + s.n_test, TSNE_MAX_SHAPES)


def disk_peak(p: Progress, caches: dict[str, float], required_only: bool = False
              ) -> DiskPeak | None:
    """The peak of what :meth:`Progress.schedule` writes (:class:`DiskPeak`), evaluated at
    each job start; ``caches``: the shape-cache bytes of each dataset no job has started.
    With ``required_only``, the optional sweeps are left out. None when a job's cost is
    unknown (the schedule is then unknown past it)."""
    sched = p.schedule()
    if not all(math.isfinite(end) for _, end in sched.values()):
        return None
    live = [j for j in p.jobs if j.job in sched and not (required_only and j.job.optional)]
    new = sorted((j for j in live if j.status != "running"), key=lambda j: sched[j.job][0])
    first: dict[str, float] = {}
    for j in new:
        if j.shape.dataset in caches:
            first.setdefault(j.shape.dataset, sched[j.job][0])
    best = DiskPeak(0.0, None, ())
    for j in new:
        t = sched[j.job][0]
        on = [k for k in new if sched[k.job][0] <= t < sched[k.job][1] and _store_bytes(k.shape)]
        freed = sum(_store_bytes(k.shape) for k in live
                    if k.status == "running" and sched[k.job][1] <= t)
        need = (sum(b for d, b in caches.items() if d in first and first[d] <= t)
                + sum(_store_bytes(k.shape) for k in on) - freed)
        if need > best.nbytes:
            best = DiskPeak(need, j.job, tuple(k.job for k in on if k is not j))
    return best


def disk_lines(p: Progress, cache_dir: str | Path) -> list[str]:
    """The disk the plan's datasets need (:mod:`gwcnn_repro.diskspace`'s estimates) against the
    free space of the cache: each dataset's shape cache (with or without the dense D, as its
    jobs' ``data.dense_d``), the Γ its learned jobs' grid tSNE plot leaves in the shared Γ
    cache (counted with the shape cache: written once, kept) and its largest learned job's
    warm-start store, then the peak of
    what the lanes' schedule writes at once (:func:`disk_peak`), with and without the optional
    sweeps, against the free space less ``diskspace.RESERVE_BYTES`` (what a stage's own check
    keeps spare). A dataset with a started job is taken as cached already."""
    import shutil

    from gwcnn_repro.diskspace import RESERVE_BYTES, _existing, gb, shape_entry_bytes

    data: dict[str, dict] = {}
    for j in p.jobs:
        s = j.shape
        if not s.dataset:
            continue
        d = data.setdefault(s.dataset, {"shapes": 0, "n": s.n_points, "gamma": 0,
                                        "plot": 0, "started": False, "dense": s.dense_d})
        d["shapes"] = max(d["shapes"], s.n_shapes)
        d["gamma"] = max(d["gamma"], _store_bytes(s))
        d["plot"] = max(d["plot"], _plot_maps_bytes(s))
        d["started"] |= j.status != "not started"
    if not data:
        return []
    free = shutil.disk_usage(_existing(Path(cache_dir))).free
    shown = os.path.relpath(Path(cache_dir).absolute(), PLAN_FILE.parents[1])
    lines = ["## Disk", "", f"Free at the cache (`{shown}`): **{gb(free)}**. A shape-cache "
             "entry holds the dense float64 D (8 MB at n = 1000) unless `data.dense_d` is false "
             "(0.58 MB: D's eigenpairs only); a stored Γ is 2 bytes a cell and point.", "",
             "| dataset | shapes | n | shape cache | grid tSNE maps (Γ cache) | "
             "a learned job's warm-start store | started |",
             "|---|---|---|---|---|---|---|"]
    caches: dict[str, float] = {}
    for name, d in data.items():
        cache = d["shapes"] * shape_entry_bytes(d["n"], dense_d=d["dense"])
        lines.append(f"| {name} | {d['shapes']} | {d['n']} | {gb(cache)}"
                     f"{'' if d['dense'] else ' (lean: no dense D)'} | "
                     f"{gb(d['plot']) if d['plot'] else '–'} | "
                     f"{gb(d['gamma']) if d['gamma'] else '–'} | "
                     f"{'yes' if d['started'] else 'no'} |")
        if not d["started"]:
            caches[name] = cache + d["plot"]
    lines += ["", "The most the lanes' schedule writes at once (the caches of the datasets not "
              "started, from their first job, grid tSNE maps included; the warm-start stores "
              "of the learned jobs running together, each gone when its job finishes), against "
              "the free space less the "
              f"{gb(RESERVE_BYTES)} a stage keeps spare:", ""]
    room = free - RESERVE_BYTES
    optional = any(j.job.optional for j in p.jobs if j.status != "finished")
    for required_only in ((True, False) if optional else (False,)):
        peak = disk_peak(p, caches, required_only)
        what = "the required sweeps" if required_only else "every sweep"
        if peak is None:
            lines.append(f"- {what}: unknown (a job's cost is not measured yet)")
            continue
        if peak.job is None:
            lines.append(f"- {what}: nothing new to write: fits.")
            continue
        beside = (f", beside {', '.join(f'`{k.label}`' for k in peak.beside)}"
                  if peak.beside else "")
        verdict = ("fits" if peak.nbytes <= room else "**does not fit**: that job's stages "
                   "would refuse to start (DiskSpaceError) until space is freed, the cache "
                   "moves, or its sweep runs alone")
        lines.append(f"- {what}: {gb(peak.nbytes)}, when `{peak.job.label}` starts{beside}: "
                     f"{verdict}.")
    return lines + [""]


def _rel(path: Path) -> str:
    root = PLAN_FILE.parents[1]
    try:
        return str(path.resolve().relative_to(root))
    except ValueError:
        return str(path)


def plot_progress(p: Progress, out: str | Path) -> Path:
    """Two panels, a row per job: left, its wall time so far and, hatched, what is left
    (estimated); right, the lanes' schedule from now (:meth:`Progress.finish_times`): when each
    unfinished job should run, in campaign hours, with a line where each group ends."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"finished": "#2a9d8f", "running": "#e9c46a", "stopped": "#f4a261",
               "failed": "#e76f51", "not started": "#bbbbbb"}
    jobs = p.jobs
    ends = p.finish_times()
    fig, (ax, sx) = plt.subplots(1, 2, figsize=(13, 0.28 * len(jobs) + 1.6), sharey=True,
                                 gridspec_kw={"width_ratios": [1, 1.3]})
    group_end: dict[int, float] = {}
    for i, j in enumerate(jobs):
        done_h = j.elapsed_s / 3600
        left_h = 0.0 if math.isnan(j.remaining_s) else j.remaining_s / 3600
        ax.barh(i, done_h, color=colours[j.status])
        ax.barh(i, left_h, left=done_h, color="none", edgecolor=colours[j.status],
                hatch="///")
        if math.isnan(j.remaining_s):
            ax.text(done_h, i, "  ?", va="center", fontsize=7)
        end = ends.get(j.job)
        if end is None:
            continue
        if math.isinf(end):
            sx.text(0, i, " ? (a cost not measured yet)", va="center", fontsize=7)
            continue
        span = 0.0 if math.isnan(j.remaining_s) else j.remaining_s
        sx.barh(i, span / 3600, left=(end - span) / 3600, color=colours[j.status])
        group_end[j.job.group] = max(group_end.get(j.job.group, 0.0), end)
    for g, end in sorted(group_end.items()):
        sx.axvline(end / 3600, color="#555555", lw=0.8, ls="--")
        sx.text(end / 3600, -0.8, f" group {g}", fontsize=7, rotation=90, va="bottom",
                ha="right", color="#555555")
    ax.set_yticks(range(len(jobs)), [f"{j.job.group}: {j.job.label}" for j in jobs],
                  fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("hours of wall time (solid: so far; hatched: left, estimated)")
    sx.set_xlabel(f"campaign hours from now ({p.plan.parallel} lanes, plan order; dashed: "
                  "a group ends)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours.values()]
    ax.legend(handles, list(colours), fontsize=7, loc="lower right")
    ax.set_title(f"{p.plan.profile}-profile campaign: {_hours(p.remaining_s())} job-hours left",
                 fontsize=9)
    sx.set_title(f"the lanes' schedule: {_hours(p.campaign_s())} h of campaign time left",
                 fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_progress(uri: str, out: str | Path, plan_path: str | Path = PLAN_FILE,
                   experiment: str = "gwcnn", provenance: str = "",
                   shape_of: Callable[[Job, str], JobShape] = job_shape) -> Path:
    """Write the progress page at ``out``, its figure beside it (``<stem>.png``) and the
    Siamese runs' curves (``<stem>_siamese.png``, :mod:`gwcnn_repro.report.curves`)."""
    from gwcnn_repro.report.curves import curve_lines, plot_curves, read_curves
    from gwcnn_repro.settings import cache_root

    plan = load_plan(plan_path)
    p = collect_progress(uri, plan, experiment, shape_of=shape_of)
    out = Path(out)
    fig = plot_progress(p, out.with_suffix(".png"))
    text = render_progress(p, provenance, resume="bash scripts/paper_resume.sh",
                           cache_dir=cache_root())
    text += f"\n![progress]({fig.name})\n"
    curves = read_curves(uri, [(j.job.label, j.state) for j in p.jobs if j.state is not None])
    if curves:
        cfig = plot_curves(curves, out.with_name(f"{out.stem}_siamese.png"))
        text += "\n" + "\n".join(curve_lines(curves, cfig.name))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m gwcnn_repro.report.progress sweeps [GROUP ...]``: the plan's sweep lines
    (:func:`sweep_lines`), for ``scripts/paper_runs.sh``; ``--plan FILE`` another plan."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m gwcnn_repro.report.progress")
    ap.add_argument("what", choices=("sweeps", "groups", "profile", "parallel"))
    ap.add_argument("groups", nargs="*", type=int)
    ap.add_argument("--plan", default=str(PLAN_FILE))
    args = ap.parse_args(argv)
    try:
        plan = load_plan(args.plan)
        if args.what == "sweeps":
            print("\n".join(sweep_lines(plan, args.groups or None)))
        elif args.what == "groups":
            print(" ".join(map(str, plan.groups)))
        elif args.what == "profile":
            print(plan.profile)
        else:
            print(plan.parallel)
    except PlanError as e:
        ap.exit(2, f"error: {e}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
