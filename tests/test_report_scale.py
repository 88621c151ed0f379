"""``gwcnn-report --scale``: two report folders' tables side by side (issue 18: the fast
reports kept beside the paper ones "so readers can see what scale changes")."""

from __future__ import annotations

import csv

import pytest

from gwcnn_repro.report.scale import COLUMNS, ScaleInputError, read_cells, render_scale

HEADER = [*COLUMNS, "ours_accuracy_std"]


def _folder(path, profile: str, cells: dict[tuple[int, str], tuple]) -> None:
    """table1..4.csv with one row per (table, cell): (accuracy %, mAP, runs, folds)."""
    path.mkdir(parents=True)
    for t in (1, 2, 3, 4):
        with (path / f"table{t}.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, HEADER)
            w.writeheader()
            w.writerow({"table": t, "row": "x", "cell": "", "paper_accuracy": "50"})  # GI etc.
            for (tt, cell), (acc, mp, n, folds) in cells.items():
                if tt == t:
                    w.writerow({"table": t, "row": f"row {cell}", "cell": cell,
                                "paper_accuracy": "90.3", "paper_map": "0.87",
                                "ours_accuracy_mean": acc, "ours_map_mean": mp,
                                "n_seeds": n, "profile": profile if n else "",
                                "folds": "0 1 2 3 4" if folds else ""})


@pytest.fixture
def folders(tmp_path):
    _folder(tmp_path / "fast", "fast", {(2, "split10_distorted"): (94.8, 0.88, 3, False),
                                        (4, "modelnet10"): (68.3, 0.46, 5, True),
                                        (2, "split10_augmented"): (97.7, 0.92, 1, False)})
    _folder(tmp_path / "paper", "paper", {(2, "split10_distorted"): (95.7, 0.92, 3, False),
                                          (4, "modelnet10"): ("", "", 0, True)})
    return tmp_path / "fast", tmp_path / "paper"


def test_each_cell_at_both_profiles_and_the_change(folders):
    text = render_scale(*folders)
    assert text.startswith("# What scale changes: profile fast against profile paper")
    assert ("| row | cell | the paper's acc. / mAP | profile fast: acc. / mAP | runs | "
            "profile paper: acc. / mAP | runs | change acc. / mAP |") in text
    # 95.7 - 94.8 = +0.9 points, 0.92 - 0.88 = +0.04
    assert ("| row split10_distorted | `split10_distorted` | 90.3 / 0.87 | 94.8 / 0.88 | 3 seeds "
            "| 95.7 / 0.92 | 3 seeds | +0.9 / +0.04 |") in text
    assert ("| `modelnet10` | 90.3 / 0.87 | 68.3 / 0.46 | 5 folds | – / – | none finished | "
            "– / – |") in text
    # a cell in one folder only has no change
    assert "| 97.7 / 0.92 | 1 seed | – / – | none finished | – / – |" in text
    assert "`x`" not in text  # the paper's other methods are not our cells


def test_a_folder_without_its_tables_or_with_another_csv_is_named(folders, tmp_path):
    fast, _ = folders
    (fast / "table3.csv").unlink()
    with pytest.raises(ScaleInputError, match=r"table3\.csv: no such table"):
        read_cells(fast)
    (fast / "table3.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ScaleInputError, match=r"table3\.csv: not a gwcnn-report table"):
        read_cells(fast)


def test_gwcnn_report_scale_writes_the_page(folders, tmp_path, capsys):
    from gwcnn_repro.cli.report import main

    out = tmp_path / "rep" / "scale.md"
    assert main(["--scale", *map(str, folders), "--out", str(out)]) == 0
    assert "report made by: `" in out.read_text() and "+0.9 / +0.04" in out.read_text()
    with pytest.raises(SystemExit):
        main(["--scale", *map(str, folders)])  # no --out
    assert "--scale needs --out FILE" in capsys.readouterr().err
