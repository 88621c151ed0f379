"""gwcnn-bench train runs end to end on a few real shapes and writes its report."""

from __future__ import annotations

import math

import pytest

from gwcnn_repro.bench import main

#: The per-form table's heading (figures.readme copies the section under it).
SECTION = "## The paper's timing section"
TINY = ["--n", "40", "--grid", "8", "--shapes", "6", "--pairs", "2", "--val-pairs", "2",
        "--epochs", "2"]


@pytest.fixture(scope="module")
def shape_cache(tmp_path_factory):
    """One shape cache for the module: the tiny subset is prepared once."""
    return tmp_path_factory.mktemp("cache")


def _form_table(text: str) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the per-form table, each a list of its cells."""
    lines = [ln for ln in text.split(SECTION)[1].splitlines() if ln.startswith("| ")]
    cells = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines]
    return cells[0], cells[1:]


def _seconds(cell: str) -> float:
    value, unit = cell.split(" ")
    assert unit in ("s", "h", "MiB"), cell
    return float(value)


def _check_form_columns(text: str, forms: list[str]) -> dict[str, list[str]]:
    """The per-form table has a column per form (and one ratio to dense per factored form when
    dense ran), every timing cell finite and > 0; returns {row: cells}."""
    header, rows = _form_table(text)
    ratios = [f"{f} / dense" for f in forms if f != "dense"] if "dense" in forms else []
    assert header == ["what", "paper (2017 GPU)", "issue 16 goal", *forms, *ratios, "note"]
    by_row = {r[0]: r for r in rows}
    for what in ("Siamese epoch 1 (cold", "Siamese epoch 2 (warm", "GW s/shape",
                 "Γ, 50 iterations", "Γ, 5 iterations", "gradient of Γ", "warm step with",
                 "100 epochs", "peak RSS after this form"):
        row = next(r for name, r in by_row.items() if name.startswith(what)
                   or what in name)
        values = [_seconds(c) for c in row[3:3 + len(forms)]]
        assert all(math.isfinite(v) and v > 0 for v in values), (what, values)
        for c in row[3 + len(forms):3 + len(forms) + len(ratios)]:  # times only
            assert (c == "") if "RSS" in what else (c.endswith("×") and float(c[:-1]) > 0), \
                (what, c)
    return by_row


def test_train_bench_writes_a_report_with_a_column_per_form(shrec_dir, shape_cache, tmp_path,
                                                            monkeypatch):
    monkeypatch.setenv("GWCNN_CACHE", str(shape_cache))
    out = tmp_path / "train.md"
    main(["train", *TINY, "--finetune", "--report", str(out)])  # default: dense,d,d+d0
    text = out.read_text()
    for what in ("Siamese epoch 1 (cold", "Siamese epoch 2 (warm", "classifier epoch",
                 "end-to-end fine-tuning", "peak RSS of the whole run", "git commit",
                 "forms: dense, factored D, factored D and D0"):
        assert what in text, what
    rows = _check_form_columns(text, ["dense", "factored D", "factored D and D0"])
    # the ranks used: D's over the training shapes (both factored forms), D0's for d+d0
    assert text.count("rank of D over the 6 training shapes: median ") == 2
    assert "rank of D0: " in text and "- dense: solver.d_rank=null, d0_rank=null" in text
    # the paper's figures beside ours (the classifier's is form-independent, above)
    for what, paper in (("Γ, 50 iterations", "1 s"), ("Γ, 5 iterations", "0.2 s"),
                        ("gradient of Γ", "1 s"), ("Siamese metric learning", "12 h")):
        row = next(r for name, r in rows.items() if name.startswith(what))
        assert row[1] == paper, (what, row)
    assert "| classifier, 200 epochs |" in text and "paper: 6 min" in text


def test_train_bench_runs_one_form(shrec_dir, shape_cache, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GWCNN_CACHE", str(shape_cache))
    main(["train", *TINY, "--forms", "d"])
    text = capsys.readouterr().out
    _check_form_columns(text, ["factored D"])  # no dense column, so no ratios
    assert "forms: factored D (" in text and "rank of D0" not in text


@pytest.mark.parametrize("forms", ["dense,bogus", "", "d,d"])
def test_train_bench_refuses_a_bad_form(forms, capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--forms", forms])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --forms" in err and ("dense, d, d+d0" in err or "repeated" in err), err


def test_modelnet_bench_writes_stage_times_rss_and_the_paper_size_estimate(
        modelnet40_points_dir, tmp_path, monkeypatch):
    """gwcnn-bench modelnet on 1 + 1 real ModelNet40 point clouds per class of 3 classes' worth
    of the real folder (the subset flags), tiny settings: every stage, the RSS table, the
    estimate section."""
    root = modelnet40_points_dir
    sub = tmp_path / "mn40"
    for c in ("airplane", "bed", "chair"):  # a 3-class copy keeps the test small
        for split, k in (("train", 3), ("test", 1)):
            (sub / c / split).mkdir(parents=True)
            for p in sorted((root / c / split).glob("*.npy"))[:k]:
                (sub / c / split / p.name).symlink_to(p)
    monkeypatch.setenv("GWCNN_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "mn.md"
    main(["modelnet", "--dataset", "modelnet40", "--root", str(sub), "--n", "40", "--grid", "8",
          "--train-per-class", "2", "--test-per-class", "1", "--pairs", "2", "--val-pairs", "2",
          "--threads", "1", "--report", str(out)])
    text = out.read_text()
    assert "9 shapes (12 indexed)" in text and "6 train, 3 test" in text
    for what in ("preprocessing (shape cache)", "Siamese epoch 1 (cold", "Siamese epoch 2 (warm",
                 "cold maps at the kept D0", "classifier epoch", "## Peak resident memory",
                 "after the Siamese epochs", "## The paper-size run here", "total, 5 folds",
                 "25 h", "git commit"):
        assert what in text, what
    # the campaign's solver by default (profile=paper), not the dense products
    assert "low-rank GW products: D factored (rank auto, tolerance 0.005), fixed D0 factored " \
           "(rank auto)" in text
