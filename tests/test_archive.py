"""A store and its checkpoints carried to a fresh machine through a run archive (issue 18:
``gwcnn_repro/tracking/archive.py``), end to end with ``gwcnn-run`` as the campaign runs it.

A smoke learned cell is stopped by SIGTERM mid-Siamese epoch 2 on "machine A" (its own store,
shape cache, Γ cache and checkpoint folder). Its store is exported with the checkpoint; on
"machine B" (a new store, an empty cache: no shapes, no Γ, no warm-start files) the archive is
imported and the same ``gwcnn-run`` resumes the run from its checkpoint and finishes it. The
imported run must carry everything the reports read (params, tags, metric histories, inputs,
artifacts, times), and the Siamese epochs done on A must be exactly those of an uninterrupted
run. Exporting B's store back into the archive then rewrites the same run file (its archive id
is kept), now FINISHED, and drops the checkpoint.
"""

from __future__ import annotations

import gzip
import json
import math
import re
import signal
import subprocess
from pathlib import Path

import pytest
from test_checkpoint_resume import CELL, _result
from test_harness_sweep import _children, _cmd, _env, _parents

from gwcnn_repro.tracking.archive import (
    ARCHIVE_TAG,
    WARM_DROPPED_TAG,
    ArchiveError,
    _decode,
    _dumps,
    export_store,
    import_archive,
    read_records,
)


def _job(work: Path, cache: Path, attempt: int, kill: str | None = None,
         cell: str = "split10_learned"):
    args = [f"cell={cell}", *CELL[1:], f"tracking.uri=sqlite:///{work / 'mlflow.db'}",
            f"paths.gamma_dir={work / 'gamma'}", f"hydra.run.dir={work / f'run{attempt}'}"]
    env = {"GWCNN_TEST_KILL_AT": kill} if kill else {}
    return subprocess.run([*_cmd("gwcnn-run"), *args], cwd=work, env={**_env(cache), **env},
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=600)


def _history(uri: str, run_id: str) -> dict:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    return {k: sorted((m.step, m.timestamp, m.value if not math.isnan(m.value) else "nan")
                      for m in client.get_metric_history(run_id, k))
            for k in client.get_run(run_id).data.metrics}


def _artifacts(uri: str, run_id: str) -> dict[str, str]:
    """Every artifact of the run, path -> sha256 of its bytes."""
    import hashlib
    import tempfile

    from mlflow import MlflowClient

    client = MlflowClient(uri)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(client.download_artifacts(run_id, "", tmp))
        for q in local.rglob("*"):
            if q.is_file():
                out[str(q.relative_to(local))] = hashlib.sha256(q.read_bytes()).hexdigest()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("cell", ["split10_learned", "split10_learned_paper"])
def test_a_stopped_cell_resumes_on_a_fresh_machine_from_the_archive(tmp_path, cell):
    """Both Siamese protocols: the paper's warm chain restarts cold after the import."""
    import torch
    from mlflow import MlflowClient

    a, b, archive = tmp_path / "a", tmp_path / "b", tmp_path / "archive"
    for d in (a, b):
        (d / "cache").mkdir(parents=True)
    # machine A: stopped mid-epoch 2, checkpointed
    p = _job(a, a / "cache", 0, kill="siamese:2:step1:TERM", cell=cell)
    assert p.returncode == 128 + signal.SIGTERM, p.stdout[-3000:]
    uri_a = f"sqlite:///{a / 'mlflow.db'}"
    (run_a,) = _children(uri_a)
    assert run_a.info.status == "KILLED"
    h = run_a.data.tags["config_hash"]
    s = export_store(uri_a, archive, a / "cache" / "checkpoints")
    assert s.runs == len(_children(uri_a)) + len(_parents(uri_a)) == 2
    assert s.checkpoints == [h] and s.written == 2
    info = json.loads((archive / "checkpoints" / h / "checkpoint.json").read_text())
    assert info["manifest"]["run_id"] == run_a.info.run_id
    assert info["files"]["siamese.pt"]["label"] == "siamese:2:step1"
    assert info["files"]["siamese.pt"]["warm_entries_dropped"] > 0  # Γ files are not archived
    assert info["files"]["siamese.pt"]["encoding"] == "shuffle4+gzip"
    page = (archive / "README.md").read_text()
    assert "- runs: 2 (1 cell runs: 1 KILLED; the rest are sweep parents)" in page
    assert f"| `{cell}` | 8 | – | KILLED | – | – | `siamese:2:step1` | – | " \
           f"`{run_a.info.run_id}` |" in page
    assert "- models: 0 (" in page  # a stopped cell has no model yet
    # exporting again changes nothing: the same files, byte for byte
    before = {q: q.read_bytes() for q in archive.rglob("*") if q.is_file()}
    s2 = export_store(uri_a, archive, a / "cache" / "checkpoints")
    assert s2.written == 0 and before == {q: q.read_bytes() for q in archive.rglob("*")
                                          if q.is_file()}

    # an archive written before the byte planes (encoding "gzip") keeps its file as long as
    # the checkpoint is the same state, and imports as well (machine B reads this one)
    gz, ckj = archive / "checkpoints" / h / "siamese.pt.gz", archive / "checkpoints" / h / \
        "checkpoint.json"
    meta = json.loads(ckj.read_text())
    raw = _decode(gz, meta["files"]["siamese.pt"])
    gz.write_bytes(gzip.compress(raw, mtime=0))
    meta["files"]["siamese.pt"] = {**meta["files"]["siamese.pt"], "encoding": "gzip"}
    ckj.write_text(_dumps(meta))
    old = gz.read_bytes()
    export_store(uri_a, archive, a / "cache" / "checkpoints")
    assert gz.read_bytes() == old and json.loads(ckj.read_text()) == meta

    # machine B: a new store and an empty cache
    uri_b = f"sqlite:///{b / 'mlflow.db'}"
    got = import_archive(archive, uri_b, b / "cache" / "checkpoints")
    assert set(got.created) == {run_a.info.run_id, run_a.data.tags["mlflow.parentRunId"]}
    assert got.checkpoints == [h]
    (run_b,) = _children(uri_b)
    assert run_b.info.status == "KILLED" and run_b.info.run_id != run_a.info.run_id
    assert run_b.data.tags[ARCHIVE_TAG] == run_a.info.run_id
    assert run_b.data.tags[WARM_DROPPED_TAG] == "siamese:2:step1"
    # the record names no folder of A; B's import puts B's own store folder where A's was
    rec_a = json.loads((archive / "runs" / f"{run_a.info.run_id}.json").read_text())
    assert str(a) not in json.dumps({k: rec_a[k] for k in ("params", "tags", "inputs")})
    as_a = lambda d: {k: v.replace(str(b), str(a)) for k, v in d.items()}  # noqa: E731
    assert as_a(run_b.data.params) == run_a.data.params
    tags_a = {k: v for k, v in run_a.data.tags.items() if k != "mlflow.parentRunId"}
    assert {k: v for k, v in as_a(run_b.data.tags).items()
            if k not in ("mlflow.parentRunId", ARCHIVE_TAG, WARM_DROPPED_TAG)} == tags_a
    assert (run_b.info.start_time, run_b.info.end_time) == (run_a.info.start_time,
                                                            run_a.info.end_time)
    assert _history(uri_b, run_b.info.run_id) == _history(uri_a, run_a.info.run_id)
    (parent_b,) = _parents(uri_b)
    assert run_b.data.tags["mlflow.parentRunId"] == parent_b.info.run_id
    assert _artifacts(uri_b, run_b.info.run_id) == _artifacts(uri_a, run_a.info.run_id)
    assert _artifacts(uri_a, run_a.info.run_id)
    manifest = json.loads((b / "cache" / "checkpoints" / h / "manifest.json").read_text())
    assert manifest["run_id"] == run_b.info.run_id and manifest["store"] == uri_b
    state = torch.load(b / "cache" / "checkpoints" / h / "siamese.pt", weights_only=True)
    state_a = torch.load(a / "cache" / "checkpoints" / h / "siamese.pt", weights_only=True)
    assert state["warm"]["ids"] == [] and state_a["warm"]["ids"]
    assert torch.equal(state["metric"]["W"], state_a["metric"]["W"])
    assert torch.equal(state["opt"]["state"][0]["exp_avg"], state_a["opt"]["state"][0]["exp_avg"])
    # importing twice adds nothing
    again = import_archive(archive, uri_b, b / "cache" / "checkpoints")
    assert not again.created and len(again.skipped) == 2

    # the rerun on B resumes the imported run and finishes it
    p = _job(b, b / "cache", 1, cell=cell)
    assert p.returncode == 0, p.stdout[-4000:]
    assert f"resuming run {run_b.info.run_id} from checkpoint siamese:2:step1" in p.stdout
    # the warm-start Γ files stayed on A: epoch 2's maps on B start cold (an uninterrupted run
    # maps every shape warm after epoch 1; the smoke profile has 2 Siamese epochs)
    solves = {int(e): (int(c), int(w)) for e, c, w in re.findall(
        r"metric learning epoch (\d+)/\d+: .*\((\d+) cold / (\d+) warm solves\)", p.stdout)}
    assert list(solves) == [2] and solves[2][0] > 0, solves
    (done,) = _children(uri_b)
    assert done.info.run_id == run_b.info.run_id and done.info.status == "FINISHED"
    assert done.data.tags["resume_count"] == "1"
    # epoch 1, done on A, is the archived one; epoch 2 was finished on B with cold maps
    hist = MlflowClient(uri_b).get_metric_history(done.info.run_id, "train/siamese_loss_warm")
    hist_a = MlflowClient(uri_a).get_metric_history(run_a.info.run_id,
                                                    "train/siamese_loss_warm")
    assert [(m.step, m.value) for m in hist if m.step <= 1] == [
        (m.step, m.value) for m in hist_a if m.step <= 1]
    res = _result(uri_b, done)
    assert 0.0 <= res["final"]["test_accuracy"] <= 1.0

    # B exported back into the same archive: the same run file, now FINISHED, no checkpoint
    s3 = export_store(uri_b, archive, b / "cache" / "checkpoints")
    assert s3.runs == 2 and s3.checkpoints_removed == [h]
    assert not (archive / "checkpoints" / h).exists()
    recs = {r["archive_id"]: r for r in read_records(archive)}
    assert set(recs) == {run_a.info.run_id, run_a.data.tags["mlflow.parentRunId"]}
    rec = recs[run_a.info.run_id]
    assert rec["status"] == "FINISHED" and "checkpoint" not in rec
    assert rec["tags"]["mlflow.parentRunId"] == run_a.data.tags["mlflow.parentRunId"]

    # and a third store made from it holds the finished run as B has it: what the reports read
    c = tmp_path / "c"
    c.mkdir()
    uri_c = f"sqlite:///{c / 'c.db'}"
    import_archive(archive, uri_c)
    (run_c,) = _children(uri_c)
    as_b = lambda d: {k: v.replace(str(c), str(b)).replace(  # noqa: E731
        "$GWCNN_CACHE", str(b / "cache")) for k, v in d.items()}  # no cache given: placeholder
    assert run_c.info.status == "FINISHED" and as_b(run_c.data.params) == done.data.params
    assert run_c.data.metrics == done.data.metrics
    assert _history(uri_c, run_c.info.run_id) == _history(uri_b, done.info.run_id)
    ins = lambda r: sorted((d.dataset.name, d.dataset.digest, d.dataset.profile,  # noqa: E731
                            tuple((t.key, t.value) for t in d.tags))
                           for d in r.inputs.dataset_inputs)
    assert ins(run_c) == ins(done) and ins(done)
    assert _artifacts(uri_c, run_c.info.run_id) == _artifacts(uri_b, done.info.run_id)
    assert {"config.yaml", "confusion.json", "logs/gwcnn-run.resume1.log"} <= set(
        _artifacts(uri_c, run_c.info.run_id))


def test_records_are_read_parents_first_and_bad_files_are_named(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    base = {"format": 1, "experiment": "gwcnn", "status": "FINISHED", "params": {},
            "metrics": {"m": {"step": [0, 1], "timestamp": [5, 6], "value": [float("nan"), 2.5]}}}
    (runs / "a.json").write_text(_dumps({**base, "archive_id": "a",
                                         "tags": {"mlflow.parentRunId": "p"}}))
    (runs / "p.json").write_text(_dumps({**base, "archive_id": "p", "tags": {}}))
    recs = read_records(tmp_path)
    assert [r["archive_id"] for r in recs] == ["p", "a"]
    assert math.isnan(recs[0]["metrics"]["m"]["value"][0])
    assert '"value": [NaN,2.5]' in (runs / "p.json").read_text()  # one line per history
    with pytest.raises(ArchiveError, match="no runs/ folder"):
        read_records(tmp_path / "nowhere")
    (runs / "z.json").write_text("{")
    with pytest.raises(ArchiveError, match=r"z\.json: not valid JSON"):
        read_records(tmp_path)
    (runs / "z.json").write_text(_dumps({**base, "archive_id": "z", "format": 7, "tags": {}}))
    with pytest.raises(ArchiveError, match=r"z\.json: archive format 7"):
        read_records(tmp_path)
    (runs / "z.json").write_text(_dumps({"format": 1, "archive_id": "z"}))
    with pytest.raises(ArchiveError, match=r"z\.json: no 'experiment'"):
        read_records(tmp_path)
    assert issubclass(ArchiveError, ValueError)


@pytest.mark.parametrize("dtype", ["float16", "float32", "float64"])
def test_packed_matrices_come_back_bit_for_bit(dtype):
    """A checkpoint's square matrices are archived as an upper triangle and a mirror XOR: the
    unpacked tensor has exactly the original bits (NaN, -0.0 and asymmetric entries included),
    and anything else passes through untouched."""
    import torch

    from gwcnn_repro.tracking.archive import SYM_KEY, SYM_MIN, _pack, _unpack

    g = torch.Generator().manual_seed(0)
    dt = getattr(torch, dtype)
    sym = torch.rand(SYM_MIN, SYM_MIN, generator=g, dtype=torch.float64)
    sym = (sym + sym.T).to(dt)
    asym = sym.clone()
    asym[3, 5] = float("nan")
    asym[7, 2] = -0.0
    asym[10, 40] += 1.0
    small = torch.rand(SYM_MIN - 1, SYM_MIN - 1, generator=g).to(dt)
    state = {"a": [sym, asym], "b": (small, 3, "x"), "c": torch.arange(5)}
    packed = _pack(state)
    assert SYM_KEY in packed["a"][0] and SYM_KEY in packed["a"][1]
    assert packed["b"][0] is small and packed["c"] is state["c"]
    assert int((packed["a"][0]["xor"] != 0).sum()) == 0  # a symmetric matrix: an all-zero XOR
    assert int((packed["a"][1]["xor"] != 0).sum()) == 3
    back = _unpack(packed)
    bits = getattr(torch, {2: "int16", 4: "int32", 8: "int64"}[sym.element_size()])
    for x, y in zip(state["a"], back["a"], strict=True):
        assert y.dtype == x.dtype and torch.equal(x.view(bits), y.view(bits))
    assert back["b"][1:] == (3, "x") and torch.equal(back["c"], state["c"])


@pytest.mark.parametrize("n", [0, 1, 5, 8, 4099])
def test_byte_planes_come_back(n):
    from gwcnn_repro.tracking.archive import _shuffle, _unshuffle

    raw = bytes((i * 37 + 11) % 256 for i in range(n))
    assert _unshuffle(_shuffle(raw), n) == raw
    assert len(_shuffle(raw)) == n + (-n) % 4


def test_a_checkpoint_saved_during_the_export_makes_it_read_the_run_again(tmp_path, monkeypatch):
    """The run's record and its checkpoint must say the same epoch: a checkpoint written while
    the record is read (a cell ending an epoch during an export) makes the export read both
    again, so the archive holds the later checkpoint with the record read after it."""
    import torch
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import archive

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    run = client.create_run(client.create_experiment("gwcnn"),
                            tags={"kind": "cell", "config_hash": "h1", "cell": "c"})
    ck = tmp_path / "checkpoints" / "h1"
    ck.mkdir(parents=True)
    (ck / "manifest.json").write_text(json.dumps({"run_id": run.info.run_id}))
    torch.save({"label": "siamese:1"}, ck / "siamese.pt")
    calls = []
    real = archive.run_record

    def record_then_epoch_ends(client_, run_, ids):
        calls.append(run_.info.run_id)
        rec = real(client_, run_, ids)
        if len(calls) == 1:  # the cell saves its next epoch while the record is being read
            client.log_metric(run.info.run_id, "train/loss", 1.0, step=2)
            torch.save({"label": "siamese:2", "pad": torch.zeros(8)}, ck / "siamese.pt")
        return rec

    monkeypatch.setattr(archive, "run_record", record_then_epoch_ends)
    s = export_store(uri, tmp_path / "archive", tmp_path / "checkpoints")
    assert calls == [run.info.run_id] * 2 and s.checkpoints == ["h1"]
    (rec,) = read_records(tmp_path / "archive")
    assert rec["checkpoint"]["siamese.pt"]["label"] == "siamese:2"
    assert rec["metrics"]["train/loss"]["step"] == [2]
