#!/usr/bin/env python
"""A screenshot (and the rendered DOM) of the MLflow UI's runs page for a store.

Starts ``mlflow ui`` on 127.0.0.1 at a free port (14-40 s), opens
``#/experiments/<id>/runs`` in headless Chromium, writes the PNG, stops the server:

    python scripts/ui_screenshot.py --tracking-uri sqlite:///mlflow.db --out reports/mlflow_ui.png
    python scripts/ui_screenshot.py --tracking-uri sqlite:///mlflow.db --out ui.png --dom ui.html
    python scripts/ui_screenshot.py --server http://127.0.0.1:5000 --out ui.png  # a running UI

Needs ``chromium`` (``apt-get install -y chromium``). The parent runs (one per table) show on
the page; their child runs are collapsed. The helpers (:func:`free_port`,
:func:`mlflow_server`, :func:`chromium`) are shared with tests/test_harness_ui.py and
tests/test_harness_postgres.py.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# The flags checked in docs/facts.md#chromium: no sandbox (root), no network
# besides the page, no first-run dialogs, 20 s of virtual time for the page's scripts.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--virtual-time-budget=20000"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mlflow_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "mlflow"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "mlflow"]


def wait_http(url: str, proc: subprocess.Popen | None = None, timeout: float = 180.0,
              what: str = "server") -> float:
    """Poll ``url`` until it answers 200; fail if ``proc`` exits or ``timeout`` passes.

    Returns:
        The seconds it took.
    """
    t0 = time.perf_counter()
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                if r.status == 200:
                    return time.perf_counter() - t0
        except OSError:
            pass
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before {url} answered")
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(f"{what} did not answer {url} within {timeout:.0f} s")
        time.sleep(0.5)


def stop(proc: subprocess.Popen, grace: float = 15.0) -> None:
    """SIGTERM the process group of ``proc`` (started with ``start_new_session``), SIGKILL it
    after ``grace`` seconds."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    except ProcessLookupError:
        pass


@contextmanager
def mlflow_server(backend_uri: str, *, command: str = "ui", artifacts: str | None = None,
                  log_path: Path | None = None, timeout: float = 180.0,
                  env: dict | None = None) -> Iterator[dict]:
    """Run ``mlflow ui`` (or ``server``) on 127.0.0.1 at a free port, one worker, until exit.

    Yields:
        ``{"url", "port", "seconds" (until /health answered), "proc"}``.
    """
    port = free_port()
    cmd = [*_mlflow_cmd(), command, "--backend-store-uri", backend_uri, "--host", "127.0.0.1",
           "--port", str(port), "--workers", "1"]
    if artifacts:
        cmd += ["--artifacts-destination", artifacts]
    env = dict(os.environ if env is None else env)
    env.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    log = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        seconds = wait_http(f"{url}/health", proc, timeout, what=f"mlflow {command}")
        yield {"url": url, "port": port, "seconds": seconds, "proc": proc}
    finally:
        stop(proc)
        if log_path:
            log.close()


def chromium_exe() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def chromium(url: str, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    """Headless Chromium on ``url`` with :data:`CHROMIUM_FLAGS` and ``args`` (``--dump-dom``,
    ``--screenshot=PATH``), in a throwaway profile; stdout is the DOM with ``--dump-dom``."""
    exe = chromium_exe()
    if exe is None:
        raise FileNotFoundError("chromium not found (apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="gwcnn-chromium-") as profile:
        return subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args, url],
                              capture_output=True, text=True, timeout=timeout, check=True)


def runs_url(base: str, experiment_id: str) -> str:
    """The runs table of an experiment (the bare ``#/experiments/<id>`` is a GenAI overview)."""
    return f"{base}/#/experiments/{experiment_id}/runs"


def experiment_id(tracking_uri: str, name: str) -> str:
    from mlflow import MlflowClient

    exp = MlflowClient(tracking_uri).get_experiment_by_name(name)
    if exp is None:
        raise SystemExit(f"no experiment {name!r} in {tracking_uri}")
    return exp.experiment_id


def run_id(tracking_uri: str, exp_id: str, name: str) -> str:
    """The id of the newest run named ``name``."""
    from mlflow import MlflowClient

    runs = MlflowClient(tracking_uri).search_runs(
        [exp_id], f"attributes.run_name = '{name}'", order_by=["attributes.start_time DESC"],
        max_results=1)
    if not runs:
        raise SystemExit(f"no run named {name!r} in {tracking_uri}")
    return runs[0].info.run_id


def capture(base: str, exp_id: str, out: Path, dom: Path | None = None,
            window: str = "1400,900") -> str:
    """Screenshot the runs page of ``exp_id`` into ``out`` (and its DOM into ``dom``); one
    Chromium run does both.

    Returns:
        The rendered DOM.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    html = chromium(runs_url(base, exp_id), f"--screenshot={out.absolute()}",
                    f"--window-size={window}", "--dump-dom").stdout
    if dom is not None:
        dom.write_text(html)
    return html


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--tracking-uri", help="the store, e.g. sqlite:///mlflow.db")
    src.add_argument("--server", help="an MLflow UI already running, e.g. http://127.0.0.1:5000")
    ap.add_argument("--experiment", default="gwcnn")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--dom", type=Path, help="also write the rendered DOM here")
    ap.add_argument("--window-size", default="1400,900")
    ap.add_argument("--run", help="also screenshot this child run's page (its run name, e.g. "
                    "split10_learned/seed0) into OUT with the suffix _run")
    args = ap.parse_args(argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    if args.server:
        exp_id = experiment_id(args.server, args.experiment)
        capture(args.server.rstrip("/"), exp_id, args.out, args.dom, args.window_size)
    else:
        exp_id = experiment_id(args.tracking_uri, args.experiment)
        with mlflow_server(args.tracking_uri) as srv:
            print(f"mlflow ui up in {srv['seconds']:.1f} s at {srv['url']}")
            t0 = time.perf_counter()
            capture(srv["url"], exp_id, args.out, args.dom, args.window_size)
            print(f"chromium: {time.perf_counter() - t0:.1f} s")
            if args.run:
                run_out = args.out.with_name(args.out.stem + "_run" + args.out.suffix)
                rid = run_id(args.tracking_uri, exp_id, args.run)
                url = f"{runs_url(srv['url'], exp_id)}/{rid}"
                chromium(url, f"--screenshot={run_out.absolute()}",
                         f"--window-size={args.window_size}")
                print(f"wrote {run_out}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
