"""One table cell end to end on the synthetic shapes: learned D0, fixed grids, D4, ablations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.train.config import (
    CellConfig,
    DataConfig,
    GridConfig,
    MetricLearningConfig,
    ModelConfig,
    PathsConfig,
    SyntheticConfig,
    TrainerConfig,
)
from gwcnn_repro.train.experiment import run_cell

SMOKE = CellConfig(
    data=DataConfig(dataset="synthetic", n_points=60, synthetic=SyntheticConfig(3, 6, 4)),
    grid=GridConfig(kind="learned", size=8),
    solver=GWSettings(alpha=0.01, n_iter_cold=20, n_iter_warm=3),
    metric_learning=MetricLearningConfig(epochs=2, pairs_per_step=3, val_pairs=6,
                                         margin_shapes=6, lr=0.05),
    model=ModelConfig(channels=(8, 16), hidden=32),
    trainer=TrainerConfig(epochs=40, batch_size=8, lr=3e-3),
)


def tweak(cfg: CellConfig, **changes) -> CellConfig:
    """``tweak(cfg, grid__kind="distorted", seed=1)``: a copy with fields of groups replaced."""
    for key, value in changes.items():
        section, _, name = key.partition("__")
        if not name:
            cfg = dataclasses.replace(cfg, **{section: value})
            continue
        group = getattr(cfg, section)
        if "__" in name:
            outer, inner = name.split("__")
            value = dataclasses.replace(getattr(group, outer), **{inner: value})
            name = outer
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(group, **{name: value})})
    return cfg


@pytest.fixture()
def cache(tmp_path):
    return tmp_path


def smoke(tmp_path: Path, **changes) -> CellConfig:
    paths = PathsConfig(data_dir=str(tmp_path / "data"), cache_dir=str(tmp_path / "cache"))
    return tweak(SMOKE, paths=paths, **changes)


def test_learned_cell_runs_and_beats_chance(cache):
    res = run_cell(smoke(cache, paths__output_dir=str(cache / "out")))
    m = res.metrics
    assert m["n_train"] == 12 and m["n_test"] == 6 and m["n_skipped"] == 0
    assert m["test_accuracy"] > 1 / 3 + 0.2  # chance is 1/3
    assert 0 < m["test_map"] <= 1
    assert m["siamese_best_epoch"] in (0, 1, 2)
    assert len(res.history["siamese"]) == 3
    for key in ("preprocess_s", "gw_initial_s", "gw_step_s", "gw_grad_s", "siamese_epoch_s",
                "classifier_epoch_s"):
        assert res.timings[key] > 0, key
    for name in ("d0", "confusion", "tsne", "tsne_grid", "images", "metrics"):
        assert Path(res.artifacts[name]).stat().st_size > 100, name
    assert res.confusion.sum() == 6
    _check_predictions(res)


def _check_predictions(res) -> None:
    """predictions.csv: one row per test shape, in the test split's order, whose means are the
    run's accuracy and mAP and whose counts are its confusion matrix."""
    from gwcnn_repro.train.artifacts import read_predictions

    table = read_predictions(res.artifacts["predictions"])
    test = [r for r in res.data.data.records if r.split == "test"]
    assert list(table["shape_id"]) == [r.shape_id for r in test]
    assert list(table["label"]) == [r.label for r in test]
    assert list(table["class_name"]) == [r.class_name for r in test]
    assert table["correct"].mean() == pytest.approx(res.metrics["test_accuracy"], abs=1e-12)
    assert table["ap"].mean() == pytest.approx(res.metrics["test_map"], abs=1e-12)
    cm = np.zeros_like(res.confusion)
    np.add.at(cm, (table["label"].to_numpy(), table["predicted"].to_numpy()), 1)
    assert (cm == res.confusion).all()


def test_fixed_grid_cells_share_the_gamma_cache(cache):
    a = run_cell(smoke(cache, grid__kind="distorted"))
    assert a.metrics["maps_cached"] == 0
    # The D4 row and the GC-only row use the same distorted grid: every map is a cache hit.
    b = run_cell(smoke(cache, grid__kind="distorted", features__use=("gc",),
                       trainer__augment_d4=True, trainer__epochs=5))
    assert b.metrics["maps_cached"] == 18
    assert b.metrics["test_accuracy"] >= 0
    # the first cell prepared the 18 shapes, the second read them all from the shape cache
    assert a.timings["preprocess_prepared"] == 18 and b.timings["preprocess_prepared"] == 0


def test_a_cells_preprocessing_reports_its_progress_through_the_hooks(cache):
    """Stage 1 hands each prepared shape to ``hooks.within("preprocess", ...)`` (a cold
    ModelNet40 cache is hours of it, silent before); a warm cache calls nothing."""
    from gwcnn_repro.train.experiment import prepare_cell_data

    class Hooks:
        def __init__(self):
            self.calls = []

        def within(self, what, done, total, unit):
            self.calls.append((what, done, total, unit))

    from gwcnn_repro.data import shapes_to_prepare
    from gwcnn_repro.train.experiment import index_records, shape_settings

    cold, warm = Hooks(), Hooks()
    cfg = smoke(cache)
    # what the progress page counts is what the cell prepares (the same keys)
    left = lambda: shapes_to_prepare(index_records(cfg), **shape_settings(cfg))  # noqa: E731
    assert left() == 18
    data = prepare_cell_data(cfg, hooks=cold)
    assert data.n_prepared == 18 and left() == 0
    assert [c[1] for c in cold.calls] == list(range(1, 19))
    assert {(c[0], c[2], c[3]) for c in cold.calls} == {("preprocess", 18, "shape")}
    assert prepare_cell_data(smoke(cache), hooks=warm).n_prepared == 0 and warm.calls == []


def test_the_no_map_baseline_cell_classifies_without_any_gw_solve(cache):
    res = run_cell(smoke(cache, model__kind="histogram", paths__output_dir=str(cache / "out")))
    m = res.metrics
    assert m["n_train"] == 12 and m["n_test"] == 6
    assert m["test_accuracy"] > 1 / 3 + 0.2 and 0 < m["test_map"] <= 1  # chance is 1/3
    assert m["histogram_features"] == 4 * 32  # three descriptors and D, 32 bins each
    assert "gw_initial_s" not in res.timings and "siamese" not in res.history  # no map at all
    assert not (Path(cache) / "cache" / "gamma").exists()
    assert res.confusion.sum() == 6
    assert Path(res.artifacts["confusion"]).stat().st_size > 100
    _check_predictions(res)
    with pytest.raises(SettingError, match="model.kind"):
        run_cell(smoke(cache, model__kind="svm"))


def test_bad_cell_settings_name_the_setting(cache):
    with pytest.raises(SettingError, match="features"):
        run_cell(smoke(cache, features__use=("gc", "sdf")))
    with pytest.raises(SettingError, match="grid"):
        run_cell(smoke(cache, grid__kind="hexagonal"))
    with pytest.raises(SettingError, match="margin"):
        run_cell(smoke(cache, metric_learning__margin=-1.0))
    with pytest.raises(SettingError, match="solver.alpha"):
        smoke(cache, solver=GWSettings(alpha=0.0))


def test_same_seed_same_metrics(cache):
    cfg = smoke(cache, grid__kind="distorted")
    a, b = run_cell(cfg), run_cell(cfg)
    keys = ("test_accuracy", "test_map", "train_accuracy")
    assert {k: a.metrics[k] for k in keys} == {k: b.metrics[k] for k in keys}
    assert a.history["classifier_loss"] == b.history["classifier_loss"]


def test_a_bad_mesh_is_skipped_and_recorded(cache):
    from gwcnn_repro.train.experiment import index_records

    recs = index_records(smoke(cache))  # writes the synthetic set under the cache
    victim = next(r for r in recs if r.split == "train")
    Path(victim.path).write_text("v 0 0 0\nf 1 2 3\n")  # face indices out of range
    res = run_cell(smoke(cache, grid__kind="distorted"))
    assert res.metrics["n_skipped"] == 1 and res.metrics["n_train"] == 11
    assert res.skipped[0][0] == victim.path and "out of range" in res.skipped[0][1]


def test_an_empty_class_stops_before_any_work(cache, tmp_path):
    import shutil

    from gwcnn_repro.errors import DatasetError
    from gwcnn_repro.train.experiment import index_records

    recs = index_records(smoke(cache))
    root = tmp_path / "copy"
    shutil.copytree(Path(recs[0].path).parents[2], root)
    cls = sorted(p for p in root.iterdir() if p.is_dir())[0]
    for f in (cls / "test").iterdir():
        f.unlink()
    with pytest.raises(DatasetError, match=r"data.split: split 'test'.*no shapes of classes"):
        run_cell(smoke(cache, data__root=str(root)))


def test_modelnet_folds_hold_out_a_validation_split(modelnet10_dir):
    from gwcnn_repro.train.experiment import _check_splits, index_records

    recs = index_records(tweak(SMOKE, data__dataset="modelnet", data__root=str(modelnet10_dir),
                               data__fold=2))
    splits = {r.split for r in recs}
    assert splits == {"train", "val", "test"}
    _check_splits(recs, ("train", "val"), "ModelNet10")  # every class in both


def test_synthetic_modelnet_layout_goes_through_index_modelnet_and_its_folds(cache):
    from gwcnn_repro.train.experiment import index_records

    cfg = smoke(cache, grid__kind="distorted", data__synthetic__layout="modelnet",
                trainer__epochs=5)
    recs = index_records(cfg)
    root = cache / "cache" / "synthetic" / "modelnet_c3_n6_t4"  # the layout names the folder
    assert all(Path(r.path).parents[2] == root and r.path.endswith(".off") for r in recs)
    official = run_cell(cfg)
    assert (official.metrics["n_train"], official.metrics["n_test"]) == (12, 6)
    assert "val_accuracy" not in official.metrics
    # fold 0 of 2 holds out 2 of each class's 4 train shapes: they select the classifier's
    # epoch, and the cell still reports on the official test split
    fold = run_cell(tweak(cfg, data__fold=0, data__n_folds=2))
    m = fold.metrics
    assert (m["n_train"], m["n_val"], m["n_test"]) == (6, 6, 6)
    assert 1 <= m["classifier_best_epoch"] <= 5
    assert m["val_accuracy"] == max(fold.history["classifier_val_accuracy"])
    assert m["maps_cached"] == 18  # the same OFF shapes, one cache


def test_per_class_subsets_are_fixed_across_folds_and_seeds(modelnet10_dir):
    """data.train_per_class / test_per_class shrink ModelNet for a 2-core machine: at most k of
    each class, the same shapes whatever the fold or seed (so folds share one cache), and the
    folds partition exactly the kept train shapes."""
    from collections import Counter

    from gwcnn_repro.train.experiment import index_records

    base = tweak(SMOKE, data__dataset="modelnet", data__root=str(modelnet10_dir),
                 data__train_per_class=3, data__test_per_class=2, data__n_folds=3)
    full = index_records(tweak(base, data__train_per_class=0, data__test_per_class=0))
    recs = index_records(base)
    for split, k in (("train", 3), ("test", 2)):
        per = Counter(r.class_name for r in recs if r.split == split)
        avail = Counter(r.class_name for r in full if r.split == split)
        assert per == {c: min(k, n) for c, n in avail.items()}
    kept = {r.shape_id for r in recs}
    held = Counter()
    for fold in range(3):
        for seed in (0, 1):
            rf = index_records(tweak(base, data__fold=fold, seed=seed))
            assert {r.shape_id for r in rf} == kept
        rf = index_records(tweak(base, data__fold=fold))
        held.update(r.shape_id for r in rf if r.split == "val")
    assert set(held) == {r.shape_id for r in recs if r.split == "train"}
    assert set(held.values()) == {1}
    with pytest.raises(SettingError, match="train_per_class"):
        run_cell(tweak(base, data__train_per_class=-1))


def test_a_learned_d0s_maps_stay_in_the_runs_checkpoint_folder(cache, tmp_path):
    """A learned D0 is the run's own: its maps' images go to the checkpoint folder (a resume
    reads them there; they go when the run finishes), not the Γ to the shared cache, which would
    keep 2 MB a shape per run at paper size. A fixed grid's maps stay shared (the test above)."""
    import numpy as np

    from gwcnn_repro.train.checkpoint import CellHooks, Checkpointer

    ck = Checkpointer(tmp_path / "ck")
    cfg = smoke(cache)
    shared = Path(cfg.paths.gamma)
    before = set(shared.rglob("*.npy")) if shared.exists() else set()
    res = run_cell(cfg, hooks=CellHooks(ck, every_s=0, attempt=1))
    own = sorted((ck.dir / "gamma").rglob("*.img.npy"))  # images only, 12 KB a shape at paper size
    n = res.metrics["n_train"] + res.metrics["n_test"]
    assert len(own) == n and res.metrics["maps_cached"] == 0
    after = set(shared.rglob("*.npy")) if shared.exists() else set()
    assert after == before  # nothing of this run's D0 in the shared cache
    k = cfg.grid.size
    imgs = {p.name.split(".")[0]: np.load(p) for p in own}
    assert all(a.shape == (len(cfg.features.channels), k, k) for a in imgs.values())
    # without hooks (a figure, a notebook) the shared cache is used, as before
    res2 = run_cell(smoke(cache, seed=1))
    assert res2.metrics["maps_cached"] == 0 and len(set(shared.rglob("*.npy")) - after) == n


def test_a_test_split_with_one_shape_per_class_stops_before_training(tmp_path, monkeypatch):
    """Its retrieval mAP has no query: the cell says so after preprocessing, before the hours
    of the Siamese stage (a ModelNet40 subset with data.test_per_class=1 used to fail in its
    evaluation, after training)."""
    from gwcnn_repro.errors import DatasetError
    from gwcnn_repro.train import experiment

    def no_training(*a, **k):
        raise AssertionError("fit_d0 ran")

    monkeypatch.setattr(experiment, "fit_d0", no_training)
    monkeypatch.setattr(experiment, "classify_histogram", no_training)
    for kind in ("gwcnn", "histogram"):
        cfg = smoke(tmp_path, data__synthetic=SyntheticConfig(3, 5, 4), model__kind=kind)
        with pytest.raises(DatasetError, match="'test' split has at most one shape per class "
                                               r"\(3 classes\), so its retrieval mAP"):
            run_cell(cfg)


def test_tsne_sample_keeps_every_class_in_proportion():
    """ModelNet10's class sizes (fold 0): 1,000 of 4,827 shapes, each class within one shape of
    its share, every class present; the same draw every time; every shape when few."""
    from gwcnn_repro.train.artifacts import tsne_sample

    sizes = [156, 615, 306, 286, 286, 286, 687, 200, 565, 1440]  # sums to 4,827
    labels = np.repeat(np.arange(10), sizes)
    rng = np.random.default_rng(3)
    labels = labels[rng.permutation(labels.size)]  # classes interleaved, as a dataset's order
    idx = tsne_sample(labels, 1000)
    assert idx.size == 1000 and np.all(np.diff(idx) > 0)
    got = np.bincount(labels[idx], minlength=10)
    share = np.array(sizes) * 1000 / labels.size
    assert np.all(np.abs(got - share) < 1), (got, share)
    assert np.array_equal(idx, tsne_sample(labels, 1000))
    assert not np.array_equal(idx, tsne_sample(labels, 1000, seed=1))
    assert np.array_equal(tsne_sample(labels[:600], 1000), np.arange(600))
    tiny = np.r_[np.zeros(999, int), 1]  # a class of one shape keeps it
    assert set(tiny[tsne_sample(tiny, 10)]) == {0, 1}


def test_a_learned_cells_grid_tsne_maps_only_the_sampled_shapes(cache, monkeypatch):
    """The second tSNE plot of a learned cell maps the sample's shapes at the initial grid, not
    every shape (at ModelNet40's size: 1,000 of 12,311), and both plots show those shapes."""
    from gwcnn_repro.evaluation import plots
    from gwcnn_repro.train import artifacts, experiment

    monkeypatch.setattr(artifacts, "TSNE_MAX_SHAPES", 7)
    mapped, plotted = [], []
    real_map, real_plot = experiment.map_shapes, plots.plot_tsne

    def spy_map(data, D0, cfg, **kw):
        mapped.append([r.shape_id for r in data.data.records])
        return real_map(data, D0, cfg, **kw)

    def spy_plot(x, labels, *a, **kw):
        plotted.append((len(x), kw.get("title", "")))
        return real_plot(x, labels, *a, **kw)

    monkeypatch.setattr(experiment, "map_shapes", spy_map)
    monkeypatch.setattr(plots, "plot_tsne", spy_plot)
    monkeypatch.setattr("gwcnn_repro.evaluation.plot_tsne", spy_plot)
    res = run_cell(smoke(cache, paths__output_dir=str(cache / "out")))
    records = res.data.data.records
    picked = artifacts.tsne_sample(res.data.labels, 7)
    assert len(records) == 18 and 7 <= picked.size <= 7 + 3
    # stage 3 maps every shape at the kept D0; the plot maps the sample at the grid, last
    assert len(mapped[-2]) == len(records)
    assert mapped[-1] == [records[i].shape_id for i in picked]
    assert [n for n, _ in plotted] == [picked.size, picked.size]
    assert all(f"({picked.size} of 18 shapes, by class)" in t for _, t in plotted)
    assert Path(res.artifacts["tsne_grid"]).stat().st_size > 100
