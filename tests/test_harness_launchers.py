"""The launchers run jobs, not only compose: smoke multiruns through hydra-submitit-launcher's
local executor (the SLURM launcher's code path without a cluster), read back from the store: two
seeds of a SHREC cell, and Table 4's sweep unchanged, one job per cross-validation fold. About
40 s each under load."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_harness_sweep import _children, _gwcnn_run

pytestmark = pytest.mark.slow


def _submitit_multirun(tmp_path, *overrides: str) -> tuple[str, Path]:
    """A smoke multirun through submitit's local executor; the store URI and the sweep dir."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = tmp_path / "sweep"
    p = _gwcnn_run(tmp_path, tmp_path / "cache", "-m", *overrides, "profile=smoke",
                   "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep}",
                   f"tracking.uri={uri}")
    assert p.returncode == 0, p.stdout[-4000:]
    assert "Submitit 'local' sweep output dir" in p.stdout
    return uri, sweep


def test_submitit_local_runs_two_jobs_into_the_store(tmp_path):
    uri, sweep = _submitit_multirun(tmp_path, "cell=split10_distorted", "seed=0,1")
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


def test_table4_sweep_runs_one_submitit_job_per_fold(tmp_path):
    """``experiment=table4`` as a user would send it to SLURM (``hydra/launcher=slurm``), here
    through the local executor: ModelNet40's point clouds (the smoke stand-ins), one job per
    fold, each scored on the official test split, averaged over the folds by the report."""
    from gwcnn_repro.report.tables import collect

    uri, sweep = _submitit_multirun(tmp_path, "experiment=table4", "cell=modelnet40")
    runs = _children(uri)
    assert sorted(r.data.tags["fold"] for r in runs) == ["0", "1"]  # the smoke profile's folds
    assert {r.data.tags["cell"] for r in runs} == {"modelnet40"}
    assert len({r.data.tags["process"] for r in runs}) == 2
    assert len({r.data.tags["settings_hash"] for r in runs}) == 1  # folds are replicates
    for r in runs:
        m = r.data.metrics
        assert m["n_test"] == 6 and m["n_val"] == 6 and 1 <= m["classifier_best_epoch"] <= 20
    cells = collect(uri)
    assert sorted(cells["modelnet40"].folds) == [0, 1]
    assert len(sorted(Path(sweep, ".submitit").glob("*/*_0_log.out"))) == 2
