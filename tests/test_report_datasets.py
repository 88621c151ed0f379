"""Reports by dataset and what parent runs carry: a ``data=folder`` sweep of a paper cell never
reaches the paper's tables (nor the claims), it gets its own table; each parent is named by
table, profile and sweep (and data when not the paper's) and logs its cells' aggregates,
checked against hand computations. Runs fabricated in a SQLite store under tmp_path."""

from __future__ import annotations

import csv
import itertools
import math
import re

import pytest
from hydra import compose, initialize_config_dir

from gwcnn_repro.report import claims as cl
from gwcnn_repro.report.tables import (
    PAPER,
    collect,
    collect_all,
    dataset_file,
    parent_tags,
    summarise_parent,
    write_reports,
)
from gwcnn_repro.tracking.runs import close_parents, ensure_parents

_clock = itertools.count(1)
FOLDER = {"name": "folder:/x/mymeshes", "dataset": "folder", "root": "/x/mymeshes"}
SHREC = {"name": "shrec", "dataset": "shrec", "root": "$GWCNN_DATA/shrec_16", "split": "10"}
#: (sweep, data, cell, tables, accuracies by seed, mAPs by seed); the folder sweep ends last,
#: so a report that ignored the data would take its runs for Table 2's cells.
RUNS = [
    ("A", SHREC, "split10_distorted", "2", [0.90, 0.92, 0.94], [0.80, 0.82, 0.84]),
    ("A", SHREC, "split10_learned", "2,3", [0.86, 0.88], [0.70, 0.74]),
    ("B", FOLDER, "split10_distorted", "2", [0.70, 0.80, 0.75], [0.60, 0.66, 0.63]),
    ("B", FOLDER, "split10_baseline", "1", [0.60, 0.64], [0.50, 0.52]),
]
GROUP = {"A": "sweeps/paper-data", "B": "sweeps/my-meshes"}


def _run(client, exp: str, sweep: str, data: dict, cell: str, tables: str, seed: int,
         acc: float, mp: float, parent: str) -> str:
    end = next(_clock) * 3_600_000
    tags = {"kind": "cell", "cell": cell, "seed": str(seed), "profile": "fast",
            "tables": tables, "sweep_group": GROUP[sweep], "git_commit": "abc123",
            "settings_hash": f"h-{cell}-{data['dataset']}", "mlflow.parentRunId": parent}
    rid = client.create_run(exp, start_time=end - 60_000, tags=tags).info.run_id
    for k, v in data.items():
        client.log_param(rid, f"data.{k}", v)
    client.log_metric(rid, "test_accuracy", acc)
    client.log_metric(rid, "test_map", mp)
    client.set_terminated(rid, "FINISHED", end_time=end)
    return rid


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Two sweeps (A on SHREC'11, B on a folder), their parents closed with their summaries."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking import ensure_store

    uri = f"sqlite:///{tmp_path_factory.mktemp('datasets')}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    parents = {}
    for sweep, data, keys in (("A", SHREC, ["2", "3"]), ("B", FOLDER, ["1", "2"])):
        per_key = {k: parent_tags(k, data, "fast", GROUP[sweep]) for k in keys}
        made = ensure_parents(uri, exp, GROUP[sweep], keys, {"profile": "fast"}, per_key)
        parents[sweep] = {k: rid for k, (rid, _) in made.items()}
    for sweep, data, cell, tables, accs, maps in RUNS:
        parent = parents[sweep][tables.split(",")[0]]
        for seed, (a, m) in enumerate(zip(accs, maps, strict=True)):
            _run(client, exp, sweep, data, cell, tables, seed, a, m, parent)
    for sweep in GROUP:
        close_parents(uri, exp, GROUP[sweep], summarise=summarise_parent)
    return {"uri": uri, "client": client, "parents": parents}


def _std(v: list[float]) -> float:
    m = sum(v) / len(v)
    return math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


def test_runs_are_grouped_by_their_data(store):
    groups = collect_all(store["uri"])
    assert set(groups) == {PAPER, "folder:mymeshes"}
    assert sorted(groups[PAPER]) == ["split10_distorted", "split10_learned"]
    assert sorted(groups["folder:mymeshes"]) == ["split10_baseline", "split10_distorted"]
    paper = collect(store["uri"])  # what the paper's tables (and older callers) read
    assert paper["split10_distorted"].accuracy == [0.90, 0.92, 0.94]


def test_a_folder_run_is_in_its_datasets_table_and_never_beside_the_paper(store, tmp_path):
    written = write_reports(store["uri"], tmp_path)
    assert {p.name for p in written} == {
        *(f"table{t}.{e}" for t in (1, 2, 3, 4) for e in ("md", "csv")), "README.md",
        "dataset_folder_mymeshes.md"}
    t2 = (tmp_path / "table2.md").read_text()
    # SHREC'11 runs only: 92.0 ± 2.0 against the paper's 88.66 (Δ +3.3); never the folder's 75.0
    assert ("| distorted grid, no learning | **GWCNN** (`split10_distorted`) | 88.66 | 0.85 | "
            "92.0 ± 2.0 | 0.82 ± 0.02 | +3.3 | -0.03 | 3 |") in t2
    assert "75.0" not in t2 and "-13.7" not in t2 and "folder" not in t2
    t1 = (tmp_path / "table1.md").read_text()  # the folder's no-map runs: not Table 1's
    assert "`split10_baseline`) | – | – | not run |" in t1.replace("| 10 train / 10 test ", "")
    rows = list(csv.DictReader((tmp_path / "table2.csv").open()))
    ours = {r["cell"]: r for r in rows if r["cell"]}
    assert float(ours["split10_distorted"]["ours_accuracy_mean"]) == pytest.approx(92.0)
    ds = (tmp_path / "dataset_folder_mymeshes.md").read_text()
    assert ds.startswith("# Our runs on `folder:mymeshes`")
    assert "| cell | acc. | mAP | seeds | no map | no map acc. | no map mAP |" in ds
    # 75.0 ± 5.0 (0.70, 0.80, 0.75); the no-map runs beside it: 62.0 ± 2.8 (0.60, 0.64)
    assert ("| `split10_distorted` | 75.0 ± 5.0 | 0.63 ± 0.03 | 3 | `split10_baseline` | "
            "62.0 ± 2.8 | 0.51 ± 0.01 |") in ds
    assert "88.66" not in ds and "paper acc." not in ds and "Δ acc." not in ds
    assert "`split10_baseline` |" not in ds.split("| `split10_distorted`")[0]  # not its own row
    readme = (tmp_path / "README.md").read_text()
    assert "| [folder:mymeshes](dataset_folder_mymeshes.md) | 2 | 2, 3 | fast |" in readme
    assert dataset_file("synthetic-shrec_c3_n6_t4") == "dataset_synthetic-shrec_c3_n6_t4.md"


def test_the_index_links_the_reports_written_beside_the_tables(store, tmp_path):
    out = tmp_path / "reports"
    write_reports(store["uri"], out, see_also={"the claims": tmp_path / "reports" / "claims.md",
                                               "the progress": tmp_path / "prog" / "p.md",
                                               "not written": None})
    readme = (out / "README.md").read_text()
    assert readme.endswith("See also:\n\n- [the claims](claims.md)\n"
                           "- [the progress](../prog/p.md)\n")
    write_reports(store["uri"], out)
    assert "See also" not in (out / "README.md").read_text()


def test_the_claims_read_only_the_papers_data(store):
    runs = cl.select_runs(cl.read_runs(store["uri"]), "fast")
    assert [r.metrics["test_accuracy"] for r in runs["split10_distorted"]] == [0.90, 0.92, 0.94]
    assert "split10_baseline" not in runs  # its only runs read the folder


def _parent(store, sweep: str, key: str):
    return store["client"].get_run(store["parents"][sweep][key])


def test_parents_are_named_by_table_profile_data_and_sweep(store):
    p2 = _parent(store, "A", "2")
    assert re.fullmatch(r"table2 · fast · [0-9a-f]{4}", p2.info.run_name), p2.info.run_name
    assert p2.data.tags["dataset"] == "shrec11" and p2.info.status == "FINISHED"
    assert "| distorted grid, no learning | GWCNN | `split10_distorted` | 88.66 | 0.85 |" in (
        p2.data.tags["mlflow.note.content"])
    f2 = _parent(store, "B", "2")
    assert re.fullmatch(r"table2 · fast · folder:mymeshes · [0-9a-f]{4}", f2.info.run_name)
    assert f2.data.tags["dataset"] == "folder:mymeshes"
    assert "88.66" not in f2.data.tags["mlflow.note.content"]  # no paper number beside it
    assert p2.info.run_name[-4:] != f2.info.run_name[-4:]  # the two sweeps' short ids


def test_parents_carry_their_cells_aggregates_and_report(store):
    client = store["client"]
    m = _parent(store, "A", "2").data.metrics
    assert m["split10_distorted/test_accuracy_mean"] == pytest.approx(0.92)
    assert m["split10_distorted/test_accuracy_std"] == pytest.approx(_std([0.90, 0.92, 0.94]))
    assert m["split10_distorted/test_accuracy_std"] == pytest.approx(0.02)
    assert m["split10_distorted/test_map_mean"] == pytest.approx(0.82)
    assert m["split10_distorted/test_map_std"] == pytest.approx(0.02)
    assert m["split10_distorted/n_runs"] == 3
    assert m["split10_learned/test_accuracy_mean"] == pytest.approx(0.87)
    assert m["split10_learned/test_map_std"] == pytest.approx(_std([0.70, 0.74]))
    # Table 3's parent: the shared cell (whose runs hang under Table 2's), not Table 2's own
    m3 = _parent(store, "A", "3").data.metrics
    assert "split10_learned/test_accuracy_mean" in m3 and "split10_distorted/n_runs" not in m3
    rid = store["parents"]["A"]["2"]
    assert [f.path for f in client.list_artifacts(rid, "report")] == ["report/table2.md"]
    text = open(client.download_artifacts(rid, "report/table2.md")).read()
    assert "| 88.66 | 0.85 | 92.0 ± 2.0 | 0.82 ± 0.02 | +3.3 |" in text
    # the folder sweep's Table 2 parent: its runs only, in its dataset's table
    fm = _parent(store, "B", "2").data.metrics
    assert fm["split10_distorted/test_accuracy_mean"] == pytest.approx(0.75)
    assert fm["split10_distorted/test_accuracy_std"] == pytest.approx(0.05)
    fid = store["parents"]["B"]["2"]
    assert [f.path for f in client.list_artifacts(fid, "report")] == [
        "report/dataset_folder_mymeshes.md"]
    b1 = _parent(store, "B", "1").data.metrics
    assert b1["split10_baseline/test_accuracy_mean"] == pytest.approx(0.62)
    assert b1["split10_baseline/test_accuracy_std"] == pytest.approx(_std([0.60, 0.64]))


def test_a_reopened_parent_logs_its_summary_once(store):
    from gwcnn_repro.tracking.runs import search_all

    client, rid = store["client"], store["parents"]["A"]["2"]
    exp = client.get_run(rid).info.experiment_id
    ensure_parents(store["uri"], exp, GROUP["A"], ["2"], {"profile": "fast"})  # reopened
    close_parents(store["uri"], exp, GROUP["A"], run_ids=[rid], summarise=summarise_parent)
    assert len(client.get_metric_history(rid, "split10_distorted/test_accuracy_mean")) == 1
    assert len(search_all(client, exp, "tags.kind = 'parent'")) == 4


def test_the_sweep_callback_names_its_parents(tmp_path, monkeypatch):
    from mlflow import MlflowClient

    from gwcnn_repro.cli.run import CONF_DIR
    from gwcnn_repro.tracking.callback import TrackingCallback

    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    names = {}
    for sweep, overrides in (("paper", ["experiment=paper", "profile=smoke"]),
                             ("folder", ["experiment=table2", "profile=fast", "data=folder",
                                         "data.root=/x/mymeshes"])):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", return_hydra_config=True, overrides=[
                *overrides, f"tracking.uri={uri}", f"hydra.sweep.dir={tmp_path}/{sweep}"])
        cb = TrackingCallback()
        cb.on_multirun_start(cfg)
        cb.on_multirun_end(cfg)  # no cell ran: nothing to summarise, the parents end
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("gwcnn").experiment_id
    for r in client.search_runs([exp], "tags.kind = 'parent'"):
        names[r.info.run_name[:-5]] = (r.data.tags["dataset"], r.info.status)
    assert names == {
        "table1 · smoke ·": ("shrec11 (synthetic stand-ins)", "FINISHED"),
        "table2 · smoke ·": ("shrec11 (synthetic stand-ins)", "FINISHED"),
        "table3 · smoke ·": ("shrec11 (synthetic stand-ins)", "FINISHED"),
        "table4 · smoke ·": ("modelnet10, modelnet40 (synthetic stand-ins)", "FINISHED"),
        "table2 · fast · folder:mymeshes ·": ("folder:mymeshes", "FINISHED")}


def test_tuned_runs_are_listed_apart_and_never_in_the_papers_tables(tmp_path):
    """Two trials of a search on SHREC'11 (data.val_fraction = 0.2), ending after sweep A's
    runs of the same cell: the paper's Table 2 and the claims keep A's runs; the trials get a
    table of their own, a row per trial, best validation accuracy first."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.tables import SEARCH
    from gwcnn_repro.tracking import ensure_store

    uri = f"sqlite:///{tmp_path}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    for seed, (a, m) in enumerate(zip(RUNS[0][4], RUNS[0][5], strict=True)):
        _run(client, exp, "A", SHREC, "split10_distorted", "2", seed, a, m, "")
    # lr, val acc., val loss, test acc., test mAP: the loss and the accuracy rank them apart
    trials = [("0.001", 0.70, 0.40, 0.95, 0.90), ("0.0001", 0.80, 0.90, 0.60, 0.55)]
    for i, (lr, val, loss, acc, mp) in enumerate(trials):
        end = next(_clock) * 3_600_000
        tags = {"kind": "cell", "cell": "split10_distorted", "seed": "0", "profile": "fast",
                "tables": "2", "sweep_group": "sweeps/search", "settings_hash": f"trial{i}",
                "hparams_search": "hparams_search_shrec_lr", "optimized_metric": "val_loss"}
        rid = client.create_run(exp, start_time=end - 60_000, tags=tags).info.run_id
        for k, v in {**{f"data.{k}": v for k, v in SHREC.items()}, "data.val_fraction": "0.2",
                     "trainer.lr": lr, "seed": "0"}.items():
            client.log_param(rid, k, v)
        for k, v in (("val_accuracy", val), ("val_loss", loss), ("test_accuracy", acc),
                     ("test_map", mp)):
            client.log_metric(rid, k, v)
        client.set_terminated(rid, "FINISHED", end_time=end)

    groups = collect_all(uri)
    assert set(groups) == {PAPER, SEARCH + "shrec11"}
    assert groups[PAPER]["split10_distorted"].accuracy == [0.90, 0.92, 0.94]
    assert len(groups[SEARCH + "shrec11"]) == 2  # one entry per trial, not the latest only
    runs = cl.select_runs(cl.read_runs(uri), "fast")
    assert [r.metrics["test_accuracy"] for r in runs["split10_distorted"]] == [0.90, 0.92, 0.94]

    written = {p.name for p in write_reports(uri, tmp_path / "r")}
    assert "dataset_search_shrec11.md" in written
    t2 = (tmp_path / "r" / "table2.md").read_text()
    assert "92.0 ± 2.0" in t2 and "95.0" not in t2 and "60.0" not in t2
    text = (tmp_path / "r" / "dataset_search_shrec11.md").read_text()
    assert text.startswith("# Tuned runs on `shrec11`")
    assert "`data.val_fraction` = 0.2" in text and "| `trainer.lr` |" in text
    rows = [ln for ln in text.splitlines() if ln.startswith("| `split10_distorted`")]
    # scored by val_loss: the lowest first (0.40: lr 1e-3), though its val accuracy is lower
    assert rows[0].startswith("| `split10_distorted` (best) | 0.001 | 0.400 | 70.0 | 95.0 ± – |")
    assert rows[1].startswith("| `split10_distorted` | 0.0001 | 0.900 | 80.0 | 60.0 ± – |")
    assert "best validation loss (`val_loss`) first" in text
    # a search scored by the accuracy: the highest first
    from gwcnn_repro.report.tables import render_search

    for c in groups[SEARCH + "shrec11"].values():
        c.optimized_metric = ""
    rows = [ln for ln in render_search(groups[SEARCH + "shrec11"]).splitlines()
            if ln.startswith("| `split10_distorted`")]
    assert rows[0].startswith("| `split10_distorted` (best) | 0.0001 | 0.900 | 80.0 |")


def test_a_cell_is_made_by_its_sweep_or_else_its_own_command(tmp_path):
    """A parent is shared by every later call with its sweep group: here first created by a
    single run of another cell. Its command made neither job of the sweep that came later, so
    they show their own; a parent sweep that lists the cell (or no cell=) is shown instead."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.tables import sweep_covers
    from gwcnn_repro.tracking import ensure_store

    assert sweep_covers("gwcnn-run -m profile=paper cell=a,b seed=0", "b")
    assert sweep_covers("gwcnn-run -m experiment=shrec profile=fast", "b")
    assert not sweep_covers("gwcnn-run -m cell=a,bb", "b")
    assert not sweep_covers("gwcnn-run profile=paper cell=a seed=0", "a")  # not a sweep
    uri = f"sqlite:///{tmp_path}/m.db"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(tracking_uri=uri)
    single = "gwcnn-run profile=paper cell=split10_learned seed=0"
    sweep = "gwcnn-run -m profile=paper cell=split10_distorted seed=0,1"
    for parent_cmd, cell in ((single, "split10_distorted"), (sweep, "split10_learned")):
        pid = client.create_run(exp, tags={"kind": "parent", "command": parent_cmd}).info.run_id
        for seed in (0, 1):
            rid = _run(client, exp, "A", SHREC, cell, "2", seed, 0.9, 0.8, pid)
            client.set_tag(rid, "command", f"gwcnn-run profile=paper cell={cell} seed={seed}")
    got = collect(uri)  # the seeds' own commands, as the one sweep that reruns them
    assert got["split10_distorted"].commands == [
        "gwcnn-run -m profile=paper cell=split10_distorted seed=0,1"]
    # the other parent's sweep does not list split10_learned either: its own commands
    assert got["split10_learned"].commands == [
        "gwcnn-run -m profile=paper cell=split10_learned seed=0,1"]
    covering = client.create_run(exp, tags={"kind": "parent", "command": sweep}).info.run_id
    _run(client, exp, "A", SHREC, "split10_distorted", "2", 2, 0.9, 0.8, covering)
    assert sweep in collect(uri)["split10_distorted"].commands


def test_commands_that_differ_only_in_the_seed_are_one_sweep():
    from gwcnn_repro.report.tables import merge_seed_commands

    assert merge_seed_commands(["gwcnn-run cell=a seed=2", "other", "gwcnn-run cell=a seed=10",
                                "gwcnn-run cell=b seed=0", "gwcnn-run -m cell=a seed=0,1"]) == [
        "gwcnn-run -m cell=a seed=2,10", "other", "gwcnn-run cell=b seed=0",
        "gwcnn-run -m cell=a seed=0,1"]  # a sweep's own command is not another's shape
    assert merge_seed_commands(["X=1 gwcnn-run p=q seed=1", "X=1 gwcnn-run p=q seed=0"]) == [
        "X=1 gwcnn-run -m p=q seed=0,1"]
    assert merge_seed_commands(["gwcnn-run cell=a seed=0"]) == ["gwcnn-run cell=a seed=0"]
    folds = [f"gwcnn-run cell=m seed=0 data.fold={f}" for f in (0, 1, 2)]
    assert merge_seed_commands(folds, "data.fold") == [
        "gwcnn-run -m cell=m seed=0 data.fold=0,1,2"]
