"""The claims report (issue 18): intervals and verdicts against hand computations, the chained
claims' combination, the runs it reads (one profile, the claims' data), the compute per table,
and ``gwcnn-report --claims`` on a small synthetic MLflow store."""

from __future__ import annotations

import itertools
import math
import sys

import pytest

from gwcnn_repro.report import claims as cl
from gwcnn_repro.report.compare import T975

HOUR_MS = 3_600_000
_clock = itertools.count(1)


def _run(client, exp, cell: str, seed: int, acc: float, mp: float = 0.8, *,
         profile: str = "paper", fold: int | None = None, data: tuple[str, str] | None = None,
         metrics: dict | None = None, hours: float = 1.0) -> None:
    """A FINISHED cell run; ``hours`` of wall time, ending after every run made before it."""
    end = next(_clock) * 100 * HOUR_MS
    name, dataset = data or cl.cell_data(cell, profile)
    tags = {"kind": "cell", "cell": cell, "seed": str(seed), "profile": profile,
            "settings_hash": f"h-{cell}-{profile}-{name}", "git_commit": "abc123"}
    if fold is not None:
        tags["fold"] = str(fold)
    rid = client.create_run(exp, start_time=int(end - hours * HOUR_MS), tags=tags).info.run_id
    for k, v in {"data.name": name, "data.dataset": dataset, "resources.device": "cpu",
                 "data.n_points": "1000", "resources.torch_threads": "2"}.items():
        client.log_param(rid, k, v)
    for k, v in {"test_accuracy": acc, "test_map": mp, **(metrics or {})}.items():
        client.log_metric(rid, k, v)
    client.set_terminated(rid, "FINISHED", end_time=end)


ACC = {  # per seed 0, 1, 2
    "split10_learned_paper": [0.91, 0.92, 0.93],
    "split10_distorted": [0.90, 0.90, 0.90],
    "split10_augmented": [0.84, 0.84, 0.83],
    "split10_learned": [0.85, 0.86, 0.87],
    "split10_euclidean": [0.96, 0.98, 1.00],  # Table 3's cells against split10_learned_paper
    "split10_gc_cf": [0.86, 0.86, 0.86],
    "split10_gc": [0.91, 0.91, 0.92],
}
GW_INITIAL = [1.5, 1.6, 1.7]  # s per shape, the distorted cell's runs
MN10_MAP = [0.72, 0.73, 0.74, 0.75, 0.76]  # per fold


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store

    uri = f"sqlite:///{tmp_path_factory.mktemp('claims')}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    for seed in range(3):  # another profile, made first: never read by a paper report
        _run(client, exp, "split10_distorted", seed, 0.10, profile="fast")
    for cell, accs in ACC.items():
        for seed, acc in enumerate(accs):
            m = {"cpu_s": 7200.0, "peak_rss_mb": 1024.0 * (1 + seed)}
            if cell == "split10_distorted":
                m["gw_initial_s"] = GW_INITIAL[seed]
            _run(client, exp, cell, seed, acc, metrics=m)
    _run(client, exp, "split16_learned", 0, 0.97, 0.93)  # one run: no interval
    for fold, mp in enumerate(MN10_MAP):
        _run(client, exp, "modelnet10", 0, 0.8, mp, fold=fold, hours=2.0)
    # another dataset under a paper cell's name, ending last: never read either
    _run(client, exp, "split10_distorted", 0, 0.10, data=("folder:/x", "folder"))
    return uri


@pytest.fixture(scope="module")
def results(store):
    runs = cl.select_runs(cl.read_runs(store), "paper")
    return runs, {c.number: [cl.evaluate_link(lk, runs, "paper") for lk in c.links]
                  for c in cl.paper_claims()}


def _t_interval(diffs: list[float]) -> tuple[float, float]:
    n = len(diffs)
    m = sum(diffs) / n
    sd = math.sqrt(sum((d - m) ** 2 for d in diffs) / (n - 1))
    half = T975[n - 1] * sd / math.sqrt(n)
    return m - half, m + half


def test_the_hand_computed_paired_case_is_inconclusive(results):
    """Differences 1, 2, 3 points: mean 2, sd 1, t(0.975, 2) = 4.303, half-width
    4.303 / sqrt(3) = 2.484, interval (-0.48, 4.48): it holds 0."""
    r = results[1]["1"][0]
    assert r.link.text == "learned (paper's protocol) − distorted" and r.method == "paired t"
    assert (r.n, r.n_a, r.n_b) == (3, 3, 3)
    assert r.diff == pytest.approx(2.0)
    assert (r.lo, r.hi) == pytest.approx((2 - 4.303 / math.sqrt(3), 2 + 4.303 / math.sqrt(3)))
    assert r.lo == pytest.approx(-0.484, abs=1e-3) and r.hi == pytest.approx(4.484, abs=1e-3)
    assert r.verdict == cl.INCONCLUSIVE
    assert r.ours_a == pytest.approx(92.0) and r.ours_b == pytest.approx(90.0)


def test_reproduced_and_not_reproduced_links_and_their_chains(results):
    _, res = results
    aug = res["1"][1]  # distorted − augmented: 6, 6, 7 points
    assert (aug.lo, aug.hi) == pytest.approx(_t_interval([6, 6, 7]))
    assert aug.lo > 0 and aug.verdict == cl.REPRODUCED
    geo = res["2"][0]  # geodesic − Euclidean: -5, -6, -7: entirely below 0
    assert (geo.lo, geo.hi) == pytest.approx((-6 - 4.303 / math.sqrt(3), -6 + 4.303 / math.sqrt(3)))
    assert geo.hi < 0 and geo.verdict == cl.NOT_REPRODUCED
    wks, cf = res["3"]  # 5, 6, 7 then -5, -5, -6
    assert (wks.verdict, cf.verdict) == (cl.REPRODUCED, cl.NOT_REPRODUCED)
    verdicts = {n: cl.combine(r.verdict for r in rs) for n, rs in res.items()}
    assert verdicts["1"] == cl.INCONCLUSIVE  # inconclusive + reproduced
    assert verdicts["1b"] == cl.NOT_REPRODUCED  # ours − distorted: -5, -4, -3
    assert verdicts["2"] == verdicts["3"] == cl.NOT_REPRODUCED  # one link not: the chain not


def test_one_sample_links_against_the_papers_figures(results):
    _, res = results
    acc16, map16 = res["4"]  # one run of split16_learned: no interval
    assert (acc16.n, acc16.method, acc16.verdict) == (1, "–", cl.INCONCLUSIVE)
    assert cl.runs_col(acc16) == "1 run"
    assert acc16.diff == pytest.approx(97.0 - 96.6) and map16.diff == pytest.approx(0.93 - 0.72)
    mn10, mn40 = res["5"]  # ModelNet10 folds against GI's 0.75, claimed above -0.05
    assert mn10.method == "one-sample t" and mn10.n == 5
    assert (mn10.lo, mn10.hi) == pytest.approx(_t_interval([m - 0.75 for m in MN10_MAP]))
    assert mn10.lo > -cl.COMPETITIVE_MAP and mn10.verdict == cl.REPRODUCED
    assert (mn40.n_a, mn40.verdict) == (0, cl.INCONCLUSIVE)  # not run
    assert cl.combine(r.verdict for r in res["5"]) == cl.INCONCLUSIVE


def test_timings_are_tested_against_about_the_papers_at_profile_paper_only(results):
    runs, res = results
    initial = res["6"][0]  # 1.5, 1.6, 1.7 s against "about 1 s": below 2 x 1 s
    assert initial.link.threshold == pytest.approx((cl.ABOUT_FACTOR - 1) * 1.0)
    assert (initial.lo, initial.hi) == pytest.approx(_t_interval([0.5, 0.6, 0.7]))
    assert initial.verdict == cl.REPRODUCED
    assert all(r.verdict == cl.INCONCLUSIVE for r in res["6"][1:])  # not logged
    fast = cl.evaluate_link(initial.link, runs, "fast")
    assert fast.verdict == cl.INCONCLUSIVE and "profile paper only" in fast.method


def test_only_the_profiles_runs_on_the_claims_data_are_read(results):
    runs, _ = results
    distorted = runs["split10_distorted"]
    assert [r.seed for r in distorted] == [0, 1, 2]
    assert [r.metrics["test_accuracy"] for r in distorted] == ACC["split10_distorted"]
    assert {r.params["data.name"] for rs in runs.values() for r in rs} <= {"shrec", "modelnet10"}
    assert [r.fold for r in runs["modelnet10"]] == [0, 1, 2, 3, 4]


def test_another_profile_is_its_own_report(store):
    runs = cl.select_runs(cl.read_runs(store), "fast")
    assert list(runs) == ["split10_distorted"]
    assert [r.metrics["test_accuracy"] for r in runs["split10_distorted"]] == [0.1] * 3
    # the latest run is the other dataset's, of profile paper: the default profile
    assert cl.latest_profile(cl.read_runs(store)) == "paper"


def test_unpaired_runs_get_a_seeded_percentile_bootstrap():
    def runs_of(cell, seeds, accs):
        return [cl.Run(cell, s, -1, {"test_accuracy": a}, {}, {}, 0, 1)
                for s, a in zip(seeds, accs, strict=True)]

    runs = {"split10_learned_paper": runs_of("split10_learned_paper", [0, 1, 2],
                                             [0.90, 0.92, 0.94]),
            "split10_euclidean": runs_of("split10_euclidean", [3, 4], [0.85, 0.86])}
    link = next(c for c in cl.paper_claims() if c.number == "2").links[0]  # geodesic − Eucl.
    r = cl.evaluate_link(link, runs)
    assert r.method == "bootstrap (unpaired)" and (r.n, r.n_a, r.n_b) == (2, 3, 2)
    assert r.diff == pytest.approx(92.0 - 85.5)
    # every resampled difference of means lies between the extreme ones: 90 - 86 and 94 - 85
    assert 4.0 - 1e-9 <= r.lo < r.diff < r.hi <= 9.0 + 1e-9
    assert r.verdict == cl.REPRODUCED
    assert cl.evaluate_link(link, runs).lo == r.lo  # the fixed seed: the same digits again
    d, lo, hi = cl.bootstrap_difference([1.0, 1.0], [0.0, 0.0])
    assert (d, lo, hi) == (1.0, 1.0, 1.0)


def test_verdict_and_combination_rules():
    assert cl.verdict(0.1, 2.0, 0.0, 1, 3) == cl.REPRODUCED
    assert cl.verdict(-2.0, -0.1, 0.0, 1, 3) == cl.NOT_REPRODUCED
    assert cl.verdict(-0.1, 2.0, 0.0, 1, 3) == cl.INCONCLUSIVE
    assert cl.verdict(0.1, 2.0, 0.0, 1, 1) == cl.INCONCLUSIVE  # fewer than 2 runs
    assert cl.verdict(0.2, 0.5, 1.0, -1, 3) == cl.REPRODUCED  # below the threshold claimed
    assert cl.verdict(1.2, 1.5, 1.0, -1, 3) == cl.NOT_REPRODUCED
    assert cl.combine([cl.REPRODUCED] * 2) == cl.REPRODUCED
    assert cl.combine([cl.REPRODUCED, cl.NOT_REPRODUCED, cl.INCONCLUSIVE]) == cl.NOT_REPRODUCED
    assert cl.combine([cl.REPRODUCED, cl.INCONCLUSIVE]) == cl.INCONCLUSIVE
    assert cl.combine([]) == cl.INCONCLUSIVE


def test_compute_per_table(results):
    runs, _ = results
    by = {c.label: c for c in cl.compute_used(runs)}
    t2 = by["Table 2"]  # learned x2, distorted, augmented: 3 runs each, 1 h and 2 CPU-h each
    assert (t2.runs, t2.measured) == (12, 12)
    assert t2.wall_h == pytest.approx(12.0) and t2.core_h == pytest.approx(24.0)
    assert t2.peak_gib == pytest.approx(3.0)
    t4 = by["Table 4"]  # 5 folds without cpu_s: 2 h x 2 torch threads each
    assert (t4.runs, t4.measured, t4.peak_gib) == (5, 0, None)
    assert t4.wall_h == pytest.approx(10.0) and t4.core_h == pytest.approx(20.0)
    assert by["all tables (each run once)"].runs == 7 * 3 + 1 + 5
    assert "25 h" in t4.paper
    assert t2.last_attempt_only == 0


def test_compute_flags_a_resumed_run_that_counted_its_last_attempt_only():
    runs = {"split10_distorted": [
        cl.Run("split10_distorted", 0, -1, {"cpu_s": 3600.0}, {}, {"resume_count": "1"},
               0, 3_600_000),  # made before usage tags: its last attempt only
        cl.Run("split10_distorted", 1, -1, {"cpu_s": 7200.0}, {},
               {"resume_count": "1", "usage.attempt0": "3000 900"}, 0, 3_600_000)]}
    (t2,) = [c for c in cl.compute_used(runs) if c.label == "Table 2"]
    assert (t2.runs, t2.measured, t2.last_attempt_only) == (2, 2, 1)
    assert t2.core_h == pytest.approx(3.0)
    # both resumed without wall_s: their wall time includes the time they lay stopped
    assert "| Table 2 | 2 | 2.00 (2 with stopped time) | 3.00 | 2 / 2, 1 last attempt only |" \
        in "\n".join(cl._compute_table(runs))


@pytest.mark.parametrize("profile", ["paper", "smoke"])
def test_each_cell_s_claim_data_is_what_its_config_reads(profile):
    """cell_data names the data.name / data.dataset the composed cell config logs: a run of a
    table's cell whose data differ is not that cell's (the ModelNet baselines read modelnet10
    and modelnet40: their runs were once left out of the compute table)."""
    from gwcnn_repro.cli.prepare import cell_config
    from gwcnn_repro.report.paper import ROWS

    for cell in sorted({r.cell for r in ROWS}):
        _, cfg = cell_config([f"cell={cell}", f"profile={profile}"], jobs=1, threads=1,
                             progress=False)
        assert cl.cell_data(cell, profile) == (cfg.data.name, cfg.data.dataset), cell


def test_compute_counts_the_time_runs_ran_not_the_time_they_lay_stopped():
    """wall_s (the attempts' wall times) where logged; else end − start, which for a resumed
    run includes the time it lay stopped (counted and said), and for one attempt is its wall."""
    runs = {"split10_distorted": [
        cl.Run("split10_distorted", 0, -1, {"cpu_s": 3600.0, "wall_s": 1800.0}, {},
               {"resume_count": "1", "usage.attempt0": "1000 900 900"}, 0, 7_200_000),
        cl.Run("split10_distorted", 1, -1, {"cpu_s": 3600.0}, {},
               {"resume_count": "1", "usage.attempt0": "3000 900"}, 0, 3_600_000),
        cl.Run("split10_distorted", 2, -1, {"cpu_s": 3600.0}, {}, {}, 0, 3_600_000)]}
    (t2,) = [c for c in cl.compute_used(runs) if c.label == "Table 2"]
    assert t2.wall_h == pytest.approx(0.5 + 1 + 1) and t2.wall_with_stops == 1
    assert "| Table 2 | 3 | 2.50 (1 with stopped time) | 3.00 | 3 / 3 |" in "\n".join(
        cl._compute_table(runs))


def test_attempt_tags_give_the_wall_time_only_when_every_attempt_kept_it():
    from gwcnn_repro.tracking.usage import attempts_wall_s, earlier_attempts, parse_attempt

    tags = {"usage.attempt0": "120.5 800.0 300", "usage.attempt1": "30.0 950.5 60.5"}
    assert parse_attempt("usage.attempt0", tags["usage.attempt0"]) == (120.5, 800.0, 300.0)
    assert parse_attempt("usage.attempt9", "1 2") == (1.0, 2.0, None)  # before wall_s
    assert attempts_wall_s(tags, 2) == pytest.approx(360.5)
    assert attempts_wall_s(tags, 1) == pytest.approx(300.0) and attempts_wall_s(tags, 0) == 0
    assert attempts_wall_s(tags, 3) is None  # attempt 2 left no tag
    assert attempts_wall_s({**tags, "usage.attempt1": "30 950"}, 2) is None
    assert earlier_attempts(tags, 2) == (150.5, 950.5)  # three-field tags still sum the CPU
    with pytest.raises(ValueError, match="usage.attempt1='1 2 3 4'"):
        attempts_wall_s({"usage.attempt1": "1 2 3 4"}, 2)


def test_gwcnn_report_writes_the_claims(store, tmp_path):
    from gwcnn_repro.cli.report import main

    out = tmp_path / "reports" / "claims.md"
    assert main(["--tracking-uri", store, "--claims", str(out)]) == 0  # default: latest profile
    text = out.read_text()
    assert "FINISHED cell runs of profile `paper` only (27 runs of 9 cells)" in text
    assert "report made by: `" in text and "machine: " in text and "`abc123`" in text
    assert ("| 1 | Table 2: learned > distorted > D4-augmented grid (split 10, accuracy; learned "
            "under the paper's protocol) | **inconclusive** | inconclusive, reproduced |") in text
    assert ("| 1 | learned (paper's protocol) − distorted | accuracy, % | 90.3 − 88.7 = +1.6 | "
            "92.0 − 90.0 | +2.0 | (-0.5, +4.5) | > 0 | paired t | 3 pairs (3 + 3 runs) | "
            "inconclusive |") in text
    assert "**not reproduced**" in text and "## Compute used" in text
    assert "| Table 2 | 12 | 12.00 | 24.00 | 12 / 12 | 3.00 |" in text
    assert "Claim 6's runs: device cpu, 1000 points per shape" in text
    assert "Profile `smoke`" not in text
    assert "![every link: ours, its interval, the paper's, the claimed side](claims.png)" in text
    png = out.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    with pytest.raises(SystemExit):
        main(["--tracking-uri", store])  # neither --out nor --claims


def test_the_claims_figure_draws_each_link_in_its_panel_s_units(results):
    """The forest plot's rows: a difference link as is; a time as ours ÷ the paper's, with the
    threshold at ABOUT_FACTOR; a link without runs has no dot, no bar."""
    from gwcnn_repro.report import claims_figure as cf

    _, res = results
    learned = cf.row_values(res["1"][0])  # paired: 2 points, (-0.48, 4.48); paper 90.3 - 88.7
    assert (learned["ours"], learned["threshold"]) == pytest.approx((2.0, 0.0))
    assert (learned["lo"], learned["hi"]) == pytest.approx(_t_interval([1, 2, 3]))
    assert learned["paper"] == pytest.approx(90.3 - 88.66, abs=0.01)
    initial = cf.row_values(res["6"][0])  # 1.5, 1.6, 1.7 s against 1 s: 1.6x, bar 1 + t
    lo, hi = _t_interval([0.5, 0.6, 0.7])
    assert (initial["ours"], initial["lo"], initial["hi"]) == pytest.approx((1.6, 1 + lo, 1 + hi))
    assert (initial["paper"], initial["threshold"]) == (1.0, pytest.approx(cl.ABOUT_FACTOR))
    mn10 = cf.row_values(res["5"][0])  # claimed above -0.05
    assert mn10["threshold"] == pytest.approx(-cl.COMPETITIVE_MAP)
    assert not cf.is_shape_interval(res["1"][0]) and not cf.is_shape_interval(res["6"][0])
    mn40 = cf.row_values(res["5"][1])  # not run
    assert all(math.isnan(mn40[k]) for k in ("ours", "lo", "hi"))
    with pytest.raises(ValueError, match="no links"):
        cf.plot_claims([], "unused.png")


def test_the_usage_meter_gives_cpu_seconds_and_the_peak_since_its_start():
    """What gwcnn-run logs per cell (cpu_s, peak_rss_mb) and the compute table sums: 200 MiB
    touched after the start is in the peak; on Linux a later start resets the peak."""
    from gwcnn_repro.tracking.usage import UsageMeter

    meter = UsageMeter.start()
    block = bytearray(200 * 2**20)
    block[::4096] = b"\x01" * len(range(0, len(block), 4096))  # touch every page
    sum(i * i for i in range(200_000))
    m = meter.metrics()
    assert m["cpu_s"] > 0 and m["peak_rss_mb"] >= 200
    del block
    if sys.platform.startswith("linux"):
        assert UsageMeter.start().metrics()["peak_rss_mb"] < m["peak_rss_mb"] - 150


def test_earlier_attempts_sum_the_cpu_and_keep_the_largest_peak():
    """A run resumed twice: attempts 0 and 1 left their tags; attempt 2 adds theirs only."""
    from gwcnn_repro.tracking.usage import earlier_attempts

    tags = {"usage.attempt0": "120.5 800.0", "usage.attempt1": "30.0 950.5",
            "usage.attempt2": "7.0 100.0", "usage.attemptx": "junk", "cell": "c"}
    assert earlier_attempts(tags, 2) == (150.5, 950.5)
    assert earlier_attempts(tags, 0) == (0.0, 0.0)  # a first attempt adds nothing
    with pytest.raises(ValueError, match="usage.attempt0='12'"):
        earlier_attempts({"usage.attempt0": "12"}, 1)


def test_one_run_against_a_replicated_cell_borrows_its_spread():
    """Table 3's cells have one seed. Hand-computed: geodesic (a, replicated) 90, 92, 94 (mean
    92, sd 2), Euclidean (b, one run) 99: d = 92 − 99 = −7; half-width t(0.975, 2) · 2 ·
    √(1 + 1/3) = 4.303 · 2 · 1.1547 = 9.937, interval (−16.94, 2.94): it holds 0,
    inconclusive. Euclidean at 104: d = −12, interval (−21.94, −2.06): not reproduced."""
    def runs_of(cell, seeds, accs):
        return [cl.Run(cell, s, -1, {"test_accuracy": a}, {}, {}, 0, 1)
                for s, a in zip(seeds, accs, strict=True)]

    link = next(c for c in cl.paper_claims() if c.number == "2").links[0]  # geodesic − Eucl.
    assert link.a == ("split10_learned_paper",) and link.b == ("split10_euclidean",)
    half = 4.303 * 2.0 * math.sqrt(1 + 1 / 3)
    assert half == pytest.approx(9.937, abs=1e-3)
    # the single run on the b side (Euclidean, seed 0), the replicated cell on the a side
    runs = {"split10_learned_paper": runs_of("split10_learned_paper", [0, 1, 2],
                                             [0.90, 0.92, 0.94]),
            "split10_euclidean": runs_of("split10_euclidean", [0], [0.99])}
    r = cl.evaluate_link(link, runs)
    assert r.method == "t, 1 run + the other's spread" and (r.n, r.n_a, r.n_b) == (3, 3, 1)
    assert r.diff == pytest.approx(92.0 - 99.0)
    assert (r.lo, r.hi) == pytest.approx((-7.0 - half, -7.0 + half))
    assert r.verdict == cl.INCONCLUSIVE
    runs["split10_euclidean"] = runs_of("split10_euclidean", [0], [1.04])
    r = cl.evaluate_link(link, runs)
    assert (r.lo, r.hi) == pytest.approx((-12.0 - half, -12.0 + half)) and r.hi < 0
    assert r.verdict == cl.NOT_REPRODUCED
    # the single run on the a side: the sign follows a − b
    d, lo, hi = cl.borrowed_spread_difference(85.0, [90.0, 92.0, 94.0], single_is_a=True)
    assert (d, lo, hi) == pytest.approx((-7.0, -7.0 - half, -7.0 + half))
    # one run on each side: no interval
    runs["split10_learned_paper"] = runs_of("split10_learned_paper", [1], [0.90])
    r = cl.evaluate_link(link, runs)
    assert r.method == "–" and r.verdict == cl.INCONCLUSIVE


# --- one run on a side: the bootstrap over the test shapes --------------------------------------


def _table(ids, labels, predicted, ap=None):
    import numpy as np
    import pandas as pd

    labels, predicted = np.asarray(labels), np.asarray(predicted)
    return pd.DataFrame({"shape_id": ids, "label": labels, "class_name": "c",
                         "predicted": predicted, "predicted_class": "c",
                         "correct": (labels == predicted).astype(int),
                         "ap": np.full(len(ids), np.nan) if ap is None else ap})


def _one(cell, seed, metrics, table=None, fold=-1):
    return cl.Run(cell, seed, fold, metrics, {}, {}, 0, 1,
                  load_predictions=(lambda: table) if table is not None else None)


def _claim_link(number, i=0):
    return next(c for c in cl.paper_claims() if c.number == number).links[i]


def test_one_run_against_a_paper_figure_resamples_its_test_shapes():
    """split16_learned, one seed: 114 of 120 test shapes right (95 %) against GI's 96.6. The
    bootstrap of a proportion is about binomial: sd √(0.95 · 0.05 / 120) = 1.99 points, so the
    interval is about −1.6 ± 1.96 · 1.99 = (−5.5, +2.3), asymmetric as the binomial is (the
    percentiles of resampled means, not a normal band). From the logged accuracy and n_test
    alone: no predictions file is needed for the accuracy."""
    link = _claim_link("4", 0)
    runs = {"split16_learned": [_one("split16_learned", 0,
                                     {"test_accuracy": 114 / 120, "n_test": 120.0})]}
    r = cl.evaluate_link(link, runs, "paper")
    assert r.method == "bootstrap over 120 test shapes (1 run)" and r.n == 120
    assert r.diff == pytest.approx(95.0 - 96.6)
    sd = 100 * math.sqrt(0.95 * 0.05 / 120)
    assert r.lo == pytest.approx(r.diff - 1.96 * sd, abs=0.9)
    assert r.hi == pytest.approx(r.diff + 1.96 * sd, abs=0.9)
    assert r.lo < 0 < r.hi and r.verdict == cl.INCONCLUSIVE
    # the same interval as resampling the 0/1 terms by hand, with the report's seed
    terms, ids = cl.shape_terms(runs["split16_learned"][0], cl.ACC)
    assert ids is None and terms.sum() == 114 * 100 and len(terms) == 120
    assert cl.bootstrap_mean(terms, 96.6) == pytest.approx((r.diff, r.lo, r.hi))
    # the mAP link has no per-shape terms without predictions.csv: no interval
    m = cl.evaluate_link(_claim_link("4", 1), {"split16_learned": [_one(
        "split16_learned", 0, {"test_map": 0.9, "n_test": 120.0})]}, "paper")
    assert m.method == "–" and m.verdict == cl.INCONCLUSIVE


def test_a_one_run_maps_link_resamples_the_query_aps_of_its_predictions():
    """ModelNet40 fold 0 against GI's 0.51, claimed above −0.05: 100 query APs, half 0.9 and
    half 0.5 (mean 0.70, sd of the mean 0.2 / √100 = 0.02): d = 0.70 − 0.51 = 0.19, interval
    about 0.19 ± 0.04, above −0.05: reproduced. A NaN AP (a class of one) is left out."""
    import numpy as np

    link = _claim_link("5", 1)
    ap = np.r_[np.full(50, 0.9), np.full(50, 0.5), np.nan]
    ids = [f"s{i}" for i in range(101)]
    table = _table(ids, np.zeros(101, int), np.zeros(101, int), ap)
    runs = {"modelnet40": [_one("modelnet40", 0, {"test_map": 0.7}, table, fold=0)]}
    r = cl.evaluate_link(link, runs, "paper")
    assert r.method == "bootstrap over 100 test shapes (1 run)" and r.n == 100
    assert r.diff == pytest.approx(0.70 - 0.51)
    assert (r.lo, r.hi) == pytest.approx((0.19 - 1.96 * 0.02, 0.19 + 1.96 * 0.02), abs=0.006)
    assert r.verdict == cl.REPRODUCED


def test_two_single_runs_on_one_test_set_are_paired_shape_by_shape():
    """GC+CF (a) and GC (b), seed 0, on the same 300 test shapes: a is wrong on shapes 0-29,
    b on shapes 0-35. The per-shape differences are +100 on 6 shapes and 0 elsewhere: d = 2
    points, paired sd √(0.02 · 0.98 / 300) · 100 = 0.81, interval about (0.4, 3.6): reproduced.
    Unpaired (the same runs without their files, or on different seeds), each run's own spread
    counts, √((0.1 · 0.9 + 0.12 · 0.88) / 300) · 100 = 2.55, about (−3.0, +7.0): inconclusive."""
    import numpy as np

    link = _claim_link("3", 1)
    assert link.a == ("split10_gc_cf",) and link.b == ("split10_gc",)
    ids = [f"T{i}" for i in range(300)]
    y = np.arange(300) % 30
    pa, pb = y.copy(), y.copy()
    pa[:30] = (y[:30] + 1) % 30
    pb[:36] = (y[:36] + 1) % 30
    acc_a, acc_b = 270 / 300, 264 / 300
    ta, tb = _table(ids, y, pa), _table(ids[::-1], y[::-1], pb[::-1])  # order is no matter
    runs = {"split10_gc_cf": [_one("split10_gc_cf", 0, {"test_accuracy": acc_a,
                                                        "n_test": 300.0}, ta)],
            "split10_gc": [_one("split10_gc", 0, {"test_accuracy": acc_b, "n_test": 300.0},
                                tb)]}
    r = cl.evaluate_link(link, runs, "paper")
    assert r.method == "bootstrap over 300 test shapes (paired, 1 + 1 runs)" and r.n == 300
    assert r.diff == pytest.approx(2.0)
    sd = 100 * math.sqrt(0.02 * 0.98 / 300)
    assert (r.lo, r.hi) == pytest.approx((2 - 1.96 * sd, 2 + 1.96 * sd), abs=0.5)
    assert r.lo > 0 and r.verdict == cl.REPRODUCED
    from gwcnn_repro.report.claims_figure import is_shape_interval

    assert is_shape_interval(r)  # drawn dashed: not an interval over seeds
    # different seeds: different split-10 draws, nothing to pair
    runs["split10_gc"] = [_one("split10_gc", 1, {"test_accuracy": acc_b, "n_test": 300.0}, tb)]
    u = cl.evaluate_link(link, runs, "paper")
    assert u.method == "bootstrap over 300 + 300 test shapes (unpaired, 1 + 1 runs)"
    sd_u = 100 * math.sqrt((0.1 * 0.9 + 0.12 * 0.88) / 300)
    assert (u.lo, u.hi) == pytest.approx((2 - 1.96 * sd_u, 2 + 1.96 * sd_u), abs=0.7)
    assert u.lo < 0 < u.hi and u.verdict == cl.INCONCLUSIVE
    # without the files (runs made before predictions.csv): the logged counts, unpaired
    runs = {c: [_one(c, 0, {"test_accuracy": a, "n_test": 300.0})]
            for c, a in (("split10_gc_cf", acc_a), ("split10_gc", acc_b))}
    assert cl.evaluate_link(link, runs, "paper").method == u.method


def test_the_predictions_artifact_is_read_from_the_store(tmp_path):
    """read_runs reads a run's predictions.csv from the store when a link needs it, once."""
    import numpy as np
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store
    from gwcnn_repro.train.artifacts import PREDICTIONS_FILE

    uri = f"sqlite:///{tmp_path}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    _run(client, exp, "modelnet40", 0, 0.7, 0.7, fold=0, metrics={"n_test": 4.0})
    rid = client.search_runs([exp])[0].info.run_id
    path = tmp_path / PREDICTIONS_FILE
    _table(["a", "b", "c", "d"], [0, 0, 1, 1], [0, 1, 1, 1], [0.8, 0.6, 0.7, 0.7]).to_csv(
        path, index=False)
    client.log_artifact(rid, str(path))
    runs = cl.select_runs(cl.read_runs(uri), "paper")
    run = runs["modelnet40"][0]
    table = run.predictions()
    assert list(table["shape_id"]) == ["a", "b", "c", "d"]
    assert np.allclose(table["ap"], [0.8, 0.6, 0.7, 0.7]) and run.predictions() is table
    terms, ids = cl.shape_terms(run, cl.MAP)
    assert ids == ["a", "b", "c", "d"] and terms.mean() == pytest.approx(0.7)
    terms, ids = cl.shape_terms(run, cl.ACC)  # from the file, so with the ids: pairable
    assert ids is not None and terms.mean() == pytest.approx(75.0)
    r = cl.evaluate_link(_claim_link("5", 1), runs, "paper")
    assert r.method == "bootstrap over 4 test shapes (1 run)"
    # a run without the file has none
    _run(client, exp, "split16_learned", 0, 0.9, 0.8)
    run16 = cl.select_runs(cl.read_runs(uri), "paper")["split16_learned"][0]
    assert run16.predictions() is None and cl.shape_terms(run16, cl.MAP) is None


def test_a_malformed_predictions_file_names_itself(tmp_path):
    from gwcnn_repro.errors import ArtifactError
    from gwcnn_repro.train.artifacts import read_predictions

    bad = tmp_path / "predictions.csv"
    bad.write_text("shape_id,label\nT1,0\n")
    with pytest.raises(ArtifactError, match=r"predictions.csv: not a predictions file.*correct"):
        read_predictions(bad)
    with pytest.raises(ArtifactError, match="missing.csv"):
        read_predictions(tmp_path / "missing.csv")
