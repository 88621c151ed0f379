"""gwcnn-report --compare: one cell under two values of a setting, the paired difference and
its 95 % t-interval checked against a hand computation, on a small synthetic store."""

from __future__ import annotations

import math

import pytest

from gwcnn_repro.report.compare import (
    T975,
    collect_groups,
    paired_difference,
    render_comparison,
)
from gwcnn_repro.report.tables import solver_form


def test_paired_difference_by_hand():
    a = {0: 0.90, 1: 0.88, 2: 0.86}
    b = {0: 0.91, 1: 0.86, 2: 0.87, 3: 0.5}  # seed 3 has no partner: left out
    d, half, n = paired_difference(a, b)
    diffs = [0.01, -0.02, 0.01]
    m = sum(diffs) / 3
    sd = math.sqrt(sum((x - m) ** 2 for x in diffs) / 2)
    assert n == 3 and d == pytest.approx(m)
    assert half == pytest.approx(4.303 * sd / math.sqrt(3))
    assert T975[2] == 4.303  # scipy.stats.t.ppf(0.975, 2) = 4.3027


def test_solver_form_names_the_products():
    assert solver_form({}) == "exact GW products (dense D and D0)"
    assert "D factored (rank auto, tolerance 0.005)" in solver_form({"solver.d_rank": "auto"})
    assert "fixed D0 factored (rank 32)" in solver_form({"solver.d0_rank": "32"})
    assert solver_form({"model.kind": "histogram", "solver.d_rank": "auto"}) == (
        "no GW map (the solver settings are not used)")


def test_compare_groups_runs_by_the_logged_setting(tmp_path):
    import time

    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store

    uri = f"sqlite:///{tmp_path}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    values = {None: [0.90, 0.88, 0.86], "auto": [0.91, 0.86, 0.87]}
    for rank, accs in values.items():
        for seed, acc in enumerate(accs):
            run = client.create_run(exp, tags={"kind": "cell", "cell": "c", "seed": str(seed),
                                               "git_commit": "abc"})
            rid = run.info.run_id
            if rank is not None:  # a dense run does not log the key (its default)
                client.log_param(rid, "solver.d_rank", rank)
            client.log_metric(rid, "test_accuracy", acc)
            client.log_metric(rid, "test_map", acc - 0.1)
            time.sleep(0.01)
            client.set_terminated(rid, "FINISHED")
    groups = collect_groups(uri, "c", "solver.d_rank")
    assert [g.value for g in groups] == ["None", "auto"]  # the default first
    assert groups[1].accuracy == {0: 0.91, 1: 0.86, 2: 0.87}
    text = render_comparison("c", "solver.d_rank", groups)
    d, half, _ = paired_difference(groups[0].accuracy, groups[1].accuracy)
    assert f"{100 * d:+.1f} ± {100 * half:.1f}" in text
    assert "| `None` | [0, 1, 2] | 88.0 ± 2.0 |" in text
