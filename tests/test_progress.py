"""The paper-size campaign's plan, its sweeps, and its progress page
(gwcnn_repro/report/progress.py, scripts/paper_plan.yaml, scripts/paper_runs.sh)."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gwcnn_repro.report.progress import (
    Job,
    JobShape,
    PlanError,
    collect_progress,
    load_plan,
    render_progress,
    sweep_lines,
    write_progress,
)

REPO = Path(__file__).resolve().parents[1]
CELLS = sorted(p.stem for p in (REPO / "conf" / "cell").glob("*.yaml"))
# issue 18's three, and the D4-augmented grid so that claim 1's two links pair over seeds
THREE_SEEDS = {"split10_learned_paper", "split10_distorted", "split10_baseline",
               "split10_augmented"}


def test_the_campaign_runs_every_cell_once_at_the_issues_seeds_and_folds():
    plan = load_plan()
    assert plan.profile == "paper" and plan.parallel == 2
    jobs = plan.jobs()
    assert len({j.key for j in jobs}) == len(jobs) == sum(len(s.jobs()) for s in plan.sweeps())
    assert sorted({j.cell for j in jobs}) == CELLS
    for cell in CELLS:
        mine = [j for j in jobs if j.cell == cell]
        seeds = {j.seed for j in mine}
        assert seeds == ({0, 1, 2} if cell in THREE_SEEDS else {0}), cell
        folds = {j.fold for j in mine}
        assert folds == ({0, 1, 2, 3, 4} if cell.startswith("modelnet") else {None}), cell
    # Issue 18's order: SHREC'11 Tables 1-2, ModelNet10, Table 3, ModelNet40
    first = {}
    for i, j in enumerate(jobs):
        first.setdefault(j.group, i)
    assert list(first) == [1, 2, 3, 4]
    assert {j.cell for j in jobs if j.group == 3} == {"split10_euclidean", "split10_gc_cf",
                                                      "split10_gc"}
    # fold 0 of each ModelNet cell comes before any other fold of it
    for cell in ("modelnet10", "modelnet10_baseline", "modelnet40", "modelnet40_baseline"):
        order = [j.fold for j in jobs if j.cell == cell]
        assert order[0] == 0
    # only ModelNet40's folds 1-4 are optional ("as many folds as fit, at least one"), last
    assert {(j.cell, j.fold) for j in jobs if j.optional} == {
        (c, f) for c in ("modelnet40", "modelnet40_baseline") for f in (1, 2, 3, 4)}
    assert all(j.optional for j in jobs[-8:])


def test_sweep_lines_are_what_paper_runs_reads():
    plan = load_plan()
    lines = sweep_lines(plan, [2])
    assert lines == ["2\tg2_mn10\tcell=modelnet10_baseline,modelnet10\tseed=0\tdata.fold=0",
                     "2\tg2_mn10_folds\tcell=modelnet10_baseline,modelnet10\tseed=0\t"
                     "data.fold=1,2,3,4"]
    assert len(sweep_lines(plan)) == len(plan.sweeps())
    with pytest.raises(PlanError, match="no group 7"):
        sweep_lines(plan, [7])
    p = subprocess.run([sys.executable, "-m", "gwcnn_repro.report.progress", "sweeps", "3"],
                       capture_output=True, text=True, check=True)
    assert p.stdout.splitlines() == sweep_lines(plan, [3])


GOOD = """profile: p
parallel: 2
groups:
  1:
    - {name: a, cells: [x], seeds: [0]}
"""


@pytest.mark.parametrize("text, message", [
    ("profile: p\nparallel: 2\n", "missing groups"),
    (GOOD.replace("parallel: 2", "parallel: 0"), "parallel must be an integer >= 1"),
    (GOOD.replace("seeds: [0]", "seeds: []"), "seeds: want a non-empty list of integers"),
    (GOOD.replace("seeds: [0]", "seeds: [0], fold: [1]"), "keys must be name, cells, seeds"),
    (GOOD.replace("cells: [x]", "cells: x"), "cells must be a non-empty list"),
    (GOOD + "    - {name: a, cells: [y], seeds: [0]}\n", "sweep name 'a' used twice"),
    (GOOD + "extra: 1\n", "unknown key"),
    (GOOD.replace("seeds: [0]", "seeds: [0], optional: 1"), "optional must be true or false"),
    ("groups: [\n", "not YAML"),
    (GOOD + "price_like: [a]\n", "price_like must map dataset names"),
    (GOOD + "price_like: {a: a}\n", "no self or chain"),
    (GOOD + "price_like: {a: b, b: c}\n", "no self or chain"),
])
def test_a_bad_plan_names_its_file_and_the_problem(tmp_path, text, message):
    path = tmp_path / "plan.yaml"
    path.write_text(text)
    with pytest.raises(PlanError, match=message) as e:
        load_plan(path)
    assert str(path) in str(e.value) and isinstance(e.value, ValueError)


def test_a_missing_plan_is_a_plan_error(tmp_path):
    with pytest.raises(PlanError, match="cannot read the plan"):
        load_plan(tmp_path / "nope.yaml")


# --- the progress page on a hand-made store -------------------------------------------------

PLAN = """profile: p
parallel: 2
groups:
  1:
    - {name: learn, cells: [learned], seeds: [0, 1, 2]}
    - {name: fixed, cells: [fixed, base], seeds: [0]}
  2:
    - {name: more, cells: [broken], seeds: [0]}
"""
SHAPES = {"learned": JobShape("learned", 10, 20, 100, 50),
          "fixed": JobShape("fixed", 0, 20, 100, 50),
          "base": JobShape("none", 0, 20, 100, 50),
          "broken": JobShape("none", 0, 20, 100, 50)}
NOW = 2_000_000_000.0  # the clock of the page


TRAIN_LOSS = "train/siamese_loss_warm"
#: learned/0 (protocol paper): epoch 0 has no training loss; the smallest is 1.5, first at 4
PAPER_TRAIN = [math.nan, 3.0, 2.0, 2.5, 1.5, 1.5, 1.8, 1.6, 1.7, 1.9, 2.0]
#: learned/1 (protocol cold, running, epoch 6): the smallest cold loss 4.9, first at epoch 2
COLD_VAL = [5.0, 5.5, 4.9, 6.0, 4.9, 5.1, 5.2]


def _shape_of(job: Job, profile: str) -> JobShape:
    assert profile == "p"
    return SHAPES[job.cell]


def _store(tmp_path: Path) -> str:
    """Runs of every state the page knows, with hand-chosen times (module docstring's model):

    - learned/0 FINISHED: Siamese epochs 1 (cold) 500 s, 2..10 200 s each (2.0 s a shape-epoch),
      maps_s 300 for 150 solved maps (2.0 s a map), classifier_epoch_s 1.0 (0.01 s an image);
      an older KILLED run of it is ignored;
    - learned/1 resumed (KILLED, then RUNNING again, its end_time the first attempt's),
      heartbeat 10 s old, 6 epochs, epochs 2..6 100..140 s (own pace 1.2 s); an older KILLED
      run of it started before it;
    - learned/2: only a tuned run (data.val_fraction) and a run of another profile: not started;
    - fixed/0 KILLED in its classifier (5 of 20 epochs); base/0 RUNNING, heartbeat 1000 s old
      (it died then: its wall time ends at the heartbeat);
    - broken/0 FAILED.
    """
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    c = MlflowClient(tracking_uri=uri)
    exp = c.create_experiment("gwcnn")

    def run(cell, seed, status, start_s, end_s=None, profile="p", params=(), beat=None,
            metrics=(), history=()):
        tags = {"kind": "cell", "cell": cell, "seed": str(seed), "profile": profile}
        if beat is not None:
            tags["heartbeat"] = f"{beat:.0f}"
        r = c.create_run(exp, start_time=int(start_s * 1000), tags=tags)
        rid = r.info.run_id
        for k, v in params:
            c.log_param(rid, k, v)
        for k, v in metrics:
            c.log_metric(rid, k, v)
        for k, step, v in history:
            c.log_metric(rid, k, v, step=step)
        if status != "RUNNING":
            c.set_terminated(rid, status, end_time=int(end_s * 1000))
        return rid

    sia = [("time/siamese_epoch_s", 0, 50.0), ("time/siamese_epoch_s", 1, 500.0)]
    run("learned", 0, "KILLED", NOW - 9000, NOW - 8000)
    run("learned", 0, "FINISHED", NOW - 7200, NOW - 3600,
        params=[("metric_learning.protocol", "paper"), ("metric_learning.epochs", "10")],
        metrics=[("maps_s", 300.0), ("maps_cached", 0.0), ("classifier_epoch_s", 1.0),
                 ("test_accuracy", 0.9), ("test_map", 0.8), ("gw_initial_s", 9.0),
                 ("siamese_best_epoch", 4.0)],
        history=sia + [("time/siamese_epoch_s", e, 200.0) for e in range(2, 11)]
        + [("time/classifier_epoch_s", e, 1.0) for e in range(1, 21)]
        + [(TRAIN_LOSS, e, v) for e, v in enumerate(PAPER_TRAIN)])
    rid = run("learned", 1, "KILLED", NOW - 3600, NOW - 3000,  # resumed: RUNNING again
              params=[("metric_learning.protocol", "cold"), ("metric_learning.epochs", "10")])
    c.update_run(rid, "RUNNING")
    c.set_tag(rid, "heartbeat", f"{NOW - 10:.0f}")
    for k, step, v in sia + [("time/siamese_epoch_s", e, 100.0 + 10 * (e - 2))
                             for e in range(2, 7)]:
        c.log_metric(rid, k, v, step=step)
    for e, v in enumerate(COLD_VAL):
        c.log_metric(rid, "val/siamese_loss_cold", v, step=e)
        c.log_metric(rid, TRAIN_LOSS, math.nan if e == 0 else 1.0 / (e + 1), step=e)
    run("learned", 1, "KILLED", NOW - 3700, NOW - 3650)
    run("learned", 2, "FINISHED", NOW - 500, NOW - 100, params=[("data.val_fraction", "0.2")],
        metrics=[("test_accuracy", 0.5)])
    run("learned", 2, "FINISHED", NOW - 500, NOW - 100, profile="other",
        metrics=[("test_accuracy", 0.5)])
    run("fixed", 0, "KILLED", NOW - 1000, NOW - 900,
        history=[("time/classifier_epoch_s", e, 1.0) for e in range(1, 6)])
    run("base", 0, "RUNNING", NOW - 2000, beat=NOW - 1000)
    run("broken", 0, "FAILED", NOW - 300, NOW - 200)
    return uri


def test_progress_states_and_estimates_match_a_hand_computed_store(tmp_path):
    plan_path = tmp_path / "plan.yaml"
    plan_path.write_text(PLAN)
    p = collect_progress(_store(tmp_path), load_plan(plan_path), shape_of=_shape_of, now=NOW)
    by = {j.job.label: j for j in p.jobs}
    assert list(by) == ["learned/seed0", "learned/seed1", "learned/seed2", "fixed/seed0",
                        "base/seed0", "broken/seed0"]
    assert {k: j.status for k, j in by.items()} == {
        "learned/seed0": "finished", "learned/seed1": "running",
        "learned/seed2": "not started", "fixed/seed0": "stopped", "base/seed0": "stopped",
        "broken/seed0": "failed"}
    # paces: Siamese the median of 2.0 (seed 0) and 1.2 (seed 1's own); maps 300/150;
    # classifier 1.0 / 100 images (the FINISHED run's; the gw_initial_s fallback is not used)
    assert p.paces.siamese == pytest.approx(1.6) and p.paces.n_siamese == 2
    assert p.paces.cold_map == pytest.approx(2.0) and p.paces.classifier == pytest.approx(0.01)
    left = {k: j.remaining_s for k, j in by.items()}
    assert left["learned/seed0"] == 0
    # 4 epochs x 100 shapes x 1.2 s + 150 maps x 2 s + 20 epochs x 100 images x 0.01 s
    assert left["learned/seed1"] == pytest.approx(480 + 300 + 20)
    # not started: epoch 1 at the first-epoch pace, 9 warm. Epoch 1 took 500 s in both runs,
    # 2.5 x seed 0's next epochs (200 s) and 500 / 120 x seed 1's (100..140 s): the median
    # ratio x the Siamese pace
    first = 1.6 * (2.5 + 500 / 120) / 2
    assert p.paces.first_epoch == pytest.approx(first) and p.paces.n_first == 2
    assert math.isnan(p.paces.validation)  # no cold-protocol run
    seed2 = 100 * first + 9 * 100 * 1.6 + 300 + 20
    assert left["learned/seed2"] == pytest.approx(seed2)
    assert left["fixed/seed0"] == pytest.approx(15 * 100 * 0.01)  # its maps were done
    assert left["base/seed0"] == pytest.approx(20) and left["broken/seed0"] == pytest.approx(20)
    assert p.remaining_s() == pytest.approx(800 + seed2 + 15 + 20 + 20)
    assert by["learned/seed1"].elapsed_s == pytest.approx(3600)  # until now, not its end_time
    assert by["base/seed0"].elapsed_s == pytest.approx(1000)  # start to its last heartbeat
    assert by["fixed/seed0"].elapsed_s == pytest.approx(100)
    assert by["learned/seed1"].done_fraction == pytest.approx(3600 / 4400)
    assert by["learned/seed1"].stage == "Siamese epoch 6 of 10, 120 s per epoch"
    assert by["fixed/seed0"].stage == "classifier epoch 5 of 20"
    assert by["learned/seed0"].stage == "test accuracy 90.0 %, mAP 0.800"
    text = render_progress(p)
    assert "1 finished" in text and "1 running" in text and "2 stopped" in text
    assert f"**{(855 + seed2) / 3600:.1f} job-hours**" in text
    assert f"- first-epoch shape (its maps start cold): {first:.3g} s (median of 2 runs); " \
           f"{first / 1.6:.2f} × a Siamese shape-epoch" in text
    # the lanes' schedule: learned/1 (running, 800 s) holds a lane; the other takes learned/2
    # (seed2 s); fixed, base, broken follow on the first lane at 800, 815, 835 (15, 20, 20 s)
    ends = {j.label: t for j, t in p.finish_times().items()}
    assert ends == pytest.approx({"learned/seed1": 800, "learned/seed2": seed2,
                                  "fixed/seed0": 815, "base/seed0": 835, "broken/seed0": 855})
    assert p.campaign_s() == pytest.approx(seed2)
    assert f"**{seed2 / 3600:.1f} h of campaign time** on 2 lanes" in text
    assert f"## Group 2: 0 of 1 finished, {20 / 3600:.1f} job-hours left, done in " \
           f"{855 / 3600:.1f} h of campaign time" in text
    assert "validation shape-epoch (protocol cold): not measured yet (priced as a cold map's)" \
        in text
    assert "## Group 2: 0 of 1 finished" in text
    assert "without the optional" not in text  # the plan has no optional sweep
    # the sweep "learn" optional: the same schedule, but the required jobs end with broken/0
    plan_path.write_text(PLAN.replace("seeds: [0, 1, 2]}", "seeds: [0, 1, 2], optional: true}"))
    (tmp_path / "again").mkdir()
    q = collect_progress(_store(tmp_path / "again"), load_plan(plan_path), shape_of=_shape_of,
                         now=NOW)
    assert [j.job.label for j in q.jobs if j.job.optional] == [
        "learned/seed0", "learned/seed1", "learned/seed2"]
    assert q.campaign_s() == pytest.approx(seed2)
    assert q.campaign_s(required_only=True) == pytest.approx(855)
    text = render_progress(q)
    assert f"- without the optional sweep (`learn`; run if time allows): " \
           f"**{855 / 3600:.1f} h of campaign time**" in text
    assert "| `learned/seed2` | learn (optional) | not started |" in text


def test_an_unmeasured_unit_is_unknown_not_zero(tmp_path):
    plan_path = tmp_path / "plan.yaml"
    plan_path.write_text(PLAN)
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    MlflowClient(tracking_uri=uri).create_experiment("gwcnn")
    p = collect_progress(uri, load_plan(plan_path), shape_of=_shape_of, now=NOW)
    assert all(j.status == "not started" for j in p.jobs)
    text = render_progress(p)
    assert "**unknown job-hours**" in text and "Siamese shape-epoch: not measured yet" in text
    assert "**unknown h of campaign time**" in text  # not 0: every job's cost is unknown


def _hand_progress(rows):
    """A Progress of hand-set jobs: rows of (cell, status, remaining h, shape), one sweep each
    (cells named opt* are optional), planned in that order on 2 lanes."""
    from gwcnn_repro.report.progress import JobProgress, Paces, Plan, Progress, Sweep

    sweeps = {1: tuple(Sweep(name=c, group=1, cells=(c,), seeds=(0,),
                             optional=c.startswith("opt")) for c, *_ in rows)}
    plan = Plan(path=Path("plan.yaml"), profile="p", parallel=2, groups=sweeps)
    jobs = plan.jobs()
    return Progress(plan, [JobProgress(j, shape, status, None, "", 0.0, h * 3600.0)
                           for j, (_, status, h, shape) in zip(jobs, rows, strict=True)],
                    Paces(math.nan, math.nan, math.nan), NOW)


def test_the_disk_peak_follows_the_lanes_schedule():
    """Hand-computed. Lanes: `run` holds one until 10 h; a, b, c, d then take the first free
    lane: a 0-5 h, b 5-9 h, opt 9-12 h (on the lane b leaves), d 10-11 h (when `run` ends).
    Stores (n_train × a Γ of 1024 × 1000 at 2 bytes and its Schur factor): run 10, a 8, b 20,
    opt 30, d 4
    shapes; c is a baseline (no store). The 'big' cache (10 GB here) is written from a's start."""
    from gwcnn_repro.diskspace import warm_entry_bytes
    from gwcnn_repro.report.progress import disk_peak

    def learned(n_train, dataset="big"):
        return JobShape("learned", 10, 20, n_train, 5, dataset, 100, 1000, 1024)

    g = warm_entry_bytes(1024, 1000)
    rows = [("run", "running", 10.0, learned(10, "old")), ("a", "not started", 5.0, learned(8)),
            ("b", "not started", 4.0, learned(20)),
            ("opt", "not started", 3.0, learned(30)),
            ("d", "not started", 1.0, learned(4)),
            ("c", "not started", 0.5, JobShape("none", 0, 20, 100, 50, "big", 100, 1000, 1024))]
    p = _hand_progress(rows)
    sched = {j.cell: t for j, t in p.schedule().items()}
    h = 3600.0
    assert sched == {"run": (0, 10 * h), "a": (0, 5 * h), "b": (5 * h, 9 * h),
                     "opt": (9 * h, 12 * h), "d": (10 * h, 11 * h), "c": (11 * h, 11.5 * h)}
    caches = {"big": 10e9}
    # Required only: a at 0 h needs 10 GB + 8 Γ; b at 5 h (a has ended) 10 GB + 20 Γ; d at
    # 10 h 10 GB + 4 Γ less run's 10 Γ, freed; c nothing new. The peak is b's.
    peak = disk_peak(p, caches, required_only=True)
    assert peak.job.cell == "b" and peak.beside == () and peak.nbytes == 10e9 + 20 * g
    # Every sweep: opt at 9 h (b ended at 9 h exactly, so not beside it) 10 GB + 30 Γ; d at
    # 10 h beside opt: 10 GB + 34 Γ − 10 Γ = 10 GB + 24 Γ. The peak is opt's.
    peak = disk_peak(p, caches)
    assert peak.job.cell == "opt" and peak.nbytes == 10e9 + 30 * g
    # Give d 12 shapes: at 10 h it is 10 GB + 42 Γ − 10 Γ, beside opt.
    rows[4] = ("d", "not started", 1.0, learned(12))
    peak = disk_peak(_hand_progress(rows), caches)
    assert peak.job.cell == "d" and [k.cell for k in peak.beside] == ["opt"]
    assert peak.nbytes == 10e9 + 32 * g
    # A cost not measured yet: the schedule, hence the peak, is unknown.
    rows[1] = ("a", "not started", math.nan, learned(8))
    assert disk_peak(_hand_progress(rows), caches) is None


def test_the_disk_section_gives_the_peak_against_the_free_space(tmp_path, monkeypatch):
    import collections
    import shutil

    from gwcnn_repro.diskspace import (
        RESERVE_BYTES,
        gamma_bytes,
        shape_entry_bytes,
        warm_entry_bytes,
    )
    from gwcnn_repro.report.progress import disk_lines

    def learned(n_train, dataset="big"):
        return JobShape("learned", 10, 20, n_train, 5, dataset, 10, 1000, 1024)

    rows = [("run", "running", 10.0, learned(10, "old")), ("a", "not started", 5.0, learned(8)),
            ("opt", "not started", 3.0, learned(30))]
    p = _hand_progress(rows)
    # the dataset's 10 shapes, each with its Γ at the grid for a learned job's tSNE plot
    shapes, plot = 10 * shape_entry_bytes(1000), 10 * gamma_bytes(1024, 1000)
    cache = shapes + plot
    g = warm_entry_bytes(1024, 1000)
    required, every = cache + 8 * g, cache + 30 * g  # a at 0 h; opt at 5 h, a has ended
    Usage = collections.namedtuple("Usage", "total used free")
    for free, verdicts in ((required + RESERVE_BYTES - 1, ("**does not fit**",) * 2),
                           (every + RESERVE_BYTES - 1, (": fits.", "**does not fit**")),
                           (every + RESERVE_BYTES, (": fits.", ": fits."))):
        monkeypatch.setattr(shutil, "disk_usage", lambda path, f=free: Usage(f, 0, f))
        text = "\n".join(disk_lines(p, tmp_path))
        req = next(x for x in text.splitlines() if x.startswith("- the required sweeps"))
        all_ = next(x for x in text.splitlines() if x.startswith("- every sweep"))
        assert f"{required / 1e9:.1f} GB, when `a/seed0` starts:" in req and verdicts[0] in req
        assert f"{every / 1e9:.1f} GB, when `opt/seed0` starts:" in all_
        assert verdicts[1] in all_
        # the started dataset is listed, not counted
        assert "| old | 10 | 1000 |" in text and "| yes |" in text
        assert (f"| big | 10 | 1000 | {shapes / 1e9:.1f} GB | {plot / 1e9:.1f} GB | "
                f"{30 * g / 1e9:.1f} GB | no |") in text


def test_write_progress_writes_the_page_and_its_figure(tmp_path):
    plan_path = tmp_path / "plan.yaml"
    plan_path.write_text(PLAN)
    out = write_progress(_store(tmp_path), tmp_path / "rep" / "prog.md", plan_path,
                         shape_of=_shape_of)
    text = out.read_text()
    assert "\n![progress](prog.png)\n" in text
    for png in (out.with_suffix(".png"), out.with_name("prog_siamese.png")):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    # the Siamese curves of the two learned runs, kept epochs by their protocols' rules
    assert "![Siamese curves](prog_siamese.png)" in text
    assert "| `learned/seed0` | paper | 10 of 10 | 4 | 1.500 | -1.1 | 2.000 | 6 |" in text
    assert "| `learned/seed1` (running) | cold | 6 of 10 | 2 | 4.900 | – | 5.200 | 4 |" in text
    assert "the run logged" not in text  # the finished run's siamese_best_epoch agrees


def test_the_kept_epoch_follows_the_protocols_rule_and_flags_a_disagreement():
    from gwcnn_repro.report.curves import TRAIN, VAL_COLD, Curve, curve_lines

    paper = Curve("a", "paper", True, 3, {TRAIN: {1: 2.0, 2: 1.0, 3: 1.0}}, logged_best=3)
    assert paper.kept_epoch() == 2 and paper.kept_loss() == 1.0
    assert "| `a` | paper | 3 of 3 | 2 (the run logged 3) | 1.000 | – | 1.000 | 1 |" in "\n".join(
        curve_lines([paper], None))
    grid = Curve("b", "cold", False, 5, {VAL_COLD: {0: 1.0, 1: 1.5}, TRAIN: {1: 0.5}})
    assert grid.kept_epoch() == 0  # the cold protocol may keep the initial grid
    # An unfinished run is named by the page's status: running unless told (stopped here)
    stopped = Curve("c", "paper", False, 5, {TRAIN: {1: 2.0}}, state="stopped")
    rows = "\n".join(curve_lines([grid, stopped], None))
    assert "| `b` (running) |" in rows and "| `c` (stopped) |" in rows
    untrained = Curve("c", "paper", False, 5, {VAL_COLD: {0: 1.0}})
    assert untrained.kept_epoch() == 0 and math.isnan(untrained.kept_loss())
    assert Curve("d", "cold", False, 5).kept_epoch() is None


# --- scripts/paper_runs.sh: lanes as one queue --------------------------------------------------

SMOKE_PLAN = """profile: smoke
parallel: 2
groups:
  1:
    - {name: s1, cells: [split10_baseline, split16_baseline], seeds: [0]}
  2:
    - {name: s2, cells: [split10_baseline], seeds: [1]}
"""


@pytest.mark.slow
def test_paper_runs_lanes_run_every_job_of_the_plan_once(tmp_path):
    from mlflow import MlflowClient

    plan = tmp_path / "plan.yaml"
    plan.write_text(SMOKE_PLAN)
    store, reports = tmp_path / "store" / "mlflow.db", tmp_path / "reports"
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    archive = tmp_path / "archive"
    env.update(PLAN=str(plan), STORE=str(store), REPORTS=str(reports), ARCHIVE=str(archive),
               GWCNN_CACHE=str(tmp_path / "cache"), MLFLOW_DISABLE_TELEMETRY="true")
    t0 = time.time()
    p = subprocess.run(["bash", str(REPO / "scripts" / "paper_runs.sh")], env=env,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    lane1 = (store.parent / "lane1.log").read_text()
    assert "lane 1, group 1, sweep s1" in lane1 and "lane 1: groups 1 2 done" in lane1
    assert "lane 0: groups 1 2 done" in p.stdout
    c = MlflowClient(tracking_uri=f"sqlite:///{store}")
    runs = c.search_runs([c.get_experiment_by_name("gwcnn").experiment_id],
                         "tags.kind = 'cell'")
    keys = sorted((r.data.tags["cell"], r.data.tags["seed"], r.info.status) for r in runs)
    assert keys == [("split10_baseline", "0", "FINISHED"), ("split10_baseline", "1", "FINISHED"),
                    ("split16_baseline", "0", "FINISHED")]
    # both lanes ran jobs (the queue was shared), and the progress page says all are done
    hosts = {r.data.tags.get("process") for r in runs}
    assert len(hosts) >= 2, hosts
    page = (reports / "smoke_progress.md").read_text()
    assert "3 finished" in page and "**0.0 job-hours**" in page
    assert (reports / "claims.md").exists() and (reports / "table1.md").exists()
    assert time.time() - t0 < 900
    # the campaign's archive holds the store at the end; on a fresh machine (a new store, an
    # empty cache) the same command imports it and reruns nothing
    every = c.search_runs([e.experiment_id for e in c.search_experiments()], "")
    assert len(list((archive / "runs").glob("*.json"))) == len(every) > len(runs)
    store2 = tmp_path / "store2" / "mlflow.db"
    env.update(STORE=str(store2), GWCNN_CACHE=str(tmp_path / "cache2"))
    p = subprocess.run(["bash", str(REPO / "scripts" / "paper_runs.sh")], env=env,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert f"{len(list((archive / 'runs').glob('*.json')))} runs imported" in p.stdout
    c2 = MlflowClient(tracking_uri=f"sqlite:///{store2}")
    runs2 = c2.search_runs([c2.get_experiment_by_name("gwcnn").experiment_id],
                           "tags.kind = 'cell'")
    assert sorted((r.data.tags["cell"], r.data.tags["seed"], r.info.status,
                   r.data.metrics["test_accuracy"]) for r in runs2) == sorted(
        (r.data.tags["cell"], r.data.tags["seed"], r.info.status,
         r.data.metrics["test_accuracy"]) for r in runs)
    assert not (tmp_path / "cache2" / "shapes").exists()  # nothing was rerun


def test_the_tables_say_which_cells_are_under_way_and_where(tmp_path):
    """unfinished_runs on the hand-made store: every started (cell, seed) with no FINISHED run,
    its status and stage from its own settings; the table says "in progress" for such a cell
    (not "not run") and lists where its runs are."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.progress import unfinished_runs
    from gwcnn_repro.report.tables import render_markdown, table_rows

    uri = _store(tmp_path)
    c = MlflowClient(tracking_uri=uri)
    exp = c.get_experiment_by_name("gwcnn").experiment_id
    for cell, key in (("learned", "metric_learning.epochs"), ("fixed", "trainer.epochs")):
        for r in c.search_runs([exp], f"tags.cell = '{cell}'"):
            if r.info.status in ("RUNNING", "KILLED"):
                c.log_param(r.info.run_id, key, "10" if cell == "learned" else "20")
    got = unfinished_runs(uri, "p", now=NOW)
    assert got == {"learned": ["seed 1 running: Siamese epoch 6 of 10"],
                   "fixed": ["seed 0 stopped: classifier epoch 5 of 20"],
                   "base": ["seed 0 stopped: preparing / cold maps"],
                   "broken": ["seed 0 failed: preparing / cold maps"]}
    pending = {"split16_learned": ["seed 0 running: Siamese epoch 3 of 100"]}
    md = render_markdown(1, table_rows(1, {}), {}, pending)
    assert "(`split16_learned`) | 96.6 | 0.96 | in progress | in progress | – | – | 0 |" in md
    assert "(`split10_learned_paper`) | 90.3 | 0.87 | not run | not run |" in md
    assert "- `split16_learned`: seed 0 running: Siamese epoch 3 of 100" in md
    assert "## Not finished yet" not in render_markdown(1, table_rows(1, {}), {})


COLD_PLAN = """profile: p
parallel: 1
groups:
  1:
    - {name: s, cells: [paper, cold], seeds: [0, 1]}
"""
COLD_SHAPES = {"paper": JobShape("learned", 10, 20, 100, 50),
               "cold": JobShape("learned", 10, 20, 100, 50, n_val=20)}


def test_cold_protocol_jobs_pay_their_validation_and_wall_time_is_the_time_attempts_ran(
        tmp_path):
    """The five-unit cost model and the attempts' wall time on a hand-made store:

    - paper/0 FINISHED, resumed once: epoch 1 300 s, epochs 2..10 150 s (1.5 s a shape-epoch,
      its epoch 1 twice its next epochs), 150 maps in 300 s, classifier 1.0 s an epoch; its logged
      wall_s 4000 s (end − start, 9000 s, includes the time it lay stopped);
    - cold/0 RUNNING (heartbeat 10 s old), resumed once, attempts' tags 1000 s and 600.5 s;
      epochs 2..6 250 s: its validation pace (250 − 100 x 1.5) / 20 = 5.0 s; epoch 1 600 s,
      less its validation shapes (20 x 5.0) 500 s, (500 / (250 − 100)) = 10/3 x its next
      epochs; paper/0's epoch 1 is 2 x its next: the first-epoch pace 1.5 x the median of 2 and
      10/3, 4.0 s;
    - paper/1 KILLED after 1000 s, resumed once but its attempt left a two-field tag (no wall
      time): its end − start, marked as including stopped time; no epoch done;
    - cold/1 not started.
    """
    from mlflow import MlflowClient

    plan_path = tmp_path / "plan.yaml"
    plan_path.write_text(COLD_PLAN)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    c = MlflowClient(tracking_uri=uri)
    exp = c.create_experiment("gwcnn")

    def run(cell, seed, start_s, tags, history=(), metrics=()):
        r = c.create_run(exp, start_time=int(start_s * 1000), tags={
            "kind": "cell", "cell": cell, "seed": str(seed), "profile": "p", **tags})
        for k, v in metrics:
            c.log_metric(r.info.run_id, k, v)
        for e, v in history:
            c.log_metric(r.info.run_id, "time/siamese_epoch_s", v, step=e)
        return r.info.run_id

    rid = run("paper", 0, NOW - 10000, {"resume_count": "1"},
              [(1, 300.0)] + [(e, 150.0) for e in range(2, 11)],
              [("maps_s", 300.0), ("maps_cached", 0.0), ("classifier_epoch_s", 1.0),
               ("test_accuracy", 0.9), ("test_map", 0.8), ("wall_s", 4000.0)])
    c.set_terminated(rid, "FINISHED", end_time=int((NOW - 1000) * 1000))
    run("cold", 0, NOW - 5000, {"resume_count": "1", "heartbeat": f"{NOW - 10:.0f}",
                                "usage.attempt0": "900 500 1000",
                                "usage.attempt1": "500 500 600.5"},
        [(1, 600.0)] + [(e, 250.0) for e in range(2, 7)])
    rid = run("paper", 1, NOW - 3000, {"resume_count": "1", "usage.attempt0": "10 10"})
    c.set_terminated(rid, "KILLED", end_time=int((NOW - 2000) * 1000))

    p = collect_progress(uri, load_plan(plan_path), shape_of=lambda j, _: COLD_SHAPES[j.cell],
                         now=NOW)
    by = {j.job.label: j for j in p.jobs}
    assert p.paces.siamese == pytest.approx(1.5) and p.paces.n_siamese == 1  # paper runs only
    assert p.paces.first_epoch == pytest.approx(4.0) and p.paces.n_first == 2
    assert p.paces.validation == pytest.approx(5.0) and p.paces.n_validation == 1
    maps_clf = 150 * 2.0 + 20 * 100 * 0.01
    left = {k: j.remaining_s for k, j in by.items()}
    assert left["cold/seed0"] == pytest.approx(4 * 250 + maps_clf)  # its own epochs
    assert left["paper/seed1"] == pytest.approx(100 * 4.0 + 9 * 100 * 1.5 + maps_clf)
    # epoch 1: 100 first-epoch shapes + 20 validation shapes; 9 x (100 x 1.5 + 20 x 5.0)
    assert left["cold/seed1"] == pytest.approx(100 * 4.0 + 20 * 5.0 + 9 * 250 + maps_clf)
    assert by["paper/seed0"].elapsed_s == pytest.approx(4000)  # not its 9000 s end − start
    assert by["cold/seed0"].elapsed_s == pytest.approx(1600.5)  # its attempts' tags
    assert by["paper/seed1"].elapsed_s == pytest.approx(1000)
    assert [k for k, j in by.items() if j.wall_has_stops] == ["paper/seed1"]
    text = render_progress(p)
    # a learned job stopped before its first Siamese epoch ended says so (not "preparing")
    assert "| `paper/seed1` | s | stopped | Siamese epoch 1 of 10 under way (its maps start " \
           "cold) | 100 / 50 | 0.3 * |" in text
    assert "| `cold/seed0` | s | running | Siamese epoch 6 of 10, 250 s per epoch | 100 / 50 | " \
           "0.4 |" in text
    assert "- validation shape-epoch (protocol cold): 5 s (median of 1 run)" in text


def test_a_first_epoch_run_beside_other_work_is_priced_by_its_ratio_to_its_next_epochs():
    """Epochs 1-6 of run a ran beside other work, three times slower (900 s, then 600 s), its
    later ones at 200 s: epoch 1 is 1.5 x its next epochs, so 1.5 x the Siamese pace (2.0 s),
    3.0 s a shape, not 900 / 100 = 9.0. Run b has NEAR_EPOCHS_MIN - 1 epochs after epoch 1:
    no ratio of its own, and with a's ratio known its epoch 1 alone is not used."""
    from gwcnn_repro.report.progress import NEAR_EPOCHS_MIN, RunState, measure_paces

    def state(epochs: dict[int, float]) -> RunState:
        return RunState("r", "RUNNING", 0, None, None, True, {}, siamese_epoch_s=epochs)

    shape = JobShape("learned", 30, 20, 100, 50)
    a = state({1: 900.0, **{e: 600.0 for e in range(2, 7)}, **{e: 200.0 for e in range(7, 30)}})
    b = state({1: 5000.0, **{e: 300.0 for e in range(2, 1 + NEAR_EPOCHS_MIN)}})
    jobs = [Job(1, "s", "x", seed) for seed in (0, 1)]
    p = measure_paces({jobs[0]: a, jobs[1]: b}, {j: shape for j in jobs})
    assert p.siamese == pytest.approx(2.0) and p.n_siamese == 1  # b has no pace of its own yet
    assert p.first_epoch == pytest.approx(1.5 * 2.0) and p.n_first == 1
    alone = measure_paces({jobs[1]: b}, {jobs[1]: shape})  # no ratio, no pace: its seconds
    assert alone.first_epoch == pytest.approx(50.0) and alone.n_first == 1


def test_the_validation_unit_takes_the_training_part_off_by_the_epochs_own_gw_seconds():
    """Paper run p: epochs of 150 s, 100 s of them GW solves (ratio 1.5), 1.5 s a shape-epoch.
    Cold run c (100 training, 20 validation shapes) ran at another time, its cores less busy:
    epochs of 250 s with 80 s of GW. Its training part is 1.5 x 80 = 120 s, so validation
    (250 - 120) / 20 = 6.5 s a shape; by the paper run's pace it would be (250 - 150) / 20 =
    5.0. Without GW seconds the pace rule stays."""
    from gwcnn_repro.report.progress import RunState, measure_paces

    def state(epoch_s: float, gw_s: float | None) -> RunState:
        eps = range(2, 12)
        return RunState("r", "RUNNING", 0, None, None, True, {},
                        siamese_epoch_s={e: epoch_s for e in eps},
                        siamese_gw_s={} if gw_s is None else {e: gw_s for e in eps})

    jp, jc = Job(1, "s", "p", 0), Job(1, "s", "c", 0)
    shapes = {jp: JobShape("learned", 10, 20, 100, 50),
              jc: JobShape("learned", 10, 20, 100, 50, n_val=20)}
    p = measure_paces({jp: state(150.0, 100.0), jc: state(250.0, 80.0)}, shapes)
    assert p.siamese == pytest.approx(1.5)
    assert p.validation == pytest.approx(6.5) and p.n_validation == 1
    q = measure_paces({jp: state(150.0, None), jc: state(250.0, None)}, shapes)
    assert q.validation == pytest.approx(5.0)


def test_a_runs_pace_is_the_median_of_its_latest_epochs_not_of_a_busy_half_hour():
    """PACE_EPOCHS warm epochs before a run has a pace of its own; then the median of its last
    PACE_WINDOW: five slow epochs (the cores shared with a test suite) do not set it."""
    from gwcnn_repro.report.progress import PACE_EPOCHS, PACE_WINDOW, RunState, run_siamese_pace

    def state(epochs: dict[int, float]) -> RunState:
        return RunState("r", "RUNNING", 0, None, None, True, {}, siamese_epoch_s=epochs)

    assert (PACE_EPOCHS, PACE_WINDOW) == (5, 15)
    early = {0: 1.0, 1: 900.0, **{e: 200.0 for e in range(2, 2 + PACE_EPOCHS - 1)}}
    assert math.isnan(run_siamese_pace(state(early), 100))  # 4 warm epochs: none yet
    epochs = {0: 1.0, 1: 900.0, **{e: 300.0 for e in range(2, 12)},  # the chain's early pace
              **{e: 200.0 for e in range(12, 22)}, **{e: 600.0 for e in range(22, 27)}}
    # the last 15 warm epochs: 10 at 200 s and 5 at 600 s (the last 5 alone would say 6.0)
    assert run_siamese_pace(state(epochs), 100) == pytest.approx(2.0)


def test_a_no_map_job_is_priced_by_the_finished_baselines_not_as_a_cnn(tmp_path):
    """A FINISHED baseline (100 + 50 shapes in 30 s: 0.2 s a shape) prices the other no-map
    jobs by their shapes; before one finished they were priced as 20 CNN epochs."""
    from mlflow import MlflowClient

    plan_path = tmp_path / "plan.yaml"
    plan_path.write_text("profile: p\nparallel: 1\ngroups:\n  1:\n"
                         "    - {name: s, cells: [base, big], seeds: [0]}\n")
    shapes = {"base": JobShape("none", 0, 20, 100, 50), "big": JobShape("none", 0, 20, 900, 100)}
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    c = MlflowClient(tracking_uri=uri)
    exp = c.create_experiment("gwcnn")
    p0 = collect_progress(uri, load_plan(plan_path), shape_of=lambda j, _: shapes[j.cell],
                          now=NOW)
    assert math.isnan(p0.paces.no_map) and math.isnan(p0.remaining_s())  # nothing measured
    r = c.create_run(exp, start_time=int((NOW - 100) * 1000), tags={
        "kind": "cell", "cell": "base", "seed": "0", "profile": "p"})
    for k, v in (("total_s", 30.0), ("classifier_epoch_s", 0.5), ("test_accuracy", 0.7),
                 ("test_map", 0.3)):
        c.log_metric(r.info.run_id, k, v)
    c.set_terminated(r.info.run_id, "FINISHED", end_time=int((NOW - 70) * 1000))
    p = collect_progress(uri, load_plan(plan_path), shape_of=lambda j, _: shapes[j.cell],
                         now=NOW)
    assert p.paces.no_map == pytest.approx(0.2) and p.paces.n_no_map == 1
    big = next(j for j in p.jobs if j.job.cell == "big")
    assert big.remaining_s == pytest.approx(1000 * 0.2)  # not 20 x 900 x 0.005 = 90 s
    assert "- no-map shape (a baseline job): 0.2 s (median of 1 run)" in render_progress(p)


def test_the_running_mean_is_centred_and_cut_at_the_ends():
    from gwcnn_repro.report.curves import running_mean

    assert running_mean([1.0, 2.0, 3.0, 4.0, 5.0], 3) == pytest.approx([1.5, 2, 3, 4, 4.5])
    assert running_mean([2.0], 9) == [2.0]


def test_the_kept_epoch_against_its_trend_in_standard_deviations():
    """Nine epochs at 1.0 and one at 0.1: the running mean of 9 at the dip is 0.9, the dip
    lies 0.8 below it; the deviations' sd (of all ten) is computed here by hand."""
    from gwcnn_repro.report import curves as cv

    v = [1.0] * 4 + [0.1] + [1.0] * 5
    c = cv.Curve("x", "paper", True, 10, {cv.TRAIN: {e + 1: x for e, x in enumerate(v)}})
    assert c.kept_epoch() == 5
    dev = [a - b for a, b in zip(v, cv.running_mean(v), strict=True)]
    assert dev[4] == pytest.approx(0.1 - 0.9)
    sd = math.sqrt(sum(d * d for d in dev) / 9)
    assert c.kept_vs_trend() == pytest.approx(-0.8 / sd)
    assert c.kept_vs_trend() < -2.5


def test_a_run_with_no_loss_yet_has_no_curve(tmp_path):
    """A paper-protocol run that has scored its initial D0 (epoch 0: a time, no loss) only."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.curves import read_curves
    from gwcnn_repro.report.progress import read_run_states

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    c = MlflowClient(tracking_uri=uri)
    exp = c.create_experiment("gwcnn")
    rid = c.create_run(exp, tags={"kind": "cell", "cell": "x", "seed": "0",
                                  "profile": "p"}).info.run_id
    c.log_param(rid, "metric_learning.protocol", "paper")
    c.log_metric(rid, "time/siamese_epoch_s", 1.0, step=0)
    states = read_run_states(uri, "p")
    assert list(states) == [("x", 0, -1)] and states[("x", 0, -1)].siamese_epoch_s == {0: 1.0}
    assert read_curves(uri, [("x/seed0", states[("x", 0, -1)])]) == []
    c.log_metric(rid, "train/siamese_loss_warm", 2.0, step=1)
    (curve,) = read_curves(uri, [("x/seed0", states[("x", 0, -1)])])
    assert curve.kept_epoch() == 1 and not curve.finished


def test_a_learned_run_in_its_first_siamese_epoch_is_not_called_preparing():
    from gwcnn_repro.report.progress import _stage

    assert _stage(0, 100, 0, 200, learned=True) == \
        "Siamese epoch 1 of 100 under way (its maps start cold)"
    assert _stage(0, 100, 0, 200) == "preparing / cold maps"  # a fixed grid's cold maps
    assert _stage(0, None, 0, None, learned=True) == "preparing / cold maps"  # total unknown
    assert _stage(3, 100, 0, 200, learned=True) == "Siamese epoch 3 of 100"


def test_a_narrow_log_axis_labels_every_tick_a_wide_one_only_some():
    """The seed-0 panel stopped after 3 epochs showed no number at all with only 2·10^k and
    5·10^k labelled; 6 epochs in (2.0-4.1) it showed only the 3 with every tick labelled."""
    from gwcnn_repro.report.curves import _tick_label, labelled_mantissas

    assert labelled_mantissas(2.1, 4.5) == (1, 2, 3, 4, 5, 6, 7, 8, 9)  # 3 and 4 inside
    assert labelled_mantissas(0.4, 6.0) == (1, 2, 5)  # 0.5, 1, 2, 5 inside
    assert labelled_mantissas(0.3, 11.0) == (1,)  # 1 and 10 inside
    assert labelled_mantissas(2.1, 3.6) is None  # only the 3 inside: the axis goes linear
    assert labelled_mantissas(1.1, 1.9) is None and labelled_mantissas(0.0, 1.0) is None
    label = _tick_label(labelled_mantissas(2.1, 4.5))
    assert [label(v) for v in (2.0, 3.0, 0.3)] == ["2", "3", "0.3"]
    label = _tick_label((1.0, 2.0, 5.0))
    assert [label(v) for v in (0.2, 3.0, 50.0, 0.0)] == ["0.2", "", "50", ""]


def test_the_trend_legend_names_each_selection_loss_in_its_own_colour():
    from gwcnn_repro.report.curves import STYLE, TRAIN, VAL_COLD, Curve, trend_legend

    paper = Curve("a", "paper", True, 3, {TRAIN: {1: 2.0}})
    cold = Curve("b", "cold", True, 3, {VAL_COLD: {0: 1.0}})
    assert [k for k, _ in trend_legend([paper, paper])] == [TRAIN]
    both = trend_legend([cold, paper, cold])
    assert [k for k, _ in both] == [VAL_COLD, TRAIN]
    assert "validation loss, cold maps" in both[0][1] and "training loss" in both[1][1]
    assert STYLE[VAL_COLD]["color"] != STYLE[TRAIN]["color"]


def test_a_datasets_jobs_are_priced_by_its_own_runs_and_its_first_learned_job_plots(tmp_path):
    """Dataset A's run measured 2.0 s a Siamese shape-epoch, B's 3.0 (the plan's median 2.5):
    B's next job is priced at 3.0, a job of C (no run) at the plan's 2.5. A has a FINISHED
    learned job, so its grid tSNE maps are cached; B's running job is the first to make them
    (its 1,500 shapes sampled down to TSNE_MAX_SHAPES), C's first job makes its 150."""
    from gwcnn_repro.report.progress import (
        Paces,
        Progress,
        RunState,
        _dataset_pace_lines,
        dataset_paces,
        estimate,
        grid_plot_maps,
        measure_paces,
    )
    from gwcnn_repro.train.artifacts import TSNE_MAX_SHAPES

    def state(status: str, epoch_s: float) -> RunState:
        return RunState("r", status, 0, None, None, status == "RUNNING", {},
                        siamese_epoch_s={e: epoch_s for e in range(2, 12)})

    ja, jb0, jb1, jc = (Job(1, "s", "a", 0), Job(1, "s", "b", 0), Job(1, "s", "b", 1),
                        Job(1, "s", "c", 0))
    shapes = {ja: JobShape("learned", 10, 20, 100, 50, dataset="A", n_shapes=150),
              jb0: JobShape("learned", 10, 20, 100, 50, dataset="B", n_shapes=1500),
              jb1: JobShape("learned", 10, 20, 100, 50, dataset="B", n_shapes=1500),
              jc: JobShape("learned", 10, 20, 100, 50, dataset="C")}
    states = {ja: state("FINISHED", 200.0), jb0: state("RUNNING", 300.0)}
    plan = measure_paces(states, shapes)
    assert plan.siamese == pytest.approx(2.5) and plan.n_siamese == 2
    by = dataset_paces(states, shapes, plan)
    assert by["A"].siamese == pytest.approx(2.0) and by["B"].siamese == pytest.approx(3.0)
    assert by["B"].n_siamese == 1 and by["C"] == plan
    assert math.isnan(by["B"].cold_map)  # measured nowhere: still unknown
    assert grid_plot_maps([ja, jb0, jb1, jc], shapes, states) == {
        jb0: TSNE_MAX_SHAPES, jc: 150}
    # a job's price: B's own pace; its plot's maps at the cold-map pace
    priced = Paces(3.0, 1.0, 0.01, 1, 1, 1, first_epoch=4.0, n_first=1)
    base = estimate(jb1, shapes[jb1], None, priced, False, NOW)
    plotting = estimate(jb1, shapes[jb1], None, priced, False, NOW, plot_maps=1000)
    assert base.remaining_s == pytest.approx(100 * 4.0 + 9 * 100 * 3.0 + 150 * 1.0 + 20)
    assert plotting.remaining_s - base.remaining_s == pytest.approx(1000 * 1.0)
    (tmp_path / "plan.yaml").write_text(PLAN)
    lines = _dataset_pace_lines(Progress(load_plan(tmp_path / "plan.yaml"), [], plan, NOW, by))
    assert "- `A`'s jobs, by its own runs: Siamese shape-epoch 2 s (1 run)" in lines
    assert "- `B`'s jobs, by its own runs: Siamese shape-epoch 3 s (1 run)" in lines
    assert not any("`C`" in line for line in lines)  # priced as the plan


def test_a_dataset_without_runs_is_priced_by_its_kin_then_by_the_plan(tmp_path):
    """``price_like: {C: B}``: C has no run, so C's Siamese shape-epoch is B's 3.0 s (not
    the plan's 2.5); B measured no classifier epoch, so C's is the plan's (A's); once C has a
    run of its own, its pace is its own. A kin named by the plan but not on any planned job is
    refused by name."""
    from gwcnn_repro.report.progress import (
        Progress,
        RunState,
        _dataset_pace_lines,
        dataset_paces,
        measure_paces,
    )

    def state(status: str, epoch_s: float, clf: float = 0.0) -> RunState:
        return RunState("r", status, 0, None, None, status == "RUNNING",
                        {"classifier_epoch_s": clf}, siamese_epoch_s={e: epoch_s
                                                                      for e in range(2, 12)})

    ja, jb, jc = Job(1, "s", "a", 0), Job(1, "s", "b", 0), Job(1, "s", "c", 0)
    shapes = {ja: JobShape("learned", 10, 20, 100, 50, dataset="A"),
              jb: JobShape("learned", 10, 20, 100, 50, dataset="B"),
              jc: JobShape("learned", 10, 20, 100, 50, dataset="C")}
    states = {ja: state("FINISHED", 200.0, clf=5.0), jb: state("RUNNING", 300.0)}
    plan = measure_paces(states, shapes)
    assert plan.siamese == pytest.approx(2.5) and plan.classifier == pytest.approx(0.05)
    by = dataset_paces(states, shapes, plan, {"C": "B"})
    assert by["C"].siamese == pytest.approx(3.0) and by["C"].n_siamese == 1
    assert by["C"].classifier == pytest.approx(0.05)  # B has none: the plan's
    assert dataset_paces(states, shapes, plan)["C"] == plan  # without the kin: the plan's
    own = dataset_paces({**states, jc: state("RUNNING", 400.0)}, shapes, plan, {"C": "B"})
    assert own["C"].siamese == pytest.approx(4.0)
    (tmp_path / "plan.yaml").write_text(PLAN + "price_like: {C: B}\n")
    loaded = load_plan(tmp_path / "plan.yaml")
    assert loaded.price_like == {"C": "B"}
    lines = _dataset_pace_lines(Progress(loaded, [], plan, NOW, by))
    assert ("- `C`'s jobs, by its own runs, or by `B`'s where its own have not measured a "
            "unit: Siamese shape-epoch 3 s (1 run)") in lines
    (tmp_path / "bad.yaml").write_text(PLAN + "price_like: {C: Z}\n")
    with pytest.raises(PlanError, match=r"price_like: C -> Z: no planned job is on dataset"):
        collect_progress(f"sqlite:///{tmp_path / 'none.db'}", load_plan(tmp_path / "bad.yaml"),
                         shape_of=lambda j, p: JobShape("learned", 10, 20, 100, 50,
                                                        dataset="C"))



def test_a_datasets_first_job_pays_its_preprocessing_at_the_measured_pace():
    """Dataset B has no run: its first job in plan order prepares its 500 shapes, priced as a
    cold map (1.0 s) until a run logs ``preprocess_prepared``; then at preprocess_s over it
    (A's 300 s for 100 shapes: 3 s). A started dataset prepares nothing more."""
    from gwcnn_repro.report.progress import (
        Paces,
        RunState,
        estimate,
        measure_paces,
        preparing_jobs,
    )

    ja, jb0, jb1 = Job(1, "s", "a", 0), Job(1, "s", "b", 0), Job(1, "s", "b", 1)
    shapes = {ja: JobShape("fixed", 0, 20, 100, 50, dataset="A", n_shapes=150),
              jb0: JobShape("fixed", 0, 20, 100, 50, dataset="B", n_shapes=500),
              jb1: JobShape("fixed", 0, 20, 100, 50, dataset="B", n_shapes=500)}
    done = RunState("r", "FINISHED", 0, None, None, False,
                    {"preprocess_s": 300.0, "preprocess_prepared": 100.0})
    states = {ja: done}
    assert preparing_jobs([ja, jb0, jb1], shapes, states) == {jb0: 500}
    assert preparing_jobs([ja, jb0, jb1], shapes, {**states, jb1: done}) == {}
    assert measure_paces(states, shapes).prepare == pytest.approx(3.0)
    cached = RunState("r", "FINISHED", 0, None, None, False,
                      {"preprocess_s": 5.0, "preprocess_prepared": 0.0})
    assert math.isnan(measure_paces({ja: cached}, shapes).prepare)  # all hits: not a pace
    unmeasured = Paces(3.0, 1.0, 0.01, 1, 1, 1)
    base = estimate(jb0, shapes[jb0], None, unmeasured, False, NOW)
    first = estimate(jb0, shapes[jb0], None, unmeasured, False, NOW, prepare_shapes=500)
    assert first.remaining_s - base.remaining_s == pytest.approx(500 * 1.0)
    measured = Paces(3.0, 1.0, 0.01, 1, 1, 1, prepare=3.0, n_prepare=1)
    first = estimate(jb0, shapes[jb0], None, measured, False, NOW, prepare_shapes=500)
    assert first.remaining_s - base.remaining_s == pytest.approx(500 * 3.0)


def test_the_shapes_missing_from_this_machines_cache_are_paid_by_their_sets_first_open_job():
    """With the cache's counts (``to_prepare``, by ``prepare_set``): a set's first job in plan
    order that has not FINISHED pays what is missing, started or not (a new machine's resume,
    a Euclidean cell's own entries); a set all in the cache costs nothing; a job whose set is
    not counted keeps the started-dataset rule."""
    from gwcnn_repro.report.progress import RunState, preparing_jobs

    j0, j1, j2, je, jx = (Job(1, "s", c, 0) for c in ("a0", "a1", "a2", "eu", "x"))
    geo = '{"dataset": "A", "distance": "geodesic"}'
    eu = '{"dataset": "A", "distance": "euclidean"}'
    shapes = {j0: JobShape("fixed", 0, 20, 100, 50, dataset="A", n_shapes=150,
                           prepare_set=geo),
              j1: JobShape("fixed", 0, 20, 100, 50, dataset="A", n_shapes=150,
                           prepare_set=geo),
              j2: JobShape("fixed", 0, 20, 100, 50, dataset="A", n_shapes=150,
                           prepare_set=geo),
              je: JobShape("fixed", 0, 20, 100, 50, dataset="A", n_shapes=150,
                           prepare_set=eu),
              jx: JobShape("fixed", 0, 20, 100, 50, dataset="X", n_shapes=70)}
    done = RunState("r", "FINISHED", 0, None, None, False, {})
    running = RunState("r", "RUNNING", 0, None, None, False, {})
    jobs = [j0, j1, j2, je, jx]
    # a new machine: j0 finished elsewhere, j1 (running) pays the whole geodesic set
    assert preparing_jobs(jobs, shapes, {j0: done, j1: running}, {geo: 150, eu: 150}) == {
        j1: 150, je: 150, jx: 70}
    # the set partly in the cache: the rest only
    assert preparing_jobs(jobs, shapes, {j0: done}, {geo: 40, eu: 0}) == {j1: 40, jx: 70}
    # all its jobs finished: nobody pays
    assert preparing_jobs(jobs, shapes, dict.fromkeys([j0, j1, j2], done),
                          {geo: 150, eu: 0}) == {jx: 70}


def test_shapes_to_prepare_counts_the_entries_a_pass_would_make(tmp_path):
    """shapes_to_prepare hashes the files for the pass's own keys: every shape on an empty
    cache, none after the pass (a recorded failure counts as done), and a setting the keys
    cover (n_points) starts a new set; a missing file is nothing to prepare."""
    from gwcnn_repro.data import make_synthetic_dataset, prepare_lazy_dataset, shapes_to_prepare

    recs = make_synthetic_dataset(tmp_path / "syn", n_classes=2, n_per_class=2, n_train=1,
                                  n_vertices=200)
    bad = tmp_path / "bad.obj"
    bad.write_text("v 1 2 banana\n")
    missing = tmp_path / "gone.obj"
    recs = [*recs, dataclasses.replace(recs[0], path=str(bad), shape_id="bad"),
            dataclasses.replace(recs[0], path=str(missing), shape_id="gone")]
    kw = {"n_points": 30, "distance": "geodesic", "features": ("gc",),
          "cache_dir": str(tmp_path / "cache")}
    assert shapes_to_prepare(recs, **kw) == len(recs) - 1  # gone.obj cannot be read
    _, skipped = prepare_lazy_dataset(recs, n_jobs=1, progress=False, **kw)
    assert len(skipped) == 2
    assert shapes_to_prepare(recs, **kw) == 0
    assert shapes_to_prepare(recs, **{**kw, "n_points": 31}) == len(recs) - 1
