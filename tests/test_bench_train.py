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
