"""Every Hydra config composes, every cell builds a valid CellConfig, the hash and the report
tables behave (no training here: fast)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from gwcnn_repro.cli.run import CONF_DIR, resolved
from gwcnn_repro.errors import SettingError
from gwcnn_repro.report.paper import ROWS, tables_of_cell
from gwcnn_repro.tracking import config_hash, settings_hash
from gwcnn_repro.tracking.runs import parent_key, process_alive, process_tag, sweep_parent_keys
from gwcnn_repro.train.config import CellConfig

CELLS = sorted(p.stem for p in (CONF_DIR / "cell").glob("*.yaml"))
EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
PROFILES = ("paper", "fast", "smoke")
TABLES = ("table1", "table2", "table3", "table4")


def _compose(overrides: list[str], hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=hydra)


def _conf(overrides: list[str], tmp_path: Path) -> dict:
    return resolved(_compose([*overrides, f"paths.output_dir={tmp_path}"]))


def build_cell_config(conf: dict) -> CellConfig:
    return CellConfig.from_dict(conf)


def _hash(overrides: list[str], tmp_path: Path) -> str:
    return config_hash(build_cell_config(_conf(overrides, tmp_path)))


def _sweep(experiment: str, profile: str = "smoke") -> tuple[list[str], list[str]]:
    cfg = _compose([f"experiment={experiment}", f"profile={profile}"], hydra=True)
    params = OmegaConf.to_container(cfg.hydra.sweeper.params, resolve=True)
    parser = OverridesParser.create()

    def values(key: str) -> list[str]:  # the sweep as Hydra expands it
        o = parser.parse_override(f"{key}={params[key]}")
        return list(o.sweep_string_iterator()) if o.is_sweep_override() else [str(o.value())]

    return values("cell"), values("seed")


def test_the_layout_has_one_group_per_concern():
    groups = {"data", "features", "distance", "grid", "solver", "metric_learning", "model",
              "trainer", "resources", "tracking", "paths", "profile", "cell", "experiment"}
    assert groups <= {p.name for p in CONF_DIR.iterdir() if p.is_dir()}
    assert (CONF_DIR / "hydra" / "launcher").is_dir()
    assert set(EXPERIMENTS) == {*TABLES, "figures", "paper", "shrec"}  # shrec: Tables 1-3
    # T1 x2 (split 10 shared with T2) + 2 no-map baselines, T2 +3 (the learned row under our
    # protocol, shared with T3), T3 +3, T4 x2 + 2 no-map baselines
    assert len(CELLS) == 14


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_every_experiment_composes_and_sweeps_existing_cells(experiment, profile):
    cells, seeds = _sweep(experiment, profile)
    assert cells and set(cells) <= set(CELLS), cells
    assert len(cells) == len(set(cells)), "a cell listed twice would run twice"
    assert all(s.strip().isdigit() for s in seeds)
    text = (CONF_DIR / "experiment" / f"{experiment}.yaml").read_text()
    assert text.startswith("# @package _global_") and "gwcnn-run -m experiment=" in text


def test_paper_runs_every_table_cell_once():
    cells, _ = _sweep("paper")
    union = [c for t in TABLES for c in _sweep(t)[0]]
    assert sorted(cells) == sorted(set(union)) == CELLS
    # The shared cell is listed by Tables 1, 2 and 3 and swept once; our protocol's by Table 2.
    assert union.count("split10_learned_paper") == 3 and cells.count("split10_learned_paper") == 1
    assert union.count("split10_learned") == 1 and cells.count("split10_learned") == 1


@pytest.mark.parametrize("profile", PROFILES)
def test_the_papers_learned_cells_run_the_papers_protocol(profile, tmp_path):
    """Every learned cell of Tables 1-4 learns D0 as §4 does (warm chain, the smallest training
    loss kept); only Table 2's extra row, split10_learned, runs ours."""
    protocols = {}
    for cell in CELLS:
        cc = build_cell_config(_conf([f"cell={cell}", f"profile={profile}"], tmp_path))
        if cc.grid.kind == "learned":
            ml = cc.metric_learning
            protocols[cell] = ml.protocol
            if ml.protocol == "paper":
                assert ml.cold_refresh_every == 0, cell  # the paper's chain is never dropped
    assert protocols == {c: "cold" if c == "split10_learned" else "paper" for c in (
        "split16_learned", "split10_learned_paper", "split10_learned", "split10_euclidean",
        "split10_gc_cf", "split10_gc", "modelnet10", "modelnet40")}


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize("profile", PROFILES)
def test_every_cell_builds_a_valid_cell_config(cell, profile, tmp_path):
    conf = _conf([f"cell={cell}", f"profile={profile}"], tmp_path)
    cc = build_cell_config(conf)  # validates
    assert cc.paths.output_dir == str(tmp_path) and conf["cell"]["name"] == cell
    assert conf["cell"]["tables"] == tables_of_cell(cell)
    if profile == "smoke":
        assert cc.data.dataset == "synthetic" and cc.data.n_points <= 64 and cc.grid.size == 8
        # the stand-in of the cell's real data: ModelNet's layout for the ModelNet cells, as
        # point clouds for ModelNet40
        want = {"modelnet10": "modelnet", "modelnet40": "modelnet_points"}.get(
            cell.removesuffix("_baseline"), "shrec")
        assert cc.data.synthetic.layout == want
    else:
        assert cc.data.dataset == ("modelnet" if cell.startswith("modelnet") else "shrec")
    if cell.startswith("modelnet"):  # §5's ModelNet settings, the rigid features
        assert cc.features.use == ("dhist", "pca", "height")
    if cell in ("modelnet10", "modelnet40"):
        assert cc.metric_learning.margin == "auto"
        assert (cc.trainer.l2, cc.trainer.weight_decay) == (1e-3, 1e-4)
    text = (CONF_DIR / "cell" / f"{cell}.yaml").read_text()
    assert text.startswith("# @package _global_") and "gwcnn-run" in text
    for r in ROWS:  # the header quotes the paper's value of every row the cell reproduces
        if r.cell == cell and r.gwcnn[0] is not None:
            assert f"{r.gwcnn[0]:g}" in text and f"{r.gwcnn[1]:.2f}" in text


def test_cells_set_what_their_tables_compare(tmp_path):
    def cc(cell, profile="paper"):
        return build_cell_config(_conf([f"cell={cell}", f"profile={profile}"], tmp_path))

    shared = cc("split10_learned")
    assert (shared.data.split, shared.grid.kind, shared.distance.kind, shared.features.use) == (
        "10", "learned", "geodesic", ("gc", "cf", "wks"))
    assert cc("split16_learned").data.split == "16"
    base = cc("split10_baseline")  # the no-map row: the shared cell's data, no map
    assert (base.model.kind, base.data.split, base.distance.kind, base.features.use) == (
        "histogram", "10", "geodesic", ("gc", "cf", "wks"))
    assert shared.model.kind == "gwcnn" and cc("split16_baseline").data.split == "16"
    assert cc("split10_distorted").grid.kind == "distorted"
    aug = cc("split10_augmented")
    assert aug.grid.kind == "regular" and aug.trainer.augment_d4
    assert cc("split10_euclidean").distance.kind == "euclidean"
    assert cc("split10_gc_cf").features.use == ("gc", "cf")
    assert cc("split10_gc").features.use == ("gc",)
    # Table 3's ablations share one preprocessing: every cell prepares all three features.
    # The SHREC ones all three intrinsic features; Table 4's two cells the rigid set of §5.
    prepared = {c: cc(c).features.prepare for c in CELLS}
    assert {p for c, p in prepared.items() if not c.startswith("modelnet")} == {
        ("gc", "cf", "wks")}
    assert prepared["modelnet10"] == prepared["modelnet40"] == ("dhist", "pca", "height")
    mn = cc("modelnet10")
    assert mn.metric_learning.epochs == 10 and mn.trainer.l2 == 1e-3
    assert mn.trainer.weight_decay == 1e-4


def test_folder_data_reads_root_and_train_fraction(tmp_path):
    root = str(tmp_path / "mine")
    for cell in ("split10_learned", "split10_distorted"):  # data=folder beats the cell's data
        cc = build_cell_config(_conf(["data=folder", f"data.root={root}", f"cell={cell}",
                                      "profile=fast"], tmp_path))
        assert (cc.data.dataset, cc.data.root, cc.data.train_fraction) == ("folder", root, 0.5)
    conf = _conf(["data=folder", f"data.root={root}", "data.train_fraction=0.7"], tmp_path)
    assert build_cell_config(conf).data.train_fraction == 0.7
    # smoke swaps in the synthetic shapes unless data.dataset=folder comes after it
    smoke = ["data=folder", f"data.root={root}", "profile=smoke"]
    assert build_cell_config(_conf(smoke, tmp_path)).data.dataset == "synthetic"
    cc = build_cell_config(_conf([*smoke, "data.dataset=folder"], tmp_path))
    assert (cc.data.dataset, cc.data.root, cc.data.n_points) == ("folder", root, 50)
    # two folders are two runs (data.name holds the root); a fixed data.name survives a move
    h = config_hash(build_cell_config(conf))
    assert _hash(["data=folder", f"data.root={root}2", "data.train_fraction=0.7"], tmp_path) != h
    named = ["data=folder", "data.name=mine"]
    assert _hash([*named, "data.root=/a"], tmp_path) == _hash([*named, "data.root=/b"], tmp_path)
    assert _hash(["data=folder", f"data.root={root}"], tmp_path) != h
    # the schema's root (null) stands under folder.yaml's ???: the typed config names the key
    with pytest.raises(SettingError, match=r"data\.root=None is not allowed"):
        build_cell_config(_conf(["data=folder"], tmp_path))
    with pytest.raises(SettingError, match="train_fraction"):
        build_cell_config(_conf(["data=folder", f"data.root={root}", "data.train_fraction=1"],
                                tmp_path))
    text = (CONF_DIR / "data" / "folder.yaml").read_text()
    assert "gwcnn-run data=folder data.root=DIR" in text


def test_profiles_hold_the_papers_settings(tmp_path):
    p = build_cell_config(_conf(["profile=paper"], tmp_path))
    assert (p.data.n_points, p.grid.size, p.solver.alpha, p.solver.n_iter_cold) == (
        1000, 32, 0.005, 50)
    assert (p.metric_learning.epochs, p.solver.n_iter_warm, p.trainer.epochs) == (
        100, 5, 200)
    f = build_cell_config(_conf(["profile=fast"], tmp_path))
    # fast (895269d): 4 cold-refreshed Siamese epochs, 1 seed
    assert f.data.n_points == 500 and f.metric_learning.epochs == 4 and f.trainer.epochs == 100
    assert f.metric_learning.cold_refresh_every == 1
    assert _sweep("table1", "fast")[1] == ["0"]
    assert _sweep("table1", "smoke")[1] == ["0", "1"]


@pytest.mark.parametrize("launcher,plugin", [
    ("slurm", "submitit"), ("submitit_local", "submitit"), ("ray", "ray"), ("joblib", "joblib"),
    ("local", "joblib"),
])
def test_launcher_configs_compose(launcher, plugin):
    cfg = _compose(["experiment=paper", f"hydra/launcher={launcher}"], hydra=True)
    assert plugin in cfg.hydra.launcher._target_.lower()


def test_default_launcher_is_joblib_and_the_callback_is_installed():
    cfg = _compose([], hydra=True)
    assert "joblib" in cfg.hydra.launcher._target_.lower()
    assert cfg.hydra.callbacks.tracking._target_.endswith("TrackingCallback")
    assert cfg.tracking.uri in ("sqlite:///mlflow.db", __import__("os").environ.get(
        "MLFLOW_TRACKING_URI"))


def test_config_hash_covers_results_not_paths_or_resources(tmp_path):
    base = build_cell_config(_conf(["profile=smoke"], tmp_path))
    h = config_hash(base)
    same = _conf(["profile=smoke", "paths.cache_dir=/elsewhere", "resources.n_jobs=2",
                  "resources.torch_threads=2", "tracking.uri=sqlite:////tmp/other.db",
                  "data.root=/moved", "profile.n_seeds=4"], tmp_path / "other")
    assert config_hash(build_cell_config(same)) == h
    assert _hash(["profile=smoke", "seed=1"], tmp_path) != h
    seed1 = build_cell_config(_conf(["profile=smoke", "seed=1"], tmp_path))
    assert settings_hash(seed1) == settings_hash(base)
    assert _hash(["profile=smoke", "trainer.lr=1e-2"], tmp_path) != h
    assert _hash(["profile=fast"], tmp_path) != h
    # Siamese settings count only when D0 is learned.
    fixed = ["profile=smoke", "cell=split10_distorted"]
    assert _hash([*fixed, "metric_learning.lr=0.5"], tmp_path) == _hash(fixed, tmp_path)
    assert _hash(["profile=smoke", "metric_learning.lr=0.5"], tmp_path) != h


@pytest.mark.parametrize("profile", PROFILES)
def test_every_cell_x_seed_of_a_profile_has_its_own_hash(profile, tmp_path):
    cells, seeds = _sweep("paper", profile)
    hashes = {_hash([f"cell={c}", f"seed={s}", f"profile={profile}"], tmp_path)
              for c in cells for s in seeds}
    assert len(hashes) == len(cells) * len(seeds)


def test_parent_keys():
    assert parent_key([1, 2, 3], [1, 2, 3, 4], "paper") == "1"
    assert parent_key([1, 2, 3], [2], "table2") == "2"
    assert parent_key([1, 2, 3], [], "figures") == "figures"
    assert parent_key([4], [], "single") == "4"
    assert sweep_parent_keys([1, 2], "x") == ["1", "2"]
    assert sweep_parent_keys([], "figures") == ["figures"]
    assert sweep_parent_keys([], "single") == []


def test_process_tags_tell_a_live_process_from_a_dead_one():
    import subprocess
    import sys

    assert process_alive(process_tag()) is True
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    tag = process_tag(p.pid)
    p.wait()
    assert process_alive(tag) is False
    assert process_alive("another-host:1:1") is None
