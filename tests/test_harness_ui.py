"""The MLflow UI on a smoke store, in a real browser: `mlflow ui` on 127.0.0.1 at a free port,
the runs page rendered by headless Chromium driven over the DevTools protocol
(scripts/ui_screenshot.py): the model-training view, the metric and cell columns, the parent
runs expanded to their child runs, and a child run's metric curves."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _ui_module():
    path = ROOT / "scripts" / "ui_screenshot.py"
    spec = importlib.util.spec_from_file_location("ui_screenshot", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ui = _ui_module()


def _gwcnn_run(workdir: Path, env: dict, *args: str) -> subprocess.CompletedProcess:
    exe = BIN / "gwcnn-run"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "gwcnn_repro.cli.run"]
    return subprocess.run([*cmd, *args], cwd=workdir, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)


def _is_png(path: Path, min_bytes: int = 20_000) -> bool:
    # a blank 1400x900 page is a few kB
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > min_bytes


def test_column_keys_and_the_persisted_ui_state():
    assert ui.column_key("metrics.test_map") == "metrics.`test_map`"
    assert ui.column_key("params.cell.name") == "params.`cell.name`"
    with pytest.raises(ValueError):
        ui.column_key("test_map")
    state = ui.ui_state("7", list(ui.DEFAULT_COLUMNS), ["p1", "p2"])
    table = json.loads(state['MLflowLocalStorage-1.1-ExperimentPage-["7"]-ReactComponentState'])
    assert table["selectedColumns"] == ["metrics.`test_accuracy`", "metrics.`test_map`",
                                        "tags.`cell`"]
    assert table["runsExpanded"] == {"p1": True, "p2": True}
    assert state["mlflow.assistant.panelOpen_v1"] == "false"
    assert "workflowType=machine_learning" in ui.runs_url("http://h", "7")


def test_ensure_store_tags_the_experiment_as_model_training(tmp_path):
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.store import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, ensure_store

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    old = client.create_experiment("old")  # made before the tag existed: it gets the tag
    client.create_experiment("mine", tags={EXPERIMENT_KIND_TAG: "genai_development"})
    new = ensure_store(uri, "gwcnn")
    assert client.get_experiment(new).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    assert ensure_store(uri, "old") == old
    assert client.get_experiment(old).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    ensure_store(uri, "mine")  # a kind set by hand is kept
    assert client.get_experiment_by_name("mine").tags[EXPERIMENT_KIND_TAG] == "genai_development"


def test_runs_page_shows_the_metric_columns_and_the_child_runs(tmp_path):
    if ui.chromium_exe() is None:
        pytest.skip("chromium absent (apt-get install -y chromium; .ci/run tries it)")
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.store import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG

    # Two cells of two tables, one seed: the parents table2 and table3 (about 25 s).
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(MLFLOW_TRACKING_URI=uri, GWCNN_CACHE=str(tmp_path / "cache"),
               MLFLOW_DISABLE_TELEMETRY="true", MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL="1")
    p = _gwcnn_run(tmp_path, env, "-m", "cell=split10_distorted,split10_gc", "profile=smoke",
                   f"hydra.sweep.dir={tmp_path / 'sweep'}")
    assert p.returncode == 0, p.stdout[-3000:]
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn")
    exp_id = exp.experiment_id
    assert exp.tags.get(EXPERIMENT_KIND_TAG) == EXPERIMENT_KIND  # the model-training kind
    parents = client.search_runs([exp_id], "tags.kind = 'parent'")
    assert len(parents) == 2
    children = client.search_runs([exp_id], "tags.kind = 'cell'")
    assert {r.info.status for r in children} == {"FINISHED"} and len(children) == 2
    assert {r.info.run_name for r in children} == {"split10_distorted/seed0",
                                                    "split10_gc/seed0"}

    png = tmp_path / "ui.png"
    with ui.mlflow_server(uri, log_path=tmp_path / "ui.log", env=env) as srv:
        print(f"mlflow ui up in {srv['seconds']:.1f} s")
        t0 = time.perf_counter()
        html = ui.capture(srv["url"], exp_id, png, dom=tmp_path / "ui.html",
                          pages=("runs", "run", "system", "model"),
                          log_path=tmp_path / "chromium.log")
        print(f"chromium, four pages: {time.perf_counter() - t0:.1f} s")
    assert srv["proc"].poll() is not None  # the server is stopped

    # The model-training view: its sidebar switch, none of the GenAI view's items.
    assert ">Model training<" in html
    for item in ui.GENAI_SIDEBAR:
        assert not re.search(rf">\s*{re.escape(item)}\s*<", html), item
    # The metric and cell columns in the table's header.
    for name in ("test_accuracy", "test_map", "cell"):
        assert f'data-testid="sort-header-{name}"' in html, name
    # Parents expanded: every child run's row (a link to the run, its name) is in the grid.
    for r in [*parents, *children]:
        assert f"#/experiments/{exp_id}/runs/{r.info.run_id}" in html, r.info.run_name
        assert f">{r.info.run_name}<" in html, r.info.run_name
    # The assistant panel is closed (its chat input is not on the page).
    assert 'data-component-id="mlflow.assistant.chat_panel.close"' not in html
    assert _is_png(png)

    # The newest FINISHED child's "Model metrics" tab, with its per-epoch curves drawn.
    run_png, run_html = tmp_path / "ui_run.png", (tmp_path / "ui_run.html").read_text()
    assert _is_png(run_png)
    assert "train/classifier_loss" in run_html and "js-plotly-plot" in run_html
    # Its "System metrics" tab: MLflow's psutil curves (mlflow.start_run(log_system_metrics=))
    sys_html = (tmp_path / "ui_system.html").read_text()
    assert _is_png(tmp_path / "ui_system.png")
    assert "cpu_utilization_percentage" in sys_html and "js-plotly-plot" in sys_html
    # Every GWCNN cell logs its model (gwcnn_repro.tracking.model): the model page is shown,
    # loaded (no skeleton left), with the datasets its metrics were measured on.
    assert _is_png(tmp_path / "ui_model.png")
    model_html = (tmp_path / "ui_model.html").read_text()
    assert "Datasets used" in model_html and 'aria-busy="true"' not in model_html
    assert re.search(r">synthetic-[^<]*-test \(#[0-9a-f]+\)", model_html), "no test set there"
