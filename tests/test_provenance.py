"""Paths and store URIs in recorded commands and reports are written as another machine reads
them: under the checkout or beside it relative to the repository, elsewhere unchanged."""

from __future__ import annotations

from gwcnn_repro.provenance import REPO_ROOT, portable_arg, portable_path, portable_uris


def test_a_sibling_sqlite_store_becomes_relative_to_the_repository():
    store = REPO_ROOT.parent / "runs" / "x" / "mlflow.db"
    assert portable_uris(f"gwcnn-report --tracking-uri sqlite:///{store} --out r") == \
        "gwcnn-report --tracking-uri sqlite:///../runs/x/mlflow.db --out r"
    # a Hydra override escapes the colon; the escape is kept
    assert portable_arg(f"tracking.uri=sqlite\\:///{store}") == \
        "tracking.uri=sqlite\\:///../runs/x/mlflow.db"
    assert portable_arg(f"tracking.uri=sqlite:///{REPO_ROOT / 'mlflow.db'}") == \
        "tracking.uri=sqlite:///mlflow.db"


def test_relative_and_foreign_uris_are_left_alone(tmp_path):
    assert portable_uris("sqlite:///mlflow.db") == "sqlite:///mlflow.db"
    assert portable_uris("postgresql+psycopg://u@h/db") == "postgresql+psycopg://u@h/db"
    if REPO_ROOT.parent not in tmp_path.parents:  # a temp folder outside the checkout's
        assert portable_uris(f"sqlite:///{tmp_path}/m.db") == f"sqlite:///{tmp_path}/m.db"


def test_a_path_under_the_given_data_root_is_written_from_gwcnn_data(tmp_path, monkeypatch):
    monkeypatch.delenv("GWCNN_DATA", raising=False)
    root = tmp_path / "data"
    assert portable_path(root / "shrec_16", data_dir=root) == "$GWCNN_DATA/shrec_16"
    assert portable_path(root, data_dir=root) == "$GWCNN_DATA"
    monkeypatch.setenv("GWCNN_DATA", str(tmp_path / "other"))  # the variable as a fallback
    assert portable_path(tmp_path / "other" / "m", data_dir=root) == "$GWCNN_DATA/m"


def test_a_key_beside_the_checkout_stays_absolute(monkeypatch):
    """A checkout in /tmp makes every temporary folder its sibling: run keys (the sweep group,
    an input set's source) stay absolute there, while a command line keeps ``../``."""
    from gwcnn_repro.tracking.callback import sweep_group
    from gwcnn_repro.tracking.inputs import source_path

    monkeypatch.delenv("GWCNN_DATA", raising=False)
    beside = REPO_ROOT.parent / "pytest-of-x" / "sweep"
    assert portable_path(beside) == "../pytest-of-x/sweep"
    assert portable_path(beside, beside=False) == str(beside)
    assert sweep_group(None, str(beside)) == str(beside)
    assert sweep_group(str(beside), "ignored") == str(beside)
    assert sweep_group("my-study", "ignored") == "my-study"
    assert sweep_group(None, str(REPO_ROOT / "multirun" / "x")) == "multirun/x"
    assert source_path(beside, None) == str(beside)
    assert source_path(beside, REPO_ROOT.parent) == "$GWCNN_DATA/pytest-of-x/sweep"


def test_the_logged_config_yaml_holds_the_params_portable_paths(tmp_path, monkeypatch):
    """``config.yaml`` and the params say the same: a path under the data root as
    ``$GWCNN_DATA/...``, one in the checkout repository-relative, other values as they are."""
    import yaml

    from gwcnn_repro.tracking.record import config_yaml, flatten

    data = tmp_path / "data"
    monkeypatch.setenv("GWCNN_DATA", str(data))
    conf = {"paths": {"data_dir": str(data / "shrec_16"), "cache_dir": str(REPO_ROOT / "cache"),
                      "store": f"sqlite:///{REPO_ROOT / 'mlflow.db'}"},
            "data": {"n_points": 1000, "classes": ["/x/alien", "ants"], "device": "cpu"},
            "seed": None}
    text = config_yaml(conf)
    assert str(tmp_path) not in text and str(REPO_ROOT) not in text
    back = yaml.safe_load(text)
    assert back["paths"] == {"data_dir": "$GWCNN_DATA/shrec_16", "cache_dir": "cache",
                             "store": "sqlite:///mlflow.db"}
    assert back["data"] == {"n_points": 1000, "classes": ["/x/alien", "ants"], "device": "cpu"}
    assert back["seed"] is None
    # the params (log_config's portable_arg of each flattened value) read the same
    params = {k: portable_arg(v) for k, v in flatten(conf).items() if k.startswith("paths.")}
    assert params == {k: v for k, v in flatten(back).items() if k.startswith("paths.")}
