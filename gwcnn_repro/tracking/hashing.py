"""The config hash: which settings make two runs the same result.

The hash covers the resolved config minus what cannot change a result: where files live
(``paths``, ``data.root``), tracking, the launcher, the sweep and cell bookkeeping, the profile
namespace (its knobs are already in the groups they feed), and per-job resources (preprocessing
workers, torch threads, progress bars). The Siamese settings count only when D0 is learned.
``data.name`` names the data, so a different data folder needs a different name.
"""

from __future__ import annotations

import copy
import hashlib
import json

#: Bump when the meaning of a hashed setting changes (every result is then redone).
HASH_VERSION = 1

#: Top-level sections that never change a result.
EXCLUDED_SECTIONS = ("paths", "tracking", "hydra", "profile", "cell", "sweep")
#: Keys inside sections that never change a result.
EXCLUDED_KEYS = {
    "data": ("root",),
    "trainer": ("n_jobs", "torch_threads", "progress"),
}


def result_settings(conf: dict) -> dict:
    """The part of a resolved config (plain dict) that determines the result."""
    out = {k: copy.deepcopy(v) for k, v in conf.items() if k not in EXCLUDED_SECTIONS}
    for section, keys in EXCLUDED_KEYS.items():
        for key in keys:
            out.get(section, {}).pop(key, None)
    if out.get("grid", {}).get("kind") != "learned":
        out.pop("metric_learning", None)
    return out


def _digest(payload: dict) -> str:
    text = json.dumps({"hash_version": HASH_VERSION, **payload}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def config_hash(conf: dict) -> str:
    """16 hex digits of the result settings (seed included): one cell x seed."""
    return _digest(result_settings(conf))


def settings_hash(conf: dict) -> str:
    """The same without the seed, and without a cross-validation fold (``data.fold`` when set:
    ModelNet's 5 folds are replicates like seeds): the runs of one cell that a report averages.
    ``data.fold: null`` stays in, so the hashes of the cells without folds are unchanged."""
    s = result_settings(conf)
    s.pop("seed", None)
    if s.get("data", {}).get("fold") is not None:
        s["data"].pop("fold")
    return _digest(s)
