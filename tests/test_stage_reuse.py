"""A figure, prepare_cells and the benchmarks run a cell's own stages (issue 15): no second
wiring of index -> preprocess -> normalise -> channels -> initial D0 -> maps.

Each stage of :mod:`gwcnn_repro.train.experiment` is wrapped by a counter; every consumer must
go through it (they look the stages up on the module when they call them). On the smoke-sized
synthetic shapes (conf/profile/smoke.yaml) and tiny benchmark settings: seconds, no real data.
"""

from __future__ import annotations

import ast
import importlib.util
from collections import Counter
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, REPO_DIR, resolved
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig

STAGES = ("prepare_cell_data", "fit_d0", "map_shapes", "classify", "evaluate")
#: Every consumer of the stages, by path under the repository.
CONSUMERS = ("gwcnn_repro/figures", "gwcnn_repro/cli/figure_job.py", "gwcnn_repro/cli/prepare.py",
             "scripts/prepare_cells.py", "gwcnn_repro/bench/train.py",
             "gwcnn_repro/bench/modelnet.py")
#: What the stages wire; a consumer calling one of these would be a second wiring.
PIECES = ("prepare_lazy_dataset", "fit_normalizer", "FeatureNormalizer", "make_grid_metric",
          "index_shrec", "index_modelnet", "index_folder", "make_synthetic_dataset",
          "map_images", "learn_metric", "train_classifier", "finetune_end_to_end",
          "MetricAlignment", "MapSettings", "ClassifierConfig", "build_cell_config")


@pytest.fixture
def calls(monkeypatch):
    """The stage calls made while the test runs: a list of (stage, args, kwargs, result)."""
    log: list[tuple] = []

    def counter(name: str, stage):
        def counted(*a, **kw):
            out = stage(*a, **kw)
            log.append((name, a, kw, out))
            return out

        return counted

    for name in STAGES:
        monkeypatch.setattr(experiment, name, counter(name, getattr(experiment, name)))
    return log


def _count(log) -> Counter:
    return Counter(name for name, *_ in log)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """One cache for the module: the smoke shapes are prepared once."""
    return tmp_path_factory.mktemp("cache")


def _smoke(cache: Path, *overrides: str) -> dict:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return resolved(compose("config", overrides=[
            "profile=smoke", f"paths.cache_dir={cache}", f"paths.output_dir={cache / 'out'}",
            *overrides]))


def _names(path: Path) -> set[str]:
    """Every name the code of ``path`` imports or uses (not its docstrings or comments)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.alias):
            names.add(node.name.rsplit(".", 1)[-1])
        elif isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
    return names


def test_no_consumer_wires_the_pieces_of_a_cell_itself():
    files = [p for c in CONSUMERS for p in sorted((REPO_DIR / c).rglob("*.py"))
             or [REPO_DIR / c]]
    assert len(files) >= 14
    for p in files:
        used = sorted(_names(p) & set(PIECES))
        assert not used, f"{p.relative_to(REPO_DIR)} wires {used} itself"


def test_prepare_cells_runs_stage_1_and_the_maps_at_the_initial_d0(cache, calls, capsys):
    spec = importlib.util.spec_from_file_location("prepare_cells",
                                                  REPO_DIR / "scripts/prepare_cells.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    from gwcnn_repro.cli import prepare

    assert script.main is prepare.main  # the script is a wrapper of the package's main
    argv = ["--jobs", "1", "--threads", "1", "--no-progress", "profile=smoke",
            f"paths.cache_dir={cache}"]
    assert script.main(argv) == 0
    assert _count(calls) == {"prepare_cell_data": 1, "map_shapes": 1}
    (_, (cfg,), _, data), (_, (data2, D0, cfg2), kw, maps) = calls
    assert isinstance(cfg, CellConfig) and cfg.data.dataset == "synthetic"
    assert cfg.resources.n_jobs == 1 and cfg2 is cfg and data2 is data
    assert D0 is data.D0_init and kw == {"timings": False} and maps.solved == len(data.data)
    assert "cold maps at the distorted grid: 0 cached" in capsys.readouterr().out
    # what it is for: the cell's stage 3 then reads every Γ from the cache
    assert experiment.map_shapes(data, data.D0_init, cfg, timings=False).hits == len(data.data)


def test_a_figure_is_drawn_from_the_stages(cache, calls, tmp_path):
    from gwcnn_repro.figures import load_cell_data, make_figure

    torch.set_num_threads(1)
    cfg = CellConfig.from_dict(_smoke(cache, "figure=fig2"))
    data = load_cell_data(cfg)
    assert _count(calls) == {"prepare_cell_data": 1}
    assert isinstance(data, experiment.CellData) and calls[0][3].D0_init is data.D0_init
    assert data.cfg is cfg and data.D0_label == f"{cfg.grid.initial} grid"

    make_figure("fig2", data, {}, tmp_path)
    assert _count(calls)["map_shapes"] == 1
    _, (sub, D0, cfg2), kw, _ = calls[-1]
    assert D0 is data.D0_init and cfg2 is cfg and kw == {"timings": False} and len(sub.data) == 2
    # the figure's images are the cell's: the same stage, the same Γ cache
    idx = [0, len(data.data) - 1]
    whole = experiment.map_shapes(data, data.D0_init, cfg, timings=False).images
    assert torch.equal(data.images(idx, data.D0_init), whole[idx])

    calls.clear()
    make_figure("fig9", data, {"epochs": 1}, tmp_path, D0=data.D0_init)
    assert _count(calls) == {"map_shapes": 2, "classify": 1, "evaluate": 1}
    _, (_, maps, ccfg), _, _ = next(c for c in calls if c[0] == "classify")
    assert maps.images.shape[0] == len(data.data) and ccfg.trainer.epochs == 1


def _bench(*argv: str) -> int:
    from gwcnn_repro.bench import main

    return main(list(argv))


def test_the_training_benchmark_runs_the_stages(tmp_path, calls, monkeypatch):
    from gwcnn_repro.data import make_synthetic_dataset

    root = tmp_path / "shrec"
    make_synthetic_dataset(root, n_classes=3, n_per_class=4, n_train=2, n_vertices=200)
    monkeypatch.setenv("GWCNN_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "train.md"
    assert _bench("train", "--root", str(root), "--n", "24", "--grid", "8", "--shapes", "3",
                  "--pairs", "2", "--val-pairs", "2", "--epochs", "2", "--jobs", "1",
                  "--finetune", "--report", str(out)) == 0
    # one prepare + Siamese stage per form (dense, factored D, factored D and D0: default
    # --forms); the classifier once; fine-tuning re-maps every shape cold at the new D0
    assert _count(calls) == {"prepare_cell_data": 3, "fit_d0": 3, "classify": 1,
                             "map_shapes": 1}
    cfg = calls[0][1][0]
    assert (cfg.data.n_points, cfg.grid.size, cfg.metric_learning.epochs) == (24, 8, 2)
    assert cfg.trainer.finetune_epochs == 2
    data = calls[0][3]
    assert len(data.train) == 3 and len(data.data) == 6  # 3 spread training shapes + a test each
    text = out.read_text()
    assert "6 shapes (3 train, 3 test)" in text and "end-to-end fine-tuning" in text


def test_the_modelnet_benchmark_runs_the_stages(tmp_path, calls, monkeypatch):
    from gwcnn_repro.data import make_synthetic_dataset

    root = tmp_path / "mn"
    make_synthetic_dataset(root, n_classes=3, n_per_class=4, n_train=3, layout="modelnet_points",
                           cloud_points=200)
    monkeypatch.setenv("GWCNN_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "mn.md"
    assert _bench("modelnet", "--dataset", "modelnet40", "--root", str(root), "--n", "24",
                  "--grid", "8", "--train-per-class", "2", "--test-per-class", "1",
                  "--pairs", "2", "--val-pairs", "2", "--jobs", "1", "--threads", "1",
                  "--report", str(out)) == 0
    assert _count(calls) == {"prepare_cell_data": 1, "fit_d0": 1, "map_shapes": 1,
                             "classify": 1}
    cfg, data = calls[0][1][0], calls[0][3]
    assert (cfg.data.train_per_class, cfg.data.test_per_class) == (2, 1)
    assert cfg.features.use == ("dhist", "pca", "height") and len(data.data) == 9
    maps = next(c for c in calls if c[0] == "map_shapes")
    assert maps[1][1] is calls[1][3].D0  # the maps are at the D0 stage 2 kept
    assert "9 shapes (12 indexed)" in out.read_text()


def test_prepare_cells_turns_a_dataset_it_cannot_use_into_a_usage_error(cache, capsys,
                                                                         tmp_path):
    from gwcnn_repro.cli import prepare

    missing = tmp_path / "no_shrec_here"
    argv = ["--jobs", "1", "--threads", "1", "--no-progress", "profile=fast",
            "cell=split10_baseline", f"data.root={missing}", f"paths.cache_dir={cache}"]
    with pytest.raises(SystemExit) as e:  # a DatasetError, not a traceback
        prepare.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "Traceback" not in err
