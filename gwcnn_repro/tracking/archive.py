"""A store's runs and its cells' checkpoints as plain files a repository can hold (issue 18).

The paper-size campaign runs for days in sessions of three hours, and the machine it runs on is
not kept between sessions: on 2026-12-18 a new session found a fresh machine, without the MLflow
store of 15 finished runs (27 h of compute) or the checkpoints of the three cells under way. Only
what was committed survived. So the campaign's state goes into the repository:

    gwcnn-store export --tracking-uri URI --checkpoints CACHE/checkpoints --out DIR
    gwcnn-store import DIR --tracking-uri URI --checkpoints CACHE/checkpoints

Paths of the exporting machine in a record's params, tags and inputs are written as
``$STORE_DIR``, ``$GWCNN_DATA``, ``$GWCNN_CACHE`` or ``$WORKDIR`` (:func:`path_roots`); an
import puts its own machine's folders back for ``$STORE_DIR`` and ``$GWCNN_CACHE``.
``$GWCNN_DATA`` stays as it is: it is how ``gwcnn-run`` itself logs a path under the data root
(:func:`gwcnn_repro.provenance.portable_path`), so a run imported on machine B reads exactly as
one made there. Text artifacts (config.yaml, logs) are copied as they are.

``export`` writes, for every run of the store (parents and cells, every status; a running
cell's record and checkpoint are read again if it saved a checkpoint meanwhile, so the two
agree on how far the run got):

    DIR/runs/<archive id>.json    the run: experiment, name, status, start and end times,
                                  params, tags, every metric's whole history (step, timestamp,
                                  value), its dataset inputs and the list of its artifacts
    DIR/artifacts/<archive id>/   its artifacts up to ``max_artifact_bytes`` each (config, logs,
                                  plots, the learned D0); larger ones are listed, not copied
    DIR/checkpoints/<run hash>/   for a run that has not finished, its cell's checkpoint
                                  (manifest.json and the stages' .pt, gzipped, each large
                                  square matrix as its upper triangle and a mirror XOR)
    DIR/models/<archive id>/      a FINISHED cell's LoggedModel (``runs:/<id>/gwcnn``: the CNN,
                                  its D0 and spec, MLmodel): model.json (name, type, tags,
                                  params, the run's output step, the linked metrics, each
                                  file's size and sha256) and the files gzipped. A learned D0
                                  is not stored twice: model.json names the run's archived
                                  ``model/learned_D0.pt`` with the sha256 of the array (about
                                  0.6 MB a learned run; 0.9 MB with a fixed grid's D0)
                                  when ``CACHE/checkpoints/<run hash>`` belongs to it

The archive id is the run id the run had in the store where it was first made (kept in the tag
``gwcnn.archive_id`` by an import), so exporting again after an import rewrites the same files:
a run's file changes only when the run did. Runs are never removed from an archive by an export
(a fresh store exports only what it holds); the checkpoint of a run that has since FINISHED is.

``import`` makes each archived run in the store (skipping those already there, by archive id),
with its start and end times, params, tags, metric histories, inputs and archived artifacts,
the parent links mapped to the new run ids, and its LoggedModel where the archive has one
(every file checked against its sha256 first; MLmodel's ids and path rewritten to the new
store's; tagged ``gwcnn.archive_model_id``), so :func:`gwcnn_repro.predict.load_model` and
``gwcnn-store backfill`` work on the imported run. A run already in the store that lacks its
model (imported from an archive written before archives carried models) gets it. A run that
was RUNNING when exported is imported as KILLED (no process runs it any more). Each archived
checkpoint is written back under ``CACHE/checkpoints/<run hash>`` with its manifest pointing at
the new run id, so the next ``gwcnn-run`` of that cell finds a KILLED run with a checkpoint and
resumes it (:mod:`~gwcnn_repro.tracking.claim`).

What is not archived, and what that costs:

- the Siamese warm-start store's Γ files (about 1.2 GB for SHREC'11 at n = 1000): an export
  empties the checkpoint's warm-start index, so the first epoch after an import maps every
  training shape cold (50 iterations instead of I = 5), as epoch 1 did; the epoch's record
  shows it (``n_cold``), and the run is tagged ``gwcnn.warm_store_dropped`` with the epoch;
- the Γ and shape caches (recomputed: about 100 s for SHREC'11's shapes);
- a model's registry versions (``gwcnn-report --register`` adds them again from the imported
  models).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from gwcnn_repro.errors import SettingError

log = logging.getLogger(__name__)

FORMAT = 1
#: The tag that keeps a run's id in the store where it was first made.
ARCHIVE_TAG = "gwcnn.archive_id"
#: The tag an import sets on a run whose Siamese warm-start store was not archived: the Siamese
#: epochs done at the export (the next one starts cold).
WARM_DROPPED_TAG = "gwcnn.warm_store_dropped"
#: Artifacts larger than this are listed in the run's file, not copied (the learned D0 of a
#: k = 32 grid is 4.2 MB as .npy; a LoggedModel is not a run artifact at all).
MAX_ARTIFACT_BYTES = 8 << 20
#: A metric history is written in pages of this many points (MLflow's log_batch limit).
BATCH = 1000
#: Stage checkpoints a cell writes (gwcnn_repro.train.checkpoint.STAGES).
CHECKPOINT_FILES = ("siamese.pt", "classifier.pt")
MANIFEST = "manifest.json"
TERMINAL = ("FINISHED", "FAILED", "KILLED")


class ArchiveError(SettingError):
    """An archive folder that cannot be read or written (names the file and the problem)."""


@dataclass
class ExportSummary:
    runs: int = 0
    written: int = 0           # run files new or changed
    artifacts: int = 0         # artifact files copied
    artifacts_skipped: list[str] = field(default_factory=list)   # "<archive id>/<path> (bytes)"
    checkpoints: list[str] = field(default_factory=list)         # run hashes
    checkpoints_removed: list[str] = field(default_factory=list)
    models: int = 0            # LoggedModels new or changed in the archive
    bytes: int = 0             # the archive's size on disk after the export


@dataclass
class ImportSummary:
    created: dict[str, str] = field(default_factory=dict)   # archive id -> new run id
    skipped: list[str] = field(default_factory=list)        # archive ids already in the store
    checkpoints: list[str] = field(default_factory=list)    # run hashes written
    checkpoints_skipped: list[str] = field(default_factory=list)  # "<hash>: why"
    models: list[str] = field(default_factory=list)         # archive ids given their model


# --- writing ------------------------------------------------------------------------------------


def _is_numbers(v) -> bool:
    return isinstance(v, list) and bool(v) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)


def _dumps(obj, level: int = 0) -> str:
    """JSON with sorted keys, one key per line, but a list of numbers on one line (a metric
    history of 3,000 points is one line, not 3,000). Strings are JSON-escaped as they are."""
    pad, inner = " " * level, " " * (level + 1)
    if isinstance(obj, dict) and obj:
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(obj[k], level + 1).rstrip()}"
                 for k in sorted(obj)]
        text = "{\n" + ",\n".join(items) + "\n" + pad + "}"
    elif isinstance(obj, list) and obj and not _is_numbers(obj):
        text = "[\n" + ",\n".join(inner + _dumps(v, level + 1).rstrip() for v in obj) + \
            "\n" + pad + "]"
    else:
        text = json.dumps(obj, separators=(",", ":"))
    return text + "\n" if level == 0 else text


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.is_file() and path.read_bytes() == data:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return True


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def archive_id(run) -> str:
    return run.data.tags.get(ARCHIVE_TAG) or run.info.run_id


def _artifacts(client, run_id: str, path: str | None = None) -> Iterable:
    for f in client.list_artifacts(run_id, path):
        if f.is_dir:
            yield from _artifacts(client, run_id, f.path)
        else:
            yield f


def _inputs(run) -> list[dict]:
    out = []
    for di in (run.inputs.dataset_inputs if run.inputs else []) or []:
        d = di.dataset
        out.append({"name": d.name, "digest": d.digest, "source_type": d.source_type,
                    "source": d.source, "schema": d.schema, "profile": d.profile,
                    "tags": {t.key: t.value for t in di.tags}})
    return out


def path_roots(uri: str, checkpoints: str | os.PathLike | None) -> list[tuple[str, str]]:
    """This machine's folders a run record names, each with the placeholder an archive writes
    for it (longest first): the store's folder, ``$GWCNN_DATA``, ``$GWCNN_CACHE`` (the
    checkpoints' parent) and, last, the folder that holds them all (``$WORKDIR``)."""
    from gwcnn_repro.tracking.store import sqlite_path

    found = {}
    db = sqlite_path(uri)
    if db is not None:
        found["$STORE_DIR"] = str(db.parent)
    if os.environ.get("GWCNN_DATA"):
        found["$GWCNN_DATA"] = str(Path(os.environ["GWCNN_DATA"]).resolve())
    if checkpoints is not None:
        found["$GWCNN_CACHE"] = str(Path(checkpoints).resolve().parent)
    if len(found) > 1:
        common = os.path.commonpath(list(found.values()))
        if common not in ("/", "") and common not in found.values():
            found["$WORKDIR"] = common
    return sorted(((path, name) for name, path in found.items()), key=lambda r: -len(r[0]))


def _swap(obj, pairs: list[tuple[str, str]]):
    """``obj`` with each string's occurrences of ``a`` replaced by ``b``, for (a, b) in order."""
    if isinstance(obj, str):
        for a, b in pairs:
            obj = obj.replace(a, b)
        return obj
    if isinstance(obj, dict):
        return {k: _swap(v, pairs) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_swap(v, pairs) for v in obj]
    return obj


def run_record(client, run, ids: dict[str, str]) -> dict:
    """The archive's record of ``run`` (``ids``: run id -> archive id of the store's runs)."""
    info, data = run.info, run.data
    tags = dict(data.tags)
    parent = tags.get("mlflow.parentRunId")
    if parent is not None:
        tags["mlflow.parentRunId"] = ids.get(parent, parent)
    tags.pop(ARCHIVE_TAG, None)
    metrics = {}
    for key in sorted(data.metrics):
        hist = sorted(client.get_metric_history(info.run_id, key),
                      key=lambda m: (m.step, m.timestamp))
        metrics[key] = {"step": [m.step for m in hist], "timestamp": [m.timestamp for m in hist],
                        "value": [m.value for m in hist]}
    exp = client.get_experiment(info.experiment_id)
    return {"format": FORMAT, "archive_id": ids[info.run_id], "experiment": exp.name,
            "run_name": info.run_name, "status": info.status, "start_time": info.start_time,
            "end_time": info.end_time, "params": dict(data.params), "tags": tags,
            "metrics": metrics, "inputs": _inputs(run)}


def _strip_warm(state: dict) -> tuple[dict, int]:
    """A Siamese state with an empty warm-start index (its Γ and Schur-factor files are not
    archived)."""
    warm = state.get("warm")
    if not warm or warm.get("kind") != "snapshot":
        return state, 0
    n = len(warm.get("ids", []))
    state = dict(state)
    state["warm"] = {**warm, "ids": [], "fingerprints": [], "potentials": [], "files": [],
                     "shapes": [], "slots": [],
                     **({"factors": []} if "factors" in warm else {})}  # their Schur factors
    return state, n


#: A square float matrix at least this wide is archived as its upper triangle and, for the
#: strict lower one, the XOR of its bits with the mirrored upper entries: exact, and about half
#: the bytes once gzipped, since the learnable metric W, Adam's moments of it and the best D0 are
#: symmetric, or nearly (measured on a paper-size Siamese checkpoint: 0 % of D0's entries differ
#: from their mirror, 3 % of W's, 32-36 % of the moments', in their last bits; 14.7 MB of
#: gzipped matrices became 7.9 MB).
SYM_MIN = 64
SYM_KEY = "__gwcnn_mirrored__"
_INT_OF = {2: "int16", 4: "int32", 8: "int64"}


def _pack(obj):
    """``obj`` with each large square float tensor replaced by (upper triangle, XOR of the
    strict lower triangle's bits with the mirrored upper ones)."""
    import torch

    if isinstance(obj, torch.Tensor):
        if (obj.ndim == 2 and obj.shape[0] == obj.shape[1] >= SYM_MIN
                and obj.is_floating_point() and obj.element_size() in _INT_OF):
            n, t = obj.shape[0], obj.contiguous()
            ints = t.view(getattr(torch, _INT_OF[t.element_size()]))
            i, j = torch.triu_indices(n, n)
            k, m = torch.triu_indices(n, n, 1)
            return {SYM_KEY: n, "triu": t[i, j].clone(), "xor": ints[m, k] ^ ints[k, m]}
        return obj
    if isinstance(obj, dict):
        return {k: _pack(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_pack(v) for v in obj)
    return obj


def _unpack(obj):
    """The inverse of :func:`_pack`, bit for bit."""
    import torch

    if isinstance(obj, dict):
        if SYM_KEY in obj:
            n, triu = int(obj[SYM_KEY]), obj["triu"]
            out = torch.empty(n, n, dtype=triu.dtype)
            i, j = torch.triu_indices(n, n)
            out[i, j] = triu
            ints = out.view(getattr(torch, _INT_OF[out.element_size()]))
            k, m = torch.triu_indices(n, n, 1)
            ints[m, k] = ints[k, m] ^ obj["xor"]
            return out
        return {k: _unpack(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_unpack(v) for v in obj)
    return obj


#: How a checkpoint file is stored: its bytes split into 4 planes (byte k of every 4-byte word,
#: k = 0..3; the file is mostly float32), then gzipped: 21 % smaller than gzip alone on a
#: paper-size Siamese checkpoint (6.3 against 7.9 MB). Files written before it say "gzip".
ENCODING = "shuffle4+gzip"


def _shuffle(raw: bytes) -> bytes:
    import numpy as np

    pad = (-len(raw)) % 4
    return np.frombuffer(raw + b"\0" * pad, np.uint8).reshape(-1, 4).T.tobytes()


def _unshuffle(data: bytes, n: int) -> bytes:
    import numpy as np

    return np.frombuffer(data, np.uint8).reshape(4, -1).T.tobytes()[:n]


def _decode(path: Path, meta: dict) -> bytes:
    """The checkpoint bytes of an archived file, by its ``encoding`` (OSError if unknown)."""
    data = gzip.decompress(path.read_bytes())
    encoding = meta.get("encoding", "gzip")
    if encoding == ENCODING:
        return _unshuffle(data, int(meta["raw_bytes"]))
    if encoding != "gzip":
        raise OSError(f"encoding {encoding!r} unknown to this code")
    return data


def _decoded(path: Path, meta: dict) -> bytes | None:
    try:
        return _decode(path, meta)
    except (OSError, EOFError, ValueError, KeyError, gzip.BadGzipFile):
        return None


def _export_checkpoint(src: Path, dst: Path, run_id: str) -> dict | None:
    """Copy ``src`` (a cell's checkpoint folder) to ``dst`` if it belongs to ``run_id``."""
    import io

    import torch

    try:
        manifest = json.loads((src / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if manifest.get("run_id") != run_id:
        return None
    info = {"manifest": manifest, "files": {}}
    try:
        old_files = json.loads((dst / "checkpoint.json").read_text())["files"]
    except (OSError, ValueError, KeyError):
        old_files = {}
    for name in CHECKPOINT_FILES:
        p = src / name
        if not p.is_file():
            continue
        try:
            state = torch.load(p, weights_only=True, map_location="cpu")
        except Exception as e:  # a checkpoint being replaced is renamed atomically: not this
            log.warning("checkpoint %s is unreadable (%s); not archived", p, e)
            continue
        dropped = 0
        if name == "siamese.pt":
            state, dropped = _strip_warm(state)
        buf = io.BytesIO()
        torch.save(_pack(state), buf)
        raw = buf.getvalue()
        kept = old_files.get(name)
        if kept is not None and _decoded(dst / f"{name}.gz", kept) == raw:
            info["files"][name] = kept  # the same state: its archived file stays as it is
            continue
        data = gzip.compress(_shuffle(raw), compresslevel=6, mtime=0)
        _write_if_changed(dst / f"{name}.gz", data)
        info["files"][name] = {"label": str(state.get("label")), "bytes": len(data),
                               "raw_bytes": len(raw), "encoding": ENCODING,
                               "warm_entries_dropped": dropped}
    if not info["files"]:
        return None
    for stale in dst.glob("*.gz"):
        if stale.name[:-3] not in info["files"]:
            stale.unlink()
    _write_if_changed(dst / "checkpoint.json", _dumps(info).encode())
    return info


# --- logged models ------------------------------------------------------------------------------

#: Where an archive keeps a run's LoggedModel, and the model's record in it.
MODELS_DIR = "models"
MODEL_RECORD = "model.json"
#: A model's D0 file, and the run artifact that holds the same matrix for a learned D0.
MODEL_D0 = "extra_files/D0.npy"
LEARNED_D0_ARTIFACT = "model/learned_D0.pt"
#: The tag an import sets on a model: its id in the store where it was first made.
MODEL_ARCHIVE_TAG = "gwcnn.archive_model_id"
#: MLmodel's top-level keys that name the store it was logged in (rewritten by an import).
_MLMODEL_IDS = ("artifact_path", "model_id", "model_uuid", "run_id")


def _array_sha(a) -> str:
    import numpy as np

    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _learned_d0(path: Path):
    """The D0 of an archived ``learned_D0.pt`` as a numpy array, or None if unreadable."""
    import torch

    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
        return state["D0"].detach().cpu().numpy()
    except Exception:  # noqa: BLE001 - any unreadable file means: store the model's own copy
        return None


def _model_record(run, model) -> dict:
    outputs = run.outputs.model_outputs if run.outputs else []
    step = next((o.step for o in outputs or [] if o.model_id == model.model_id), None)
    return {"format": FORMAT, "model_id": model.model_id, "name": model.name,
            "model_type": model.model_type, "creation_timestamp": model.creation_timestamp,
            "step": step, "tags": dict(model.tags or {}), "params": dict(model.params or {}),
            "metrics": [{"key": m.key, "value": m.value, "timestamp": m.timestamp,
                         "step": m.step, "dataset_name": m.dataset_name,
                         "dataset_digest": m.dataset_digest}
                        for m in sorted(model.metrics or [],
                                        key=lambda m: (m.key, m.step, m.timestamp))]}


def _export_model(client, run, aid: str, out: Path) -> bool:
    """Archive the run's READY LoggedModel under ``out/models/<aid>/`` (its files gzipped; a
    learned D0 that the run's archived ``model/learned_D0.pt`` holds is not stored twice).
    Returns whether a file was written. A model's files do not change once it is READY, so an
    archive that holds the same model id keeps its files."""
    import numpy as np

    from gwcnn_repro.tracking.model import run_model

    model = run_model(client, run.info.run_id)
    if model is None:
        return False
    dst = out / MODELS_DIR / aid
    rec = _model_record(run, model)
    try:
        old = json.loads((dst / MODEL_RECORD).read_text())
    except (OSError, ValueError):
        old = {}
    kept = old.get("files") if old.get("model_id") == model.model_id else None
    if kept is not None and all(v.get("same_as") or (dst / f"{p}.gz").is_file()
                                for p, v in kept.items()):
        rec["files"] = kept
        return _write_if_changed(dst / MODEL_RECORD, _dumps(rec).encode())
    from mlflow.artifacts import download_artifacts

    from gwcnn_repro.tracking.store import quiet_downloads

    files = {}
    with quiet_downloads(), tempfile.TemporaryDirectory() as tmp:
        local = Path(download_artifacts(artifact_uri=model.artifact_location, dst_path=tmp))
        learned = out / "artifacts" / aid / LEARNED_D0_ARTIFACT
        for p in sorted(q for q in local.rglob("*") if q.is_file()):
            rel = p.relative_to(local).as_posix()
            raw = p.read_bytes()
            entry = {"bytes": len(raw), "sha256": hashlib.sha256(raw).hexdigest()}
            if rel == MODEL_D0 and learned.is_file():
                d0 = np.load(p, allow_pickle=False)
                same = _learned_d0(learned)
                if same is not None and same.shape == d0.shape and np.array_equal(
                        same.astype(d0.dtype), d0):
                    files[rel] = {**entry, "same_as": LEARNED_D0_ARTIFACT,
                                  "dtype": d0.dtype.str, "array_sha256": _array_sha(d0)}
                    continue
            _write_if_changed(dst / f"{rel}.gz", gzip.compress(raw, compresslevel=6, mtime=0))
            files[rel] = entry
    for stale in dst.rglob("*.gz"):
        if stale.relative_to(dst).as_posix()[:-3] not in files:
            stale.unlink()
    rec["files"] = files
    _write_if_changed(dst / MODEL_RECORD, _dumps(rec).encode())
    return True


#: How often a run's record and checkpoint are read again when the checkpoint changed while
#: they were read (an epoch ends every few minutes at paper size: a retry is rare, two rarer).
RECORD_TRIES = 3


def _stamp(folder: Path) -> tuple:
    """What changes when a cell saves a checkpoint: each stage file's (name, mtime, size)."""
    out = []
    for name in CHECKPOINT_FILES:
        try:
            st = (folder / name).stat()
        except OSError:
            continue
        out.append((name, st.st_mtime_ns, st.st_size))
    return tuple(out)


def export_store(uri: str, out: str | os.PathLike, checkpoints: str | os.PathLike | None = None,
                 max_artifact_bytes: int = MAX_ARTIFACT_BYTES) -> ExportSummary:
    """Write every run of the store at ``uri`` (and the checkpoints under ``checkpoints`` that
    belong to its unfinished runs) into the archive folder ``out``; see the module docstring."""
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    from gwcnn_repro.tracking.runs import search_all

    out = Path(out)
    client = MlflowClient(tracking_uri=uri)
    summary = ExportSummary()
    runs = []
    for exp in client.search_experiments(view_type=ViewType.ACTIVE_ONLY):
        runs += search_all(client, exp.experiment_id, "")
    ids = {r.info.run_id: archive_id(r) for r in runs}
    ck_root = Path(checkpoints) if checkpoints is not None else None
    roots = path_roots(uri, checkpoints)
    for run in runs:
        aid = ids[run.info.run_id]
        h = run.data.tags.get("config_hash")
        live = ck_root is not None and h is not None and run.info.status != "FINISHED"
        for _ in range(RECORD_TRIES):  # a checkpoint saved meanwhile: read the run again
            stamp = _stamp(ck_root / h) if live else None
            run = client.get_run(run.info.run_id) if live else run
            rec = run_record(client, run, ids)
            info = _export_checkpoint(ck_root / h, out / "checkpoints" / h,
                                      run.info.run_id) if live else None
            if not live or _stamp(ck_root / h) == stamp:
                break
        for key in ("params", "tags", "inputs"):  # no path of this machine in the record
            rec[key] = _swap(rec[key], roots)
        listed = []
        for f in _artifacts(client, run.info.run_id):
            size = int(f.file_size or 0)
            entry = {"path": f.path, "bytes": size}
            if size <= max_artifact_bytes:
                dst = out / "artifacts" / aid / f.path
                if not (dst.is_file() and dst.stat().st_size == size):
                    with tempfile.TemporaryDirectory() as tmp:
                        local = Path(client.download_artifacts(run.info.run_id, f.path, tmp))
                        dst.parent.mkdir(parents=True, exist_ok=True)
                        shutil.copyfile(local, dst)
                    summary.artifacts += 1
                entry["sha256"] = _sha256(dst)
                entry["archived"] = True
            else:
                entry["archived"] = False
                summary.artifacts_skipped.append(f"{aid}/{f.path} ({size} bytes)")
            listed.append(entry)
        rec["artifacts"] = listed
        if run.data.tags.get("kind") == "cell" and _export_model(client, run, aid, out):
            summary.models += 1
        ck_dst = out / "checkpoints" / h if h else None
        if info is not None:
            rec["checkpoint"] = {"run_hash": h, **info["files"]}
            summary.checkpoints.append(h)
        elif ck_dst is not None and run.info.status == "FINISHED" and ck_dst.is_dir():
            shutil.rmtree(ck_dst)
            summary.checkpoints_removed.append(h)
        if _write_if_changed(out / "runs" / f"{aid}.json", _dumps(rec).encode()):
            summary.written += 1
        summary.runs += 1
    (out / "runs").mkdir(parents=True, exist_ok=True)  # an empty store: an empty archive
    held = frozenset(p.parent.name for p in (out / MODELS_DIR).glob(f"*/{MODEL_RECORD}"))
    _write_if_changed(out / "README.md", archive_readme(read_records(out), held).encode())
    summary.bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return summary


def _last(metrics: dict, key: str) -> float | None:
    values = metrics.get(key, {}).get("value") or []
    return values[-1] if values else None


def archive_readme(recs: list[dict], models: frozenset[str] = frozenset()) -> str:
    """The archive's own page: what it holds (a row per cell run; ``models``: the archive ids
    whose LoggedModel it holds) and how to use it. It names no time of export, so it changes
    only when a run does."""
    cells = [r for r in recs if r["tags"].get("kind") == "cell"]
    rows = []
    for r in sorted(cells, key=lambda r: (r["tags"].get("cell", ""), r["tags"].get("seed", ""),
                                          r["params"].get("data.fold", ""), r["archive_id"])):
        t = r["tags"]
        acc, mAP = (_last(r["metrics"], k) for k in ("test_accuracy", "test_map"))
        ck = r.get("checkpoint") or {}
        where = ", ".join(f"`{v['label']}`" for k, v in sorted(ck.items()) if k != "run_hash")
        fold = r["params"].get("data.fold")
        rows.append(f"| `{t.get('cell', '?')}` | {t.get('seed', '?')} | "
                    f"{fold if fold not in (None, 'None', 'null') else '–'} | {r['status']} | "
                    f"{'–' if acc is None else f'{100 * acc:.1f}'} | "
                    f"{'–' if mAP is None else f'{mAP:.3f}'} | {where or '–'} | "
                    f"{'yes' if r['archive_id'] in models else '–'} | `{r['archive_id']}` |")
    status = {}
    for r in cells:
        status[r["status"]] = status.get(r["status"], 0) + 1
    counts = ", ".join(f"{n} {k}" for k, n in sorted(status.items())) or "none"
    return "\n".join([
        "# A run archive (gwcnn-store export)",
        "",
        "Every run of an MLflow store and the checkpoints of its unfinished cells, as files "
        "(`gwcnn_repro/tracking/archive.py`). Written by `gwcnn-store export`; do not edit.",
        "",
        f"- runs: {len(recs)} ({len(cells)} cell runs: {counts}; the rest are sweep parents)",
        f"- checkpoints: {sum(1 for r in cells if r.get('checkpoint'))} "
        "(`checkpoints/<run hash>/`)",
        f"- models: {sum(1 for r in cells if r['archive_id'] in models)} "
        "(`models/<archive id>/`: the cell's LoggedModel, `runs:/<id>/gwcnn`)",
        "- rebuild a store and its reports from it:",
        "  `gwcnn-store import <this folder> --tracking-uri sqlite:///store.db` "
        "(add `--checkpoints $GWCNN_CACHE/checkpoints` to resume the unfinished cells), then "
        "`gwcnn-report --tracking-uri sqlite:///store.db --profile <profile> --out DIR`",
        "",
        "| cell | seed | fold | status | test accuracy % | test mAP | checkpoint | model | "
        "archive id |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ])


# --- reading ------------------------------------------------------------------------------------


def read_records(folder: str | os.PathLike) -> list[dict]:
    """The archive's run records, parents before their children."""
    folder = Path(folder)
    runs_dir = folder / "runs"
    if not runs_dir.is_dir():
        raise ArchiveError(f"{folder}: not a run archive (no runs/ folder)")
    recs = []
    for p in sorted(runs_dir.glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except ValueError as e:
            raise ArchiveError(f"{p}: not valid JSON ({e})") from e
        if rec.get("format") != FORMAT:
            raise ArchiveError(f"{p}: archive format {rec.get('format')!r}, this code reads "
                               f"{FORMAT}")
        for key in ("archive_id", "experiment", "status", "params", "tags", "metrics"):
            if key not in rec:
                raise ArchiveError(f"{p}: no {key!r}")
        recs.append(rec)
    by_id = {r["archive_id"]: r for r in recs}

    def depth(r, seen=()):
        parent = r["tags"].get("mlflow.parentRunId")
        if parent not in by_id or parent in seen:
            return 0
        return 1 + depth(by_id[parent], (*seen, r["archive_id"]))

    return sorted(recs, key=lambda r: (depth(r), r.get("start_time") or 0, r["archive_id"]))


def _metrics(rec: dict):
    from mlflow.entities import Metric

    for key, h in rec["metrics"].items():
        for step, ts, value in zip(h["step"], h["timestamp"], h["value"], strict=True):
            yield Metric(key, float(value), int(ts), int(step))


def _chunks(items: list, n: int):
    for i in range(0, len(items), n):
        yield items[i:i + n]


def _log_inputs(client, run_id: str, inputs: list[dict]) -> None:
    if not inputs:
        return
    from mlflow.entities import Dataset, DatasetInput, InputTag

    client.log_inputs(run_id, datasets=[
        DatasetInput(Dataset(name=d["name"], digest=d["digest"], source_type=d["source_type"],
                             source=d["source"], schema=d.get("schema"),
                             profile=d.get("profile")),
                     tags=[InputTag(k, v) for k, v in sorted(d.get("tags", {}).items())])
        for d in inputs])


def _import_checkpoint(folder: Path, rec: dict, run_id: str, uri: str, root: Path,
                       summary: ImportSummary) -> None:
    import io

    import torch

    h = rec["checkpoint"]["run_hash"]
    src = folder / "checkpoints" / h
    dst = root / h
    try:
        info = json.loads((src / "checkpoint.json").read_text())
    except (OSError, ValueError) as e:
        summary.checkpoints_skipped.append(f"{h}: {src / 'checkpoint.json'} unreadable ({e})")
        return
    if dst.exists():
        try:
            owner = json.loads((dst / MANIFEST).read_text()).get("run_id")
        except (OSError, ValueError):
            owner = None
        if owner not in (None, run_id):
            summary.checkpoints_skipped.append(f"{h}: {dst} belongs to run {owner}")
            return
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in info["files"]:
        gz = src / f"{name}.gz"
        try:
            data = _decode(gz, info["files"][name])
        except (OSError, EOFError, gzip.BadGzipFile) as e:
            shutil.rmtree(dst)
            summary.checkpoints_skipped.append(f"{h}: {gz} unreadable ({e})")
            return
        try:
            state = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
        except Exception as e:
            shutil.rmtree(dst)
            summary.checkpoints_skipped.append(f"{h}: {gz} unreadable ({e})")
            return
        buf = io.BytesIO()
        torch.save(_unpack(state), buf)
        (dst / name).write_bytes(buf.getvalue())
    manifest = {**info["manifest"], "run_id": run_id, "store": uri}
    (dst / MANIFEST).write_text(json.dumps(manifest, indent=1))
    summary.checkpoints.append(h)


def _model_files(folder: Path, aid: str, rec: dict, dst: Path) -> None:
    """Write the archived model's files into ``dst``, each checked against its sha256."""
    import numpy as np

    src = folder / MODELS_DIR / aid
    for rel, entry in rec["files"].items():
        out = dst / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        if entry.get("same_as"):
            art = folder / "artifacts" / aid / entry["same_as"]
            d0 = _learned_d0(art)
            if d0 is None:
                raise ArchiveError(f"{art}: unreadable, and model {rec['model_id']} takes its "
                                   f"{rel} from it")
            d0 = d0.astype(np.dtype(entry["dtype"]))
            if _array_sha(d0) != entry["array_sha256"]:
                raise ArchiveError(f"{art}: its D0 is not the one model {rec['model_id']} "
                                   f"was logged with ({rel})")
            np.save(out, d0, allow_pickle=False)
            continue
        gz = src / f"{rel}.gz"
        try:
            raw = gzip.decompress(gz.read_bytes())
        except (OSError, EOFError, gzip.BadGzipFile) as e:
            raise ArchiveError(f"{gz}: unreadable ({e})") from None
        if hashlib.sha256(raw).hexdigest() != entry["sha256"]:
            raise ArchiveError(f"{gz}: its content is not the archived file's (sha256)")
        out.write_bytes(raw)


def _rewrite_mlmodel(path: Path, values: dict[str, str]) -> None:
    """Set MLmodel's top-level ``key: value`` lines for the keys in ``values``."""
    lines = path.read_text().splitlines(keepends=True)
    for i, line in enumerate(lines):
        key = line.split(":", 1)[0]
        if key in values and not line[:1].isspace():
            lines[i] = f"{key}: {values[key]}\n"
    path.write_text("".join(lines))


def import_model(client, folder: Path, aid: str, run_id: str) -> str | None:
    """Log the archived model of run ``aid`` (if the archive has one) as a READY LoggedModel of
    run ``run_id``, as ``gwcnn-run`` logged it: its name, type, tags, params, files, the run's
    output link at its step and its linked metrics. Returns the new model id, or None when the
    archive holds no model for the run."""
    from mlflow.entities import LoggedModelOutput, LoggedModelStatus, Metric

    path = folder / MODELS_DIR / aid / MODEL_RECORD
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except ValueError as e:
        raise ArchiveError(f"{path}: not valid JSON ({e})") from None
    for key in ("model_id", "name", "files"):
        if key not in rec:
            raise ArchiveError(f"{path}: no {key!r}")
    exp = client.get_run(run_id).info.experiment_id
    with tempfile.TemporaryDirectory() as tmp:
        _model_files(folder, aid, rec, Path(tmp))  # every file checked before the model exists
        model = client.create_logged_model(
            exp, name=rec["name"], source_run_id=run_id, model_type=rec.get("model_type"),
            tags={**rec.get("tags", {}), MODEL_ARCHIVE_TAG: rec["model_id"]},
            params=rec.get("params") or None)
        try:
            mlmodel = Path(tmp) / "MLmodel"
            if mlmodel.is_file():
                _rewrite_mlmodel(mlmodel, {"artifact_path": model.artifact_location,
                                           "model_id": model.model_id,
                                           "model_uuid": model.model_id, "run_id": run_id})
            client.log_model_artifacts(model.model_id, tmp)
        except BaseException:
            client.finalize_logged_model(model.model_id, LoggedModelStatus.FAILED)
            raise
    if rec.get("step") is not None:
        client.log_outputs(run_id, [LoggedModelOutput(model.model_id, int(rec["step"]))])
    rows = [Metric(m["key"], float(m["value"]), int(m["timestamp"]), int(m["step"]),
                   model_id=model.model_id, run_id=run_id, dataset_name=m.get("dataset_name"),
                   dataset_digest=m.get("dataset_digest")) for m in rec.get("metrics", [])]
    for page in _chunks(rows, BATCH):
        client.log_batch(run_id, metrics=page)
    client.finalize_logged_model(model.model_id, LoggedModelStatus.READY)
    return model.model_id


def import_archive(folder: str | os.PathLike, uri: str,
                   checkpoints: str | os.PathLike | None = None) -> ImportSummary:
    """Make the archive's runs in the store at ``uri`` and put their checkpoints back under
    ``checkpoints``; runs already there (by archive id) are skipped. See the module docstring."""
    from mlflow import MlflowClient
    from mlflow.entities import Param, RunTag

    from gwcnn_repro.tracking.model import run_model
    from gwcnn_repro.tracking.runs import search_all
    from gwcnn_repro.tracking.store import ensure_store, store_lock

    folder = Path(folder)
    recs = read_records(folder)
    client = MlflowClient(tracking_uri=uri)
    summary = ImportSummary()
    # the placeholders back to this machine's folders; $GWCNN_DATA is the runner's own notation
    # (a run made here logs it too), and $WORKDIR names no one folder
    local = [(name, path) for path, name in path_roots(uri, checkpoints)
             if name not in ("$WORKDIR", "$GWCNN_DATA")]
    new_ids: dict[str, str] = {}
    exps: dict[str, str] = {}
    for rec in recs:
        name = rec["experiment"]
        if name not in exps:
            exps[name] = ensure_store(uri, name)
            for r in search_all(client, exps[name], ""):
                new_ids[archive_id(r)] = r.info.run_id
    with store_lock(uri):
        for rec in recs:
            aid = rec["archive_id"]
            if aid in new_ids:
                summary.skipped.append(aid)
                # a run imported before archives carried models gets its model now
                if (folder / MODELS_DIR / aid / MODEL_RECORD).is_file() and run_model(
                        client, new_ids[aid]) is None and import_model(
                        client, folder, aid, new_ids[aid]) is not None:
                    summary.models.append(aid)
                continue
            rec = {**rec, **{k: _swap(rec.get(k) or ({} if k != "inputs" else []), local)
                             for k in ("params", "tags", "inputs")}}
            tags = dict(rec["tags"])
            parent = tags.get("mlflow.parentRunId")
            if parent is not None:
                tags["mlflow.parentRunId"] = new_ids.get(parent, parent)
            tags[ARCHIVE_TAG] = aid
            status = rec["status"] if rec["status"] in TERMINAL else "KILLED"
            ck = rec.get("checkpoint") or {}
            dropped = (ck.get("siamese.pt") or {}).get("warm_entries_dropped", 0)
            if dropped:
                tags[WARM_DROPPED_TAG] = str(ck["siamese.pt"]["label"])
            run = client.create_run(exps[rec["experiment"]], start_time=rec.get("start_time"),
                                    run_name=rec.get("run_name"))
            rid = run.info.run_id
            new_ids[aid] = rid
            params = [Param(k, str(v)) for k, v in sorted(rec["params"].items())]
            for page in _chunks(params, 100):
                client.log_batch(rid, params=page)
            run_tags = [RunTag(k, str(v)) for k, v in sorted(tags.items())
                        if k != "mlflow.runName"]
            for page in _chunks(run_tags, 100):
                client.log_batch(rid, tags=page)
            for page in _chunks(list(_metrics(rec)), BATCH):
                client.log_batch(rid, metrics=page)
            _log_inputs(client, rid, rec.get("inputs") or [])
            for a in rec.get("artifacts", []):
                src = folder / "artifacts" / aid / a["path"]
                if not a.get("archived"):
                    continue
                if not src.is_file():
                    raise ArchiveError(f"{src}: listed in {aid}.json but missing")
                sub = str(Path(a["path"]).parent)
                client.log_artifact(rid, str(src), None if sub == "." else sub)
            if import_model(client, folder, aid, rid) is not None:
                summary.models.append(aid)
            client.set_terminated(rid, status, end_time=rec.get("end_time"))
            summary.created[aid] = rid
            if ck and checkpoints is not None:
                _import_checkpoint(folder, rec, rid, uri, Path(checkpoints), summary)
    return summary


# --- the command --------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """``gwcnn-store export|import|backfill``: see the module docstring (and
    :mod:`gwcnn_repro.tracking.backfill`)."""
    import argparse

    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    p = argparse.ArgumentParser(prog="gwcnn-store", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write the store's runs and checkpoints into a folder")
    e.add_argument("--out", required=True, help="the archive folder")
    i = sub.add_parser("import", help="make an archive's runs in a store")
    i.add_argument("folder", help="the archive folder")
    for q in (e, i):
        q.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI",
                                                                "sqlite:///mlflow.db"))
        q.add_argument("--checkpoints", default=None,
                       help="the cells' checkpoint folder (<paths.cache_dir>/checkpoints)")
    e.add_argument("--max-artifact-bytes", type=int, default=MAX_ARTIFACT_BYTES)
    b = sub.add_parser("backfill", help="log predictions.csv on the FINISHED GWCNN runs made "
                       "before cells logged it, recomputed from each run's model and checked "
                       "against its metrics (gwcnn_repro/tracking/backfill.py)")
    b.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI",
                                                            "sqlite:///mlflow.db"))
    b.add_argument("--cache-dir", default=os.environ.get("GWCNN_CACHE", ".cache/gwcnn"),
                   help="the caches the runs used (paths.cache_dir; default $GWCNN_CACHE)")
    b.add_argument("--cell", action="append", default=None, help="only this cell (repeatable)")
    b.add_argument("--run", action="append", default=None, help="only this run id (repeatable)")
    b.add_argument("--dry-run", action="store_true",
                   help="recompute and check, log nothing")
    args = p.parse_args(argv)
    if args.cmd == "backfill":
        return _backfill_main(args)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.cmd == "export":
            s = export_store(args.tracking_uri, args.out, args.checkpoints,
                             args.max_artifact_bytes)
            print(f"{s.runs} runs ({s.written} files new or changed), {s.artifacts} artifacts "
                  f"copied, {len(s.artifacts_skipped)} too large, {s.models} models new or "
                  f"changed, checkpoints of "
                  f"{len(s.checkpoints)} unfinished runs, {len(s.checkpoints_removed)} "
                  f"removed (finished); archive {s.bytes / 2**20:.1f} MiB in {args.out}")
            for a in s.artifacts_skipped:
                print(f"  not copied: {a}")
        else:
            s = import_archive(args.folder, args.tracking_uri, args.checkpoints)
            print(f"{len(s.created)} runs imported, {len(s.skipped)} already in the store, "
                  f"{len(s.models)} models logged, {len(s.checkpoints)} checkpoints written "
                  "back")
            for c in s.checkpoints_skipped:
                print(f"  checkpoint not written: {c}")
    except ArchiveError as err:
        print(f"gwcnn-store: {err}")
        return 2
    return 0


def _backfill_main(args) -> int:
    from gwcnn_repro.tracking.backfill import backfill

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    s = backfill(args.tracking_uri, args.cache_dir, cells=args.cell, run_ids=args.run,
                 dry_run=args.dry_run)
    print(f"predictions.csv logged on {len(s.logged)} runs, {len(s.had)} had it, "
          f"{len(s.skipped)} skipped, {len(s.failed)} failed")
    for what, rows in (("logged", s.logged), ("skipped", s.skipped), ("failed", s.failed)):
        for r in rows:
            print(f"  {what}: {r}")
    return 1 if s.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
