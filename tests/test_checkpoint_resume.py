"""Long cells that survive a kill (issue 17), end to end with ``gwcnn-run`` as a user runs it:
a smoke learned cell killed at four points (SIGKILL mid-Siamese epoch, mid cold maps, mid
classifier, and while a checkpoint is being written) and rerun gives the final metrics of an
uninterrupted run, in the same MLflow run, with no metric step twice; SIGTERM (from the test
hook, and from outside) checkpoints and ends the run KILLED with a non-zero exit; two identical
sweeps started together on one store run every cell x seed once; a submitit job whose requeue
signal arrives mid-classifier is requeued by submitit and resumes from its checkpoint.

The kill points are the test hook ``GWCNN_TEST_KILL_AT`` (gwcnn_repro/train/checkpoint.py): the
first attempt of the run sends itself the signal there. Seed 8 of the smoke cell keeps Siamese
epoch 2's D0 (not the initial grid), so a resumed Siamese stage that drifted by a bit would map
every shape at another D0.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from test_harness_sweep import _children, _cmd, _env, _gwcnn_run

pytestmark = pytest.mark.slow

CELL = ("cell=split10_learned", "profile=smoke", "seed=8", "resources.checkpoint_every_s=0",
        "paths.output_dir=null")
#: Curves whose every step must match the uninterrupted run's.
CURVES = ("val/siamese_loss_cold", "val/siamese_loss_warm", "train/siamese_loss_warm",
          "train/classifier_loss", "train/classifier_accuracy")


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _args(work: Path, attempt: int = 0, extra: tuple[str, ...] = ()) -> list[str]:
    return [*CELL, *extra, f"tracking.uri=sqlite:///{work / 'mlflow.db'}",
            f"paths.gamma_dir={work / 'gamma'}", f"hydra.run.dir={work / f'run{attempt}'}"]


def _job(work: Path, cache: Path, attempt: int = 0, kill: str | None = None,
         extra: tuple[str, ...] = ()):
    env = {"GWCNN_TEST_KILL_AT": kill} if kill else {}
    return subprocess.run([*_cmd("gwcnn-run"), *_args(work, attempt, extra)], cwd=work,
                          env={**_env(cache), **env}, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)


def _result(uri: str, run) -> dict:
    """The run's result figures (no wall times, no cache counters, no resource usage: cpu_s,
    peak_rss_mb and MLflow's system/* metrics measure the attempt, not the result; nor the
    shapes it prepared, which a resume reads from the cache) and its curves."""
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    final = {k: v for k, v in run.data.metrics.items()
             if not (k.endswith("_s") or k.split("/")[0] in ("time", "checkpoint", "system")
                     or k in ("maps_cached", "peak_rss_mb", "preprocess_prepared"))}
    curves = {k: [(m.step, m.value) for m in sorted(client.get_metric_history(
        run.info.run_id, k), key=lambda m: m.step)] for k in CURVES}
    return {"final": final, "curves": curves}


def _no_step_twice(uri: str, run_id: str) -> None:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    for key in client.get_run(run_id).data.metrics:
        steps = [m.step for m in client.get_metric_history(run_id, key)]
        assert len(steps) == len(set(steps)), (key, steps)


def _checkpoints(cache: Path) -> list[Path]:
    return sorted((cache / "checkpoints").glob("*/*")) if (cache / "checkpoints").is_dir() \
        else []


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """The uninterrupted run of the cell (its own store and Γ cache, the shared shapes)."""
    work = tmp_path_factory.mktemp("reference")
    p = _job(work, cache)
    assert p.returncode == 0, p.stdout[-4000:]
    uri = f"sqlite:///{work / 'mlflow.db'}"
    (run,) = _children(uri)
    assert run.data.metrics["siamese_best_epoch"] == 2  # a learned D0, not the grid
    assert not _checkpoints(cache)  # removed when the run FINISHED
    return _result(uri, run)


def _resumed(work: Path, cache: Path, first, label: str, reference: dict):
    """The rerun after a kill: the same run, FINISHED, resumed once from ``label``, with the
    uninterrupted run's results and no step twice."""
    from mlflow import MlflowClient

    uri = f"sqlite:///{work / 'mlflow.db'}"
    t0 = time.perf_counter()
    p = _job(work, cache, attempt=1)
    assert p.returncode == 0, p.stdout[-4000:]
    assert f"resuming run {first.info.run_id} from checkpoint {label}" in p.stdout
    print(f"resumed from {label} in {time.perf_counter() - t0:.1f} s")
    (run,) = _children(uri)  # one run per cell x seed
    assert run.info.run_id == first.info.run_id and run.info.status == "FINISHED"
    assert run.data.tags["resume_count"] == "1" and run.data.tags["resumed_from"] == label
    # the single run's own parent ends with it, also when the SIGKILL left it RUNNING
    parent = MlflowClient(uri).get_run(run.data.tags["mlflow.parentRunId"])
    assert parent.info.status == "FINISHED"
    got = _result(uri, run)
    assert got["final"] == reference["final"]
    assert got["curves"] == reference["curves"]
    _no_step_twice(uri, run.info.run_id)
    logs = {a.path for a in MlflowClient(uri).list_artifacts(run.info.run_id, "logs")}
    assert logs >= {"logs/gwcnn-run.resume1.log"}
    assert not _checkpoints(cache)
    return run


@pytest.mark.parametrize("kill,label", [
    ("siamese:2:step1", "siamese:1"),      # mid-Siamese epoch: epoch 2 is redone
    ("maps:0:item27", "siamese:2"),         # mid cold maps (8 of 18 Γ solved and kept)
    ("classifier:5:batch1", "classifier:4"),  # mid classifier epoch
    ("ckpt:siamese:2", "siamese:1"),        # while siamese.pt of epoch 2 is being written
], ids=["mid-siamese", "mid-maps", "mid-classifier", "mid-checkpoint-write"])
def test_sigkill_then_rerun_gives_the_uninterrupted_result(tmp_path, cache, reference, kill,
                                                          label):
    import torch

    p = _job(tmp_path, cache, kill=kill)
    assert p.returncode == -signal.SIGKILL, p.stdout[-3000:]
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (first,) = _children(uri)
    assert first.info.status == "RUNNING"  # SIGKILL: nobody ended it
    (ck,) = {p.parent for p in _checkpoints(cache)}
    if kill.startswith("ckpt:"):  # the half-written file is there, the last checkpoint intact
        assert list(ck.glob(".siamese.pt.*.tmp"))
        state = torch.load(ck / "siamese.pt", weights_only=True)
        assert state["label"] == "siamese:1" and state["epochs_done"] == 1
    if kill == "maps:0:item27":  # a learned D0's Γ are the run's own: in its checkpoint folder
        assert len(list((ck / "gamma").rglob("*.npy"))) == 8
        assert not list((tmp_path / "gamma").rglob("*.npy"))
    _resumed(tmp_path, cache, first, label, reference)


def test_sigkill_mid_epoch_resumes_from_the_last_within_epoch_save(tmp_path, cache,
                                                                   reference):
    """``resources.checkpoint_within_epoch_s`` tiny (the default is 600 s: ModelNet epochs take
    30 min to 2 h): the first attempt saves at every step boundary, so a SIGKILL before step 1
    of Siamese epoch 2 resumes inside that epoch (``siamese:2:step0``, with no step of it
    lost), not from epoch 1's end as above, and the cell ends with the uninterrupted result."""
    p = _job(tmp_path, cache, kill="siamese:2:step1",
             extra=("resources.checkpoint_within_epoch_s=0.000001",))
    assert p.returncode == -signal.SIGKILL, p.stdout[-3000:]
    (first,) = _children(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert first.info.status == "RUNNING"  # SIGKILL: nobody ended it
    _resumed(tmp_path, cache, first, "siamese:2:step0", reference)


def _stopped_by_sigterm(work: Path, cache: Path, point: str, says: str):
    """The job's first attempt SIGTERMed at ``point`` by the test hook: exit 143, ``says`` in
    its output, its one run KILLED. Returns (store URI, that run)."""
    p = _job(work, cache, kill=f"{point}:TERM")
    assert p.returncode == 128 + signal.SIGTERM, p.stdout[-3000:]
    assert says in p.stdout
    uri = f"sqlite:///{work / 'mlflow.db'}"
    (first,) = _children(uri)
    assert first.info.status == "KILLED"
    return uri, first


def test_sigterm_checkpoints_marks_the_run_killed_and_exits_non_zero(tmp_path, cache,
                                                                     reference):
    import torch
    from mlflow import MlflowClient

    uri, first = _stopped_by_sigterm(tmp_path, cache, "siamese:2:step1",
                                     "stopped by SIGTERM at siamese:2:step1")
    (ck,) = {p.parent for p in _checkpoints(cache)}
    state = torch.load(ck / "siamese.pt", weights_only=True)
    assert state["label"] == "siamese:2:step1" and state["open"]["done_steps"] == 1
    arts = {a.path for a in MlflowClient(uri).list_artifacts(first.info.run_id, "logs")}
    assert arts == {"logs/gwcnn-run.log"}  # the job log went up with the KILLED run
    # the stopped attempt left its CPU seconds and peak: the resumed run's cpu_s adds them
    cpu0, peak0, wall0 = map(float, first.data.tags["usage.attempt0"].split())
    assert cpu0 > 0 and peak0 > 100 and wall0 > 0
    run = _resumed(tmp_path, cache, first, "siamese:2:step1", reference)
    cpu1, _, wall1 = map(float, run.data.tags["usage.attempt1"].split())
    assert run.data.metrics["cpu_s"] == pytest.approx(cpu0 + cpu1, abs=0.5)
    assert run.data.metrics["peak_rss_mb"] >= peak0 - 0.1
    # wall_s: the two attempts' wall times, not end − start (which has the pause between them)
    assert run.data.metrics["wall_s"] == pytest.approx(wall0 + wall1, abs=0.5)
    assert run.data.metrics["wall_s"] < (run.info.end_time - run.info.start_time) / 1000


def test_sigterm_while_the_initial_d0_is_scored_stops_at_once(tmp_path, cache, reference):
    """A stop before the first Siamese epoch (the initial D0's margin and cold validation maps,
    minutes at n = 1000) is carried out at the next chunk of maps: exit 143, the run KILLED,
    nothing to resume from; the rerun redoes it and gives the uninterrupted result."""
    uri, first = _stopped_by_sigterm(tmp_path, cache, "siamese:0:val0",
                                     "stopping at siamese:0:val0 on SIGTERM")
    p = _job(tmp_path, cache, attempt=1)
    assert p.returncode == 0, p.stdout[-3000:]
    done = [r for r in _children(uri) if r.info.status == "FINISHED"]
    assert len(done) == 1 and done[0].info.run_id != first.info.run_id  # redone anew
    got = _result(uri, done[0])
    assert got["final"] == reference["final"] and got["curves"] == reference["curves"]


def test_an_outside_sigterm_mid_run_is_resumable(tmp_path, cache, reference):
    """SIGTERM from outside, as SLURM sends it, once the first checkpoint is on disk: wherever
    it lands, the run ends KILLED with exit 143, and the rerun finishes it identically."""
    from gwcnn_repro.train.checkpoint import Checkpointer

    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen([*_cmd("gwcnn-run"), *_args(tmp_path)], cwd=tmp_path,
                            env=_env(cache), stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 300
        while not any(p.name == "siamese.pt" for p in _checkpoints(cache)):
            assert proc.poll() is None and time.time() < deadline, "no checkpoint came"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (first,) = _children(uri)
    assert first.info.status == "KILLED"
    (ck,) = {p.parent for p in _checkpoints(cache)}
    where = Checkpointer(ck).resume_label(first.info.run_id)
    print(f"outside SIGTERM stopped at {where}")
    assert where and where.split(":")[0] in ("siamese", "classifier")
    _resumed(tmp_path, cache, first, where, reference)


def test_two_identical_sweeps_at_once_run_each_cell_and_seed_once(tmp_path, cache):
    """Table 2's smoke sweep (4 cells x 2 seeds) twice at the same instant on one store (two
    sweep folders, one cache): every cell x seed runs once, the other sweep finds it taken."""
    from gwcnn_repro.report.tables import collect

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    procs = [subprocess.Popen(
        [*_cmd("gwcnn-run"), "-m", "experiment=table2", "profile=smoke", f"tracking.uri={uri}",
         "paths.output_dir=null", f"hydra.sweep.dir={tmp_path / f'sweep{k}'}"],
        cwd=tmp_path, env=_env(cache), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True) for k in (0, 1)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[-3000:] for o in outs]
    runs = _children(uri)  # every child run of the store, whatever its status
    assert len(runs) == 8 and {r.info.status for r in runs} == {"FINISHED"}  # 4 cells x 2
    assert len({r.data.tags["config_hash"] for r in runs}) == 8
    ran = [o.count(": accuracy ") for o in outs]
    taken = [o.count("running as run") + o.count("done as run") for o in outs]
    print(f"two sweeps: jobs run {ran}, jobs that found their cell taken {taken}")
    assert sum(ran) == 8 and sum(taken) >= 1
    for cell in collect(uri).values():
        assert sorted(cell.seeds) == [0, 1]  # the report counts each seed once


def test_a_sigterm_stops_the_whole_sweep_and_a_rerun_finishes_it(tmp_path, cache):
    """A local sweep running its jobs in its own process (joblib with n_jobs=1, as the
    campaign's lanes run) SIGTERMed mid-job stops there, exit 143: the job
    is KILLED and checkpointed and no later job starts (Hydra would record the job failed and
    start the next one, which no signal then stops). The rerun resumes it and runs the rest."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = ["-m", "cell=split10_learned", "profile=smoke", "seed=8,9", "hydra.launcher.n_jobs=1",
            "resources.checkpoint_every_s=0", "paths.output_dir=null", f"tracking.uri={uri}",
            f"paths.gamma_dir={tmp_path / 'gamma'}", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    p = subprocess.run([*_cmd("gwcnn-run"), *args], cwd=tmp_path,
                       env={**_env(cache), "GWCNN_TEST_KILL_AT": "siamese:1:step0:TERM"},
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=900)
    assert p.returncode == 128 + signal.SIGTERM, p.stdout[-3000:]
    assert "the sweep stops here (rerun it to resume)" in p.stdout
    (first,) = _children(uri)  # seed 9 never started
    assert first.info.status == "KILLED" and first.data.tags["seed"] == "8"
    p = subprocess.run([*_cmd("gwcnn-run"), *args], cwd=tmp_path, env=_env(cache),
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:]
    runs = {r.data.tags["seed"]: r for r in _children(uri)}
    assert set(runs) == {"8", "9"} and {r.info.status for r in runs.values()} == {"FINISHED"}
    assert runs["8"].info.run_id == first.info.run_id  # the same run, resumed
    assert runs["8"].data.tags["resume_count"] == "1"
    assert runs["9"].data.tags.get("resume_count", "0") == "0"


def test_a_requeued_submitit_job_resumes_from_its_checkpoint(tmp_path, cache, reference):
    """submitit's own requeue path: the job receives submitit's preemption/timeout signal
    (SIGUSR2, sent here by the test hook after classifier epoch 5); gwcnn-run checkpoints,
    hands over to submitit's handler, which calls the launcher's ``checkpoint()``, requeues the
    job (the local executor restarts it) and exits; the requeued job resumes from classifier
    epoch 5 in the same run."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = tmp_path / "sweep"
    p = subprocess.run([*_cmd("gwcnn-run"), "-m", *CELL, "hydra/launcher=submitit_local",
                        f"tracking.uri={uri}", f"paths.gamma_dir={tmp_path / 'gamma'}",
                        f"hydra.sweep.dir={sweep}"], cwd=tmp_path,
                       env={**_env(cache), "GWCNN_TEST_KILL_AT": "classifier:5:end:USR2"},
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stdout[-4000:]
    text = "".join(f.read_text() for f in Path(sweep, ".submitit").glob("*/*_log.*"))
    assert "Calling checkpoint method" in text and "Requeued job" in text, text[-3000:]
    (run,) = _children(uri)
    assert run.info.status == "FINISHED" and run.data.tags["resume_count"] == "1"
    assert run.data.tags["resumed_from"] == "classifier:5"
    assert _result(uri, run) == reference
    _no_step_twice(uri, run.info.run_id)
    assert not _checkpoints(cache)


def test_a_finished_run_keeps_its_checkpoints_when_asked(tmp_path, cache):
    p = _gwcnn_run(tmp_path, cache, "cell=split10_distorted", "profile=smoke",
                   "paths.output_dir=null", "resources.keep_checkpoints=true",
                   "resources.checkpoint_every_s=0", f"tracking.uri=sqlite:///{tmp_path}/m.db",
                   f"hydra.run.dir={tmp_path / 'run'}")
    kept = _checkpoints(cache)
    try:
        assert p.returncode == 0, p.stdout[-3000:]
        assert {p.name for p in kept} == {"classifier.pt", "manifest.json"}
    finally:
        shutil.rmtree(cache / "checkpoints", ignore_errors=True)
