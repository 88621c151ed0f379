"""`gwcnn-bench gw` end to end on a tiny problem: it runs, reports every row and writes a report.

Timings themselves are not asserted (speed is shown by the benchmark, not by a timed test)."""

from __future__ import annotations

import re

from gwcnn_repro.bench import main


def test_gw_bench_prints_ours_and_pot_and_writes_report(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("GWCNN_DATA", str(tmp_path / "no-data"))  # random cloud, no mesh needed
    report = tmp_path / "gw.md"
    main(["gw", "--n", "40", "--grid", "4", "--iters", "2", "3", "--repeats", "1",
          "--alpha", "0.05", "--batch", "2", "--report", str(report)])
    out = capsys.readouterr().out
    for row in ("ours forward, 2 it, cold", "ours backward (implicit), 3 it",
                "POT numpy float64, stopThr 1e-09, 2 it", "POT torch float32, stopThr 1e-06, 3 it",
                "ours forward, batch 2, 3 it", "one product D0·T·D"):
        assert row in out
    # Same problem: POT's plan agrees with ours (eps = 4 alpha) far below the plan's scale.
    diffs = [float(x) for x in re.findall(r"max\|T_ours−T_POT\|/max T = ([0-9.e+-]+)", out)]
    assert len(diffs) == 8 and max(diffs) < 1e-3
    ratios = re.findall(r"ours / POT best = ([0-9.]+)", out)
    assert len(ratios) == 2 and all(float(r) > 0 for r in ratios)
    text = report.read_text()
    assert "git commit:" in text and "machine:" in text and "ours forward, 3 it, cold" in text
