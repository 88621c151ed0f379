#!/usr/bin/env python
"""Screenshots (and the rendered DOM) of the MLflow UI for a store, in its model-training view.

Starts ``mlflow ui`` on 127.0.0.1 at a free port (14-40 s), drives headless Chromium over the
Chrome DevTools Protocol, writes the PNGs, stops the server:

    python scripts/ui_screenshot.py --tracking-uri sqlite:///mlflow.db --out reports/mlflow_ui.png
    python scripts/ui_screenshot.py --tracking-uri sqlite:///mlflow.db --out ui.png --dom ui.html
    python scripts/ui_screenshot.py --server http://127.0.0.1:5000 --out ui.png  # a running UI
    python scripts/ui_screenshot.py --tracking-uri sqlite:///mlflow.db --out ui.png \
        --run split10_learned/seed0 --columns metrics.test_accuracy,metrics.test_map,tags.cell

Four pages, each a PNG (``--pages``, all by default):

- ``runs``: ``#/experiments/<id>/runs`` into OUT, with the metric and cell columns
  (``--columns``), every parent run expanded to show its child runs, and the assistant panel
  closed;
- ``run``: a child run's "Model metrics" tab (its curves, ``.../runs/<run_id>/model-metrics``)
  into OUT with the suffix ``_run``; ``--run`` names the run, else the newest FINISHED child;
- ``system``: that run's "System metrics" tab (MLflow's psutil figures while it ran:
  ``mlflow.start_run(log_system_metrics=True)``) into OUT with the suffix ``_system``;
- ``model``: the page of that run's logged model (else the experiment's newest) into OUT with
  the suffix ``_model``; skipped, with a message, when the store has no logged model.

The view is set the way the UI itself keeps it (docs/facts.md#mlflow-ui): the URL's
``workflowType=machine_learning`` (the sidebar's "Model training" switch, which MLflow 3.18 reads
instead of the experiment's ``mlflow.experimentKind`` tag) and, in the page's localStorage before
it loads, the runs table's state (``MLflowLocalStorage-1.1-ExperimentPage-["<id>"]-
ReactComponentState``: ``selectedColumns``, ``runsExpanded``) and the assistant's
(``mlflow.assistant.fab.autoOpenedOnFirstLoad_v1``, ``mlflow.assistant.panelOpen_v1``).

Needs ``chromium`` (``apt-get install -y chromium``) and nothing else: the DevTools websocket
client here is the standard library's. The helpers (:func:`free_port`, :func:`mlflow_server`,
:func:`chromium`) are shared with tests/test_harness_ui.py and tests/test_harness_postgres.py.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import struct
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


# ---------------------------------------------------------------------------------------------
# The Chrome DevTools Protocol over a websocket (RFC 6455, client side, standard library only)


class DevTools:
    """One websocket to headless Chromium's browser endpoint; pages are flat sessions on it.

    Chromium is started with ``--remote-debugging-port=0`` and writes the port it took into
    ``<profile>/DevToolsActivePort`` (the port, then the browser's websocket path), so no port
    is guessed. Use as a context manager; :meth:`close` stops Chromium and drops its profile.
    """

    def __init__(self, timeout: float = 60.0, log_path: Path | None = None):
        exe = chromium_exe()
        if exe is None:
            raise FileNotFoundError("chromium not found (apt-get install -y chromium)")
        self._profile = tempfile.TemporaryDirectory(prefix="gwcnn-chromium-")
        flags = [f for f in CHROMIUM_FLAGS if not f.startswith("--virtual-time-budget")]
        self._log = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            [exe, *flags, "--remote-debugging-port=0", f"--user-data-dir={self._profile.name}",
             "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True)
        self._next_id = 0
        self.events: list[dict] = []
        try:
            port, path = self._active_port(timeout)
            self._sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
            self._handshake(port, path)
        except BaseException:
            self.close()
            raise

    def _active_port(self, timeout: float) -> tuple[int, str]:
        f = Path(self._profile.name) / "DevToolsActivePort"
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.proc.returncode}")
            lines = f.read_text().split("\n") if f.exists() else []
            if len(lines) >= 2 and lines[0].strip().isdigit() and lines[1].strip():
                return int(lines[0]), lines[1].strip()
            time.sleep(0.1)
        raise TimeoutError(f"chromium wrote no DevToolsActivePort within {timeout:.0f} s")

    def _handshake(self, port: int, path: str) -> None:
        key = base64.b64encode(os.urandom(16)).decode()
        self._sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                            "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n")
                           .encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise ConnectionError("chromium closed the DevTools connection")
            head += chunk
        head, rest = head.split(b"\r\n\r\n", 1)
        self._buf = bytearray(rest)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools handshake refused: {head[:200]!r}")

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self._sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("chromium closed the DevTools connection")
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self._sock.sendall(head + mask + masked)

    def _recv_message(self) -> dict:
        parts: list[bytes] = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            opcode = b0 & 0x0F
            if opcode == 0x9:  # ping
                self._send_frame(0xA, payload)
                continue
            if opcode == 0x8:
                raise ConnectionError("chromium closed the DevTools connection")
            if opcode in (0x0, 0x1, 0x2):
                parts.append(payload)
                if b0 & 0x80:
                    return json.loads(b"".join(parts))

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 60.0) -> dict:
        """Call ``method`` and wait for its answer (events that arrive meanwhile are kept in
        :attr:`events`)."""
        self._next_id += 1
        mid = self._next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self._sock.settimeout(timeout)
        self._send_frame(0x1, json.dumps(msg).encode())
        while True:
            reply = self._recv_message()
            if reply.get("id") == mid:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)
            del self.events[:-200]

    def new_page(self, width: int, height: int) -> str:
        """A new tab of ``width`` x ``height`` CSS pixels; its session id."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget",
                            {"targetId": target, "flatten": True})["sessionId"]
        for method in ("Page.enable", "Runtime.enable"):
            self.send(method, session=session)
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
                  session=session)
        return session

    def evaluate(self, session: str, expression: str, timeout: float = 60.0):
        """The JSON value of ``expression`` in the page (awaited if a promise)."""
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": True}, session=session,
                      timeout=timeout)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page script failed: {r['exceptionDetails'].get('text')} "
                               f"{r['exceptionDetails'].get('exception', {}).get('description')}")
        return r.get("result", {}).get("value")

    def navigate(self, session: str, url: str) -> None:
        self.send("Page.navigate", {"url": url}, session=session)

    def wait_for(self, session: str, predicate: str, timeout: float = 90.0,
                 poll: float = 0.5) -> bool:
        """Poll the JS ``predicate`` until it is true; False after ``timeout`` seconds."""
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < timeout:
            try:
                if self.evaluate(session, predicate):
                    return True
            except RuntimeError:
                pass  # the page is between documents
            time.sleep(poll)
        return False

    def screenshot(self, session: str, out: Path) -> None:
        data = self.send("Page.captureScreenshot", {"format": "png"}, session=session)["data"]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base64.b64decode(data))

    def dom(self, session: str) -> str:
        return self.evaluate(session, "document.documentElement.outerHTML")

    def close(self) -> None:
        sock = getattr(self, "_sock", None)
        if sock is not None:
            try:
                self.send("Browser.close", timeout=10)
            except (OSError, RuntimeError, ConnectionError):
                pass
            sock.close()
            self._sock = None
        stop(self.proc, grace=10)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        self._profile.cleanup()

    def __enter__(self) -> DevTools:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# The MLflow UI's routes and the state it keeps in the browser (docs/facts.md#mlflow-ui)

#: The runs table's default columns here: ``<type>.<name>`` with type metrics, params, tags or
#: attributes (the cell is a tag of each child run, also the param ``cell.name``).
DEFAULT_COLUMNS = ("metrics.test_accuracy", "metrics.test_map", "tags.cell")

#: Sidebar items of the UI's GenAI view that its model-training view lacks (both views list
#: "Traces"; the model-training one lists Runs, Models, Traces and "Model registry").
GENAI_SIDEBAR = ("Judges", "Prompts", "Evaluation runs", "Sessions", "Playground",
                 "Agent versions")

#: The query of every page: the sidebar's "Model training" switch, and the runs table (not its
#: chart or artifact view).
VIEW_QUERY = "workflowType=machine_learning"


#: The runs table's run-name column (its ag-grid column id).
RUN_NAME_COLUMN = "attributes.`Run Name`"


def column_key(spec: str) -> str:
    """``metrics.test_map`` -> ``metrics.`test_map```, the UI's key of a runs-table column (the
    name may hold dots: ``params.cell.name`` -> ``params.`cell.name```)."""
    kind, _, name = spec.partition(".")
    if kind not in ("metrics", "params", "tags", "attributes") or not name:
        raise ValueError(f"column {spec!r}: expected metrics.NAME, params.NAME, tags.NAME or "
                         "attributes.NAME")
    return f"{kind}.`{name}`"


def column_title(spec: str) -> str:
    """The header text of a column: its name."""
    return spec.partition(".")[2]


def runs_url(base: str, experiment_id: str) -> str:
    """The runs table of an experiment in the model-training view (the bare
    ``#/experiments/<id>`` redirects by the sidebar's switch, a GenAI overview by default)."""
    return f"{base}/#/experiments/{experiment_id}/runs?{VIEW_QUERY}&compareRunsMode=TABLE"


def run_metrics_url(base: str, experiment_id: str, run: str) -> str:
    """A run's "Model metrics" tab (its metric curves)."""
    return f"{base}/#/experiments/{experiment_id}/runs/{run}/model-metrics?{VIEW_QUERY}"


def run_system_url(base: str, experiment_id: str, run: str) -> str:
    """A run's "System metrics" tab (CPU, memory, disk, network while it ran)."""
    return f"{base}/#/experiments/{experiment_id}/runs/{run}/system-metrics?{VIEW_QUERY}"


def model_url(base: str, experiment_id: str, model_id: str) -> str:
    """A logged model's page."""
    return f"{base}/#/experiments/{experiment_id}/models/{model_id}?{VIEW_QUERY}"


def ui_state(experiment_id: str, columns: list[str], expanded: list[str]) -> dict[str, str]:
    """The localStorage entries that open the runs table with ``columns`` shown, the parent
    runs ``expanded`` and the assistant panel closed."""
    keys = [column_key(c) for c in columns]
    # The grid applies widths only to the columns listed in columnOrder (then in that order).
    order = [RUN_NAME_COLUMN, "runDateAndNestInfo", "duration", *keys]
    widths = {RUN_NAME_COLUMN: 260, **{k: 190 if k.startswith("tags.") else 150 for k in keys}}
    table = {"selectedColumns": keys, "columnOrder": order, "columnWidths": widths,
             "runsExpanded": {r: True for r in expanded}}
    return {
        # LocalStorageUtils.getStoreForComponent("ExperimentPage", JSON.stringify(sorted ids))
        f"MLflowLocalStorage-1.1-ExperimentPage-{json.dumps([experiment_id])}"
        "-ReactComponentState": json.dumps(table),
        # useLocalStorage({key, version: 1}) -> "<key>_v1"; the assistant opens itself once
        # on a local server unless it already did
        "mlflow.assistant.fab.autoOpenedOnFirstLoad_v1": "true",
        "mlflow.assistant.panelOpen_v1": "false",
        "mlflow.workflowType_v1": json.dumps("machine_learning"),
    }


#: JS: click the assistant panel's Close button if the panel is open; true if it clicked.
CLOSE_ASSISTANT = """(() => {
  const b = document.querySelector('[data-component-id="mlflow.assistant.chat_panel.close"]');
  if (b) { b.click(); return true; } return false; })()"""


#: The run page's chart sections kept open by default (the per-epoch curves); the others
#: (``checkpoint``, ``time`` and "Model metrics", the one-point final numbers) are collapsed.
DEFAULT_SECTIONS = ("train", "val")


def collapse_sections(keep: list[str] | tuple) -> str:
    """JS: collapse the run page's chart sections not named in ``keep`` (an empty ``keep``
    keeps all); the names of the sections left open."""
    return f"""(() => {{
  const keep = {_js(list(keep))}, open = [];
  for (const h of document.querySelectorAll('.du-bois-light-collapse-header')) {{
    const t = h.querySelector(
      '[data-testid="experiment-view-compare-runs-section-header"] div div');
    if (!t) continue;
    const name = t.textContent.trim();
    if (keep.length && !keep.includes(name)) {{
      if (h.getAttribute('aria-expanded') === 'true') h.click();
    }} else open.push(name);
  }}
  return 'sections open: ' + open.join(', ');
}})()"""


#: JS: hide the charts' plotly toolbars (shown on hover, plotly's default, but drawn over every
#: chart in headless Chromium's screenshots).
HIDE_CHART_TOOLBARS = """(() => { const s = document.createElement('style');
  s.textContent = '.modebar-container { visibility: hidden !important; }';
  document.head.appendChild(s); return 'chart toolbars hidden'; })()"""

#: JS: the chart cards on screen have drawn their plots (none is loading).
CHARTS_DRAWN = """(() => {
  const cards = [...document.querySelectorAll('[data-testid="experiment-view-compare-runs-card"]')]
    .filter(c => { const r = c.getBoundingClientRect();
                   return c.offsetParent && r.bottom > 0 && r.top < innerHeight; });
  return cards.every(c => c.querySelector('.js-plotly-plot')
    && !c.querySelector('.du-bois-light-spin-spinning'));
})()"""


def _js(v) -> str:
    return json.dumps(v)


def _grid_ready(titles: list[str], names: list[str]) -> str:
    """JS: the runs grid shows every column title in its header and any of ``names`` (child
    runs) in its rows."""
    return f"""(() => {{
  const head = [...document.querySelectorAll('.ag-header-cell')].map(e => e.textContent);
  const rows = [...document.querySelectorAll('.ag-row')].map(e => e.textContent).join('\\n');
  const titles = {_js(titles)}, names = {_js(names)};
  return titles.every(t => head.some(h => h.includes(t)))
    && (names.length === 0 || names.some(n => rows.includes(n)));
}})()"""


def _store_facts(base: str, exp_id: str, run: str | None) -> dict:
    """What the pages need from the store behind ``base`` (the UI's server answers the REST
    API): the parents to expand, the names of their children, the run and model to show."""
    from mlflow import MlflowClient
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

    client = MlflowClient(base)
    runs = client.search_runs([exp_id], order_by=["attributes.start_time DESC"],
                              max_results=1000)
    parents = {r.data.tags[MLFLOW_PARENT_RUN_ID] for r in runs
               if MLFLOW_PARENT_RUN_ID in r.data.tags}
    children = [r for r in runs if MLFLOW_PARENT_RUN_ID in r.data.tags]
    if run is not None:
        chosen = next((r for r in runs if r.info.run_name == run or r.info.run_id == run), None)
        if chosen is None:
            raise SystemExit(f"no run named {run!r} in experiment {exp_id}")
    else:
        chosen = next((r for r in children if r.info.status == "FINISHED"),
                      children[0] if children else (runs[0] if runs else None))
    models = []
    try:
        models = client.search_logged_models([exp_id], order_by=[
            {"field_name": "creation_time", "ascending": False}])
    except Exception as e:  # noqa: BLE001 - an older server without logged models
        print(f"logged models not searchable: {e}")
    if chosen is not None:
        own = [m for m in models if m.source_run_id == chosen.info.run_id]
        models = own or models
    return {"parents": sorted(parents), "children": [r.info.run_name for r in children],
            "run": chosen, "model": models[0] if models else None}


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
            window: str = "1400,900", *, columns: list[str] | tuple = DEFAULT_COLUMNS,
            pages: tuple = ("runs",), run: str | None = None, timeout: float = 90.0,
            sections: list[str] | tuple = DEFAULT_SECTIONS, run_height: int = 1300,
            log_path: Path | None = None) -> str:
    """Screenshot the UI for experiment ``exp_id`` at ``base``: the runs page into ``out`` (its
    DOM into ``dom``), and with ``"run"`` / ``"model"`` in ``pages`` the run's metric curves
    into ``<out>_run.png`` (its chart sections but ``sections`` collapsed, at least
    ``run_height`` pixels high) and its logged model into ``<out>_model.png``.

    Returns:
        The rendered DOM of the runs page ("" if it was not asked for).
    """
    width, height = (int(v) for v in window.split(","))
    facts = _store_facts(base, exp_id, run)
    columns = list(columns)
    html = ""
    with DevTools(timeout=timeout, log_path=log_path) as cdp:
        page = cdp.new_page(width, height)
        # Same origin as the UI, so the state lands in its localStorage before it loads.
        cdp.navigate(page, f"{base}/health")
        cdp.wait_for(page, "document.readyState === 'complete'", timeout=30)
        state = ui_state(exp_id, columns, facts["parents"])
        cdp.evaluate(page, f"(() => {{ localStorage.clear(); const s = {_js(state)}; "
                     "for (const k in s) localStorage.setItem(k, s[k]); return true; })()")

        def shoot(url: str, ready: str, png: Path, what: str, then: str | None = None,
                  settled: str = "true", size: tuple[int, int] = (width, height)) -> None:
            t0 = time.perf_counter()
            cdp.send("Emulation.setDeviceMetricsOverride",
                     {"width": size[0], "height": size[1], "deviceScaleFactor": 1,
                      "mobile": False}, session=page)
            cdp.navigate(page, url)
            ok = cdp.wait_for(page, ready, timeout=timeout)
            if cdp.evaluate(page, CLOSE_ASSISTANT):
                print(f"{what}: closed the assistant panel")
            if then:
                print(f"{what}: {cdp.evaluate(page, then)}")
                ok = cdp.wait_for(page, settled, timeout=timeout) and ok
            # The pointer off the content (a chart under it shows its toolbar).
            cdp.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": 5,
                                                  "y": size[1] - 5}, session=page)
            time.sleep(1.5)  # let charts and the grid finish their layout
            cdp.screenshot(page, png)
            if dom is not None:
                dom.with_name(f"{dom.stem}{png.stem[len(out.stem):]}{dom.suffix}").write_text(
                    cdp.dom(page))
            print(f"{what}: {'ready' if ok else 'NOT READY (timed out)'} in "
                  f"{time.perf_counter() - t0:.1f} s, wrote {png}")

        if "runs" in pages:
            shoot(runs_url(base, exp_id),
                  _grid_ready([column_title(c) for c in columns], facts["children"][:50]),
                  out, "runs page")
            html = cdp.dom(page)
        chosen = facts["run"]
        if "run" in pages:
            if chosen is None:
                print("run page: skipped, the experiment has no runs")
            else:
                png = out.with_name(out.stem + "_run" + out.suffix)
                shoot(run_metrics_url(base, exp_id, chosen.info.run_id),
                      "document.querySelectorAll('.js-plotly-plot').length > 0 && "
                      f"document.body.innerText.includes({_js(chosen.info.run_name)})",
                      png, f"run page ({chosen.info.run_name}, model metrics)",
                      then=f"[{collapse_sections(sections)}, {HIDE_CHART_TOOLBARS}]"
                      ".join('; ')", settled=CHARTS_DRAWN,
                      size=(width, max(height, run_height)))
        if "system" in pages and chosen is not None:
            png = out.with_name(out.stem + "_system" + out.suffix)
            shoot(run_system_url(base, exp_id, chosen.info.run_id),
                  "document.querySelectorAll('.js-plotly-plot').length > 0 && "
                  "document.body.innerText.includes('cpu_utilization_percentage')",
                  png, f"system metrics page ({chosen.info.run_name})",
                  then=HIDE_CHART_TOOLBARS, settled=CHARTS_DRAWN,
                  size=(width, max(height, run_height)))
        if "model" in pages:
            model = facts["model"]
            if model is None:
                print("model page: skipped, the experiment has no logged model")
            else:
                png = out.with_name(out.stem + "_model" + out.suffix)
                # ready once its id and parameters are shown and nothing is loading (skeletons
                # are aria-busy: the metrics and the source run come in later requests)
                shoot(model_url(base, exp_id, model.model_id),
                      f"document.body.innerText.includes({_js(model.model_id)}) && "
                      "document.body.innerText.includes('Parameters') && "
                      "document.querySelectorAll('[aria-busy=\"true\"]').length === 0",
                      png, f"model page ({model.name}, {model.model_id})")
    return html


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--tracking-uri", help="the store, e.g. sqlite:///mlflow.db")
    src.add_argument("--server", help="an MLflow UI already running, e.g. http://127.0.0.1:5000")
    ap.add_argument("--experiment", default="gwcnn")
    ap.add_argument("--out", type=Path, required=True, help="the PNG of the runs page; the run "
                    "and model pages go beside it with the suffixes _run and _model")
    ap.add_argument("--dom", type=Path, help="also write the rendered DOM of each page here "
                    "(the run and model pages' with the suffixes _run and _model)")
    ap.add_argument("--window-size", default="1400,900", help="WIDTH,HEIGHT in CSS pixels")
    ap.add_argument("--columns", default=",".join(DEFAULT_COLUMNS),
                    help="the runs table's columns, comma-separated TYPE.NAME with TYPE "
                    "metrics, params, tags or attributes (default: %(default)s)")
    ap.add_argument("--pages", default="runs,run,system,model",
                    help="which of runs, run, system, model to screenshot (default: "
                    "%(default)s)")
    ap.add_argument("--run", help="the run whose metric curves (and logged model) to show: its "
                    "run name, e.g. split10_learned/seed0, or id; default the newest FINISHED "
                    "child run")
    ap.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                    help="the run page's chart sections to keep open, comma-separated (the "
                    "metric names' prefixes; '' keeps all; default: %(default)s)")
    ap.add_argument("--timeout", type=float, default=90.0,
                    help="seconds to wait for each page to render")
    args = ap.parse_args(argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    columns = [c.strip() for c in args.columns.split(",") if c.strip()]
    for c in columns:
        column_key(c)  # fail early on a malformed column
    pages = tuple(p.strip() for p in args.pages.split(",") if p.strip())
    if bad := set(pages) - {"runs", "run", "system", "model"}:
        ap.error(f"--pages: unknown {sorted(bad)}")
    kw = {"columns": columns, "pages": pages, "run": args.run, "timeout": args.timeout,
          "sections": [x.strip() for x in args.sections.split(",") if x.strip()]}
    if args.server:
        exp_id = experiment_id(args.server, args.experiment)
        capture(args.server.rstrip("/"), exp_id, args.out, args.dom, args.window_size, **kw)
    else:
        exp_id = experiment_id(args.tracking_uri, args.experiment)
        with mlflow_server(args.tracking_uri) as srv:
            print(f"mlflow ui up in {srv['seconds']:.1f} s at {srv['url']}")
            t0 = time.perf_counter()
            capture(srv["url"], exp_id, args.out, args.dom, args.window_size, **kw)
            print(f"chromium: {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
