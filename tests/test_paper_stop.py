"""``scripts/paper_stop.sh``: the campaign's lanes stop without losing work.

The lanes and their jobs are stand-ins in a temporary "clone": a ``scripts/paper_runs.sh`` whose
lane starts job after job (as the real lane goes down its sweeps) beside an exporter subshell
asleep, and a ``.venv/bin/gwcnn-run`` that, on SIGTERM, writes that it checkpointed and exits
143 (as gwcnn-run does). The stop must end the lanes before it signals the jobs (else a lane
would start the next job), wait for the jobs, then export the archive; and it must touch no
process of another clone (the real lanes may run beside the test suite).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STOP = ROOT / "scripts" / "paper_stop.sh"

JOB = f"""#!{sys.executable}
import os, signal, sys, time
here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
def stop(signum, frame):
    time.sleep(0.5)  # the state is saved at the next safe point
    with open(os.path.join(here, "checkpointed"), "a") as f:
        f.write(f"{{os.getpid()}}\\n")
    sys.exit(128 + signum)
signal.signal(signal.SIGTERM, stop)
with open(os.path.join(here, "started"), "a") as f:
    f.write(f"{{os.getpid()}}\\n")
while True:
    time.sleep(0.1)
"""

LANES = """#!/usr/bin/env bash
( trap 'kill "$nap" 2>/dev/null; exit 0' TERM
  while :; do sleep 600 & nap=$!; wait "$nap"; done ) &
lane() { while :; do "$PWD/.venv/bin/gwcnn-run" -m x || echo "job rc=$?"; done; }
lane 1 &
lane 0
"""


def _clone(root: Path) -> Path:
    (root / "scripts").mkdir(parents=True)
    (root / ".venv" / "bin").mkdir(parents=True)
    (root / "scripts" / "paper_runs.sh").write_text(LANES)
    job = root / ".venv" / "bin" / "gwcnn-run"
    job.write_text(JOB)
    job.chmod(0o755)
    return root


def _lines(p: Path) -> list[str]:
    return p.read_text().split() if p.exists() else []


def _start(clone: Path) -> subprocess.Popen:
    lanes = subprocess.Popen(["bash", "scripts/paper_runs.sh"], cwd=clone,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    t0 = time.time()
    while len(_lines(clone / "started")) < 2 and time.time() - t0 < 30:
        time.sleep(0.1)
    assert len(_lines(clone / "started")) == 2, "the stand-in lanes did not start their jobs"
    return lanes


def _stop(clone: Path, tmp: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(STOP), *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "CLONE": str(clone),
                                            "RUNS": str(tmp / "runs"),
                                            "CACHE": str(tmp / "cache"),
                                            "ARCHIVE": str(tmp / "archive"), **env})


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (not yet reaped) is gone too
        return f.read().split(") ", 1)[1][0] != "Z"


def _running_in(folder: Path) -> list[int]:
    """The live processes whose working folder is ``folder``."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if os.readlink(d / "cwd") == str(folder) and _alive(int(d.name)):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _kill_all(*clones: Path) -> None:
    for c in clones:
        for pid in _running_in(c):
            os.kill(pid, 9)


def test_the_lanes_end_first_then_each_job_checkpoints_and_nothing_else_starts(tmp_path):
    clone, other = _clone(tmp_path / "paper"), _clone(tmp_path / "other")
    try:
        lanes, beside = _start(clone), _start(other)
        jobs = [int(p) for p in _lines(clone / "started")]
        p = _stop(clone, tmp_path)
        assert p.returncode == 0, p.stdout + p.stderr
        assert "lanes ended" in p.stdout and "every job stopped" in p.stdout
        # each job got its SIGTERM and saved; no lane started another job after it
        assert sorted(map(int, _lines(clone / "checkpointed"))) == sorted(jobs)
        time.sleep(1.0)
        assert sorted(map(int, _lines(clone / "started"))) == sorted(jobs)
        assert not any(_alive(j) for j in jobs)
        lanes.wait(timeout=10)
        assert _running_in(clone) == []  # the lane subshells and the exporter's sleep too
        # there is no store: nothing to export, said so
        assert f"no store at {tmp_path / 'runs' / 'mlflow.db'}" in p.stdout
        # the other clone's lanes and jobs run on, untouched
        assert beside.poll() is None
        assert all(_alive(int(j)) for j in _lines(other / "started"))
        assert not (other / "checkpointed").exists()
    finally:
        _kill_all(clone, other)


def test_a_stop_at_a_time_waits_for_it(tmp_path):
    clone = _clone(tmp_path / "paper")
    try:
        _start(clone)
        at = time.strftime("%H:%M:%S", time.localtime(time.time() + 4))
        t0 = time.time()
        p = _stop(clone, tmp_path, "--at", at)
        assert p.returncode == 0, p.stdout + p.stderr
        assert time.time() - t0 >= 2.5 and "will stop the lanes" in p.stdout
        assert len(_lines(clone / "checkpointed")) == 2
    finally:
        _kill_all(clone)


def test_a_time_of_day_already_past_is_tomorrows(tmp_path):
    """A session may cross midnight: ``--at 02:05`` at 23:20 means tomorrow's 02:05."""
    clone = _clone(tmp_path / "paper")
    try:
        _start(clone)
        past = time.time() - 120
        at = time.strftime("%H:%M", time.localtime(past))
        p = subprocess.Popen(["bash", str(STOP), "--at", at], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "CLONE": str(clone), "RUNS": str(tmp_path / "r"),
                                  "CACHE": str(tmp_path / "c"), "ARCHIVE": str(tmp_path / "a")},
                             start_new_session=True)
        try:
            line = p.stdout.readline()
            tomorrow = time.strftime("%Y-%m-%d", time.localtime(past + 86400))
            assert f"will stop the lanes of {clone} at {tomorrow} {at}:00" in line, line
            time.sleep(1.0)
            assert p.poll() is None  # it waits, and nothing was stopped
            assert not (clone / "checkpointed").exists()
        finally:
            os.killpg(p.pid, 9)
            p.wait()
    finally:
        _kill_all(clone)


def test_editing_the_script_while_it_waits_changes_nothing(tmp_path):
    """The body is parsed before the wait: a pull that rewrites the file cannot derail it."""
    clone = _clone(tmp_path / "paper")
    repo = tmp_path / "repo" / "scripts"
    repo.mkdir(parents=True)
    stop = repo / "paper_stop.sh"
    stop.write_text(STOP.read_text())
    (repo / "paper_env.sh").write_text((ROOT / "scripts" / "paper_env.sh").read_text())
    try:
        _start(clone)
        at = time.strftime("%H:%M:%S", time.localtime(time.time() + 4))
        p = subprocess.Popen(["bash", str(stop), "--at", at], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True,
                             env={**os.environ, "CLONE": str(clone), "RUNS": str(tmp_path / "r"),
                                  "CACHE": str(tmp_path / "c"), "ARCHIVE": str(tmp_path / "a")})
        assert "will stop the lanes" in p.stdout.readline()
        # rewritten in place while it sleeps (same inode, as an editor or git may do)
        with open(stop, "r+") as f:
            f.write("echo derailed; exit 7\n" * 400)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0 and "derailed" not in out, out
        assert "every job stopped" in out and len(_lines(clone / "checkpointed")) == 2
    finally:
        _kill_all(clone)


@pytest.mark.parametrize("args,says", [
    (("--at", "half past never"), "is not a time of day"),
    (("--at", "2020-01-01 00:00"), "is past"),
    (("--now",), "usage"),
])
def test_bad_arguments_are_refused_before_anything_stops(tmp_path, args, says):
    clone = _clone(tmp_path / "paper")
    try:
        _start(clone)
        p = _stop(clone, tmp_path, *args)
        assert p.returncode == 2 and says in p.stderr
        assert not (clone / "checkpointed").exists()  # nothing was stopped
    finally:
        _kill_all(clone)


def test_the_archive_is_exported_after_the_stop(tmp_path):
    """With a store, the stop ends by exporting it (and the checkpoints) into the archive."""
    from gwcnn_repro.tracking import ensure_store

    clone = _clone(tmp_path / "paper")
    (tmp_path / "runs").mkdir()
    ensure_store(f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}", "gwcnn")
    p = _stop(clone, tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "no lane of" in p.stdout and "no job of" in p.stdout
    assert "archive exported to" in p.stdout
    assert (tmp_path / "archive" / "README.md").exists()
    assert (tmp_path / "archive" / "runs").is_dir()  # an empty store: an empty archive
    # which imports into a new store as nothing, not as an error
    from gwcnn_repro.tracking.archive import import_archive

    got = import_archive(tmp_path / "archive", f"sqlite:///{tmp_path / 'new.db'}")
    assert got.created == {} and got.skipped == []
