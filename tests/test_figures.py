"""The figure cells (conf/figure/, experiment=figures) on the smoke profile, and the rules they
draw with: farthest points, point matching, the back-map Γᵀ, the mesh view, the README."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from gwcnn_repro.cli.run import CONF_DIR, run
from gwcnn_repro.figures import FIGURES, FigureResult, figure_config, write_readme, write_sidecar
from gwcnn_repro.figures.render import View
from gwcnn_repro.figures.shapes import farthest_points, match_points, to_grid, to_points

NAMES = ("fig2", "fig3_4", "fig7", "fig8", "fig9")
PNGS = {"fig2": ["fig2"], "fig3_4": ["fig3", "fig4"], "fig7": ["fig7"], "fig8": ["fig8"],
        "fig9": ["fig9"]}
#: A drawn figure with panels, colour bars and a caption is well above this; an empty canvas
#: or a failed draw is a few kB.
MIN_PNG_BYTES = 30_000


# --- the rules ----------------------------------------------------------------------------------


def _path_metric(n: int) -> np.ndarray:
    x = np.arange(n, dtype=float)
    return np.abs(x[:, None] - x[None, :]) / (n - 1)


def test_farthest_points_start_at_an_end_and_spread():
    D = _path_metric(11)
    pts = farthest_points(D, 3)
    assert set(pts[:2]) == {0, 10} and pts[2] == 5  # both ends, then the middle


def test_match_points_recovers_a_permutation_and_breaks_mirror_ties_by_handedness():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3))
    D = np.linalg.norm(x[:, None] - x[None], axis=-1)
    perm = np.array([3, 0, 4, 1, 2])
    q = match_points(D, D[np.ix_(perm, perm)])
    assert (perm[q] == np.arange(5)).all()
    # A mirror image has the same distances; with positions, the mirror-consistent pairing of
    # two symmetric pairs is told from the swapped one.
    sym = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0.2], [0, -1, 0.2], [0, 0, 1.0]])
    Ds = np.linalg.norm(sym[:, None] - sym[None], axis=-1)
    assert (match_points(Ds, Ds, sym, sym) == np.arange(5)).all()
    mirror = sym * np.array([1, -1, 1])  # y -> -y: B is A's mirror image, point 2 <-> point 3
    q = tuple(match_points(Ds, Ds, sym, mirror))
    assert q in {(0, 1, 3, 2, 4), (1, 0, 2, 3, 4)}  # pairs by position, not by index


def test_back_map_is_the_adjoint_and_keeps_constants():
    from gwcnn_repro.gw import GWSettings, gw_solve, make_grid_metric

    rng = np.random.default_rng(1)
    pts = rng.normal(size=(40, 3))
    D = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    D /= D.max()
    mu = np.full(40, 1 / 40)
    D0 = make_grid_metric(4, "distorted").double()
    g = gw_solve(D0, torch.tensor(D), torch.full((16,), 1 / 16, dtype=torch.float64),
                 torch.tensor(mu), GWSettings(alpha=0.01), n_iter=30).gamma.numpy()  # (16,40)
    # Constants survive both ways (Γμ = 1, Γᵀμ0 = 1), to the Sinkhorn tolerance.
    assert np.allclose(to_grid(g, mu, np.ones(40)), 1.0, atol=1e-4)
    assert np.allclose(to_points(g, np.ones(16)), 1.0, atol=1e-4)
    # Adjoint: <Γ diag(μ) f, h>_μ0 = <f, Γᵀ diag(μ0) h>_μ.
    f, h = rng.normal(size=40), rng.normal(size=16)
    assert np.isclose((to_grid(g, mu, f) * h).sum() / 16, (f * to_points(g, h) * mu).sum())


def test_view_is_a_rotation_and_deterministic():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(200, 3)) * np.array([3.0, 2.0, 1.0])
    for up in ("pca", "x", "y", "z"):
        R = View(v, up).R
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    a, b = View(v).R, View(v.copy()).R
    assert np.array_equal(a, b)
    assert np.ptp(View(v)(v)[:, 0]) > np.ptp(View(v)(v)[:, 2])  # largest extent horizontal


def test_figure_config_rejects_unknown_settings():
    assert figure_config("fig2", {"classes": ["man"], "n_marked": 4}).classes == ("man",)
    with pytest.raises(ValueError, match="unknown settings"):
        figure_config("fig2", {"n_markd": 4})
    with pytest.raises(ValueError, match="unknown figure"):
        figure_config("fig5", {})


def test_readme_lists_every_sidecar_with_its_provenance(tmp_path):
    png = tmp_path / "fig8.png"
    png.write_bytes(b"png")
    res = FigureResult("fig8", {"fig8": png}, "Fig. 8 (ours): a caption.", {"knn1_grid": 0.5},
                       {"classes": "a,b"})
    write_sidecar(res, tmp_path, {"command": "gwcnn-run figure=fig8", "git_commit": "abc",
                                  "machine": "m"})
    text = write_readme(tmp_path).read_text()
    assert "## Fig. 8" in text and "![fig8](fig8.png)" in text and "a caption" in text
    assert "`gwcnn-run figure=fig8`" in text and "`abc`" in text and "knn1_grid" in text
    assert "Not generated yet: fig2, fig3_4, fig7, fig9" in text
    assert "## The timing section (§5)" in text and "Not measured yet" in text


def test_readme_carries_the_timing_section_of_the_training_benchmark(tmp_path):
    """Issue 9's timing section: the paper's five figures beside ours, copied with the
    benchmark's provenance from ``../train_benchmark.md``, and only that section."""
    figs = tmp_path / "figures"
    figs.mkdir()
    (tmp_path / "train_benchmark.md").write_text(
        "# Training benchmark\n\n- command: `gwcnn-bench train`\n- git commit: `c0ffee`\n"
        "- machine: m\n\n| what | value |\n|---|---|\n| epoch | 1 s |\n\n"
        "## The paper's timing section (§5), beside ours\n\nIntro.\n\n"
        "| what | paper (2017 GPU) | ours |\n|---|---:|---:|\n| Γ cold | 1 s | 1.06 s |\n"
        "\n## Later\n\nnot copied\n")
    text = write_readme(figs).read_text()
    section = text.split("## The timing section (§5)")[1]
    assert "`gwcnn-bench train`" in section and "`c0ffee`" in section
    assert "| Γ cold | 1 s | 1.06 s |" in section and "Intro." in section
    assert "not copied" not in section and "| epoch | 1 s |" not in section


# --- the harness --------------------------------------------------------------------------------


def _compose(overrides: list[str], hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=hydra)


def test_experiment_figures_sweeps_every_figure_over_the_split10_cell():
    cfg = _compose(["experiment=figures", "profile=smoke"], hydra=True)
    params = OmegaConf.to_container(cfg.hydra.sweeper.params)
    assert params["cell"] == "split10_learned" and params["seed"] == "0"
    assert params["figure"].split(",") == list(NAMES) == list(FIGURES)
    assert cfg.sweep.name == "figures" and list(cfg.sweep.tables) == []
    for name in NAMES:
        fig = _compose([f"figure={name}", "profile=fast"]).figure
        assert fig.name == name
        settings = {k: v for k, v in OmegaConf.to_container(fig).items()
                    if k not in ("name", "version", "d0", "learn_epochs")}
        figure_config(name, settings)  # every key of the yaml is a setting of the figure


def test_a_figure_changes_no_table_cell_hash(tmp_path):
    from gwcnn_repro.tracking import config_hash, job_hash
    from gwcnn_repro.train.config import CellConfig

    base = _compose(["profile=fast", f"paths.output_dir={tmp_path}"])
    assert "figure" not in base
    conf = OmegaConf.to_container(_compose(["profile=fast", "figure=fig8",
                                            f"paths.output_dir={tmp_path}"]), resolve=True)
    table = OmegaConf.to_container(base, resolve=True)
    fig_cfg, table_cfg = CellConfig.from_dict(conf), CellConfig.from_dict(table)
    assert fig_cfg == table_cfg  # the figure's cell is the table's cell
    assert job_hash(fig_cfg, conf["figure"]) != job_hash(table_cfg)
    assert config_hash(fig_cfg) == config_hash(table_cfg) == job_hash(table_cfg)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """Every figure cell of experiment=figures on the smoke profile, through gwcnn-run's run()."""
    root = tmp_path_factory.mktemp("figs")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    out = {"root": root, "uri": uri, "figures": root / "reports", "summaries": {},
           "seconds": {}}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GWCNN_CACHE", str(root / "cache"))
        mp.setenv("GWCNN_DATA", str(root / "data"))
        torch.set_num_threads(1)
        for name in NAMES:
            t0 = time.perf_counter()
            cfg = _compose([
                f"figure={name}", "profile=smoke", "experiment=figures", f"tracking.uri={uri}",
                f"tracking.group={root / 'sweep'}", f"tracking.command=test {name}",
                f"paths.output_dir={root / name}", f"paths.cache_dir={root / 'cache'}",
                f"paths.figures_dir={out['figures']}",
            ])
            out["summaries"][name] = run(cfg)
            out["seconds"][name] = time.perf_counter() - t0
        out["rerun"] = run(cfg)
    print("figure cells (s):", {k: round(v, 1) for k, v in out["seconds"].items()})
    return out


def _runs(uri: str, flt: str) -> list:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn")
    return client.search_runs([exp.experiment_id], flt, max_results=100)


def test_every_figure_cell_writes_its_pngs(smoke):
    for name in NAMES:
        assert smoke["summaries"][name]["status"] == "finished", name
        for png in PNGS[name]:
            p = smoke["figures"] / f"{png}.png"
            assert p.stat().st_size > MIN_PNG_BYTES, p
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figure_runs_are_tracked_apart_from_the_tables(smoke):
    from gwcnn_repro.report.tables import collect

    runs = _runs(smoke["uri"], "tags.kind = 'figure'")
    assert sorted(r.data.tags["figure"] for r in runs) == sorted(NAMES)
    from mlflow import MlflowClient

    client = MlflowClient(smoke["uri"])
    for r in runs:
        assert r.info.status == "FINISHED" and r.data.metrics["wall_s"] > 0
        arts = {a.path for a in client.list_artifacts(r.info.run_id, "figures")}
        assert {f"figures/{p}.png" for p in PNGS[r.data.tags["figure"]]} <= arts
        assert "caption.md" in {a.path for a in client.list_artifacts(r.info.run_id)}
    parents = _runs(smoke["uri"], "tags.kind = 'parent'")
    assert [p.data.tags["table"] for p in parents] == ["figures"]
    assert collect(smoke["uri"]) == {}  # the table reports see no figure run
    assert smoke["rerun"]["status"] == "skipped"  # resumed like a table cell


def test_toy_loss_drops_and_the_numbers_are_logged(smoke):
    m = smoke["summaries"]["fig3_4"]["metrics"]
    assert m["loss_after"] < 0.9 * m["loss_before"], m
    assert 0 <= m["region_share_before"] <= 1 and 0 <= m["region_share_after"] <= 1
    f2 = smoke["summaries"]["fig2"]["metrics"]
    assert 0 < f2["overlap_matched_mean"] <= 1 and f2["grid_shift_cells_best_d4"] <= (
        f2["grid_shift_cells_mean"] + 1e-9)
    f8 = smoke["summaries"]["fig8"]["metrics"]
    assert f8["n_classes"] == 3 and 0 <= f8["knn1_grid"] <= 1
    f9 = smoke["summaries"]["fig9"]["metrics"]
    assert f9["first_channels"] == 8 and f9["last_channels"] == 16  # smoke CNN: [8, 16]


def test_figures_readme_lists_all_figures_with_their_commands(smoke):
    text = (smoke["figures"] / "README.md").read_text()
    for name in NAMES:
        doc = json.loads((smoke["figures"] / f"{name}.json").read_text())
        assert doc["command"].endswith(f"test {name}") and doc["profile"] == "smoke"
        assert doc["command"].startswith("GWCNN_DATA=")  # the data root it read
        assert f"test {name}`" in text
        for png in PNGS[name]:
            assert f"({png}.png)" in text
    assert "Not generated yet" not in text
    assert "Paper's Fig. 8" in text and "Geometry images are not part of this project" in text
    def d0(name):
        return json.loads((smoke["figures"] / f"{name}.json").read_text())["notes"]["d0_source"]

    # No table run in this store: Fig. 7 learns D0, Figs. 8 and 9 reuse it.
    assert d0("fig7").startswith("learned by this job") and "no table run" in d0("fig7")
    assert d0("fig8").startswith("learned by an earlier figure job")
    assert d0("fig9").startswith("learned by an earlier figure job")


def test_auto_d0_is_the_table_runs_learned_d0(smoke, tmp_path, monkeypatch):
    from mlflow import MlflowClient

    from gwcnn_repro.cli.figure_job import D0_ARTIFACT, _from_store, resolve_d0
    from gwcnn_repro.cli.run import resolved
    from gwcnn_repro.figures import load_cell_data
    from gwcnn_repro.tracking import config_hash
    from gwcnn_repro.train.config import CellConfig
    from gwcnn_repro.train.metric_learning import EpochRecord, MetricLearningResult

    monkeypatch.setenv("GWCNN_CACHE", str(smoke["root"] / "cache"))
    uri = f"sqlite:///{tmp_path / 'tables.db'}"
    conf = resolved(_compose(["figure=fig7", "profile=smoke", f"tracking.uri={uri}",
                              f"paths.output_dir={tmp_path}"]))
    cfg = CellConfig.from_dict(conf)
    client = MlflowClient(uri)
    exp = client.create_experiment("gwcnn")
    assert _from_store(uri, conf, cfg) is None
    # A FINISHED table cell run of the same settings, with its learned D0 as run_cell logs it.
    h = config_hash(cfg)
    run = client.create_run(exp, tags={"kind": "cell", "cell": "split10_learned",
                                       "profile": "smoke", "seed": "0", "config_hash": h})
    data = load_cell_data(cfg)
    D0 = data.D0_init * 0.9 + 0.05
    rec = EpochRecord(0, 1.0, 1.0, 1.0, 0.1, 0.1, 1, 0, 0)
    path = MetricLearningResult(D0, 1, 1.0, [rec, dataclasses.replace(rec, epoch=1)]).save(
        tmp_path / "learned_D0.pt")
    client.log_artifact(run.info.run_id, str(path), "model")
    client.set_terminated(run.info.run_id)
    assert D0_ARTIFACT == "model/learned_D0.pt"
    got, label, source = resolve_d0("auto", conf, data, tmp_path)
    assert torch.equal(got, D0) and label == "learned D0 (Siamese epoch 1 of 1)"
    assert run.info.run_id in source and h in source
    grid, label, _ = resolve_d0("grid", conf, data, tmp_path)
    assert torch.equal(grid, data.D0_init) and label == "distorted grid"
