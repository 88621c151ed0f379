"""The run hash: which settings make two runs the same result.

The hash is taken from the typed config (:meth:`CellConfig.result_dict`: every field of every
group, defaults included, minus the resources and the paths, which cannot change a result, and
the settings a cell does not use), so a dataclass default can never change a result without
changing the hash. ``data.name`` names the data, so a different data folder needs a different
name.
"""

from __future__ import annotations

import hashlib
import json

from gwcnn_repro.train.config import CellConfig

#: Bump when the meaning of a hashed setting changes (every result is then redone). 2: the hash
#: is taken from the typed config (runs made before it are not skipped).
HASH_VERSION = 2


def _digest(payload: dict) -> str:
    text = json.dumps({"hash_version": HASH_VERSION, **payload}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def result_settings(cfg: CellConfig) -> dict:
    """The settings that determine the result of one cell x seed, as plain data."""
    return cfg.result_dict()


def config_hash(cfg: CellConfig) -> str:
    """16 hex digits of the result settings (seed included): one cell x seed."""
    return _digest(result_settings(cfg))


def settings_hash(cfg: CellConfig) -> str:
    """The same without the seed and the cross-validation fold (ModelNet's 5 folds are
    replicates like seeds): the runs of one cell that a report averages."""
    s = result_settings(cfg)
    s.pop("seed", None)
    s["data"].pop("fold", None)
    return _digest(s)


def job_hash(cfg: CellConfig, figure: dict | None = None) -> str:
    """The hash a job's run is resumed by: :func:`config_hash` for a table cell; for a figure
    cell, the cell's settings and the figure's (so it never collides with its table cell)."""
    if not figure:
        return config_hash(cfg)
    return _digest({**result_settings(cfg), "figure": figure})
