"""A cell's logged MLflow model: it reloads with the same predictions, predicts on a mesh file
with the pipeline's own image, draws Fig. 9 without retraining, and registers once per run.

One smoke cell (split10_distorted on the synthetic shapes: 3 classes, 8x8 grid, 50 points) is
run and logged into a SQLite store under tmp_path, as ``gwcnn-run`` logs a cell.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from gwcnn_repro.errors import GWCNNError, MeshError, SettingError

#: The reloaded CNN runs the same weights through the same CPU ops as the in-memory one.
LOGITS_ATOL = 1e-6
#: predict_mesh solves the shape alone, the cell in batches of 8 with padding: the Γ differ by
#: solver rounding, and Γ is stored in float16 (steps of 2^-11 relative), so an entry may round
#: to the neighbouring float16. Relative to the image's largest value (measured: up to 1.3e-4).
IMAGE_RTOL = 2e-3
#: The probabilities of predict_mesh's image against the pipeline's image, through the softmax.
PROBA_ATOL = 1e-3
CELL = "split10_distorted"


def _overrides(root: Path) -> list[str]:
    return [f"cell={CELL}", "profile=smoke", f"paths.cache_dir={root / 'cache'}",
            f"paths.data_dir={root / 'data'}"]


def _log_run(client, exp: str, cfg, res, seed: int, with_model: bool = True) -> str:
    """A FINISHED child run of the cell as gwcnn-run tags it, with the cell's result logged."""
    from gwcnn_repro.tracking import config_hash, settings_hash
    from gwcnn_repro.tracking.record import log_cell_result, log_config

    tags = {"kind": "cell", "cell": CELL, "tables": "2", "seed": str(seed), "profile": "smoke",
            "config_hash": config_hash(dataclasses.replace(cfg, seed=seed)),
            "settings_hash": settings_hash(cfg)}
    run_id = client.create_run(exp, tags=tags).info.run_id
    log_config(client, run_id, dataclasses.asdict(cfg), "")  # the report reads data.* params
    if with_model:  # as gwcnn-run does: the inputs first, the model links its metrics to them
        from gwcnn_repro.tracking.inputs import log_cell_inputs

        sets = log_cell_inputs(client, run_id, cfg, res.data)
        log_cell_result(client, run_id, res, cfg.paths.output_dir, inputs=sets)
    else:  # a run made before models were logged
        client.log_metric(run_id, "test_accuracy", res.metrics["test_accuracy"])
        client.log_metric(run_id, "test_map", res.metrics["test_map"])
    client.set_terminated(run_id)
    return run_id


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The smoke cell, run once and logged as seed 0 and seed 1 (one model each), plus a
    seed-2 run without a model."""
    from mlflow import MlflowClient

    from gwcnn_repro.cli.prepare import cell_config
    from gwcnn_repro.tracking import ensure_store
    from gwcnn_repro.train.experiment import run_cell

    root = tmp_path_factory.mktemp("model")
    _, cfg = cell_config(_overrides(root), jobs=1, threads=1, progress=False)
    cfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths,
                                                             output_dir=str(root / "out")))
    torch.set_num_threads(1)
    res = run_cell(cfg)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    exp = ensure_store(uri, "gwcnn")
    client = MlflowClient(uri)
    runs = [_log_run(client, exp, cfg, res, seed) for seed in (0, 1)]
    bare = _log_run(client, exp, cfg, res, 2, with_model=False)
    return {"root": root, "cfg": cfg, "res": res, "uri": uri, "client": client, "runs": runs,
            "bare": bare, "exp": exp}


@pytest.fixture(scope="module")
def loaded(cell):
    from gwcnn_repro.predict import load_model

    return load_model(f"runs:/{cell['runs'][0]}/gwcnn", tracking_uri=cell["uri"])


def test_one_logged_model_per_run_at_the_kept_epoch(cell):
    from gwcnn_repro.tracking.model import log_cell_model, run_model

    client, res = cell["client"], cell["res"]
    run = client.get_run(cell["runs"][0])
    (out,) = run.outputs.model_outputs
    assert out.step == res.classification.result.best_epoch == cell["cfg"].trainer.epochs
    model = client.get_logged_model(out.model_id)
    assert model.name == "gwcnn" and model.status == "READY" and model.source_run_id == \
        run.info.run_id
    assert model.tags["cell"] == CELL and model.tags["seed"] == "0"
    assert {m.key for m in model.metrics} >= {"test_accuracy", "train/classifier_loss"}
    # the split metrics name the dataset they were measured on (the model page's "Datasets
    # used"): the run's logged test / train inputs, by name and digest
    logged = {d.dataset.name: d.dataset.digest for d in run.inputs.dataset_inputs}
    linked = {m.key: (m.dataset_name, m.dataset_digest) for m in model.metrics
              if m.key in ("test_accuracy", "train_accuracy")}
    assert set(linked) == {"test_accuracy", "train_accuracy"}
    for key, split in (("test_accuracy", "-test"), ("train_accuracy", "-train")):
        name, digest = linked[key]
        assert name.endswith(split) and logged[name] == digest
    # Logging again (a resumed run's second attempt) keeps the one model.
    again = log_cell_model(client, run.info.run_id, res, res.artifacts["model_spec"])
    assert again.model_id == out.model_id == run_model(client, run.info.run_id).model_id
    assert len(client.get_run(run.info.run_id).outputs.model_outputs) == 1
    # No run has a model of its own under the run's artifacts, and no dataset was copied.
    arts = Path(model.artifact_location.removeprefix("file://"))
    files = {p.relative_to(arts).as_posix(): p.stat().st_size for p in arts.rglob("*")
             if p.is_file()}
    assert {"MLmodel", "data/model.pth", "extra_files/D0.npy",
            "extra_files/gwcnn_model.json", "input_example.json"} <= set(files)
    assert not [f for f in files if f.endswith((".obj", ".off", ".npz"))]
    assert sum(files.values()) < 1_000_000  # the 8x8 smoke grid: CNN + D0 + spec
    assert "model_spec" not in {a.path for a in client.list_artifacts(run.info.run_id)}


def test_the_reloaded_model_gives_the_same_predictions(cell, loaded, tmp_path):
    import mlflow

    from gwcnn_repro.tracking.model import _tracking_uri

    res = cell["res"]
    images = res.classification.maps.images  # (S,K,k,k), every shape of the cell
    with torch.no_grad():
        ours = res.classification.result.model.eval()(images)
        again = loaded.cnn(images)
    assert torch.allclose(again, ours, atol=LOGITS_ATOL, rtol=0)
    assert torch.equal(loaded.D0, res.classification.maps.D0)
    assert loaded.class_names == tuple(res.class_names)
    assert loaded.spec.image_shape == tuple(images.shape[1:]) == (3, 8, 8)
    # The pyfunc flavour: images in, logits out, with the logged signature.
    with _tracking_uri(cell["uri"]):  # runs:/ finds a LoggedModel in the global store only
        pyfunc = mlflow.pyfunc.load_model(f"runs:/{cell['runs'][0]}/gwcnn", dst_path=tmp_path)
    logits = pyfunc.predict(images.numpy())
    assert np.allclose(logits, ours.numpy(), atol=LOGITS_ATOL, rtol=0)
    sig = pyfunc.metadata.signature
    assert tuple(sig.inputs.to_dict()[0]["tensor-spec"]["shape"]) == (-1, 3, 8, 8)


def test_predict_mesh_gives_a_class_and_the_pipelines_image(cell, loaded, tmp_path):
    from gwcnn_repro.predict import predict_mesh

    res = cell["res"]
    records = res.data.data.records
    i = next(j for j, r in enumerate(records) if r.split == "test")
    name, probs, image = predict_mesh(loaded, records[i].path, cache_dir=tmp_path)
    assert name in res.class_names and probs.shape == (len(res.class_names),)
    assert probs.sum() == pytest.approx(1.0) and name == res.class_names[int(probs.argmax())]
    ref = res.classification.maps.images[i]  # the cell's own image of that shape
    assert image.shape == ref.shape == loaded.spec.image_shape
    err = float((image - ref).abs().max())
    assert err <= IMAGE_RTOL * float(ref.abs().max()), err
    expected = loaded.probabilities(ref[None])[0].double().numpy()
    assert np.allclose(probs, expected, atol=PROBA_ATOL)
    # With the cell's own caches, the shape and its Γ are read: the image is the cell's.
    _, _, cached = predict_mesh(loaded, records[i].path, cache_dir=cell["cfg"].paths.cache_dir)
    assert torch.equal(cached, ref)


def test_a_bad_mesh_is_a_value_error_naming_the_file(loaded, tmp_path):
    from gwcnn_repro.predict import predict_mesh

    missing = tmp_path / "nope.obj"
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0\nf 1 2 3\n")
    odd = tmp_path / "shape.txt"
    odd.write_text("v 0 0 0\n")
    for path in (missing, bad, odd):
        with pytest.raises(MeshError) as e:
            predict_mesh(loaded, path, cache_dir=tmp_path / "c")
        assert isinstance(e.value, GWCNNError | ValueError) and str(path) in str(e.value)


def test_a_uri_without_a_gwcnn_model_is_a_setting_error(cell):
    from gwcnn_repro.predict import load_model

    with pytest.raises(SettingError, match="runs:/"):
        load_model(f"runs:/{cell['bare']}/gwcnn", tracking_uri=cell["uri"])


def test_register_adds_one_version_per_run_and_a_rerun_none(cell, capsys):
    from gwcnn_repro.cli.report import main
    from gwcnn_repro.predict import load_model
    from gwcnn_repro.report.register import register_table

    uri, client = cell["uri"], cell["client"]
    assert main(["--tracking-uri", uri, "--register", "--table", "2"]) == 0
    assert "2 new version(s), 0 already registered, 1 run(s) without a model" in \
        capsys.readouterr().out
    versions = client.search_model_versions(f"name = 'gwcnn-{CELL}'")
    assert sorted(v.run_id for v in versions) == sorted(cell["runs"])
    for v in versions:
        run_tags = client.get_run(v.run_id).data.tags
        assert v.tags["table"] == "2" and v.tags["profile"] == "smoke"
        assert (v.tags["seed"], v.tags["config_hash"]) == (run_tags["seed"],
                                                            run_tags["config_hash"])
    again = register_table(uri, 2)
    assert sorted(r.status for r in again) == ["already", "already", "no model"]
    assert len(client.search_model_versions(f"name = 'gwcnn-{CELL}'")) == 2
    assert register_table(uri, 1) == []  # split10_distorted is a Table 2 cell
    seed0 = next(v for v in versions if v.tags["seed"] == "0")
    model = load_model(f"models:/gwcnn-{CELL}/{seed0.version}", tracking_uri=uri)
    assert torch.equal(model.D0, cell["res"].classification.maps.D0)


def test_fig9_draws_the_logged_classifier_without_retraining(cell, monkeypatch):
    """The figure job finds the table cell's run by its config hash and loads its model: the
    test accuracy is the cell's, and no classifier is trained."""
    from hydra import compose, initialize_config_dir

    from gwcnn_repro.cli import figure_job
    from gwcnn_repro.cli.run import CONF_DIR, resolved
    from gwcnn_repro.train import experiment
    from gwcnn_repro.train.config import CellConfig

    root, client = cell["root"], cell["client"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        conf = resolved(compose("config", overrides=[
            *_overrides(root), "figure=fig9", f"tracking.uri={cell['uri']}",
            f"paths.output_dir={root / 'fig9'}", "paths.figures_dir=null"]))
    cfg = CellConfig.from_dict(conf)

    def no_training(*a, **k):
        raise AssertionError("Fig. 9 trained a classifier although the run has a model")

    monkeypatch.setattr(experiment, "classify", no_training)
    run_id = client.create_run(cell["exp"], tags={"kind": "figure"}).info.run_id
    metrics = figure_job.run_figure_job(client, run_id, conf, cfg, {})
    assert metrics["classifier_logged"] == 1.0
    assert metrics["test_accuracy"] == cell["res"].metrics["test_accuracy"]
    tags = client.get_run(run_id).data.tags
    assert tags["fig.classifier"].startswith("logged model models:/m-")
    assert cell["runs"][0] in tags["fig.d0_source"]
    caption = client.download_artifacts(run_id, "caption.md", str(root / "dl"))
    assert "the table cell's logged classifier" in Path(caption).read_text()


def test_the_run_archive_carries_the_models_to_a_new_store(cell, tmp_path):
    """``gwcnn-store export`` writes each cell's LoggedModel, ``import`` logs it again on the
    imported run: it loads there with the same CNN weights and D0, with its tags, params,
    output step and linked metrics. A learned D0 that the run's ``model/learned_D0.pt`` holds is
    archived once; a damaged model file is an ArchiveError naming it; a run imported from an
    archive without models gets its model from a later one."""
    import gzip
    import json
    import shutil

    from mlflow import MlflowClient

    from gwcnn_repro.predict import load_model
    from gwcnn_repro.tracking import ensure_store
    from gwcnn_repro.tracking.archive import (
        MODEL_ARCHIVE_TAG,
        MODELS_DIR,
        ArchiveError,
        export_store,
        import_archive,
    )
    from gwcnn_repro.tracking.model import run_model

    client, res = cell["client"], cell["res"]
    # a run that also holds its D0 as a learned cell does (own experiment: the other tests
    # count the runs of "gwcnn")
    exp = ensure_store(cell["uri"], "archive-models")
    learned = _log_run(client, exp, cell["cfg"], res, 3)
    pt = tmp_path / "learned_D0.pt"
    torch.save({"D0": res.classification.maps.D0.detach().clone()}, pt)
    client.log_artifact(learned, str(pt), "model")
    with_model = [*cell["runs"], learned]

    archive = tmp_path / "archive"
    s = export_store(cell["uri"], archive)
    assert s.models == 3
    models = archive / MODELS_DIR
    assert sorted(p.name for p in models.iterdir()) == sorted(with_model)  # not the bare run
    page = (archive / "README.md").read_text()
    assert "- models: 3 (" in page and page.count(" | yes | `") == 3
    assert f"| – | `{cell['bare']}` |" in page
    grid = json.loads((models / cell["runs"][0] / "model.json").read_text())
    assert "same_as" not in grid["files"]["extra_files/D0.npy"]
    assert (models / cell["runs"][0] / "extra_files" / "D0.npy.gz").is_file()
    rec = json.loads((models / learned / "model.json").read_text())
    assert rec["files"]["extra_files/D0.npy"]["same_as"] == "model/learned_D0.pt"
    assert not (models / learned / "extra_files" / "D0.npy.gz").exists()
    before = {q: q.read_bytes() for q in models.rglob("*") if q.is_file()}
    assert export_store(cell["uri"], archive).models == 0  # the same models: nothing rewritten
    assert before == {q: q.read_bytes() for q in models.rglob("*") if q.is_file()}

    uri_b = f"sqlite:///{tmp_path / 'b.db'}"
    got = import_archive(archive, uri_b)
    assert sorted(got.models) == sorted(with_model)
    client_b = MlflowClient(uri_b)
    images = res.classification.maps.images
    for aid in with_model:
        rid = got.created[aid]
        old, new = run_model(client, aid), run_model(client_b, rid)
        assert new.status == "READY" and new.source_run_id == rid
        assert new.tags[MODEL_ARCHIVE_TAG] == old.model_id
        assert {k: v for k, v in new.tags.items() if k != MODEL_ARCHIVE_TAG} == old.tags
        assert (new.name, new.model_type, new.params) == (old.name, old.model_type, old.params)
        key = lambda m: (m.key, m.step, m.timestamp, m.value, m.dataset_digest)  # noqa: E731
        assert sorted(map(key, new.metrics)) == sorted(map(key, old.metrics))
        assert [(o.step) for o in client_b.get_run(rid).outputs.model_outputs] == [
            o.step for o in client.get_run(aid).outputs.model_outputs]
        # the run's history holds each value once (the linked metrics are the same points)
        assert len(client_b.get_metric_history(rid, "test_accuracy")) == len(
            client.get_metric_history(aid, "test_accuracy"))
        a = load_model(f"runs:/{aid}/gwcnn", tracking_uri=cell["uri"])
        b = load_model(f"runs:/{rid}/gwcnn", tracking_uri=uri_b)
        assert torch.equal(b.D0, a.D0) and torch.equal(b.D0, res.classification.maps.D0)
        with torch.no_grad():
            assert torch.equal(b.cnn(images), a.cnn(images))  # the same weights, bit for bit
        assert b.spec == a.spec
        mlmodel = Path(new.artifact_location.removeprefix("file://"), "MLmodel").read_text()
        assert f"\nrun_id: {rid}\n" in mlmodel and f"\nmodel_id: {new.model_id}\n" in mlmodel
        assert new.artifact_location in mlmodel and aid not in mlmodel
    again = import_archive(archive, uri_b)
    assert not again.created and not again.models

    # a model file whose bytes changed is named, before any model of that run is made
    damaged = tmp_path / "damaged"
    shutil.copytree(archive, damaged)
    pth = damaged / MODELS_DIR / cell["runs"][0] / "data" / "model.pth.gz"
    pth.write_bytes(gzip.compress(b"not the CNN", mtime=0))
    with pytest.raises(ArchiveError, match=r"model\.pth\.gz: its content is not the archived"):
        import_archive(damaged, f"sqlite:///{tmp_path / 'c.db'}")

    # an archive without models (as written before they were archived), then this one
    uri_d = f"sqlite:///{tmp_path / 'd.db'}"
    bare = tmp_path / "no-models"
    shutil.copytree(archive, bare, ignore=shutil.ignore_patterns(MODELS_DIR))
    first = import_archive(bare, uri_d)
    assert first.created and not first.models
    later = import_archive(archive, uri_d)
    assert not later.created and sorted(later.models) == sorted(with_model)
    client_d = MlflowClient(uri_d)
    assert all(run_model(client_d, first.created[aid]) is not None for aid in with_model)
