"""Which jobs of a sweep are left to run: their run hash is not FINISHED in the store.

Used by the ``resume`` sweeper (``hydra_plugins/gwcnn_resume_sweeper``) before it launches a
batch. Each job's config is composed here, in the launching process, as the launcher would
compose it, and hashed from the typed config exactly as the job hashes itself
(:func:`gwcnn_repro.tracking.job_hash`); one query lists the FINISHED hashes of the store.

Composing costs about 0.5 s a job (Hydra's defaults tree), which made a rerun of a finished
smoke sweep a third of its first run. So each job's hash is memoised (:class:`HashMemo`, a JSON
file in the cache root) under a digest of everything its composed config is a function of: the
config files of every ``file://`` source, the code that defines the schema nodes and the hash,
the ``GWCNN_*`` environment, Hydra's and OmegaConf's versions, and the job's overrides. Any
change to one of them is a miss, and a miss composes as before. Each job records its own hash
as it starts (:func:`remember_job_hash`), so even the first rerun after a sweep composes
nothing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

#: ``paths.output_dir`` interpolates Hydra's job runtime, which a composed-ahead config has not
#: got yet; it never enters the hash, so any value does.
_NO_OUTPUT = "paths.output_dir=unused"


def job_config(config_loader, sweep_config: DictConfig, overrides: Sequence[str]) -> dict:
    """One job's composed config, resolved, without the ``hydra`` node."""
    cfg = config_loader.load_sweep_config(sweep_config, [*overrides, _NO_OUTPUT])
    conf = OmegaConf.to_container(cfg, resolve=False)
    conf.pop("hydra", None)
    return OmegaConf.to_container(OmegaConf.create(conf), resolve=True)


#: Modules whose source decides a composed config's schema or its hash.
_HASH_CODE = ("gwcnn_repro.config", "gwcnn_repro.train.config", "gwcnn_repro.gw.settings",
              "gwcnn_repro.tracking.hashing", "gwcnn_repro.cli.schema", "gwcnn_repro.cli.resume")
#: Entries kept in the memo file (the newest; an evicted job is composed again, nothing else).
MEMO_ENTRIES = 20000


def config_digest(config_sources) -> str:
    """A digest of everything but the overrides that a job's composed config depends on.

    Args:
        config_sources: Hydra's ``hydra.runtime.config_sources`` (the same list in the
            launching process and in each job)."""
    import importlib

    import hydra
    import omegaconf

    h = hashlib.sha256(f"hydra {hydra.__version__} omegaconf {omegaconf.__version__}".encode())
    for src in config_sources:
        if src.schema != "file":
            h.update(f"{src.schema}://{src.path}".encode())
            continue
        root = Path(str(src.path))
        for f in sorted(root.rglob("*")):
            if f.is_file() and f.suffix in (".yaml", ".yml"):
                h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    for name in _HASH_CODE:
        h.update(Path(importlib.import_module(name).__file__).read_bytes())
    env = sorted((k, v) for k, v in os.environ.items() if k.startswith("GWCNN_"))
    h.update(json.dumps(env).encode())
    return h.hexdigest()


class HashMemo:
    """Job hashes memoised by (config digest, overrides), in ``<cache>/job_hashes.json``.

    Concurrent sweeps may each write the file (atomically); one may lose the other's new
    entries, which costs a compose on the next rerun and nothing else."""

    def __init__(self, path: Path, digest: str) -> None:
        self.path, self.digest, self.new = path, digest, {}
        try:
            self.entries = json.loads(path.read_text())
        except (OSError, ValueError):
            self.entries = {}

    def key(self, overrides: Sequence[str]) -> str:
        return hashlib.sha256(json.dumps([self.digest, list(overrides)]).encode()).hexdigest()

    def get(self, overrides: Sequence[str]) -> str | None:
        return self.entries.get(self.key(overrides))

    def put(self, overrides: Sequence[str], job_hash: str) -> None:
        self.new[self.key(overrides)] = job_hash

    def save(self) -> None:
        """Merge the new entries into the file (re-read under its lock: parallel jobs write)."""
        if not self.new:
            return
        from gwcnn_repro.atomic import atomic_write
        from gwcnn_repro.tracking.store import file_lock

        with file_lock(self.path.with_name(self.path.name + ".lock")):
            try:
                entries = {**json.loads(self.path.read_text()), **self.new}
            except (OSError, ValueError):
                entries = {**self.entries, **self.new}
            entries = dict(list(entries.items())[-MEMO_ENTRIES:])
            text = json.dumps(entries).encode()
            atomic_write(self.path, lambda f: f.write(text), prefix=".job_hashes.")


def memo_path(cache_dir: str | os.PathLike) -> Path:
    return Path(cache_dir) / "job_hashes.json"


def remember_job_hash(cache_dir: str | os.PathLike, config_sources, overrides: Sequence[str],
                      job_hash: str) -> None:
    """Record a job's own hash under its overrides (called by the job; never fails it)."""
    try:
        memo = HashMemo(memo_path(cache_dir), config_digest(config_sources))
        memo.put(list(overrides), job_hash)
        memo.save()
    except OSError as e:  # a read-only cache: the next rerun composes, nothing else
        log.warning("could not record the job hash in %s: %s", memo_path(cache_dir), e)


def finished_hashes(uri: str, experiment: str) -> set[str]:
    """The ``config_hash`` tags of every FINISHED run of the experiment (one query)."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return set()
    runs = search_all(client, exp.experiment_id, "attributes.status = 'FINISHED'")
    return {r.data.tags["config_hash"] for r in runs if "config_hash" in r.data.tags}


def pending_jobs(config_loader, sweep_config: DictConfig,
                 batch: Sequence[Sequence[str]]) -> list[Sequence[str]]:
    """The jobs of ``batch`` whose run hash is not FINISHED (all of them when a job's config
    does not build: the job itself then reports the error)."""
    from gwcnn_repro.errors import SettingError
    from gwcnn_repro.tracking import job_hash
    from gwcnn_repro.train.config import CellConfig

    t0 = time.perf_counter()
    tr = sweep_config.tracking
    done = finished_hashes(str(tr.uri), str(tr.experiment))
    if not done:
        return list(batch)
    memo = HashMemo(memo_path(str(sweep_config.paths.cache_dir)),
                    config_digest(sweep_config.hydra.runtime.config_sources))
    left, hits = [], 0
    for overrides in batch:
        h = memo.get(overrides)
        if h is None:
            try:
                conf = job_config(config_loader, sweep_config, overrides)
                h = job_hash(CellConfig.from_dict(conf), conf.get("figure"))
            except SettingError:
                left.append(overrides)
                continue
            memo.put(overrides, h)
        else:
            hits += 1
        if h not in done:
            left.append(overrides)
    memo.save()
    log.info("resume: %d of %d jobs already FINISHED in %s, %d to launch (checked in %.1f s, "
             "%d hashes memoised)", len(batch) - len(left), len(batch), tr.uri, len(left),
             time.perf_counter() - t0, hits)
    return left
