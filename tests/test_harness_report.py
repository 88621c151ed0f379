"""Report tables from given runs (no store): values, spreads, differences, missing cells."""

from __future__ import annotations

import csv
import io

import pytest

from gwcnn_repro.report.paper import ROWS, TITLES, tables_of_cell
from gwcnn_repro.report.tables import CellRuns, mean_std, render_csv, render_markdown, table_rows


def _runs(cell: str, acc: list[float], mp: list[float], profile: str = "fast") -> CellRuns:
    return CellRuns(cell, "h" + cell, profile, seeds=list(range(len(acc))), accuracy=acc,
                    map=mp, git_commits=["abc123"], commands=["gwcnn-run -m experiment=table1"])


def test_mean_and_sample_std():
    assert mean_std([1.0]) == (1.0, 0.0)
    m, s = mean_std([0.8, 0.9, 1.0])
    assert m == pytest.approx(0.9) and s == pytest.approx(0.1)


def test_table1_rows_carry_the_paper_and_ours():
    cells = {"split10_learned_paper": _runs("split10_learned_paper", [0.88, 0.90, 0.92],
                                            [0.80, 0.82, 0.84])}
    rows = table_rows(1, cells)
    assert [(r["row"], r["method"]) for r in rows][:4] == [
        ("16 train / 4 test", m) for m in ("SG", "SN", "GI", "GWCNN")]
    ours10 = next(r for r in rows if r["cell"] == "split10_learned_paper")
    assert ours10["ours_accuracy_mean"] == pytest.approx(90.0)
    assert ours10["ours_accuracy_std"] == pytest.approx(2.0)
    assert ours10["diff_accuracy"] == pytest.approx(90.0 - 90.3)
    assert ours10["diff_map"] == pytest.approx(0.82 - 0.87)
    assert ours10["n_seeds"] == 3
    md = render_markdown(1, rows, cells)
    assert md.startswith(f"# {TITLES[1]}")
    assert "| 10 train / 10 test | GI | 88.6 | – |" in md  # split-10 baseline mAP unknown
    assert "| 90.0 ± 2.0 | 0.82 ± 0.02 | -0.3 | -0.05 | 3 |" in md
    assert "`split16_learned`) | 96.6 | 0.96 | not run | not run | – | – | 0 |" in md
    assert "commit `abc123`" in md and "gwcnn-run -m experiment=table1" in md
    assert "Profile `smoke`" not in md
    # our no-map rows (not in the paper) sit under each split's GWCNN row, without paper values
    assert "| **no map: histograms + logistic regression (ours)** (`split10_baseline`) | – | – " \
        "| not run |" in md.replace("| 10 train / 10 test ", "")
    parsed = list(csv.DictReader(io.StringIO(render_csv(rows))))
    assert [r["method"] for r in parsed].count("GWCNN") == 2 and len(parsed) == 10
    assert parsed[-2]["ours_accuracy_mean"] == "90.0" and parsed[-1]["cell"] == "split10_baseline"


def test_the_no_map_rows_report_ours_without_a_difference():
    cells = {"split16_baseline": _runs("split16_baseline", [0.99, 0.97], [0.88, 0.86])}
    rows = table_rows(1, cells)
    r = next(r for r in rows if r["cell"] == "split16_baseline")
    assert r["ours_accuracy_mean"] == pytest.approx(98.0) and r["n_seeds"] == 2
    assert r["diff_accuracy"] is None and r["paper_accuracy"] is None
    assert "| 98.0 ± 1.4 | 0.87 ± 0.01 | – | – | 2 |" in render_markdown(1, rows, cells)


def test_one_seed_has_no_spread_and_smoke_is_flagged():
    cells = {"modelnet10": _runs("modelnet10", [0.5], [0.4], profile="smoke")}
    md = render_markdown(4, table_rows(4, cells), cells)
    assert "| 50.0 ± – | 0.40 ± – | -35.8 | -0.34 | 1 |" in md
    assert "Profile `smoke`" in md


def test_every_cell_of_the_paper_is_in_a_table():
    assert {r.table for r in ROWS} == set(TITLES)
    assert tables_of_cell("split10_learned") == [2]  # Table 2's row under our protocol
    # the paper's protocol: the paper's one run of Tables 1, 2 and 3 (90.3 / 0.87 in each)
    assert tables_of_cell("split10_learned_paper") == [1, 2, 3]
    assert tables_of_cell("modelnet40") == [4]


def test_made_by_says_how_the_siamese_stage_ran():
    cr = _runs("split16_learned", [0.94], [0.92])
    cr.siamese_epochs, cr.kept_epoch, cr.val_cold, cr.wall_s = [4], [3], [(6.855, 6.505)], [5872.0]
    md = render_markdown(1, table_rows(1, {"split16_learned": cr}), {"split16_learned": cr})
    assert ("4 Siamese epochs, kept epoch 3 (a learned D0; cold validation loss 6.86 at the "
            "initial D0, 6.50 at the kept one); wall time per seed 98 min") in md
    cr.wall_s = [24.6]  # under a minute: in seconds, not "0 min"
    md = render_markdown(1, table_rows(1, {"split16_learned": cr}), {"split16_learned": cr})
    assert "wall time per seed 25 s" in md and "0 min" not in md
    cr.kept_epoch = [0]
    md = render_markdown(1, table_rows(1, {"split16_learned": cr}), {"split16_learned": cr})
    assert "kept epoch 0 (the initial grid;" in md
