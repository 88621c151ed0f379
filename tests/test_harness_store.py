"""The MLflow store: created once under a lock, the sweep callback's parent runs, a failed
cell recorded as FAILED (no training: a few seconds, mostly MLflow's imports)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, run
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.tracking.callback import TrackingCallback


@pytest.fixture(autouse=True)
def _no_telemetry(monkeypatch):
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")


def test_parallel_processes_create_one_fresh_store(tmp_path):
    # docs/facts.md#mlflow: 8 processes creating one fresh SQLite store at once all crashed. Under
    # ensure_store's lock, 4 that start the same instant all get the same experiment.
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    start = time.time() + 8  # after every process has imported mlflow
    script = textwrap.dedent(f"""
        import time
        import mlflow
        from gwcnn_repro.tracking import ensure_store
        time.sleep(max(0.0, {start} - time.time()))
        print("EXP", ensure_store({uri!r}, "gwcnn"))
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [e[-2000:] for _, e in outs]
    ids = {line.split()[1] for o, _ in outs for line in o.splitlines() if line.startswith("EXP")}
    assert len(ids) == 1
    from mlflow import MlflowClient

    names = [e.name for e in MlflowClient(uri).search_experiments()]
    assert names.count("gwcnn") == 1


def _sweep_config(tmp_path, *overrides, hydra: bool = True):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", return_hydra_config=hydra, overrides=[
            "experiment=paper", "profile=smoke", f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
            f"hydra.sweep.dir={tmp_path}/sweep", f"paths.output_dir={tmp_path}/job",
            f"paths.cache_dir={tmp_path}/cache", *overrides])


def test_callback_opens_the_store_and_a_parent_per_table_before_any_job(tmp_path):
    from mlflow import MlflowClient

    cfg = _sweep_config(tmp_path)
    uri = cfg.tracking.uri
    assert not (tmp_path / "mlflow.db").exists()
    cb = TrackingCallback()
    cb.on_multirun_start(cfg)
    assert (tmp_path / "mlflow.db").is_file()
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn")
    assert exp.artifact_location == (tmp_path / "mlartifacts").as_uri()
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'parent'")
    assert sorted(r.data.tags["table"] for r in parents) == ["1", "2", "3", "4"]
    assert {r.info.status for r in parents} == {"RUNNING"}
    assert {r.data.tags["sweep_group"] for r in parents} == {str(tmp_path / "sweep")}
    cb.on_multirun_end(cfg)
    parents = client.search_runs([exp.experiment_id], "tags.kind = 'parent'")
    assert {r.info.status for r in parents} == {"FINISHED"}
    # A rerun in the same sweep directory reopens the same parents: no new ones.
    TrackingCallback().on_multirun_start(cfg)
    again = client.search_runs([exp.experiment_id], "tags.kind = 'parent'")
    assert {r.info.run_id for r in again} == {r.info.run_id for r in parents}
    assert {r.info.status for r in again} == {"RUNNING"}


@pytest.fixture()
def _keep_environ():
    """run() exports paths.data_dir / cache_dir for run_cell; undo that after the test."""
    saved = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(saved)


def test_a_failing_cell_is_recorded_failed_and_is_not_done(tmp_path, _keep_environ):
    from mlflow import MlflowClient

    # Outside a sweep: run() opens (and closes) the parent of the cell's first table itself.
    cfg = _sweep_config(tmp_path, "profile=fast", "cell=split10_gc",
                        f"paths.data_dir={tmp_path}/no-data", "tracking.group=g", hydra=False)
    with pytest.raises(DatasetError):
        run(cfg)
    client = MlflowClient(cfg.tracking.uri)
    exp = client.get_experiment_by_name("gwcnn")
    runs = client.search_runs([exp.experiment_id])
    by_kind = {r.data.tags["kind"]: r for r in runs}
    assert len(runs) == 2
    assert by_kind["cell"].info.status == "FAILED"
    assert by_kind["cell"].data.tags["tables"] == "3"
    assert by_kind["cell"].data.params["features.use"] == '["gc"]'
    assert by_kind["parent"].data.tags["table"] == "3"
    assert by_kind["parent"].info.status == "FAILED"
    assert by_kind["cell"].data.tags["mlflow.parentRunId"] == by_kind["parent"].info.run_id
