"""``metric_learning.protocol`` (issue 18): the paper's protocol (warm starts throughout, the D0
after the epoch with the smallest training loss, no validation maps) beside ours (cold
validation maps), on the synthetic shapes; its settings, its run hash and its checkpoints."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from gwcnn_repro.cli.run import CONF_DIR, resolved
from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw import GWSettings, make_grid_metric
from gwcnn_repro.tracking import config_hash
from gwcnn_repro.train import MetricLearningConfig
from gwcnn_repro.train import metric_learning as ml
from gwcnn_repro.train.checkpoint import CellHooks, Checkpointer
from gwcnn_repro.train.config import CellConfig

PAPER = MetricLearningConfig(epochs=3, pairs_per_step=3, val_pairs=8, lr=0.05, margin=2.0,
                             protocol="paper")
COLD = dataclasses.replace(PAPER, protocol="cold")
SOLVER = GWSettings(alpha=0.01, n_iter_warm=3, n_iter_cold=20)
#: config_hash of two learned cells built in code, as the code before the protocol existed
#: (commit 6b7ed93) gives them: a default-protocol ("cold") run keeps its hash, so the store's
#: runs stay done. CellConfig() and a split-10 cell at n = 500, 4 cold-refreshed epochs.
HASHES_BEFORE = ("088a249fb0d85860", "d6424030ef6e5f88")


def _learn(train, cfg, hooks=None):
    torch.set_num_threads(1)
    return ml.learn_metric(train, cfg, SOLVER, make_grid_metric(6, "distorted"), seed=1,
                           hooks=hooks)


@pytest.fixture(scope="module")
def train(synthetic_train):
    return synthetic_train


@pytest.fixture(scope="module")
def paper_run(train):
    return _learn(train, PAPER)


def _history(res) -> list[dict]:
    drop = ("seconds", "gw_seconds")  # wall times differ between two runs
    return [{k: "nan" if v != v else v for k, v in dataclasses.asdict(h).items()
             if k not in drop} for h in res.history]


def test_each_protocol_runs(train, paper_run):
    n_paired = 2 * (len(train) // 2)
    cold = _learn(train, COLD)
    for res in (paper_run, cold):
        assert [h.epoch for h in res.history] == [0, 1, 2, 3]
        assert all(np.isfinite(h.train_loss_warm) for h in res.history[1:])
        assert res.D0.shape == (36, 36) and torch.isfinite(res.D0).all()
    # paper: no validation pairs at all; the warm chain is never dropped (§3.2)
    assert all(math.isnan(h.val_loss_cold) and math.isnan(h.val_loss_warm)
               for h in paper_run.history)
    assert len(paper_run.val_pairs) == 0 and paper_run.config["protocol"] == "paper"
    assert (paper_run.history[1].n_cold, paper_run.history[1].n_warm) == (n_paired, 0)
    assert all(h.n_cold == 0 and h.n_warm == n_paired for h in paper_run.history[2:])
    # cold: selection on cold validation pairs, the initial D0 competing as epoch 0
    assert all(np.isfinite(h.val_loss_cold) for h in cold.history)
    assert cold.best_epoch == int(np.argmin([h.val_loss_cold for h in cold.history]))


def test_paper_keeps_the_epoch_with_the_smallest_training_loss(train, paper_run):
    losses = [h.train_loss_warm for h in paper_run.history[1:]]
    assert paper_run.best_epoch == 1 + int(np.argmin(losses))
    # the kept D0 is the one at the end of that epoch: a run stopped there ends with it
    upto = _learn(train, dataclasses.replace(PAPER, epochs=paper_run.best_epoch))
    assert torch.equal(upto.D0, paper_run.D0)


def test_paper_selection_follows_the_recorded_training_loss(train, monkeypatch):
    """Training losses forced to 3, 1, 2 (the optimisation itself untouched): epoch 2 is kept,
    its D0 is what training left after epoch 2, and the initial grid (no loss) is not kept."""
    forced = {1: 3.0, 2: 1.0, 3: 2.0}
    step = ml.SiameseRun._step

    def fake_step(self, pairs):
        _, seconds = step(self, pairs)
        return forced[self._open.epoch] * len(pairs), seconds

    monkeypatch.setattr(ml.SiameseRun, "_step", fake_step)
    res = _learn(train, PAPER)
    assert [h.train_loss_warm for h in res.history[1:]] == pytest.approx([3.0, 1.0, 2.0])
    assert res.best_epoch == 2
    monkeypatch.undo()
    run = ml.SiameseRun(train, PAPER, SOLVER, make_grid_metric(6, "distorted"), seed=1)
    run.epoch(1), run.epoch(2)
    assert torch.equal(res.D0, run.layer.metric().detach())
    # all losses NaN: no epoch wins, the initial grid is returned exactly
    monkeypatch.setattr(ml.SiameseRun, "_step",
                        lambda self, pairs: (math.nan, step(self, pairs)[1]))
    res = _learn(train, dataclasses.replace(PAPER, epochs=1))
    assert res.best_epoch == 0 and torch.equal(res.D0, make_grid_metric(6, "distorted"))


def test_paper_computes_no_validation_maps(train, monkeypatch):
    calls = {"cold": 0, "warm": 0}
    cold_images, warm_images = ml.cold_images, ml._warm_images

    def count(kind, fn):
        def wrapped(*a, **kw):
            calls[kind] += 1
            return fn(*a, **kw)
        return wrapped

    monkeypatch.setattr(ml, "cold_images", count("cold", cold_images))
    monkeypatch.setattr(ml, "_warm_images", count("warm", warm_images))
    _learn(train, dataclasses.replace(PAPER, epochs=2))  # margin 2.0: no auto-margin maps
    assert calls == {"cold": 0, "warm": 0}
    _learn(train, dataclasses.replace(COLD, epochs=2))
    assert calls == {"cold": 3, "warm": 2}  # epochs 0, 1, 2 cold; 1, 2 warm


def test_paper_resumes_bit_identically_with_its_selection_state(train, paper_run, tmp_path):
    class Crash(Exception):
        pass

    class CrashAt(CellHooks):
        def point(self, stage, epoch, where):
            if self.attempt == 0 and (stage, epoch, where) == ("siamese", 3, "step1"):
                raise Crash

    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(Crash):
        _learn(train, PAPER, CrashAt(ck, every_s=0))
    state = ck.load("siamese")
    assert state["protocol"] == "paper" and state["epochs_done"] == 2
    best = state["best"]  # the selection state: the best training loss so far and its epoch
    losses = [h["train_loss_warm"] for h in state["history"][1:]]
    assert best["epoch"] == 1 + int(np.argmin(losses)) and best["loss"] == min(losses)
    res = _learn(train, PAPER, CellHooks(ck, every_s=0, attempt=1))
    assert torch.equal(res.D0, paper_run.D0) and res.best_epoch == paper_run.best_epoch
    assert _history(res) == _history(paper_run)
    # a checkpoint of one protocol is never resumed under the other
    run = ml.SiameseRun(train, COLD, SOLVER, make_grid_metric(6, "distorted"), start=False)
    with pytest.raises(SettingError, match="metric_learning.protocol='cold'"):
        run.load_state_dict(state)


@pytest.mark.parametrize("change,key", [
    ({"protocol": "warm"}, "metric_learning.protocol='warm' is not allowed"),
    ({"cold_refresh_every": 1}, "metric_learning.cold_refresh_every=1 is not allowed: 0 with "
                                "metric_learning.protocol='paper'"),
    ({"pairs": "balanced"}, "metric_learning.pairs='balanced' is not allowed: 'permutation' "
                            "with metric_learning.protocol='paper'"),
])
def test_bad_protocol_settings_name_the_setting(train, change, key):
    cfg = dataclasses.replace(PAPER, **change)
    with pytest.raises(SettingError, match=key):
        cfg.validate()
    with pytest.raises(SettingError, match=key):
        _learn(train, cfg)
    # ours keeps its cold refresh and balanced pairs
    dataclasses.replace(COLD, cold_refresh_every=1, pairs="balanced").validate()


def _cell(overrides: list[str]) -> CellConfig:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        conf = resolved(compose("config", overrides=[*overrides, "paths.output_dir=/tmp/x"]))
    return CellConfig.from_dict(conf)


def test_the_protocol_is_hashed_only_when_it_is_not_the_default():
    cold = _cell(["cell=split10_learned", "profile=fast"])
    assert cold.metric_learning.protocol == "cold"
    assert cold.metric_learning.cold_refresh_every == 1  # the fast profile's, for ours
    assert "protocol" not in cold.result_dict()["metric_learning"]
    base = CellConfig()
    split10 = dataclasses.replace(
        base, data=dataclasses.replace(base.data, split="10", n_points=500),
        metric_learning=MetricLearningConfig(epochs=4, cold_refresh_every=1, val_pairs=16))
    assert (config_hash(base), config_hash(split10)) == HASHES_BEFORE
    paper = dataclasses.replace(cold, metric_learning=dataclasses.replace(
        cold.metric_learning, protocol="paper", cold_refresh_every=0))
    assert paper.result_dict()["metric_learning"]["protocol"] == "paper"
    assert config_hash(paper) != config_hash(dataclasses.replace(
        paper, metric_learning=dataclasses.replace(paper.metric_learning, protocol="cold")))
    # paper scores no validation pairs: their number cannot change its result
    fewer = dataclasses.replace(paper, metric_learning=dataclasses.replace(
        paper.metric_learning, val_pairs=3))
    assert config_hash(fewer) == config_hash(paper)


@pytest.mark.parametrize("profile", ["fast", "paper", "smoke"])
def test_the_paper_protocol_cells_compose_under_every_profile(profile):
    for cell in ("split16_learned", "split10_learned_paper"):
        c = _cell([f"cell={cell}", f"profile={profile}"])
        assert (c.metric_learning.protocol, c.metric_learning.cold_refresh_every) == ("paper", 0)
        assert c.metric_learning.pairs == "permutation"
    twin = _cell(["cell=split10_learned", f"profile={profile}"])
    paper = _cell(["cell=split10_learned_paper", f"profile={profile}"])
    # the two Table 2 rows differ in the protocol (and the fast profile's cold refresh) only
    same = dataclasses.replace(twin.metric_learning, protocol="paper", cold_refresh_every=0)
    assert dataclasses.replace(twin, metric_learning=same) == paper


def test_protocol_paper_over_a_cold_refreshing_profile_is_refused_by_name():
    with pytest.raises(SettingError, match=r"metric_learning\.cold_refresh_every=1 .*protocol"):
        _cell(["cell=split10_learned", "profile=fast", "metric_learning.protocol=paper"])
