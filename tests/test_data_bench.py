"""Smoke test of ``gwcnn-bench preprocess`` on three meshes (the full run is a manual step)."""

from __future__ import annotations

import pytest

from gwcnn_repro.bench import preprocess as bench
from gwcnn_repro.settings import data_root


def test_bench_script_writes_a_report(tmp_path, capsys):
    if not (data_root() / "shrec_16").exists():
        pytest.skip("real data not found (set GWCNN_DATA)")
    report = tmp_path / "bench.md"
    argv = ["--limit", "3", "--n-points", "64", "--n-jobs", "2", "--report", str(report)]
    assert bench.main(argv) == 0
    text = report.read_text()
    assert "| cold pass: prepared / skipped / hits | 3 / 0 / 0 |" in text
    assert "| cache-hit pass: shapes / hits | 3 / 3 |" in text
    assert "git commit" in text and "nproc" in text
    # The report says what the cache checks (issue 6): a CRC-32 of the manifest only, and a
    # 64-bit word-sum checksum per member.
    assert "64-bit word-sum" in text and "checks each member's CRC-32" not in text
    assert "cache code version `geometry=" in text
    assert "cache-hit pass: wall time" in capsys.readouterr().out
