"""`gwcnn-bench gw` end to end on a tiny problem: it runs, reports every form and writes a report.

Timings themselves are not asserted (speed is shown by the benchmark, not by a timed test)."""

from __future__ import annotations

import re

from gwcnn_repro.bench import main

FORMS = ("| dense |", "| factored D (r=8) |", "| factored D and D0 (r=8, q=")
POTS = ("POT numpy float64, stopThr 1e-09", "POT numpy float64, stopThr 1e-06",
        "POT torch float32, stopThr 1e-09", "POT torch float32, stopThr 1e-06")


def test_gw_bench_prints_every_form_and_pot_and_writes_report(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("GWCNN_DATA", str(tmp_path / "no-data"))  # random cloud, no mesh needed
    report = tmp_path / "gw.md"
    main(["gw", "--n", "40", "--grid", "4", "--cold-iters", "6", "--warm-iters", "2",
          "--repeats", "1", "--alpha", "0.05", "--d-rank", "8", "--d0-rank", "auto",
          "--batch", "2", "--report", str(report)])
    out = capsys.readouterr().out
    for row in FORMS + POTS + ("| shape by shape |", "| batched |", "Load average"):
        assert row in out, row
    # Same problem: POT's plan agrees with ours (eps = 4 alpha) far below the plan's scale.
    diffs = [float(x) for x in re.findall(r"max\|T_ours−T_POT\|/max T = ([0-9.e+-]+)", out)]
    assert len(diffs) == 4 and max(diffs) < 1e-3
    # Each form's cold, warm and (with a dense D0) step times, and its Γ error against the
    # exact solve: small for dense float32 (rounding), larger for a rank-8 D of 40 points.
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in out.splitlines()
            if line.startswith("| dense") or line.startswith("| factored")}
    assert len(rows) == 3
    for form, cells in rows.items():
        times = [c.strip() for c in cells[:4]]
        assert all(float(t) > 0 for t in times[:3]), form
        assert (times[3] == "—") == ("D0" in form)  # no gradient in a factored (fixed) D0
        assert float(cells[5]) < (1e-3 if form == "dense" else 0.5)
    ratios = re.findall(r"ours / POT best = ([0-9.]+) \(forward, 6 it, cold\); ([0-9.]+)", out)
    assert len(ratios) == 3 and all(float(r) > 0 for pair in ratios for r in pair)
    text = report.read_text()
    assert "git commit:" in text and "machine:" in text and "| dense |" in text


def test_gw_accuracy_mode_writes_its_table(tmp_path, capsys, shrec_dir):
    report = tmp_path / "acc.md"
    main(["gw", "--accuracy", "2", "--n", "60", "--grid", "4", "--cold-iters", "5",
          "--report", str(report)])
    out = capsys.readouterr().out
    for rank in ("| auto |", "| 32 |", "| 64 |"):
        assert rank in out
    text = report.read_text()
    assert "Low-rank distance factors" in text and "coupling total variation" in text


def test_factors_bench_runs_both_arms_and_the_kept_factors_save_factorisations(
        tmp_path, capsys, shrec_dir):
    """`gwcnn-bench factors` on 4 real shapes: an "off" and an "on" run of the same Siamese
    stage; the "on" run factorises only in its cold epoch, and learns the same D0 to within
    the CG tolerance's effect."""
    report = tmp_path / "factors.md"
    main(["factors", "--shapes", "4", "--epochs", "3", "--rounds", "1", "--n", "60", "--grid",
          "4", "--pairs", "2", "--report", str(report)])
    out = capsys.readouterr().out
    rows = [line.split("|")[1:-1] for line in out.splitlines()
            if re.match(r"\| [12] \| (on|off) \|", line)]
    assert [r[1].strip() for r in rows] == ["off", "on"]
    direct = {r[1].strip(): int(r[5].split("/")[1]) for r in rows}
    assert direct["on"] < direct["off"], direct  # warm epochs: no factorisation when kept
    assert float(rows[1][6]) < 1e-4  # max |ΔD0| / max D0 against the "off" run
    assert re.search(r"\*\*[0-9.]+x\*\*", out)
    assert "Schur factors in the warm-start store" in report.read_text()
