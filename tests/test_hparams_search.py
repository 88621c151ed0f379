"""The hyper-parameter search (conf/hparams_search/, hydra_plugins/gwcnn_optuna_sweeper): the
validation split it scores, the run hashes that split leaves alone, the search space, and an
Optuna smoke search over 3 trials that is killed and resumed without repeating a trial."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import kill_group_when
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, resolved
from gwcnn_repro.data.records import ShapeRecord
from gwcnn_repro.errors import SettingError
from gwcnn_repro.tracking import job_hash
from gwcnn_repro.train.config import CellConfig
from gwcnn_repro.train.experiment import mark_validation

BIN = Path(sys.executable).parent
#: Run hashes measured at commit 68c7cb4, before data.val_fraction existed: the runs tracked
#: since then must keep them (val_fraction = 0 is left out of the hash).
TRACKED = {
    ("split10_distorted", "fast"): "cd3323b98ab9291c",
    ("split10_distorted", "smoke"): "46b1dfbf252eb92d",
    ("split16_learned", "fast"): "8fa698e1fe58559b",
    ("split16_learned", "smoke"): "a0c0ccca078a4bdd",
}


def _compose(overrides: list[str], hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=[*overrides, "paths.output_dir=/tmp/unused"],
                       return_hydra_config=hydra)


def _cell(overrides: list[str]) -> CellConfig:
    return CellConfig.from_dict(resolved(_compose(overrides)))


@pytest.mark.parametrize(("cell", "profile"), sorted(TRACKED))
def test_val_fraction_zero_keeps_the_tracked_run_hashes(cell, profile):
    cfg = _cell([f"cell={cell}", f"profile={profile}"])
    assert cfg.data.val_fraction == 0 and "val_fraction" not in cfg.result_dict()["data"]
    assert job_hash(cfg) == TRACKED[cell, profile]
    held_out = _cell([f"cell={cell}", f"profile={profile}", "data.val_fraction=0.2"])
    assert job_hash(held_out) != TRACKED[cell, profile]
    assert (cfg.select_split, held_out.select_split) == (None, "val")


def test_val_fraction_is_checked():
    with pytest.raises(SettingError, match=r"data.val_fraction=1.0"):
        _cell(["data.val_fraction=1.0"])
    with pytest.raises(SettingError, match=r"data.val_fraction=0.2 .*data.fold=0"):
        _cell(["cell=modelnet10", "data.fold=0", "data.val_fraction=0.2"])


def _records(n_train: int, n_test: int, n_classes: int = 3) -> list[ShapeRecord]:
    return [ShapeRecord(f"{c}/{s}{i}.obj", c, f"class{c}", f"{c}-{s}{i}", s)
            for c in range(n_classes) for s, n in (("train", n_train), ("test", n_test))
            for i in range(n)]


def test_mark_validation_takes_a_stratified_seeded_share_of_train_only():
    recs = _records(n_train=10, n_test=10)
    marked = mark_validation(recs, 0.2, seed=0)
    assert [r.shape_id for r in marked] == [r.shape_id for r in recs]  # order kept
    for c in range(3):
        splits = [m.split for r, m in zip(recs, marked, strict=True) if r.label == c]
        assert splits.count("val") == 2 and splits.count("train") == 8
    moved = {m.shape_id for m in marked if m.split == "val"}
    assert all(r.split == "train" for r in recs if r.shape_id in moved)  # never a test shape
    assert moved == {m.shape_id for m in mark_validation(recs, 0.2, seed=0) if m.split == "val"}
    assert moved != {m.shape_id for m in mark_validation(recs, 0.2, seed=1) if m.split == "val"}
    # a small class still gives one shape to each side
    small = mark_validation(_records(n_train=2, n_test=1), 0.1, seed=0)
    for c in range(3):
        assert sorted(r.split for r in small if r.label == c) == ["test", "train", "val"]


def test_search_space_reads_hydra_override_grammar():
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    from hydra_plugins.gwcnn_optuna_sweeper.optuna_sweeper import default_storage, search_space

    space, fixed = search_space(
        {"trainer.lr": "tag(log, interval(1e-4, 1e-2))", "trainer.batch_size": "choice(8, 16)",
         "trainer.epochs": "tag(int, interval(10, 50))", "seed": 0},
        ["cell=split10_distorted", "trainer.weight_decay=interval(0, 1e-3)", "seed=1"])
    assert space == {"trainer.lr": FloatDistribution(1e-4, 1e-2, log=True),
                     "trainer.batch_size": CategoricalDistribution([8, 16]),
                     "trainer.epochs": IntDistribution(10, 50),
                     "trainer.weight_decay": FloatDistribution(0.0, 1e-3)}
    assert fixed == ["cell=split10_distorted", "seed=1"]  # the command line wins
    assert default_storage("sqlite:///runs/mlflow.db") == "sqlite:///runs/optuna.db"
    assert default_storage("sqlite:////abs/mlflow.db") == "sqlite:////abs/optuna.db"


class _Launcher:
    """Stands in for Hydra's launcher: each job returns its ``x`` (or ``fail`` raises)."""

    def __init__(self):
        self.launched: list[tuple[int, list[list[str]]]] = []

    def launch(self, jobs, initial_job_idx):
        self.launched.append((initial_job_idx, [list(j) for j in jobs]))
        return [_Return(j) for j in jobs]


class _Return:
    def __init__(self, overrides):
        self.overrides = list(overrides)

    @property
    def return_value(self):
        values = dict(o.split("=", 1) for o in self.overrides)
        if "fail" in values:
            raise RuntimeError("the job failed")
        return float(values["x"])


def _sweeper(tmp_path, n_trials: int, **kw):
    from omegaconf import OmegaConf

    from hydra_plugins.gwcnn_optuna_sweeper.optuna_sweeper import OptunaSweeper

    sw = OptunaSweeper(direction="maximize", study_name="s",
                       storage=f"sqlite:///{tmp_path / 'optuna.db'}", n_trials=n_trials,
                       n_jobs=kw.pop("n_jobs", 2),
                       sampler={"_target_": "optuna.samplers.RandomSampler", "seed": 0},
                       params={"x": "interval(0, 1)"})
    sw.config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path / "sweep")}}})
    sw.launcher = _Launcher()
    return sw


def test_sweeper_relaunches_killed_trials_and_runs_only_what_is_left(tmp_path):
    """A killed sweep left trial 0 COMPLETE, trial 1 RUNNING with its params (its process is
    dead), trial 2 RUNNING without params or owner (killed while it asked), and trial 3 is
    RUNNING in a live sweep (this process). n_trials = 5: 1 and 2 are launched again (one
    launch, job numbers = trial numbers), one new trial (4) is asked; 0 and 3 are left alone."""
    import socket

    import optuna
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState

    from hydra_plugins.gwcnn_optuna_sweeper.optuna_sweeper import OWNER

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space = {"x": FloatDistribution(0, 1)}
    study = optuna.create_study(study_name="s", storage=f"sqlite:///{tmp_path / 'optuna.db'}",
                                direction="maximize")
    study.tell(study.ask(space), 0.5)
    gone = subprocess.Popen(["true"])
    gone.wait()  # a pid that no longer runs
    study.ask(space).set_user_attr(OWNER, f"{socket.gethostname()}:{gone.pid}")
    study.ask()
    study.ask(space).set_user_attr(OWNER, f"{socket.gethostname()}:{os.getpid()}")
    before = study.trials

    sw = _sweeper(tmp_path, n_trials=5)
    sw.sweep([])
    trials = study.trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3 + [TrialState.RUNNING,
                                                                     TrialState.COMPLETE]
    assert [idx for idx, _ in sw.launcher.launched] == [1, 4]
    assert [len(jobs) for _, jobs in sw.launcher.launched] == [2, 1]
    assert sw.launcher.launched[0][1][0] == [f"x={before[1].params['x']}"]  # its own params
    assert trials[0].values == before[0].values
    assert all(t.value == t.params["x"] for t in trials[1:] if t.state == TrialState.COMPLETE)
    assert len({t.params["x"] for t in trials if t.params}) == 5
    assert (tmp_path / "sweep" / "optimization_results.yaml").is_file()

    sw = _sweeper(tmp_path, n_trials=5)  # nothing left: nothing launched
    sw.sweep([])
    assert sw.launcher.launched == [] and len(study.trials) == 5


def test_a_failed_job_fails_its_trial_and_the_sweep(tmp_path):
    import optuna
    from optuna.trial import TrialState

    sw = _sweeper(tmp_path, n_trials=2, n_jobs=1)
    with pytest.raises(RuntimeError, match="the job failed"):
        sw.sweep(["fail=1"])
    study = optuna.load_study(study_name="s", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    assert [t.state for t in study.trials] == [TrialState.FAIL]


def test_hparams_search_composes_with_the_optuna_sweeper():
    cfg = _compose(["hparams_search=shrec_lr", "cell=split10_distorted", "profile=fast"],
                   hydra=True)
    sw = cfg.hydra.sweeper
    assert sw._target_.endswith("gwcnn_optuna_sweeper.optuna_sweeper.OptunaSweeper")
    assert (sw.direction, sw.study_name, sw.storage) == ("minimize", "shrec_lr", None)
    assert sw.sampler.seed == 0 and set(sw.params) == {"trainer.lr", "trainer.weight_decay"}
    assert cfg.optimized_metric == "val_loss" and cfg.data.val_fraction == 0.2
    assert cfg.sweep.name == "hparams_search_shrec_lr"
    plain = _compose(["cell=split10_distorted"], hydra=True)  # other sweeps keep theirs
    assert plain.hydra.sweeper._target_.endswith("ResumeSweeper")
    assert plain.optimized_metric is None


# --- the smoke search, killed and resumed (subprocesses, as a user runs them) ---------------


def _env(cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(GWCNN_CACHE=str(cache), MLFLOW_DISABLE_TELEMETRY="true", PYTHONUNBUFFERED="1")
    return env


def _search_cmd(work: Path, *extra: str) -> list[str]:
    exe = BIN / "gwcnn-run"
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "gwcnn_repro.cli.run"]
    # lr from 3e-3 (the smoke default) up: the smoke CNN learns, so val and test differ
    return [*head, "-m", "hparams_search=shrec_lr", "cell=split10_distorted", "profile=smoke",
            "hydra.sweeper.n_trials=3", "hydra.sweeper.n_jobs=1", "hydra/launcher=basic",
            "trainer.lr=tag(log,interval(3e-3,3e-2))", f"hydra.sweep.dir={work / 'sweep'}",
            *extra]


def _study(work: Path, name: str = "shrec_lr"):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.load_study(study_name=name, storage=f"sqlite:///{work / 'optuna.db'}")


def _cell_runs(work: Path) -> dict:
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{work / 'mlflow.db'}")
    exp = client.get_experiment_by_name("gwcnn")
    return {r.info.run_id: r for r in client.search_runs([exp.experiment_id],
                                                         "tags.kind = 'cell'")}


@pytest.mark.slow
def test_smoke_search_resumes_after_a_kill_without_repeating_a_trial(tmp_path):
    from optuna.trial import TrialState

    work, cache = tmp_path / "work", tmp_path / "cache"
    work.mkdir()
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen(_search_cmd(work), cwd=work, env=_env(cache), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    first = tmp_path / "first.log"

    def told() -> bool:  # a trial is COMPLETE in the study (once the sweep made it)
        if "Optuna study shrec_lr" not in first.read_text():
            return False
        try:
            return any(t.state == TrialState.COMPLETE for t in _study(work).trials)
        except Exception as e:  # SQLite busy while the sweep writes: read again
            print(f"reading the study: {e!r}")
            return False

    try:  # SIGKILL the whole sweep once its first trial is told
        kill_group_when(proc, told, 240, lambda: first.read_text()[-3000:])
    finally:
        log.close()
    before = {t.number: t for t in _study(work).trials}
    done = {n for n, t in before.items() if t.state == TrialState.COMPLETE}
    assert done and len(done) < 3  # killed between its first trial and its last
    runs_before = _cell_runs(work)

    p = subprocess.run(_search_cmd(work), cwd=work, env=_env(cache), stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:]
    trials = _study(work).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3  # 3 in all, none extra
    params = [tuple(sorted(t.params.items())) for t in trials]
    assert len(set(params)) == 3
    for n in done:  # kept as they were, and their jobs not launched again
        assert (trials[n].params, trials[n].values) == (before[n].params, before[n].values)
        assert f"#{n} : " not in p.stdout
    runs = _cell_runs(work)
    for rid in (r for r, run in runs_before.items() if run.info.status == "FINISHED"):
        assert runs[rid].info.end_time == runs_before[rid].info.end_time  # not redone
    finished = [r for r in runs.values() if r.info.status == "FINISHED"]
    assert len({r.data.tags["config_hash"] for r in finished}) == 3
    # each trial's value is its run's validation loss at the kept classifier epoch (the first
    # of best validation accuracy), never a test split's figure
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{work / 'mlflow.db'}")
    by_lr = {float(r.data.params["trainer.lr"]): r for r in finished}
    for t in trials:
        run = by_lr[t.params["trainer.lr"]]
        m, tags = run.data.metrics, run.data.tags
        assert t.value == pytest.approx(m["val_loss"], abs=0) and m["n_val"] == 3
        curve = {h.step: h.value for h in client.get_metric_history(run.info.run_id,
                                                                    "val/classifier_loss")}
        acc = {h.step: h.value for h in client.get_metric_history(run.info.run_id,
                                                                  "val/classifier_accuracy")}
        best = int(m["classifier_best_epoch"])
        assert curve[best] == m["val_loss"] and acc[best] == m["val_accuracy"] == max(acc.values())
        assert min(s for s, a in acc.items() if a == m["val_accuracy"]) == best
        assert tags["experiment"] == tags["hparams_search"] == "hparams_search_shrec_lr"
        assert tags["optimized_metric"] == "val_loss"
        assert run.info.run_name == f"split10_distorted/seed0 · trial {t.number}"

    # A new study with the same seed draws trial 0 again: its run is FINISHED, so the job is
    # skipped and returns the metric read from that run.
    p = subprocess.run(_search_cmd(work, "hydra.sweeper.study_name=again",
                                   "hydra.sweeper.n_trials=1"),
                       cwd=work, env=_env(cache), stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:]
    assert "done as run" in p.stdout
    (again,) = _study(work, "again").trials
    assert (again.params, again.values) == (trials[0].params, trials[0].values)
    assert len(_cell_runs(work)) == len(runs)  # no new run
