"""A team store: a real PostgreSQL 15 server behind a real `mlflow server` (artifacts proxied
to a directory), one smoke job logging to it over HTTP, its run read back with the client.

PostgreSQL refuses to run as root: as root the cluster is created and run as the `postgres`
user (`runuser`), in a temporary directory owned by it; otherwise as the current user."""

from __future__ import annotations

import os
import pwd
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from test_harness_ui import ui  # scripts/ui_screenshot.py: free_port, mlflow_server

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
PG_BIN = Path("/usr/lib/postgresql/15/bin")  # Debian's postgresql-15 (dpkg -L postgresql-15)




def _pg_bin() -> Path | None:
    for d in (PG_BIN, *(Path(p).parent for p in filter(None, [shutil.which("pg_ctl")]))):
        if all((d / b).exists() for b in ("initdb", "pg_ctl", "postgres")):
            return d
    return None


def _as_pg(user: str | None, *cmd: str) -> list[str]:
    return ["runuser", "-u", user, "--", *cmd] if user else list(cmd)


@pytest.fixture
def postgres():
    """A throwaway PostgreSQL cluster on 127.0.0.1 at a free port with a database ``mlflow``
    (role ``mlflow``, trust auth); stopped and removed afterwards.

    Yields:
        ``{"uri": "postgresql+psycopg://...", "seconds": start time}``.
    """
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip(f"PostgreSQL binaries absent (initdb/pg_ctl/postgres in {PG_BIN}; "
                    "apt-get install -y postgresql-15)")
    psycopg = pytest.importorskip("psycopg", reason="pip install 'psycopg[binary]' (dev extra)")
    user = None
    # A root-owned /tmp/pytest-of-root is 0700, so the cluster lives in its own /tmp dir.
    tmp = Path(tempfile.mkdtemp(prefix="gwcnn-pg-"))
    if os.geteuid() == 0:
        user = "postgres"
        pw = pwd.getpwnam(user)  # created by the postgresql-15 package
        os.chown(tmp, pw.pw_uid, pw.pw_gid)
    data, log, port = tmp / "data", tmp / "server.log", ui.free_port()
    pg_ctl = str(bindir / "pg_ctl")
    started = False
    try:
        t0 = time.perf_counter()
        subprocess.run(_as_pg(user, str(bindir / "initdb"), "-D", str(data), "-A", "trust",
                              "-U", "mlflow", "-E", "UTF8"),
                       check=True, capture_output=True, text=True, timeout=120)
        started = True
        subprocess.run(_as_pg(user, pg_ctl, "-D", str(data), "-l", str(log), "-w", "-t", "60",
                              "-o", f"-k {tmp} -h 127.0.0.1 -p {port}", "start"),
                       check=True, capture_output=True, text=True, timeout=90)
        seconds = time.perf_counter() - t0
        with psycopg.connect(host="127.0.0.1", port=port, user="mlflow", dbname="postgres",
                             autocommit=True, connect_timeout=10) as conn:
            conn.execute("CREATE DATABASE mlflow")
        yield {"uri": f"postgresql+psycopg://mlflow@127.0.0.1:{port}/mlflow", "seconds": seconds}
    finally:
        if started:
            subprocess.run(_as_pg(user, pg_ctl, "-D", str(data), "-m", "fast", "-w", "-t", "60",
                                  "stop"), capture_output=True, timeout=90)
        shutil.rmtree(tmp, ignore_errors=True)


def test_smoke_job_logs_to_mlflow_server_on_postgres(postgres, tmp_path):
    from mlflow import MlflowClient

    print(f"postgres: initdb + start in {postgres['seconds']:.1f} s")
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update(MLFLOW_DISABLE_TELEMETRY="true", GWCNN_CACHE=str(tmp_path / "cache"))
    artifacts = tmp_path / "artifacts"
    with ui.mlflow_server(postgres["uri"], command="server", artifacts=str(artifacts),
                          log_path=tmp_path / "server.log", env=env) as srv:
        print(f"mlflow server on postgres up in {srv['seconds']:.1f} s")
        exe = BIN / "gwcnn-run"
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "gwcnn_repro.cli.run"]
        t0 = time.perf_counter()
        p = subprocess.run([*cmd, "cell=split10_distorted", "profile=smoke",
                            f"hydra.run.dir={tmp_path / 'run'}"],
                           cwd=tmp_path, env={**env, "MLFLOW_TRACKING_URI": srv["url"]},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           timeout=600)
        print(f"smoke job over HTTP: {time.perf_counter() - t0:.1f} s")
        assert p.returncode == 0, p.stdout[-3000:] + (tmp_path / "server.log").read_text()[-3000:]
        assert not list(tmp_path.rglob("*.db"))  # nothing fell back to a local SQLite store

        client = MlflowClient(srv["url"])
        exp = client.get_experiment_by_name("gwcnn")
        runs = client.search_runs([exp.experiment_id], "tags.kind = 'cell'")
        assert len(runs) == 1
        run = runs[0]
        assert run.info.status == "FINISHED"
        assert run.data.tags["cell"] == "split10_distorted" and run.data.tags["seed"] == "0"
        assert 0 <= run.data.metrics["test_accuracy"] <= 1
        parents = client.search_runs([exp.experiment_id], "tags.kind = 'parent'")
        # named by table, profile and a short id of the run's group (tracking/runs.py)
        assert len(parents) == 1 and re.fullmatch(r"table2 · smoke · [0-9a-f]{4}",
                                                  parents[0].info.run_name)
        # the run's train and test sets went through the server as its inputs
        assert {d.dataset.name for d in run.inputs.dataset_inputs} == {
            "synthetic-shrec_c3_n6_t4-train", "synthetic-shrec_c3_n6_t4-test"}
        assert run.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
        # Artifacts went through the server into --artifacts-destination.
        assert run.info.artifact_uri.startswith("mlflow-artifacts:")
        assert any(f.path == "config.yaml" for f in client.list_artifacts(run.info.run_id))
        assert list(artifacts.rglob("config.yaml"))
        # A rerun against the same team store skips the finished run.
        p = subprocess.run([*cmd, "cell=split10_distorted", "profile=smoke",
                            f"hydra.run.dir={tmp_path / 'run2'}"],
                           cwd=tmp_path, env={**env, "MLFLOW_TRACKING_URI": srv["url"]},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           timeout=600)
        assert p.returncode == 0 and "done as run" in p.stdout, p.stdout[-3000:]
    # The runs live in PostgreSQL, not in the server process.
    import psycopg

    dsn = postgres["uri"].replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(dsn, connect_timeout=10) as conn:
        row = conn.execute("SELECT status FROM runs WHERE run_uuid = %s",
                           (run.info.run_id,)).fetchone()
    assert row == ("FINISHED",)


def test_simultaneous_claims_on_postgres_give_one_run(postgres):
    """The server-store claim (gwcnn_repro/tracking/claim.py: a claim tag read back, the
    earliest live one winning) on a real PostgreSQL store: four processes claiming one cell x
    seed at the same instant leave one run, the others report it running."""
    from mlflow import MlflowClient
    from test_checkpoint import _race

    from gwcnn_repro.tracking import ensure_store

    uri = postgres["uri"]
    exp = ensure_store(uri, "gwcnn")  # the schema and experiment first, as the sweep callback
    claims = _race(uri, exp, server=True)
    assert sorted(s for s, _ in claims) == ["run", "running", "running", "running"]
    winner = next(r for s, r in claims if s == "run")
    assert {r for s, r in claims if s == "running"} == {winner}
    runs = MlflowClient(uri).search_runs([exp], "tags.config_hash = 'hh'")
    assert [r.info.run_id for r in runs] == [winner]
