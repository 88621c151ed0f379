"""The resume sweeper's memo of job hashes (issue 16: a rerun of a finished sweep is cheap).

A memoised hash is only valid while everything the composed config depends on is unchanged;
these tests change each input in turn and check the digest moves with it, and that a memo hit
gives the hash that composing would.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import gwcnn_repro.cli.run  # noqa: F401  (registers the schema nodes, as gwcnn-run does)
from gwcnn_repro.cli.resume import HashMemo, config_digest, job_config
from gwcnn_repro.tracking import job_hash
from gwcnn_repro.train.config import CellConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
OVERRIDES = ["cell=split10_distorted", "profile=smoke", "seed=1"]


def _compose(conf_dir: Path, overrides=OVERRIDES):
    with initialize_config_dir(str(conf_dir), version_base=None):
        return compose("config", overrides=[*overrides, "paths.output_dir=unused"],
                       return_hydra_config=True)


@pytest.fixture
def conf_copy(tmp_path) -> Path:
    dst = tmp_path / "conf"
    shutil.copytree(CONF, dst)
    return dst


def test_digest_is_stable_and_moves_with_a_config_file(conf_copy):
    d1 = _digest(_compose(conf_copy))
    assert _digest(_compose(conf_copy)) == d1
    f = conf_copy / "profile" / "smoke.yaml"
    f.write_text(f.read_text() + "\n# a comment changes the bytes, so the digest\n")
    assert _digest(_compose(conf_copy)) != d1


def test_digest_moves_with_the_gwcnn_environment(conf_copy, monkeypatch):
    d1 = _digest(_compose(conf_copy))
    monkeypatch.setenv("GWCNN_SOMETHING", "x")
    assert _digest(_compose(conf_copy)) != d1


def _digest(cfg) -> str:
    return config_digest(cfg.hydra.runtime.config_sources)


def _hash(cfg) -> str:
    d = OmegaConf.to_container(cfg, resolve=False)
    d.pop("hydra")
    return job_hash(CellConfig.from_dict(OmegaConf.to_container(OmegaConf.create(d),
                                                                resolve=True)))


def test_memo_hit_is_the_composed_hash_and_survives_a_reload(conf_copy, tmp_path):
    cfg = _compose(conf_copy)
    h = _hash(cfg)
    path = tmp_path / "memo.json"
    memo = HashMemo(path, _digest(cfg))
    assert memo.get(OVERRIDES) is None
    memo.put(OVERRIDES, h)
    memo.save()
    back = HashMemo(path, _digest(cfg))
    assert back.get(OVERRIDES) == h
    assert back.get([*OVERRIDES[:-1], "seed=2"]) is None  # other overrides: a miss
    assert HashMemo(path, "another digest").get(OVERRIDES) is None  # another config: a miss


def test_job_config_composes_what_the_job_hashes(conf_copy):
    """The sweeper's compose-ahead (job_config) gives the hash the job computes for itself."""
    from hydra.core.global_hydra import GlobalHydra

    with initialize_config_dir(str(conf_copy), version_base=None):
        sweep = compose("config", overrides=["profile=smoke"], return_hydra_config=True)
        loader = GlobalHydra.instance().config_loader()
        conf = job_config(loader, sweep, OVERRIDES)
    assert job_hash(CellConfig.from_dict(conf)) == _hash(_compose(conf_copy))


def test_a_corrupt_memo_file_is_an_empty_memo(tmp_path):
    path = tmp_path / "memo.json"
    path.write_text("{not json")
    memo = HashMemo(path, "d")
    assert memo.get(["x=1"]) is None
    memo.put(["x=1"], "h")
    memo.save()
    assert HashMemo(path, "d").get(["x=1"]) == "h"
