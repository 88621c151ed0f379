"""A cell run's inputs (gwcnn_repro/tracking/inputs.py): its train / val / test sets as MLflow
datasets with names, digests from the cache keys, portable sources and contexts. Tiny smoke
cells (the no-map baseline: no GW map, a few seconds each) in a SQLite store under tmp_path."""

from __future__ import annotations

import json
import os

import pytest
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, run
from gwcnn_repro.data.records import ShapeRecord
from gwcnn_repro.tracking.inputs import (
    data_from_params,
    data_label,
    input_sets,
    set_name,
    shape_digest,
    source_path,
)


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    """run() exports paths.data_dir / cache_dir for run_cell; undo that after each test."""
    saved = dict(os.environ)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    yield
    os.environ.clear()
    os.environ.update(saved)


# --- names, digests, sources --------------------------------------------------------------------


def test_names_follow_the_data_split_and_fold():
    assert set_name({"dataset": "shrec", "name": "shrec", "split": "10"}, "train") == (
        "shrec11-split10-train")
    assert set_name({"dataset": "modelnet", "name": "modelnet40", "fold": 2}, "val") == (
        "modelnet40-fold2-val")
    assert set_name({"dataset": "modelnet", "name": "modelnet10", "fold": None}, "test") == (
        "modelnet10-test")
    assert set_name({"dataset": "folder", "name": "folder:/x/mymeshes", "root": "/x/mymeshes",
                     "split": "16"}, "test") == "folder:mymeshes-test"
    assert data_label({"dataset": "folder", "name": "mine", "root": "/x/y"}) == "folder:mine"
    syn = {"dataset": "synthetic", "name": "shrec", "root": None,
           "synthetic": {"classes": 3, "per_class": 6, "train": 4, "layout": "modelnet"}}
    assert data_label(syn) == "synthetic-modelnet_c3_n6_t4"
    # the params a run logged (flattened, as strings) give the same names
    params = {"data.dataset": "synthetic", "data.name": "shrec", "data.root": "None",
              "data.synthetic.classes": "3", "data.synthetic.per_class": "6",
              "data.synthetic.train": "4"}  # no layout param: runs before it existed (shrec)
    assert data_label(data_from_params(params)) == "synthetic-shrec_c3_n6_t4"


def test_the_digest_is_the_sets_keys_and_classes_in_any_order():
    keys, classes = ["k1", "k2", "k3"], ["a", "a", "b"]
    d = shape_digest(keys, classes)
    assert len(d) == 16 and d == shape_digest(keys[::-1], classes[::-1])
    assert shape_digest(["k1", "k2", "k4"], classes) != d  # a shape (or a setting) changed
    assert shape_digest(keys, ["a", "b", "b"]) != d  # a shape moved to another class
    assert shape_digest(keys[:2], classes[:2]) != d  # a shape left out


def test_input_sets_split_the_shapes_by_context(tmp_path):
    recs = [ShapeRecord(f"{c}/{i}.obj", label, c, f"{c}{i}", split)
            for label, c in enumerate("ab") for i, split in enumerate(["train", "val", "test"])]
    keys = [f"key{i}" for i in range(len(recs))]
    data = {"dataset": "modelnet", "name": "modelnet10", "fold": 0}
    sets = input_sets(data, recs, keys, "$GWCNN_DATA/modelnet10", {"points_per_shape": 50})
    assert [(s.name, s.context) for s in sets] == [
        ("modelnet10-fold0-train", "training"), ("modelnet10-fold0-val", "validation"),
        ("modelnet10-fold0-test", "test")]
    assert sets[0].digest == shape_digest(["key0", "key3"], ["a", "b"])
    assert sets[0].profile == {"shapes": 2, "classes": 2, "points_per_shape": 50}
    with pytest.raises(ValueError, match="records but"):
        input_sets(data, recs, keys[:-1], "x")
    root = tmp_path / "data" / "shrec_16"
    root.mkdir(parents=True)
    assert source_path(root, tmp_path / "data") == "$GWCNN_DATA/shrec_16"
    assert source_path(tmp_path / "elsewhere", tmp_path / "data") == str(tmp_path / "elsewhere")


# --- on a run -----------------------------------------------------------------------------------


def _run(tmp_path, *overrides) -> str:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[
            "profile=smoke", f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
            "tracking.group=inputs", "paths.output_dir=null",
            f"paths.cache_dir={tmp_path}/cache", *overrides])
    out = run(cfg)
    assert out["status"] == "finished"
    return out["run_id"]


def _inputs(tmp_path, run_id: str) -> dict[str, tuple]:
    """context -> (name, digest, source uri, profile) of a run's logged datasets."""
    from mlflow import MlflowClient

    run = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run_id)
    out = {}
    for di in run.inputs.dataset_inputs:
        ctx = {t.key: t.value for t in di.tags}["mlflow.data.context"]
        d = di.dataset
        out[ctx] = (d.name, d.digest, json.loads(d.source)["uri"], json.loads(d.profile),
                    d.source_type)
    return out


def test_a_run_logs_its_sets_with_digests_equal_across_seeds(tmp_path):
    seed0 = _inputs(tmp_path, _run(tmp_path, "cell=split10_baseline", "seed=0"))
    assert set(seed0) == {"training", "test"}
    name, digest, source, profile, kind = seed0["training"]
    assert name == "synthetic-shrec_c3_n6_t4-train" and kind == "local"
    assert source.endswith("cache/synthetic/shrec_c3_n6_t4")
    assert profile["shapes"] == 12 and profile["classes"] == 3  # 3 classes x 4 train poses
    assert profile["points_per_shape"] == 50
    assert seed0["test"][0] == "synthetic-shrec_c3_n6_t4-test" and seed0["test"][1] != digest
    # another seed of the same split: the same shapes, the same datasets
    seed1 = _inputs(tmp_path, _run(tmp_path, "cell=split10_baseline", "seed=1"))
    assert {c: v[:2] for c, v in seed1.items()} == {c: v[:2] for c, v in seed0.items()}
    # another split (3 train poses per class, not 4): other shapes in each set
    other = _inputs(tmp_path, _run(tmp_path, "cell=split10_baseline", "seed=0",
                                   "data.synthetic.train=3"))
    assert other["training"][0] == "synthetic-shrec_c3_n6_t3-train"
    assert other["training"][1] != digest and other["test"][1] != seed0["test"][1]
    # the same shapes prepared otherwise (40 points, not 50): other cache keys, other digests
    coarser = _inputs(tmp_path, _run(tmp_path, "cell=split10_baseline", "seed=0",
                                     "profile.n_points=40"))
    assert coarser["training"][0] == name and coarser["training"][1] != digest


def test_a_modelnet_fold_logs_its_validation_set(tmp_path):
    sets = _inputs(tmp_path, _run(tmp_path, "cell=modelnet10_baseline", "data.fold=0"))
    assert {c: v[0] for c, v in sets.items()} == {
        "training": "synthetic-modelnet_c3_n6_t4-fold0-train",
        "validation": "synthetic-modelnet_c3_n6_t4-fold0-val",
        "test": "synthetic-modelnet_c3_n6_t4-fold0-test"}
    n = {c: v[3]["shapes"] for c, v in sets.items()}
    assert n == {"training": 6, "validation": 6, "test": 6}  # 2 folds of 4 train poses x 3
