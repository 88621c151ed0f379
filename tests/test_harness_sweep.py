"""The smoke sweep end to end (`gwcnn-run -m experiment=paper profile=smoke`), its report,
resume by rerunning, and resume after a SIGKILL. Subprocesses, as a user runs them."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import kill_group_when

from gwcnn_repro.report.paper import ROWS

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
N_CELLS, N_SEEDS = 14, 2  # experiment=paper (9 paper cells, T2's learned row under our
#                            protocol too, 4 no-map baselines), smoke
CREATED = "Creating initial MLflow database tables"


def _cmd(name: str) -> list[str]:
    exe = BIN / name
    module = {"gwcnn-run": "gwcnn_repro.cli.run", "gwcnn-report": "gwcnn_repro.cli.report"}
    return [str(exe)] if exe.exists() else [sys.executable, "-m", module[name]]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """One shape and Γ cache for every sweep of this module (as for all tables of a study)."""
    return tmp_path_factory.mktemp("cache")


def _env(cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    # MLflow's system metrics every second (default 10 s: longer than a smoke run)
    env.update(GWCNN_CACHE=str(cache), MLFLOW_DISABLE_TELEMETRY="true", PYTHONUNBUFFERED="1",
               MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL="1")
    return env


def _gwcnn_run(workdir: Path, cache: Path, *args: str, **kw) -> subprocess.CompletedProcess:
    """Run gwcnn-run; stdout holds stdout and stderr interleaved as they were written."""
    return subprocess.run([*_cmd("gwcnn-run"), *args], cwd=workdir, env=_env(cache),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=600, **kw)


def _children(uri: str) -> list:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn")
    return client.search_runs([exp.experiment_id], "tags.kind = 'cell'", max_results=1000)


def _parents(uri: str) -> list:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn")
    return client.search_runs([exp.experiment_id], "tags.kind = 'parent'")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, cache):
    """The exact CI command, in a fresh working directory (default store sqlite:///mlflow.db)."""
    work = tmp_path_factory.mktemp("smoke")
    t0 = time.perf_counter()
    p = _gwcnn_run(work, cache, "-m", "experiment=paper", "profile=smoke",
                   f"hydra.sweep.dir={work / 'sweep'}")
    seconds = time.perf_counter() - t0
    assert p.returncode == 0, p.stdout[-4000:]
    print(f"smoke paper sweep: {seconds:.1f} s")
    return {"work": work, "uri": f"sqlite:///{work / 'mlflow.db'}", "out": p.stdout,
            "seconds": seconds, "cache": cache}


def test_smoke_sweep_logs_every_cell_and_seed_once(smoke):
    runs = _children(smoke["uri"])
    assert len(runs) == N_CELLS * N_SEEDS
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert len({r.data.tags["config_hash"] for r in runs}) == N_CELLS * N_SEEDS
    shared = [r for r in runs if r.data.tags["cell"] == "split10_learned_paper"]
    assert len(shared) == N_SEEDS and {r.data.tags["tables"] for r in shared} == {"1,2,3"}
    parents = _parents(smoke["uri"])
    assert sorted(r.data.tags["table"] for r in parents) == ["1", "2", "3", "4"]
    assert {r.info.status for r in parents} == {"FINISHED"}
    parent_of = {r.data.tags["table"]: r.info.run_id for r in parents}
    for r in runs:  # each child under the parent of its first table
        first = r.data.tags["tables"].split(",")[0]
        assert r.data.tags["mlflow.parentRunId"] == parent_of[first]
    acc = [r.data.metrics["test_accuracy"] for r in runs]
    assert all(0 <= a <= 1 for a in acc)
    assert sum(acc) / len(acc) > 0.5  # 3 synthetic classes: chance is 1/3
    # The store was created once, by the launching process, before the jobs started.
    out = smoke["out"]
    assert out.count(CREATED) == 1 and out.index(CREATED) < out.index("Launching jobs")
    assert smoke["seconds"] < 180 * 2  # the ≤ 3 min goal on 2 idle cores, with slack for load


def test_runs_carry_mlflows_source_git_and_system_metrics(smoke):
    """Provenance from MLflow's run context (not our own tags), system metrics from
    mlflow.start_run(log_system_metrics=True) while each child ran."""
    from gwcnn_repro.provenance import REPO_ROOT

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                          text=True).stdout.strip()
    children, parents = _children(smoke["uri"]), _parents(smoke["uri"])
    for r in children + parents:
        t = r.data.tags
        assert Path(t["mlflow.source.name"]).name == "gwcnn-run", t["mlflow.source.name"]
        assert t["mlflow.source.type"] == "LOCAL" and t.get("mlflow.user")
        assert t["mlflow.source.git.commit"] == head and "git_commit" not in t
    with_system = [r for r in children if "system/cpu_utilization_percentage" in r.data.metrics]
    assert with_system, sorted(children[0].data.metrics)
    m = with_system[0].data.metrics
    assert 0 <= m["system/cpu_utilization_percentage"] <= 100
    assert m["system/system_memory_usage_megabytes"] > 100


def test_modelnet_cells_read_the_synthetic_modelnet_layout(smoke, cache):
    """Smoke runs ModelNet10 on OFF files and ModelNet40 on .npy point clouds in ModelNet's
    layout (index_modelnet), the SHREC cells on OBJ files in the SHREC layout (index_shrec):
    one set each, by layout."""
    syn = cache / "synthetic"
    assert sorted(p.name for p in syn.iterdir() if p.is_dir()) == [
        "modelnet_c3_n6_t4", "modelnet_points_c3_n6_t4", "shrec_c3_n6_t4"]
    assert len(list((syn / "modelnet_c3_n6_t4").glob("*/*/*_[0-9][0-9][0-9][0-9].off"))) == 18
    assert len(list((syn / "modelnet_points_c3_n6_t4").glob("*/*/*_[0-9][0-9][0-9][0-9].npy"))
               ) == 18
    assert len(list((syn / "shrec_c3_n6_t4").glob("*/*/T*.obj"))) == 18
    want = {"modelnet10": "modelnet", "modelnet40": "modelnet_points"}
    for r in _children(smoke["uri"]):
        layout = r.data.params.get("data.synthetic.layout", "shrec")
        cell = r.data.tags["cell"]
        assert layout == want.get(cell.removesuffix("_baseline"), "shrec"), cell
        assert r.data.params["data.dataset"] == "synthetic"


def test_a_learned_cell_logs_params_metrics_curves_and_artifacts(smoke):
    from mlflow import MlflowClient

    run = next(r for r in _children(smoke["uri"])
               if r.data.tags["cell"] == "split16_learned" and r.data.tags["seed"] == "0")
    p, m = run.data.params, run.data.metrics
    assert p["cell.name"] == "split16_learned" and p["profile.name"] == "smoke"
    assert p["grid.kind"] == "learned" and p["data.n_points"] == "50" and p["seed"] == "0"
    for key in ("test_accuracy", "test_map", "gw_step_s", "gw_grad_s", "preprocess_s",
                "siamese_epoch_s", "classifier_epoch_s", "maps_s", "cpu_s", "peak_rss_mb"):
        assert key in m, key
    assert m["gw_grad_s"] > 0 and m["preprocess_s"] > 0
    # run_cell times a cold solve only when some map was not in the Γ cache yet.
    assert m.get("gw_initial_s", 1) > 0
    assert "gw_initial_s" in m or m["maps_cached"] == m["n_train"] + m["n_test"]
    assert any("gw_initial_s" in r.data.metrics for r in _children(smoke["uri"]))
    client = MlflowClient(smoke["uri"])
    # split16_learned runs the paper's protocol: training losses of the 2 smoke epochs, and no
    # validation pairs (split10_learned, our protocol, scores them from the initial D0 on)
    steps = [h.step for h in client.get_metric_history(run.info.run_id, "train/siamese_loss_warm")]
    assert sorted(steps) == [1, 2]
    assert not client.get_metric_history(run.info.run_id, "val/siamese_loss_cold")
    ours = next(r for r in _children(smoke["uri"])
                if r.data.tags["cell"] == "split10_learned" and r.data.tags["seed"] == "0")
    steps = [h.step for h in client.get_metric_history(ours.info.run_id, "val/siamese_loss_cold")]
    assert sorted(steps) == [0, 1, 2]  # the initial D0, then 2 smoke epochs
    for key in ("train/classifier_loss", "train/classifier_accuracy"):
        assert sorted(m.step for m in client.get_metric_history(run.info.run_id, key)) == \
            list(range(1, 21))
    # logged live, as each epoch ended: the first Siamese epoch well before the last classifier
    first = client.get_metric_history(run.info.run_id, "train/siamese_loss_warm")
    last = client.get_metric_history(run.info.run_id, "train/classifier_loss")
    assert min(m.timestamp for m in first) < max(m.timestamp for m in last)
    root = Path(client.download_artifacts(run.info.run_id, "", str(smoke["work"] / "dl")))
    for rel in ("config.yaml", "confusion.json", "metrics.json", "predictions.csv",
                "plots/tsne_learned.png", "plots/tsne_grid.png", "plots/mapped_images.png",
                "plots/confusion.png",
                "model/learned_D0.pt", "hydra/overrides.yaml", "logs/gwcnn-run.log"):
        assert (root / rel).stat().st_size > 50, rel
    assert "n_points: 50" in (root / "config.yaml").read_text()
    assert "classifier: epoch 20 of 20," in (root / "logs/gwcnn-run.log").read_text()
    assert not (smoke["cache"] / "checkpoints").exists() or not any(
        (smoke["cache"] / "checkpoints").iterdir())  # removed when the runs FINISHED


def test_report_has_the_papers_values_and_ours(smoke):
    out = smoke["work"] / "report"
    p = subprocess.run([*_cmd("gwcnn-report"), "--tracking-uri", smoke["uri"], "--out", str(out)],
                       env=_env(smoke["work"]), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert {f.name for f in out.iterdir()} == {
        *(f"table{t}.{ext}" for t in (1, 2, 3, 4) for ext in ("md", "csv")), "README.md"}
    t1 = (out / "table1.md").read_text()
    assert "| 10 train / 10 test | SG | 62.6 | – |" in t1  # the unknown split-10 baseline mAP
    assert "| 16 train / 4 test | **GWCNN** (`split16_learned`) | 96.6 | 0.96 |" in t1
    assert "experiment=paper profile=smoke" in t1 and "Profile `smoke`" in t1
    for t in (1, 2, 3, 4):
        rows = list(csv.DictReader((out / f"table{t}.csv").open()))
        ours = [r for r in rows if r["method"] == "GWCNN"]
        paper = [r for r in ROWS if r.table == t and r.method == "GWCNN"]
        assert [(r["cell"], float(r["paper_accuracy"]), float(r["paper_map"])) for r in ours] == [
            (r.cell, r.gwcnn[0], r.gwcnn[1]) for r in paper]
        for r in ours:
            assert r["n_seeds"] == str(N_SEEDS) and r["profile"] == "smoke"
            acc = float(r["ours_accuracy_mean"])
            assert 0 <= acc <= 100
            assert float(r["diff_accuracy"]) == pytest.approx(acc - float(r["paper_accuracy"]),
                                                              abs=1e-3)
    t2 = (out / "table2.md").read_text()  # the shared cell reported by three tables
    t3 = (out / "table3.md").read_text()
    assert "`split10_learned_paper`" in t1 and "`split10_learned_paper`" in t3
    assert "`split10_learned`" not in t3  # our protocol's row is Table 2's only
    assert ("| learned metric, the paper's protocol | **GWCNN** (`split10_learned_paper`) | 90.3 "
            "| 0.87 |") in t2
    assert "| learned metric, our protocol | **GWCNN** (`split10_learned`) | 90.3 | 0.87 |" in t2
    assert "4 / 4" in (out / "README.md").read_text()  # Table 1: 2 GWCNN + 2 no-map rows
    assert "**no map: histograms + logistic regression (ours)** (`split10_baseline`)" in t1


def test_rerun_skips_every_finished_run(smoke, cache):
    before = {r.info.run_id for r in _children(smoke["uri"])}
    t0 = time.perf_counter()
    p = _gwcnn_run(smoke["work"], cache, "-m", "experiment=paper", "profile=smoke",
                   f"hydra.sweep.dir={smoke['work'] / 'sweep'}")
    print(f"smoke rerun: {time.perf_counter() - t0:.1f} s")
    assert p.returncode == 0, p.stdout[-3000:]
    # the resume sweeper drops every FINISHED job before launching (none is started)
    n = N_CELLS * N_SEEDS
    assert f"resume: {n} of {n} jobs already FINISHED" in p.stdout and "0 to launch" in p.stdout
    # every job recorded its own hash as it ran: the first rerun composes none of their configs
    assert f"{n} hashes memoised" in p.stdout
    after = _children(smoke["uri"])
    assert {r.info.run_id for r in after} == before  # nothing redone, nothing added
    assert len(_parents(smoke["uri"])) == 4  # the same parents, reopened and closed


def test_single_configuration_without_multirun(smoke, cache):
    # Already done by the sweep: skipped, so this checks the single-run path cheaply.
    p = _gwcnn_run(smoke["work"], cache, "cell=split10_gc", "profile=smoke", "seed=1")
    assert p.returncode == 0, p.stdout[-3000:]
    assert "split10_gc seed 1" in p.stdout and "done as run" in p.stdout


def test_backfill_recomputes_a_runs_predictions_from_its_model_and_checks_them(smoke, cache,
                                                                              monkeypatch):
    """gwcnn-store backfill on runs whose predictions.csv is gone (as runs made before it
    existed): a learned and a fixed-grid cell get back the same file, recomputed from their
    logged models and checked against their metrics; the no-map baseline has no model."""
    from urllib.parse import urlparse

    from mlflow import MlflowClient

    from gwcnn_repro.tracking.archive import main as store_main
    from gwcnn_repro.tracking.backfill import backfill
    from gwcnn_repro.train.artifacts import PREDICTIONS_FILE, read_predictions

    uri, client = smoke["uri"], MlflowClient(smoke["uri"])
    runs = {(r.data.tags["cell"], r.data.tags["seed"]): r for r in _children(uri)}
    chosen = [runs[("split10_learned_paper", "0")], runs[("split10_distorted", "1")]]
    saved = {}
    for r in chosen:
        path = Path(urlparse(r.info.artifact_uri).path) / PREDICTIONS_FILE
        saved[r.info.run_id] = read_predictions(path)
        path.unlink()  # a run made before cells logged the file
    monkeypatch.chdir(smoke["work"])  # the runs' repository-relative paths
    monkeypatch.setenv("GWCNN_CACHE", str(cache))
    dry = backfill(uri, cache, run_ids=[chosen[1].info.run_id], dry_run=True)
    assert len(dry.logged) == 1 and "dry run" in dry.logged[0]
    assert not any(f.path == PREDICTIONS_FILE for f in client.list_artifacts(
        chosen[1].info.run_id))  # a dry run logs nothing
    assert store_main(["backfill", "--tracking-uri", uri, "--cache-dir", str(cache)]) == 0
    for r in chosen:
        rid = r.info.run_id
        local = client.download_artifacts(rid, PREDICTIONS_FILE, str(smoke["work"] / rid))
        new, old = read_predictions(local), saved[rid]
        assert list(new["shape_id"]) == list(old["shape_id"])
        assert (new["predicted"] == old["predicted"]).all()
        assert new["ap"].to_numpy() == pytest.approx(old["ap"].to_numpy(), abs=1e-9,
                                                     nan_ok=True)
        assert client.get_run(rid).data.tags["gwcnn.predictions"] == "backfilled"
    again = backfill(uri, cache)  # every run has it now, or has no model
    assert not again.logged and not again.failed
    assert len(again.had) == N_CELLS * N_SEEDS - len(again.skipped)
    assert all("baseline" in s for s in again.skipped)

    # a store rebuilt from the run archive has the models too: the learned run, imported and
    # without its file, is recomputed from its imported model and checked as well
    from gwcnn_repro.tracking.archive import export_store, import_archive

    work = Path(smoke["work"])
    export_store(uri, work / "archive")
    uri_b = f"sqlite:///{work / 'rebuilt.db'}"
    got = import_archive(work / "archive", uri_b)
    rid = got.created[chosen[0].info.run_id]
    run_b = MlflowClient(uri_b).get_run(rid)
    (Path(urlparse(run_b.info.artifact_uri).path) / PREDICTIONS_FILE).unlink()
    rebuilt = backfill(uri_b, cache, run_ids=[rid], dry_run=True)
    assert len(rebuilt.logged) == 1 and not rebuilt.failed, rebuilt


def test_backfill_refuses_figures_that_do_not_come_back():
    """Step 4: a recomputed accuracy or mAP that is not the run's is an error naming the run;
    nothing would be logged."""
    from types import SimpleNamespace

    import numpy as np

    from gwcnn_repro.tracking.backfill import MAP_ATOL, BackfillError, _check

    class NoFiles:
        def download_artifacts(self, *a):
            raise OSError("no such artifact")

    def run(acc, mp, n=4):
        return SimpleNamespace(info=SimpleNamespace(run_id="r1"), data=SimpleNamespace(
            metrics={"test_accuracy": acc, "test_map": mp, "n_test": float(n)}))

    labels, pred = np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1])
    args = (["a", "b"], labels, pred)
    _check(NoFiles(), run(0.75, 0.8), *args, 0.8 + MAP_ATOL / 2)  # passes
    with pytest.raises(BackfillError, match="run r1: accuracy 0.750000 recomputed, 0.500000"):
        _check(NoFiles(), run(0.5, 0.8), *args, 0.8)
    with pytest.raises(BackfillError, match="run r1: mAP 0.81000000 recomputed, 0.80000000"):
        _check(NoFiles(), run(0.75, 0.8), *args, 0.81)
    with pytest.raises(BackfillError, match="run r1: 4 test shapes now, 5.0 when it ran"):
        _check(NoFiles(), run(0.75, 0.8, n=5), *args, 0.8)


def test_resume_after_sigkill_redoes_only_the_killed_job(tmp_path, cache):
    """Kill a sequential sweep while its second job runs; the rerun keeps the finished run,
    resumes the killed one where it has a checkpoint (the same run, FINISHED) or else marks it
    KILLED and redoes it, and runs the rest: one FINISHED run per cell x seed."""
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = ["-m", "experiment=table2", "profile=smoke", "profile.n_seeds=1",
            f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen([*_cmd("gwcnn-run"), *args, "hydra.launcher.n_jobs=1"],
                            cwd=tmp_path, env=_env(cache), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    first = tmp_path / "first.log"

    def caught() -> bool:  # a FINISHED and a RUNNING job (the store exists once launching)
        if "Launching jobs" not in first.read_text():
            return False
        status = [r.info.status for r in _children(uri)]
        return "FINISHED" in status and "RUNNING" in status

    try:
        kill_group_when(proc, caught, 300, lambda: f"never caught: {first.read_text()[-2000:]}")
    finally:
        log.close()
    killed_at = time.time() * 1000
    before = {r.info.run_id: r for r in _children(uri)}
    finished = {i for i, r in before.items() if r.info.status == "FINISHED"}
    running = {i for i, r in before.items() if r.info.status == "RUNNING"}
    assert finished and running

    p = _gwcnn_run(tmp_path, cache, *args)
    assert p.returncode == 0, p.stdout[-3000:]
    after = {r.info.run_id: r for r in _children(uri)}
    client = MlflowClient(uri)
    for i in finished:  # kept, not redone
        assert after[i].info.status == "FINISHED" and "resume_count" not in after[i].data.tags
    resumed = set()
    for i in running:
        tags = client.get_run(i).data.tags
        if after[i].info.status == "FINISHED":  # it had a checkpoint: the same run went on
            assert tags["resume_count"] == "1" and tags["resumed_from"]
            resumed.add(i)
        else:
            assert after[i].info.status == "KILLED" and tags.get("killed_by")
    done = [r for r in after.values() if r.info.status == "FINISHED"]
    hashes = [r.data.tags["config_hash"] for r in done]
    assert len(hashes) == len(set(hashes)) == 4  # table2's 4 cells x 1 seed, no duplicate
    new = [r for r in done if r.info.run_id not in before]
    assert all(r.info.start_time >= killed_at - 1000 for r in new)
    assert len(new) == 4 - len(finished) - len(resumed)
    print(f"killed: {len(running)}, resumed from a checkpoint: {len(resumed)}")
    assert len(_parents(uri)) == 1  # the table 2 parent, reused by the rerun
