"""The typed config (issue 15): every conf group is one dataclass, unknown keys and bad values
are refused by name, the run hash covers every field that can change a result and no other, and
a bad setting exits in one line."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, resolved
from gwcnn_repro.config import from_dict
from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.tracking import config_hash, settings_hash
from gwcnn_repro.train import config as tc

#: conf group -> the dataclass its files hold (1:1, same keys).
GROUPS = {
    "data": tc.DataConfig, "features": tc.FeaturesConfig, "distance": tc.DistanceConfig,
    "grid": tc.GridConfig, "solver": GWSettings, "metric_learning": tc.MetricLearningConfig,
    "model": tc.ModelConfig, "trainer": tc.TrainerConfig, "resources": tc.ResourcesConfig,
    "paths": tc.PathsConfig,
}
#: A bad setting must be refused well before any work (imports included).
EXIT_WITHIN_S = 10.0


def _compose(overrides: list[str]) -> dict:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return resolved(compose("config", overrides=[*overrides, "paths.output_dir=/tmp/x"]))


def test_cell_config_has_exactly_the_groups():
    fields = {f.name for f in dataclasses.fields(tc.CellConfig)}
    assert fields == {*GROUPS, "seed"}
    for name, cls in GROUPS.items():
        assert tc.CellConfig.__dataclass_fields__[name].type in (cls.__name__, cls)


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_every_conf_group_file_instantiates_its_dataclass(group):
    files = sorted((CONF_DIR / group).glob("*.yaml"))
    assert files, group
    for f in files:
        extra = ["data.root=/somewhere"] if (group, f.stem) == ("data", "folder") else []
        conf = _compose([f"{group}={f.stem}", "profile=paper", *extra])
        obj = from_dict(GROUPS[group], conf[group], group)
        obj.validate() if hasattr(obj, "validate") else None
        # every key written in the file is a field (nothing silently ignored)
        assert set(conf[group]) <= {x.name for x in dataclasses.fields(GROUPS[group])}


def test_an_unknown_key_is_refused_by_name():
    with pytest.raises(SettingError, match=r"solver\.alhpa: unknown key"):
        from_dict(GWSettings, {"alhpa": 0.01}, "solver")
    conf = _compose(["profile=smoke", "+trainer.epochz=3"])
    with pytest.raises(SettingError, match=r"trainer\.epochz: unknown key"):
        tc.CellConfig.from_dict(conf)
    with pytest.raises(SettingError, match=r"data\.synthetic\.clases: unknown key"):
        from_dict(tc.DataConfig, {"synthetic": {"clases": 3}}, "data")


def test_a_bad_type_or_range_names_the_key_the_value_and_what_is_allowed():
    with pytest.raises(SettingError, match=r"seed='abc': expected an integer"):
        tc.CellConfig.from_dict({**_compose(["profile=smoke"]), "seed": "abc"})
    with pytest.raises(SettingError, match=r"solver\.alpha=0\.0 is not allowed: a number > 0"):
        tc.CellConfig.from_dict(_compose(["profile=smoke", "solver.alpha=0"]))
    with pytest.raises(SettingError, match=r"grid\.size=0 is not allowed"):
        tc.CellConfig.from_dict(_compose(["profile=smoke", "profile.grid_size=0"]))
    with pytest.raises(SettingError, match=r"solver\.d_rank='x' is not allowed"):
        GWSettings(d_rank="x")
    with pytest.raises(SettingError, match=r"features\.use=\['sdf'\] is not allowed"):
        tc.CellConfig.from_dict(_compose(["profile=smoke", "features.use=[sdf]"]))


def _alternative(value, name: str):
    """Another valid value of a field, by its kind."""
    special = {"eta": 0.5, "store_dtype": "float32", "d_rank": 8, "d0_rank": 8,
               "d_rank_tol": 1e-2, "n_iter_grad": 2, "kind": None, "init": "regular",
               "normalize": "rank", "pairs": "balanced", "store_backing": "memory",
               "margin": 3.0, "layout": "modelnet", "dataset": "shrec",
               "fold": 1, "dropout": 0.25, "prepare": ("gc", "cf", "wks", "sdf"),
               "use": ("gc",), "channels": (4, 8), "name": "other", "sinkhorn_tol": 1e-7,
               "train_fraction": 0.3, "protocol": "paper", "val_fraction": 0.2}
    if name == "split":
        return "16" if value == "10" else "10"
    if name in special and special[name] is not None:
        assert special[name] != value, name
        return special[name]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 0.5
    raise AssertionError(f"no alternative for {name}={value!r}")


def _fields_changing(cfg: tc.CellConfig) -> list[tuple[str, str, object]]:
    out = []
    for section in ("data", "features", "distance", "grid", "solver", "metric_learning",
                    "model", "trainer"):
        obj = getattr(cfg, section)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                for g in dataclasses.fields(v):
                    out.append((section, f"{f.name}.{g.name}",
                                _alternative(getattr(v, g.name), g.name)))
            elif f.name not in ("root", "kind"):
                out.append((section, f.name, _alternative(v, f.name)))
    return out


def _replace(cfg, section: str, name: str, value):
    obj = getattr(cfg, section)
    if "." in name:
        outer, inner = name.split(".")
        value = dataclasses.replace(getattr(obj, outer), **{inner: value})
        name = outer
    return dataclasses.replace(cfg, **{section: dataclasses.replace(obj, **{name: value})})


def test_every_field_that_can_change_a_result_changes_the_hash():
    # A learned GWCNN cell on synthetic data: every group's every field is used.
    cfg = tc.CellConfig.from_dict(_compose(["profile=smoke"]))
    assert cfg.learned and cfg.data.dataset == "synthetic"
    h = config_hash(cfg)
    for section, name, value in _fields_changing(cfg):
        if (section, name) in (("model", "bins"), ("model", "C")):
            continue  # the baseline's knobs; a GWCNN cell never reads them (tested below)
        changed = _replace(cfg, section, name, value)
        assert config_hash(changed) != h, f"{section}.{name}={value!r} left the hash"
    assert config_hash(dataclasses.replace(cfg, seed=1)) != h
    # the grid kind and the model kind too
    assert config_hash(_replace(cfg, "grid", "kind", "distorted")) != h
    base = _replace(cfg, "model", "kind", "histogram")
    assert config_hash(base) != h
    assert config_hash(_replace(base, "model", "bins", 16)) != config_hash(base)


def test_resources_paths_and_unused_settings_leave_the_hash():
    cfg = tc.CellConfig.from_dict(_compose(["profile=smoke"]))
    h = config_hash(cfg)
    for f in dataclasses.fields(tc.ResourcesConfig):
        v = getattr(cfg.resources, f.name)
        alt = {"device": "cuda", "torch_threads": 4}.get(f.name) or _alternative(v, f.name)
        assert config_hash(_replace(cfg, "resources", f.name, alt)) == h, f.name
    for name, value in (("data_dir", "/else"), ("cache_dir", "/c"), ("output_dir", "/o"),
                        ("gamma_dir", "/g")):
        assert config_hash(_replace(cfg, "paths", name, value)) == h, name
    assert config_hash(_replace(cfg, "data", "root", "/moved")) == h
    # a fixed grid never reads the Siamese settings; a GWCNN cell never the baseline's
    fixed = _replace(cfg, "grid", "kind", "distorted")
    assert config_hash(_replace(fixed, "metric_learning", "lr", 0.5)) == config_hash(fixed)
    assert config_hash(_replace(cfg, "model", "bins", 16)) == h
    # seeds and folds are replicates of one setting
    assert settings_hash(dataclasses.replace(cfg, seed=3)) == settings_hash(cfg)


def _gwcnn_run(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("gwcnn-run")
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/m.db",
           "GWCNN_CACHE": str(tmp_path / "cache")}
    return subprocess.run([str(exe), *args, f"hydra.run.dir={tmp_path}/out"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120, env=env)


@pytest.mark.parametrize("override,key", [
    ("solver.alpha=0", "solver.alpha"),
    ("profile.grid_size=0", "profile.grid_size"),
    ("seed=abc", "seed"),
    ("cell=nope", "cell"),
])
def test_a_bad_setting_exits_nonzero_fast_with_one_line_naming_the_key(override, key, tmp_path):
    t0 = time.perf_counter()
    p = _gwcnn_run(["profile=smoke", override], tmp_path)
    elapsed = time.perf_counter() - t0
    assert p.returncode != 0
    assert "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert key in lines[0], p.stderr
    if key == "cell":  # Hydra's own error lists the choices
        assert "Available options" in p.stderr and "split10_learned" in p.stderr
    else:
        assert len(lines) == 1 and lines[0].startswith("gwcnn-run: error: "), p.stderr
    assert not (tmp_path / "m.db").exists()  # refused before any store or run was made
    assert elapsed < EXIT_WITHIN_S, f"{elapsed:.1f} s"
