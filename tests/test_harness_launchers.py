"""The launchers run jobs, not only compose: a 2-job smoke multirun through
hydra-submitit-launcher's local executor (the SLURM launcher's code path without a cluster),
read back from the store. About 40 s under load."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_harness_sweep import _children, _gwcnn_run

pytestmark = pytest.mark.slow


def test_submitit_local_runs_two_jobs_into_the_store(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = tmp_path / "sweep"
    p = _gwcnn_run(tmp_path, tmp_path / "cache", "-m", "cell=split10_distorted", "profile=smoke",
                   "seed=0,1", "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep}",
                   f"tracking.uri={uri}")
    assert p.returncode == 0, p.stdout[-4000:]
    assert "Submitit 'local' sweep output dir" in p.stdout
    runs = _children(uri)
    assert sorted(r.data.tags["seed"] for r in runs) == ["0", "1"]
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert {r.data.tags["cell"] for r in runs} == {"split10_distorted"}
    assert len({r.data.tags["config_hash"] for r in runs}) == 2
    for r in runs:
        assert 0 <= r.data.metrics["test_accuracy"] <= 1 and r.data.metrics["n_test"] == 6
    # each job ran in a submitit process of its own, not in the launching one
    procs = {r.data.tags["process"] for r in runs}
    assert len(procs) == 2
    logs = sorted(Path(sweep, ".submitit").glob("*/*_0_log.out"))
    assert len(logs) == 2
    assert all(Path(sweep, str(k), "metrics.json").is_file() for k in (0, 1))
