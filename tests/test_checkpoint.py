"""Checkpoints of long cells (issue 17), in process: the atomic writer and a kill while it
writes, the warm-start store's snapshots, the Siamese stage and the classifier resumed
bit-identically after a crash (at a step) or a stop, the hooks' save policy and stops, the
claim of a cell x seed on SQLite (serialised by the store lock) and by the server protocol
(claims read back), and metrics logged once per step. On the synthetic shapes: seconds."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from gwcnn_repro.gw import GWSettings, make_grid_metric
from gwcnn_repro.gw.warm_store import PersistentDiskStore
from gwcnn_repro.train import MetricLearningConfig, TrainerConfig
from gwcnn_repro.train.checkpoint import (
    CellHooks,
    Checkpointer,
    KillPoint,
    Preempted,
    stop_on_signals,
)
from gwcnn_repro.train.classifier import train_classifier
from gwcnn_repro.train.config import ModelConfig
from gwcnn_repro.train.metric_learning import learn_metric

CFG = MetricLearningConfig(epochs=3, pairs_per_step=3, val_pairs=8, lr=0.05, margin_shapes=8)
SOLVER = GWSettings(alpha=0.01, n_iter_warm=3, n_iter_cold=20)


class Crash(Exception):
    """Stands in for SIGKILL in process: everything in memory is lost, the disk stays."""


class CrashAt(CellHooks):
    """Hooks whose test point ``at`` crashes (like a SIGKILL) or asks for a stop (like a
    SIGTERM), on the first attempt."""

    def __init__(self, ckpt, at: tuple[str, int, str], how: str = "crash", **kw):
        super().__init__(ckpt, every_s=0, **kw)
        self.at, self.how = at, how

    def point(self, stage, epoch, where):
        if self.attempt == 0 and (stage, epoch, where) == self.at:
            if self.how == "crash":
                raise Crash(f"{stage}:{epoch}:{where}")
            self.stop_signal = signal.SIGTERM


@pytest.fixture(scope="module")
def train(synthetic_train):
    return synthetic_train


def _learn(train, hooks=None, cfg=CFG):
    torch.set_num_threads(1)
    return learn_metric(train, cfg, SOLVER, make_grid_metric(6, "distorted"), seed=2,
                        hooks=hooks)


def _same_learning(a, b) -> None:
    assert torch.equal(a.D0, b.D0) and a.best_epoch == b.best_epoch and a.margin == b.margin
    assert _history(a) == _history(b)


def _history(res) -> list[dict]:
    """Every figure of every epoch but its wall times (NaN as a string: NaN != NaN)."""
    drop = ("seconds", "gw_seconds")
    return [{k: "nan" if v != v else v for k, v in dataclasses.asdict(h).items()
             if k not in drop} for h in res.history]


# --- the writer ---------------------------------------------------------------------------------


def _write_and_die(directory: str) -> None:
    ck = Checkpointer(directory)
    ck.save("siamese", {"label": "siamese:2", "x": torch.arange(200_000)},
            halfway=lambda: os.kill(os.getpid(), signal.SIGKILL))


def test_a_kill_while_a_checkpoint_is_written_leaves_the_previous_one(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    size = ck.save("siamese", {"label": "siamese:1", "x": torch.ones(3)})
    assert size == ck.path("siamese").stat().st_size > 0
    # spawn, not fork: a child forked from a process whose earlier tests ran torch / OpenBLAS
    # thread pools can hang in its first torch call (seen after the GW tests: exit code None)
    p = multiprocessing.get_context("spawn").Process(target=_write_and_die,
                                                     args=(str(ck.dir),))
    p.start()
    p.join(120)
    assert p.exitcode == -signal.SIGKILL
    leftovers = list(ck.dir.glob(".siamese.pt.*.tmp"))
    assert len(leftovers) == 1 and leftovers[0].stat().st_size > 100_000  # died half-way
    state = ck.load("siamese")
    assert state["label"] == "siamese:1" and torch.equal(state["x"], torch.ones(3))
    assert not list(ck.dir.glob("*.tmp"))  # load cleans up after a killed writer
    assert ck.label("siamese") == "siamese:1" and ck.latest() == "siamese:1"
    ck.start("run-1", config_hash="h")
    assert ck.resume_label("run-1") is None  # a new owner starts empty
    ck.save("classifier", {"label": "classifier:4"})
    assert ck.resume_label("run-1") == "classifier:4" and ck.resume_label("other") is None
    ck.clear()
    assert not ck.dir.exists()


def test_kill_points_parse():
    assert KillPoint.from_env("siamese:2:step1") == KillPoint("siamese", 2, "step1",
                                                              signal.SIGKILL)
    assert KillPoint.from_env("classifier:5:end:TERM").signum == signal.SIGTERM
    assert KillPoint.from_env("ckpt:siamese:2") == KillPoint("ckpt", 2, "siamese")
    assert KillPoint.from_env("") is None
    with pytest.raises(ValueError, match="GWCNN_TEST_KILL_AT"):
        KillPoint.from_env("siamese")
    e = pickle.loads(pickle.dumps(Preempted(signal.SIGTERM, "siamese:2:step1")))  # joblib's
    assert (e.signum, e.where, str(e)) == (signal.SIGTERM, "siamese:2:step1",
                                           "stopped by SIGTERM at siamese:2:step1")


# --- the warm-start store -----------------------------------------------------------------------


def test_warm_store_snapshots_survive_later_writes_and_restore_bit_identically(tmp_path):
    st = PersistentDiskStore(tmp_path / "warm", torch.float16)
    g = {i: torch.rand(4, 5 + i) for i in range(3)}
    for i in range(3):
        st.put(f"s{i}", f"fp{i}", g[i], torch.full((5 + i,), float(i)))
    snap = st.snapshot()
    st.pin(snap)
    before = {i: st.lookup(f"s{i}", f"fp{i}", 5 + i).gamma.clone() for i in range(3)}
    # the next epoch rewrites two entries, then the process dies (no pin)
    st.put("s0", "fp0", torch.zeros(4, 5), torch.zeros(5))
    st.put("s1", "fp1b", torch.zeros(4, 6), torch.zeros(6))
    assert len(list((tmp_path / "warm").glob("*.bin"))) == 5  # the pinned files stay
    back = PersistentDiskStore(tmp_path / "warm", torch.float16)
    back.restore(snap)
    assert len(list((tmp_path / "warm").glob("*.bin"))) == 3  # the later files are removed
    for i in range(3):
        e = back.lookup(f"s{i}", f"fp{i}", 5 + i)
        assert torch.equal(e.gamma, before[i]) and torch.equal(e.potentials,
                                                               torch.full((5 + i,), float(i)))
    # a later pin drops the files only the old snapshot held
    back.put("s2", "fp2", torch.ones(4, 7), torch.ones(7))
    back.pin(back.snapshot())
    assert len(list((tmp_path / "warm").glob("*.bin"))) == 3
    # a missing file drops its entry (a cold start), the others stay
    snap2 = back.snapshot()
    (tmp_path / "warm" / snap2["files"][0]).unlink()
    third = PersistentDiskStore(tmp_path / "warm", torch.float16)
    third.restore(snap2)
    assert len(third) == 2


# --- the Siamese stage --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def uninterrupted(train):
    return _learn(train)


@pytest.mark.parametrize("backing", ["disk", "memory"])
def test_siamese_crash_mid_epoch_resumes_bit_identically(train, uninterrupted, tmp_path,
                                                         backing):
    """Killed before step 1 of epoch 2 (after epoch 1's checkpoint; epoch 2's first step has
    rewritten warm starts since): the resumed run redoes epoch 2 from epoch 1's state."""
    cfg = dataclasses.replace(CFG, store_backing=backing)
    ref = uninterrupted if backing == "disk" else _learn(train, cfg=cfg)
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(Crash):
        _learn(train, CrashAt(ck, ("siamese", 2, "step1")), cfg)
    assert ck.label("siamese") == "siamese:1"
    assert (ck.dir / "warm").is_dir() == (backing == "disk")
    hooks = CellHooks(ck, every_s=0, attempt=1)
    _same_learning(_learn(train, hooks, cfg), ref)
    assert hooks.resumed == {"siamese": "siamese:1"}
    assert not (ck.dir / "warm").exists()  # the stage ended: its warm store is gone
    assert ck.label("siamese") == "siamese:3"


def test_siamese_stop_between_steps_checkpoints_there_and_resumes(train, uninterrupted,
                                                                  tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(Preempted) as e:
        _learn(train, CrashAt(ck, ("siamese", 2, "step1"), how="stop"))
    assert e.value.where == "siamese:2:step1" and e.value.signum == signal.SIGTERM
    state = ck.load("siamese")
    assert state["label"] == "siamese:2:step1" and state["open"]["done_steps"] == 1
    assert state["epochs_done"] == 1 and state["warm"]["kind"] == "snapshot"
    assert set(state["rng"]) >= {"numpy", "torch", "python"}
    # a finished stage resumes to its result without training
    hooks = CellHooks(ck, every_s=0, attempt=1)
    _same_learning(_learn(train, hooks), uninterrupted)
    assert hooks.resumed == {"siamese": "siamese:2:step1"}
    _same_learning(_learn(train, CellHooks(ck, attempt=2)), uninterrupted)


@pytest.mark.parametrize("backing", ["disk", "memory"])
def test_siamese_saves_within_an_epoch_so_a_crash_there_loses_only_a_step(train, tmp_path,
                                                                           backing):
    """``within_epoch_s`` tiny: every step boundary saves. A crash (SIGKILL: no stop, no save
    of its own) before step 2 of epoch 2 resumes from ``siamese:2:step1``, not from epoch 1's
    end, and the stage ends bit-identically to the uninterrupted one: the saves on the way
    changed nothing."""
    cfg = dataclasses.replace(CFG, store_backing=backing, pairs_per_step=1)  # more steps
    ref = _learn(train, cfg=cfg)
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(Crash):
        _learn(train, CrashAt(ck, ("siamese", 2, "step2"), within_epoch_s=1e-9), cfg)
    state = ck.load("siamese")
    assert state["label"] == "siamese:2:step1" and state["open"]["done_steps"] == 1
    assert state["epochs_done"] == 1
    hooks = CellHooks(ck, every_s=0, attempt=1)
    _same_learning(_learn(train, hooks, cfg), ref)
    assert hooks.resumed == {"siamese": "siamese:2:step1"}
    # and a stage that saved at every step, never crashed, gives the same result
    _same_learning(_learn(train, CellHooks(Checkpointer(tmp_path / "ck2"), every_s=0,
                                           within_epoch_s=1e-9), cfg), ref)


def test_the_siamese_stage_says_how_far_each_epoch_is(train, caplog, monkeypatch):
    """With no interval, each step of each epoch after the first of its attempt gives a line
    that names the epoch and its number of steps (the pairs over pairs_per_step)."""
    from gwcnn_repro.train import checkpoint

    monkeypatch.setattr(checkpoint, "WITHIN_PROGRESS_EVERY_S", 0.0)
    caplog.set_level("INFO", logger="gwcnn_repro.train.checkpoint")
    cfg = dataclasses.replace(CFG, pairs_per_step=1)
    _learn(train, CellHooks(), cfg)
    steps = len(train) // 2  # the paper's pairs: consecutive shapes of a permutation
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("siamese ep")]
    for e in range(1, cfg.epochs + 1):
        mine = [m for m in lines if m.startswith(f"siamese epoch {e}: ")]
        assert [m.split(",")[0] for m in mine] == [
            f"siamese epoch {e}: step {k} of {steps}" for k in range(1, steps)]


# --- the classifier -----------------------------------------------------------------------------


def _images(seed=0):
    g = torch.Generator().manual_seed(seed)
    y = np.repeat(np.arange(3), 10)
    x = torch.rand(30, 2, 8, 8, generator=g) + torch.as_tensor(y, dtype=torch.float32)[
        :, None, None, None] * 0.3
    return x, y


def _clf(hooks=None):
    torch.set_num_threads(1)
    x, y = _images()
    xv, yv = _images(1)
    return train_classifier(x, y, 3, TrainerConfig(epochs=6, batch_size=8, lr=3e-3),
                            ModelConfig(channels=(4, 8), hidden=16), seed=3, val=(xv, yv),
                            hooks=hooks)


def test_classifier_crash_mid_epoch_resumes_bit_identically(tmp_path):
    ref = _clf()
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(Crash):
        _clf(CrashAt(ck, ("classifier", 4, "batch2")))
    assert ck.label("classifier") == "classifier:3"
    res = _clf(CellHooks(ck, every_s=0, attempt=1))
    assert res.losses == ref.losses and res.val_accuracy == ref.val_accuracy
    assert res.train_accuracy == ref.train_accuracy and res.best_epoch == ref.best_epoch
    for (k, a), b in zip(res.model.state_dict().items(), ref.model.state_dict().values(),
                         strict=True):
        assert torch.equal(a, b), k


# --- the hooks ----------------------------------------------------------------------------------


class _Run:
    def __init__(self):
        self.n = 0

    def state_dict(self):
        self.n += 1
        return {"n": self.n}


def test_hooks_save_when_due_log_every_epoch_and_show_progress(tmp_path, caplog,
                                                              monkeypatch):
    from gwcnn_repro.train import checkpoint

    def epochs(hooks, n=5):
        with hooks.guarded("classifier"):
            for e in range(1, n + 1):
                hooks.on_epoch_end("classifier", e, n, {"train/x": e / 10,
                                                        "val/y": float("nan")}, _Run())

    rows = []
    ck = Checkpointer(tmp_path / "ck")
    caplog.set_level("INFO", logger="gwcnn_repro.train.checkpoint")
    hooks = CellHooks(ck, log_metrics=rows.extend, every_s=3600)
    epochs(hooks)
    assert hooks.saves == {}  # five quick epochs: not worth a checkpoint
    hooks.flush()
    assert [(k, s) for k, _, s in rows if k == "train/x"] == [("train/x", e) for e in
                                                             range(1, 6)]
    assert not any(k == "val/y" for k, _, _ in rows)  # NaN is not logged
    lines = [r.getMessage() for r in caplog.records if "per epoch" in r.getMessage()]
    assert lines[0].startswith("classifier: epoch 1 of 5,") and "expected end" in lines[0]
    assert lines[-1].startswith("classifier: epoch 5 of 5,")
    # a stage's last epoch is saved once FINAL_SAVE_S of work is unsaved; every_s=0: each one
    monkeypatch.setattr(checkpoint, "FINAL_SAVE_S", 0.0)
    hooks = CellHooks(ck, log_metrics=rows.extend, every_s=3600)
    epochs(hooks)
    assert [label for label, _, _ in hooks.saves["classifier"]] == ["classifier:5"]
    hooks.flush()
    assert ("checkpoint/classifier_bytes", 5) in {(k, s) for k, _, s in rows}
    hooks = CellHooks(ck, every_s=0)
    epochs(hooks, 3)
    assert [label for label, _, _ in hooks.saves["classifier"]] == [
        "classifier:1", "classifier:2", "classifier:3"]


def test_a_resume_inside_an_epoch_times_whole_epochs_only(tmp_path, caplog, monkeypatch):
    """Resumed at ``siamese:4:step168``, the attempt ran only the end of epoch 4: its first
    progress line comes at epoch 5's end and prices an epoch by epoch 5 alone (it once said
    342 s an epoch, the rest of epoch 4, where an epoch takes 1,700 s)."""
    from gwcnn_repro.train import checkpoint

    clock = [1000.0]
    monkeypatch.setattr(checkpoint.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(checkpoint, "PROGRESS_EVERY_S", 0.0)
    caplog.set_level("INFO", logger="gwcnn_repro.train.checkpoint")
    ck = Checkpointer(tmp_path / "ck")
    for label, first in (("siamese:4:step168", 5), ("siamese:3", 4)):
        ck.save("siamese", {"label": label})
        caplog.clear()
        hooks = CellHooks(ck, every_s=3600)
        assert hooks.load("siamese")["label"] == label
        with hooks.guarded("siamese"):
            for e, seconds in ((4, 300.0), (5, 1700.0), (6, 1700.0)):
                clock[0] += seconds
                hooks.on_epoch_end("siamese", e, 10, {})
        lines = [r.getMessage() for r in caplog.records if "per epoch" in r.getMessage()]
        assert lines[0].startswith(f"siamese: epoch {first} of 10, ")
        # resumed at an epoch's end, epoch 4 ran whole in this attempt (its 300 s)
        assert f"{1700.0 if first == 5 else 300.0:.2f} s per epoch" in lines[0], lines


def test_a_long_epoch_or_stage_says_how_far_it_is_every_few_minutes(caplog, monkeypatch):
    """``within``: a line at most every WITHIN_PROGRESS_EVERY_S, its pace from the first call
    (a resumed epoch's earlier steps are not counted), its end from the units left."""
    from gwcnn_repro.train import checkpoint

    clock = [0.0]
    monkeypatch.setattr(checkpoint.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(checkpoint, "WITHIN_PROGRESS_EVERY_S", 300.0)
    caplog.set_level("INFO", logger="gwcnn_repro.train.checkpoint")
    hooks = CellHooks()
    for k in range(200, 1571):  # resumed at step 200; 2 s a step from there
        hooks.within("siamese epoch 5", k, 1571, "step")
        clock[0] += 2.0
    lines = [r.getMessage() for r in caplog.records]
    # one line per 300 s of steps: at steps 350, 500, ... (150 steps of 2 s each)
    assert len(lines) == (1570 - 200) // 150
    assert lines[0].startswith("siamese epoch 5: step 350 of 1571, 2 s a step, expected end ")
    assert lines[-1].startswith("siamese epoch 5: step 1550 of 1571, 2 s a step")
    caplog.clear()
    hooks.within("maps", 0, 10, "map")  # another name: its own clock
    clock[0] += 301.0
    hooks.within("maps", 1, 10, "map")
    assert [r.getMessage()[:30] for r in caplog.records] == ["maps: map 1 of 10, 301 s a map"]


def test_live_metrics_survive_a_store_hiccup():
    sent, fail = [], [True]

    def log_metrics(rows):
        if fail.pop() if fail else False:
            raise ConnectionError("store away")
        sent.extend(rows)

    hooks = CellHooks(log_metrics=log_metrics)
    hooks.on_epoch_end("classifier", 1, 2, {"train/x": 1.0})  # the store fails: kept
    hooks.on_epoch_end("classifier", 2, 2, {"train/x": 2.0})
    assert [(k, s) for k, _, s in sent] == [("train/x", 1), ("train/x", 2)]


def test_within_epoch_saves_come_once_their_interval_passed(tmp_path, monkeypatch):
    from gwcnn_repro.train import checkpoint

    clock = [0.0]
    monkeypatch.setattr(checkpoint.time, "perf_counter", lambda: clock[0])
    ck = Checkpointer(tmp_path / "ck")
    run = _Run()
    for within, saved in ((0.0, []), (600.0, ["siamese:1:step1", "siamese:1:step3"])):
        hooks = CellHooks(ck, every_s=3600, within_epoch_s=within)
        got = []
        with hooks.guarded("siamese"):  # the stage's clock starts at its start
            for k in range(5):  # steps 300 s apart; a save when 600 s passed since the last
                clock[0] += 300.0
                hooks.safe_point("siamese", 1, f"step{k}", run)
                if ck.label("siamese") not in (None, *got):
                    got.append(ck.label("siamese"))
            hooks.safe_point("siamese", 1, "step9")  # no run given: nothing to save
        assert got == saved and [s[0] for s in hooks.saves.get("siamese", [])] == saved
    assert ck.load("siamese")["n"] == 2  # the stage went on: two saves, no stop


def test_a_signal_stops_at_the_next_safe_point_or_at_once_outside_a_stage(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    hooks = CellHooks(ck, every_s=3600)
    run = _Run()
    with stop_on_signals(hooks):
        with hooks.guarded("siamese"):
            os.kill(os.getpid(), signal.SIGTERM)  # handled: a flag, no exception yet
            assert hooks.stop_signal == signal.SIGTERM
            with pytest.raises(Preempted, match="SIGTERM at siamese:3:step2"):
                hooks.safe_point("siamese", 3, "step2", run)
        assert ck.label("siamese") == "siamese:3:step2"
        hooks.stop_signal = None
        with pytest.raises(Preempted, match="SIGINT"):
            os.kill(os.getpid(), signal.SIGINT)  # outside a stage: at once
            time.sleep(1)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored


# --- claims -------------------------------------------------------------------------------------


def _store(tmp_path):
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    return uri, ensure_store(uri, "gwcnn"), MlflowClient(uri)


def _new(h):
    return lambda: ({"kind": "cell", "config_hash": h, "seed": "0"}, None)


def test_claims_skip_done_and_running_resume_killed_with_checkpoint(tmp_path,
                                                                    monkeypatch):
    from gwcnn_repro.tracking.claim import claim_run

    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    uri, exp, client = _store(tmp_path)
    c1 = claim_run(client, uri, exp, "h1", _new("h1"))
    assert c1.state == "run" and c1.resume_count == 0
    # alive (this process): a second claim is "running"
    assert claim_run(client, uri, exp, "h1", _new("h1")).state == "running"
    # its process died, no checkpoint: KILLED, and a new run
    client.set_tag(c1.run_id, "process", "nohost:1:1")
    client.set_tag(c1.run_id, "heartbeat", "0")
    c2 = claim_run(client, uri, exp, "h1", _new("h1"))
    assert c2.state == "run" and c2.run_id != c1.run_id
    assert client.get_run(c1.run_id).info.status == "KILLED"
    assert client.get_run(c1.run_id).data.tags["killed_by"]
    # dead with a checkpoint: the same run, reopened
    client.set_tag(c2.run_id, "process", "nohost:1:1")
    client.set_tag(c2.run_id, "heartbeat", "0")
    c3 = claim_run(client, uri, exp, "h1", _new("h1"),
                   resumable=lambda rid: "siamese:3" if rid == c2.run_id else None)
    assert (c3.state, c3.run_id, c3.resumed_from, c3.resume_count) == (
        "resume", c2.run_id, "siamese:3", 1)
    run = client.get_run(c2.run_id)
    assert run.info.status == "RUNNING" and run.data.tags["resume_count"] == "1"
    assert run.data.tags["resumed_from"] == "siamese:3" and "killed_by" not in run.data.tags
    client.set_terminated(c2.run_id, "FINISHED")
    assert claim_run(client, uri, exp, "h1", _new("h1")).state == "done"
    # another host's run with a fresh heartbeat is alive
    c4 = claim_run(client, uri, exp, "h2", _new("h2"))
    client.set_tag(c4.run_id, "process", "nohost:1:1")
    client.set_tag(c4.run_id, "heartbeat", f"{time.time():.0f}")
    assert claim_run(client, uri, exp, "h2", _new("h2")).state == "running"


CLAIMER = textwrap.dedent("""
    import sys, time
    from mlflow import MlflowClient
    from gwcnn_repro.tracking.claim import claim_run
    uri, exp, start, server = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4] == "1"
    client = MlflowClient(uri)
    new = lambda: ({"kind": "cell", "config_hash": "hh", "seed": "0"}, None)
    time.sleep(max(0.0, start - time.time()))
    c = claim_run(client, uri, exp, "hh", new, server=server, settle_s=1.0)
    print("CLAIM", c.state, c.run_id, flush=True)
    time.sleep(6)  # keep the winner alive while the others read
""")


def _race(uri: str, exp: str, server: bool, n: int = 4) -> list[tuple[str, str]]:
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}
    start = time.time() + 10  # after every process has imported mlflow
    procs = [subprocess.Popen([sys.executable, "-c", CLAIMER, uri, exp, str(start),
                               "1" if server else "0"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(n)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0] * n, [e[-2000:] for _, e in outs]
    return [tuple(line.split()[1:3]) for o, _ in outs for line in o.splitlines()
            if line.startswith("CLAIM")]


@pytest.mark.parametrize("server", [False, True], ids=["sqlite-lock", "server-protocol"])
def test_simultaneous_claims_give_one_run(tmp_path, server):
    uri, exp, client = _store(tmp_path)
    claims = _race(uri, exp, server)
    assert sorted(s for s, _ in claims) == ["run", "running", "running", "running"]
    winner = next(r for s, r in claims if s == "run")
    assert {r for s, r in claims if s == "running"} == {winner}
    runs = client.search_runs([exp], "tags.config_hash = 'hh'")  # deleted claims not listed
    assert [r.info.run_id for r in runs] == [winner]


def test_a_resumed_run_logs_each_metric_step_once(tmp_path):
    from gwcnn_repro.tracking.record import MetricLogger

    uri, exp, client = _store(tmp_path)
    rid = client.create_run(exp).info.run_id
    first = MetricLogger(client, rid)
    first([("train/a", 1.0, 1), ("train/a", 2.0, 2)])
    first([("train/a", 2.0, 2)])  # the same step again: dropped
    again = MetricLogger.of_run(client, rid)  # a resumed attempt
    again([("train/a", 2.0, 2), ("train/a", 3.0, 3), ("test_accuracy", 0.5, 0)])
    steps = [m.step for m in client.get_metric_history(rid, "train/a")]
    assert sorted(steps) == [1, 2, 3]
