"""``hydra/sweeper=gwcnn_optuna``: an Optuna search whose study resumes (conf/hparams_search/).

Hydra's own ``hydra-optuna-sweeper`` (1.3.0, the newest release) needs ``optuna<3``, whose
SQLite storage fails on the SQLAlchemy 2 that MLflow 3.18 needs (hydra issue #2562), and a
rerun on a stored study runs ``n_trials`` more trials from job 0, leaving a killed sweep's
RUNNING trials as they are (hydra PR #2647, not merged). This one keeps
the same configuration keys (``direction``, ``study_name``, ``storage``, ``n_trials``,
``n_jobs``, ``sampler``, ``params`` in Hydra's override grammar) on a current Optuna, and:

- ``n_trials`` is the size of the study: a rerun runs only the trials left. Trials
  COMPLETE or PRUNED count as done; RUNNING ones of a live sweep count as in flight.
- A RUNNING trial whose sweep process is gone (same host, pid dead: killed) is launched again
  with its own params and told when it ends, so a kill costs no trial and repeats none.
  gwcnn-run resumes or skips that trial's run by its hash.
- The sampler is built anew for each trial with ``seed + trial number``, so a resumed study
  never redraws the params of the trials it has already.
- ``storage: null`` puts ``optuna.db`` beside an SQLite MLflow store (``tracking.uri``).
- Jobs return the number to optimise (a float, or one per direction). gwcnn-run returns its
  run's ``optimized_metric`` (:mod:`gwcnn_repro.cli.hparams_search`).
"""

# No ``from __future__ import annotations``: Hydra's plugin scan executes this module before
# it is in sys.modules, where dataclasses look string annotations up.
import logging
import math
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, Override, RangeSweep
from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

#: The user attribute naming the sweep process that owns a RUNNING trial (``host:pid``).
OWNER = "sweeper_process"


@dataclass
class OptunaSweeperConf:
    _target_: str = "hydra_plugins.gwcnn_optuna_sweeper.optuna_sweeper.OptunaSweeper"
    # the sampler stays a config: it is built once per trial, with its own seed
    _recursive_: bool = False
    # "maximize" / "minimize", or a list of them (one per value the job returns)
    direction: Any = "maximize"
    study_name: str = "gwcnn"
    # null: optuna.db beside the SQLite MLflow store (tracking.uri), else ./optuna.db
    storage: str | None = None
    n_trials: int = 10
    # trials launched at once (a batch of the launcher)
    n_jobs: int = 1
    sampler: Any = field(default_factory=lambda: {"_target_": "optuna.samplers.TPESampler",
                                                  "seed": 0})
    # key -> Hydra override value: interval(a, b), tag(log, interval(a, b)),
    # tag(int, interval(a, b)), choice(...), range(...), or a fixed value
    params: dict | None = None


ConfigStore.instance().store(group="hydra/sweeper", name="gwcnn_optuna",
                             node=OptunaSweeperConf, provider="gwcnn_repro")


def default_storage(tracking_uri: str) -> str:
    """``optuna.db`` in the folder of an SQLite MLflow store, else in the working directory
    (a server store's database is not ours to add tables to)."""
    if tracking_uri.startswith("sqlite:///"):
        db = Path(tracking_uri[len("sqlite:///"):])
        return f"sqlite:///{db.parent / 'optuna.db'}"
    return "sqlite:///optuna.db"


def distribution(override: Override):
    """The Optuna distribution of a sweep override: ``interval`` (Hydra reads its ends as
    floats; ``tag(log, ...)``: log scale, ``tag(int, ...)``: integers), ``choice`` and
    ``range`` (categorical)."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    value = override.value()
    if isinstance(value, IntervalSweep):
        log_scale = "log" in value.tags
        if "int" in value.tags:
            return IntDistribution(int(value.start), int(value.end), log=log_scale)
        return FloatDistribution(float(value.start), float(value.end), log=log_scale)
    if isinstance(value, ChoiceSweep | RangeSweep):
        return CategoricalDistribution(list(override.sweep_iterator()))
    raise ValueError(f"{override.input_line}: not a search space (interval, choice or range)")


def search_space(params: dict | None, arguments: Sequence[str]) -> tuple[dict, list[str]]:
    """The distributions by key, and the fixed overrides every trial gets. ``arguments`` (the
    command line's) come after ``params`` and win."""
    lines = [f"{k}={v}" for k, v in (params or {}).items()] + list(arguments)
    space: dict = {}
    fixed: dict[str, str] = {}
    for o in OverridesParser.create().parse_overrides(lines):
        key = o.get_key_element()
        space.pop(key, None)
        fixed.pop(key, None)
        if o.is_sweep_override():
            space[key] = distribution(o)
        else:
            fixed[key] = o.input_line
    return space, list(fixed.values())


def _process() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _dead(trial) -> bool:
    """A RUNNING trial whose sweep process is gone (on this host; elsewhere we cannot tell),
    or that has no owner: a sweep killed while it asked for the trial, before it launched it
    (a live sweep names itself within milliseconds of the ask)."""
    owner = trial.user_attrs.get(OWNER)
    if owner is None:
        return True
    host, _, pid = str(owner).rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, someone else's
        return False
    return False


def _suggest(trial, name: str, dist) -> None:
    """``trial``'s value of ``name`` (the one it has, or one drawn from ``dist``)."""
    from optuna.distributions import FloatDistribution, IntDistribution

    if isinstance(dist, FloatDistribution):
        trial.suggest_float(name, dist.low, dist.high, log=dist.log, step=dist.step)
    elif isinstance(dist, IntDistribution):
        trial.suggest_int(name, dist.low, dist.high, log=dist.log, step=dist.step)
    else:
        trial.suggest_categorical(name, dist.choices)


def _values(ret, n: int) -> list[float]:
    """The job's value(s); raises the job's own error if it failed."""
    v = ret.return_value
    vals = list(v) if isinstance(v, Sequence) and not isinstance(v, str) else [v]
    try:
        out = [float(x) for x in vals]
    except (TypeError, ValueError):
        raise ValueError(f"job {ret.overrides} returned {type(v).__name__}, not a number: "
                         "set optimized_metric (conf/hparams_search/)") from None
    if len(out) != n or not all(math.isfinite(x) for x in out):
        raise ValueError(f"job {ret.overrides} returned {v!r}; expected {n} finite number(s)")
    return out


def _runs_of_numbers(trials: list) -> list[list]:
    """The trials cut where their numbers stop being consecutive: one launch each, so that
    each job's directory is ``<sweep dir>/<trial number>``."""
    groups: list[list] = []
    for t in sorted(trials, key=lambda t: t.number):
        if groups and groups[-1][-1].number + 1 == t.number:
            groups[-1].append(t)
        else:
            groups.append([t])
    return groups


class OptunaSweeper(Sweeper):
    """An Optuna study of ``n_trials`` in ``storage``, launched ``n_jobs`` trials at a time."""

    def __init__(self, direction: Any, study_name: str, storage: str | None, n_trials: int,
                 n_jobs: int, sampler: DictConfig | dict, params: dict | None) -> None:
        dirs = direction if isinstance(direction, Sequence) and not isinstance(
            direction, str) else [direction]
        self.directions = [str(d) for d in dirs]
        self.study_name = study_name
        self.storage = storage
        self.n_trials = int(n_trials)
        self.n_jobs = max(1, int(n_jobs))
        self.sampler = (OmegaConf.to_container(sampler, resolve=True)
                        if isinstance(sampler, DictConfig) else dict(sampler))
        self.params = dict(params or {})

    def setup(self, *, hydra_context, task_function, config: DictConfig) -> None:
        self.config = config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config)
        if self.storage is None:
            self.storage = default_storage(str(config.tracking.uri))

    def _sampler(self, number: int):
        from hydra.utils import instantiate

        seed = self.sampler.get("seed")
        return instantiate(self.sampler, **({} if seed is None else {"seed": int(seed) + number}))

    def _ask(self, study, space: dict):
        study.sampler = self._sampler(len(study.get_trials(deepcopy=False)))
        trial = study.ask(fixed_distributions=space)
        trial.set_user_attr(OWNER, _process())
        return trial

    def _adopt(self, study, frozen, space: dict):
        """A killed sweep's RUNNING trial, owned by this sweep, with every param of ``space``:
        those it has, and those it was killed before it drew (sampled as ``ask`` would)."""
        import optuna

        study.sampler = self._sampler(frozen.number)
        trial = optuna.trial.Trial(study, frozen._trial_id)  # no public handle on a trial id
        for name, dist in space.items():
            _suggest(trial, name, dist)
        trial.set_user_attr(OWNER, _process())
        log.info("trial %d: its sweep was killed; launched again with %s", trial.number,
                 trial.params)
        return trial

    def sweep(self, arguments: list[str]) -> list:
        import optuna
        from optuna.trial import TrialState

        space, fixed = search_space(self.params, arguments)
        if not space:
            raise ValueError("hydra.sweeper.params: no search space (interval, choice, range)")
        study = optuna.create_study(study_name=self.study_name, storage=self.storage,
                                    directions=self.directions, load_if_exists=True)
        trials = study.get_trials(deepcopy=False)
        done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
        running = [t for t in trials if t.state == TrialState.RUNNING]
        stale = [t for t in running if _dead(t)]
        left = self.n_trials - len(done) - (len(running) - len(stale))
        log.info("Optuna study %s (%s): %d of %d trials done, %d killed to relaunch, %d to run",
                 self.study_name, self.storage, len(done), self.n_trials, len(stale), max(left, 0))
        returns: list = []
        while left > 0:
            n = min(self.n_jobs, left)
            batch = [self._adopt(study, t, space) for t in stale[:n]]
            stale = stale[n:]
            batch += [self._ask(study, space) for _ in range(n - len(batch))]
            returns += self._run_batch(study, batch, fixed)
            left -= len(batch)
        self._summarise(study)
        return returns

    def _run_batch(self, study, batch: list, fixed: list[str]) -> list:
        from optuna.trial import TrialState

        rets = []
        for group in _runs_of_numbers(batch):
            jobs = [[*fixed, *(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}"
                               for k, v in t.params.items())] for t in group]
            rets += zip(group, self.launcher.launch(jobs, initial_job_idx=group[0].number),
                        strict=True)
        error = None
        for trial, ret in rets:
            try:
                study.tell(trial.number, _values(ret, len(self.directions)))
            except Exception as e:  # the job's own error, or no number
                study.tell(trial.number, state=TrialState.FAIL)
                error = error or e
        if error is not None:
            raise error
        return [ret for _, ret in rets]

    def _summarise(self, study) -> None:
        """``optimization_results.yaml`` in the sweep directory: the best trial(s)."""
        try:
            best = [{"number": t.number, "params": t.params, "values": t.values}
                    for t in study.best_trials]
        except ValueError:  # no COMPLETE trial (a single-objective study then raises)
            return
        if not best:
            return
        out = Path(str(self.config.hydra.sweep.dir))
        out.mkdir(parents=True, exist_ok=True)
        text = OmegaConf.to_yaml({"study_name": self.study_name, "storage": self.storage,
                                  "directions": self.directions, "best_trials": best})
        (out / "optimization_results.yaml").write_text(text)
        log.info("best of study %s: %s", self.study_name,
                 "; ".join(f"trial {b['number']} {b['params']} -> {b['values']}" for b in best))
