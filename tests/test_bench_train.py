"""gwcnn-bench train runs end to end on a few real shapes and writes its report."""

from __future__ import annotations

from gwcnn_repro.bench import main


def test_train_bench_writes_a_report(shrec_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GWCNN_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "train.md"
    main(["train", "--n", "40", "--grid", "8", "--shapes", "6", "--pairs", "2",
          "--val-pairs", "2", "--epochs", "2", "--finetune", "--report", str(out)])
    text = out.read_text()
    for what in ("Siamese epoch 1 (cold", "Siamese epoch 2 (warm", "classifier epoch",
                 "end-to-end fine-tuning", "peak RSS", "git commit"):
        assert what in text, what
    # the paper's timing section, its five figures beside ours
    section = text.split("## The paper's timing section")[1]
    for paper in ("| 1 s |", "| 0.2 s |", "| 12 h |", "| 6 min |"):
        assert paper in section, paper
    assert section.count("\n| ") == 6  # header + 5 rows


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
