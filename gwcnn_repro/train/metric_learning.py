"""Siamese metric learning of the grid metric D0 (paper §4, Eq. 3), under two protocols.

Shape legend: S shapes, P pairs in a step, B = 2P shapes, N points, K channels, k grid side,
M = k·k cells.

Each epoch draws a random permutation of the training shapes and pairs consecutive ones (§4).
Both shapes of a pair go through two copies of the metric alignment layer that share D0 and
the warm-start store (:meth:`MetricAlignment.twin`); the loss is Eq. (3),

    L = ‖f0 − g0‖₂                 for y1 = y2,
    L = max(0, m − ‖f0 − g0‖₂)      for y1 ≠ y2.

The first map of a shape is a cold 50-iteration solve, later ones I = ``solver.n_iter_warm``
iterations (the paper's I = 5) warm-started from the previous epoch (§3.2). Which D0 is kept
depends on ``metric_learning.protocol``:

``paper`` (§4 as written): the warm chain is never dropped, the pairs are always the
permutation's, and the D0 kept is the one at the end of the epoch with the smallest *training*
loss: the mean Eq. (3) loss over that epoch's pairs, as computed during the epoch on the
warm-chain maps the optimiser saw ("we use the Siamese network with the smallest training
error"). No validation pairs are drawn or scored. The initial D0 does NOT compete: the paper
chooses among trained networks, and the initial grid has no training loss of its own: scoring
it on epoch 1's pairs would cost a forward pass over every training shape and would give a
loss at one fixed D0, not comparable to an epoch's loss over a D0 that moves step by step.
The fixed initial grid is Table 2's "distorted grid" row, where it is compared anyway. Epoch 0
is in the history (its losses NaN); it is returned only if no epoch has a finite loss.

``cold`` (ours): warm-chain maps drift away from what a cold solve gives at the same D0
(measured before this module existed: a Siamese loss of 12.9 on warm maps was 35.7 on fresh
cold maps, worse than the initial D0's 32.5), and unseen test shapes always get cold maps. So
every epoch also measures the loss of a fixed subset of training pairs on *cold* maps, and the
D0 kept is the one with the smallest cold loss; the initial D0 competes too, as epoch 0.
``cold_refresh_every`` optionally drops the warm store every k epochs, so the chain restarts
cold, and ``pairs=balanced`` makes about half the pairs same-class.

Under both, the classifier then sees cold maps of every shape at the kept D0
(:func:`gwcnn_repro.train.experiment.map_shapes`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwcnn_repro.data.dataset import ShapeBatch, ShapeDataset, collate_shapes
from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw import LearnableMetric, MetricAlignment
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.gw.warm_store import PersistentDiskStore
from gwcnn_repro.memory import release_memory
from gwcnn_repro.train.config import MetricLearningConfig

log = logging.getLogger(__name__)

#: Bump when :meth:`SiameseRun.state_dict` changes meaning (older checkpoints are refused).
STATE_VERSION = 1


@dataclass
class EpochRecord:
    """One epoch's figures. ``train_loss_warm``: mean Eq. (3) loss of the epoch's pairs on the
    warm-chain maps the optimiser saw (NaN at epoch 0); ``val_loss_cold`` / ``val_loss_warm``:
    the fixed subset on fresh cold maps / on warm maps from the store, both at the end-of-epoch
    D0 (NaN under protocol "paper", which scores no validation pairs)."""

    epoch: int
    train_loss_warm: float
    val_loss_cold: float
    val_loss_warm: float
    seconds: float
    gw_seconds: float
    n_cold: int
    n_warm: int
    n_not_converged: int


@dataclass
class MetricLearningResult:
    """The selected D0 and the history.

    Attributes:
        D0: (M,M) float32 the D0 kept: protocol "cold", the smallest cold validation loss
            (epoch 0 = the initial grid); "paper", the smallest training loss (epochs >= 1).
        best_epoch: the epoch it comes from (0: the initial grid was kept).
        margin: the margin used.
        history: one :class:`EpochRecord` per epoch; epoch 0 holds the initial D0's losses.
        config: the settings, as a dict.
        val_pairs: (P,2) training-set indices of the validation pairs (none under "paper").
    """

    D0: Tensor
    best_epoch: int
    margin: float
    history: list[EpochRecord] = field(default_factory=list)
    config: dict = field(default_factory=dict)
    val_pairs: np.ndarray | None = None

    def save(self, path: str | Path) -> Path:
        """Write D0 and its metadata (settings, margin, history) to a torch file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(
            {
                "D0": self.D0.cpu(),
                "best_epoch": self.best_epoch,
                "margin": self.margin,
                "history": [asdict(h) for h in self.history],
                "config": self.config,
                "val_pairs": None if self.val_pairs is None else self.val_pairs.tolist(),
            },
            path,
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> MetricLearningResult:
        state = torch.load(path, weights_only=True)
        return cls(
            D0=state["D0"],
            best_epoch=state["best_epoch"],
            margin=state["margin"],
            history=[EpochRecord(**h) for h in state["history"]],
            config=state["config"],
            val_pairs=None if state["val_pairs"] is None else np.asarray(state["val_pairs"]),
        )


def selection_loss(rec: EpochRecord, protocol: str) -> float:
    """The figure the kept D0 minimises: the epoch's training loss under protocol "paper", its
    cold validation loss under "cold"."""
    return rec.train_loss_warm if protocol == "paper" else rec.val_loss_cold


def contrastive_loss(f0: Tensor, g0: Tensor, same: Tensor, margin: float) -> Tensor:
    """Eq. (3) per pair: (P,) from images f0, g0 (P,K,k,k) and ``same`` (P,) bool."""
    d = (f0 - g0).flatten(1).norm(dim=1)  # (P,)
    return torch.where(same, d, (margin - d).clamp_min(0.0))


def epoch_pairs(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n//2, 2) consecutive elements of a random permutation (§4); an odd one out rests."""
    perm = rng.permutation(n)
    return perm[: 2 * (n // 2)].reshape(-1, 2)


def balanced_epoch_pairs(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """:func:`epoch_pairs`, with every second pair's partner replaced by a random other shape
    of the first shape's class (where the class has one): about half the pairs same-class."""
    pairs = epoch_pairs(len(labels), rng)
    by_class = {c: np.flatnonzero(labels == c) for c in np.unique(labels)}
    for k in range(1, len(pairs), 2):
        i = pairs[k, 0]
        mates = by_class[labels[i]]
        mates = mates[mates != i]
        if len(mates):
            pairs[k, 1] = mates[rng.integers(len(mates))]
    return pairs


def validation_pairs(labels: np.ndarray, n_pairs: int, rng: np.random.Generator) -> np.ndarray:
    """(P,2) fixed pairs, half same-class (where a class has two shapes), half different."""
    n = len(labels)
    same, diff = [], []
    by_class = {c: np.flatnonzero(labels == c) for c in np.unique(labels)}
    multi = [c for c, idx in by_class.items() if len(idx) >= 2]
    want_same = n_pairs // 2 if multi else 0
    while len(same) < want_same:
        c = multi[rng.integers(len(multi))]
        i, j = rng.choice(by_class[c], size=2, replace=False)
        same.append((i, j))
    if len(by_class) > 1:
        while len(diff) < n_pairs - want_same:
            i, j = rng.integers(n, size=2)
            if labels[i] != labels[j]:
                diff.append((i, j))
    return np.array(same + diff, dtype=np.int64).reshape(-1, 2)


def _batch(ds: ShapeDataset, idx: Sequence[int], device: torch.device) -> ShapeBatch:
    return collate_shapes([ds[int(i)] for i in idx]).to(device)


def _layer(cfg: MetricLearningConfig, settings: GWSettings, D0_init: Tensor,
           device: torch.device, store_dir: str | None) -> MetricAlignment:
    metric = LearnableMetric(D0_init.detach().clone().float(), learnable=True)
    return MetricAlignment(settings, metric=metric, store_backing=cfg.store_backing,
                           store_dir=store_dir).to(device)


@torch.no_grad()
def cold_images(
    layer: MetricAlignment,
    ds: ShapeDataset,
    idx: Sequence[int],
    device: torch.device,
    chunk: int = 16,
    between: Callable[[int], None] | None = None,
) -> Tensor:
    """(len(idx),K,k,k) images from fresh cold solves at the layer's current D0 (no store).
    ``between(k)`` is called before chunk k (a stop's safe point)."""
    out = []
    for s in range(0, len(idx), chunk):
        if between is not None:
            between(s // chunk)
        b = _batch(ds, idx[s : s + chunk], device)
        out.append(layer(b.metric, b.mu, b.features, mask=b.mask))
        del b
        release_memory()
    return torch.cat(out)


@torch.no_grad()
def _warm_images(layer, ds, idx, device, chunk=16) -> Tensor:
    out = []
    for s in range(0, len(idx), chunk):
        b = _batch(ds, idx[s : s + chunk], device)
        out.append(
            layer(b.metric, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask,
                  fingerprints=b.keys, update_store=False)
        )
        del b
        release_memory()
    return torch.cat(out)


def _pair_loss(images: Tensor, pairs: np.ndarray, labels: np.ndarray, margin: float) -> float:
    """Mean Eq. (3) loss of pairs of rows of ``images`` indexed by ``pairs`` (into images)."""
    same = torch.as_tensor(labels[pairs[:, 0]] == labels[pairs[:, 1]], device=images.device)
    a, b = torch.as_tensor(pairs[:, 0]), torch.as_tensor(pairs[:, 1])
    return float(contrastive_loss(images[a], images[b], same, margin).mean())


def auto_margin(images: Tensor, labels: np.ndarray) -> float:
    """Mean ‖f0 − g0‖ over all pairs of different classes among ``images`` (S,K,k,k)."""
    flat = images.flatten(1).double()
    d = torch.cdist(flat, flat)
    lab = torch.as_tensor(labels)
    diff = lab[:, None] != lab[None, :]
    if not bool(diff.any()):
        raise SettingError("metric_learning.margin='auto' needs training shapes of two classes")
    return float(d[diff].mean())


def learn_metric(
    train: ShapeDataset,
    cfg: MetricLearningConfig,
    settings: GWSettings,
    D0_init: Tensor,
    *,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = False,
    store_dir: str | None = None,
    hooks=None,
) -> MetricLearningResult:
    """Learn D0 on the training split with the Siamese loss; return the D0 that
    ``cfg.protocol`` selects (see the module's docstring).

    Args:
        train: the training shapes (normalised features), e.g. ``ds.split("train")``.
        cfg: the Siamese stage's settings.
        settings: the GW solver's (cold and warm iterations, alpha, store dtype).
        D0_init: (M,M) the grid D0 starts from (epoch 0 returns it exactly).
        seed: seeds the pairings, the validation subset and the initialisation.
        device: "cpu" or "cuda".
        progress: show tqdm bars.
        store_dir: parent folder of the disk warm-start store (default ``$TMPDIR``); with a
            checkpointing ``hooks``, the store lives in the checkpoint folder instead.
        hooks: a :class:`~gwcnn_repro.train.checkpoint.CellHooks`: every epoch's metrics, the
            checkpoints (resumed from when one is saved), stops between steps. None: none.

    Raises:
        SettingError: a bad setting, or fewer than two training shapes.
        Preempted: a signal stopped it (its state is checkpointed).
    """
    from gwcnn_repro.train.checkpoint import or_default

    hooks = or_default(hooks)
    state = hooks.load("siamese")
    warm_dir = hooks.scratch_dir("warm") if cfg.store_backing == "disk" else None
    if cfg.store_backing == "disk" and state is None and len(train):
        from gwcnn_repro.diskspace import require_space, warm_entry_bytes

        n = int(train[0].mu.shape[-1])
        item = torch.empty((), dtype=settings.store_torch_dtype).element_size()
        require_space(warm_dir or store_dir or tempfile.gettempdir(),
                      len(train) * warm_entry_bytes(D0_init.shape[0], n, item),
                      f"the warm-start store of {len(train)} training shapes")
    with hooks.guarded("siamese"):
        run = SiameseRun(train, cfg, settings, D0_init, seed=seed, device=device,
                         store_dir=store_dir, warm_dir=warm_dir, start=state is None,
                         between_maps=lambda where: hooks.safe_point("siamese", 0, where))
        if state is not None:
            run.load_state_dict(state)
        else:
            hooks.on_epoch_end("siamese", 0, cfg.epochs, epoch_metrics(run.history[0]), run)
        bar = tqdm(range(run.epochs_done + 1, cfg.epochs + 1), desc="metric learning",
                   unit="epoch", disable=not progress)
        for epoch in bar:
            rec = run.epoch(epoch, between_steps=lambda k, e=epoch: _between_steps(
                hooks, run, e, k))
            hooks.on_epoch_end("siamese", epoch, cfg.epochs, epoch_metrics(rec), run)
            bar.set_postfix(warm=f"{rec.train_loss_warm:.2f}",
                            cold_val=f"{rec.val_loss_cold:.2f}", best=run.best_epoch)
    hooks.stage_done("siamese", "warm" if warm_dir is not None else None)
    return run.result()


def _between_steps(hooks, run: SiameseRun, epoch: int, k: int) -> None:
    """Before step k of an epoch: a safe point, and now and then a progress line."""
    hooks.safe_point("siamese", epoch, f"step{k}", run)
    hooks.within(f"siamese epoch {epoch}", k, run.open_steps, "step")


def epoch_metrics(rec: EpochRecord) -> dict[str, float]:
    """The live metrics of one Siamese epoch (logged with the epoch as step; epoch 0 is the
    initial D0, which has no training loss)."""
    return {"train/siamese_loss_warm": rec.train_loss_warm,
            "val/siamese_loss_cold": rec.val_loss_cold,
            "val/siamese_loss_warm": rec.val_loss_warm,
            "time/siamese_epoch_s": rec.seconds, "time/siamese_epoch_gw_s": rec.gw_seconds}


def rng_state(rng: np.random.Generator) -> dict:
    """The RNG states a resumed run restores: numpy's Generator (its bit_generator.state),
    torch's (CPU, and every CUDA device's when CUDA is up) and python's."""
    out = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
           "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class _OpenEpoch:
    """An epoch under way: its pairs, the steps done, their summed losses and GW seconds, the
    seconds spent in it before (by an earlier attempt)."""

    epoch: int
    pairs: np.ndarray
    done_steps: int = 0
    losses: list[float] = field(default_factory=list)
    gw_s: float = 0.0
    elapsed_s: float = 0.0
    resumed_at: float = 0.0


class SiameseRun:
    """The state of one Siamese stage: the two branches sharing D0 and the warm store, the
    optimiser, the pairing RNG, the fixed cold validation pairs, the history and the best D0.
    :meth:`epoch` runs one epoch (§4) and scores it; :meth:`result` is the selection;
    :meth:`state_dict` / :meth:`load_state_dict` checkpoint it at an epoch or step boundary
    (a resumed run continues bit-identically).

    Args:
        warm_dir: keep the disk warm-start store in this folder (a checkpoint's), whose files
            a :meth:`state_dict` refers to, instead of a private temporary one.
        start: score the initial D0 (the margin, epoch 0); False when :meth:`load_state_dict`
            follows.
        between_maps: called with a label (``margin<k>``, ``val<k>``) before each chunk of
            the initial D0's cold maps: a safe point where a stop ends the stage before its
            first epoch (nothing to save yet; at n = 1000 these maps take minutes).
    """

    def __init__(self, train: ShapeDataset, cfg: MetricLearningConfig, settings: GWSettings,
                 D0_init: Tensor, *, seed: int = 0, device: str = "cpu",
                 store_dir: str | None = None, warm_dir: str | Path | None = None,
                 start: bool = True, between_maps: Callable[[str], None] | None = None):
        cfg.validate()
        if len(train) < 2:
            raise SettingError(f"metric learning needs >= 2 training shapes, got {len(train)}")
        self.train, self.cfg, self.settings, self.seed = train, cfg, settings, seed
        self.dev = torch.device(device)
        self._between = between_maps
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.labels = train.labels
        if warm_dir is not None and cfg.store_backing == "disk":
            self.layer = _layer(dataclasses.replace(cfg, store_backing="memory"), settings,
                                D0_init, self.dev, None)
            self.layer.store = PersistentDiskStore(warm_dir, self.layer.store.dtype, self.dev)
        else:
            self.layer = _layer(cfg, settings, D0_init, self.dev, store_dir)
        self.branch_b = self.layer.twin()  # second Siamese copy: same D0, same warm store
        self.opt = torch.optim.Adam(self.layer.metric.parameters(), lr=cfg.lr)
        val = (validation_pairs(self.labels, cfg.val_pairs, self.rng) if cfg.protocol == "cold"
               else np.empty((0, 2), dtype=np.int64))  # "paper" scores no validation pairs
        self.val_idx = np.unique(val)
        val_pos = {int(s): p for p, s in enumerate(self.val_idx)}
        self.val_local = np.vectorize(val_pos.__getitem__)(val) if len(val) else val
        self._open: _OpenEpoch | None = None
        if start:
            self._start(D0_init)

    def _start(self, D0_init: Tensor) -> None:
        self.margin = self._margin()
        t_start = time.perf_counter()
        self.layer.reset_stats()
        self.history = [self._evaluate(0, math.nan, t_start, 0.0)]
        log.info("metric learning (protocol %s): %d training shapes, margin %.2f%s",
                 self.cfg.protocol, len(self.train), self.margin,
                 "" if self.cfg.protocol == "paper" else
                 f", validation cold loss {self.history[0].val_loss_cold:.3f} at the initial D0")
        # Epoch 0 is the initial grid itself, exactly (the layer's softplus parametrisation
        # gives it back only to rounding): a run that keeps it maps its shapes at the same D0
        # as the fixed-grid cells, so they share the Γ cache (measured before: every ModelNet
        # fold that kept the grid re-solved its 450 cold maps, 8 min, instead of reading them).
        # Under "paper" its loss is NaN, so any epoch with a finite training loss replaces it.
        loss0 = selection_loss(self.history[0], self.cfg.protocol)
        self.best = (loss0 if math.isfinite(loss0) else math.inf, 0,
                     D0_init.detach().clone().float().to(self.dev))

    @property
    def epochs_done(self) -> int:
        return len(self.history) - 1

    @property
    def complete(self) -> bool:
        return self.epochs_done >= self.cfg.epochs and self._open is None

    @property
    def best_epoch(self) -> int:
        return self.best[1]

    def _margin(self) -> float:
        if self.cfg.margin != "auto":
            return float(self.cfg.margin)
        n = len(self.train)
        pick = self.rng.choice(n, size=min(self.cfg.margin_shapes, n), replace=False)
        return auto_margin(cold_images(self.layer, self.train, pick, self.dev,
                                       between=self._between_at("margin")), self.labels[pick])

    def _between_at(self, what: str) -> Callable[[int], None] | None:
        """The safe point before chunk k of the initial D0's cold maps (None after start)."""
        if self._between is None or getattr(self, "history", None):
            return None
        return lambda k: self._between(f"{what}{k}")

    def _validation(self, epoch: int) -> tuple[float, float]:
        """(cold, warm) loss of the validation pairs at the current D0; NaN under "paper"."""
        if self.cfg.protocol == "paper":
            return math.nan, math.nan
        layer, train, dev = self.layer, self.train, self.dev
        cold = cold_images(layer, train, self.val_idx, dev,
                           between=self._between_at("val") if epoch == 0 else None)
        warm = _warm_images(layer, train, self.val_idx, dev) if epoch > 0 else cold
        val_labels = self.labels[self.val_idx]
        return (_pair_loss(cold, self.val_local, val_labels, self.margin),
                _pair_loss(warm, self.val_local, val_labels, self.margin))

    def _evaluate(self, epoch: int, train_loss: float, t0: float, gw_s: float) -> EpochRecord:
        counts = dict(self.layer.stats)  # the epoch's training solves, before the evaluation's
        val_cold, val_warm = self._validation(epoch)
        return EpochRecord(
            epoch=epoch,
            train_loss_warm=train_loss,
            val_loss_cold=val_cold,
            val_loss_warm=val_warm,
            seconds=time.perf_counter() - t0,
            gw_seconds=gw_s,
            n_cold=counts.get("cold", 0),
            n_warm=counts.get("warm", 0),
            n_not_converged=counts.get("not_converged", 0),
        )

    def _step(self, step: np.ndarray) -> tuple[float, float]:
        """One optimisation step on pairs (P,2): (the summed loss of its pairs, the seconds of
        its GW forward and backward and the update, without loading the batch)."""
        ba = _batch(self.train, step[:, 0], self.dev)
        bb = _batch(self.train, step[:, 1], self.dev)
        tg = time.perf_counter()
        f0 = self.layer(ba.metric, ba.mu, ba.features, shape_ids=ba.shape_ids, mask=ba.mask,
                        fingerprints=ba.keys)
        g0 = self.branch_b(bb.metric, bb.mu, bb.features, shape_ids=bb.shape_ids, mask=bb.mask,
                           fingerprints=bb.keys)
        loss = contrastive_loss(f0, g0, ba.labels == bb.labels, self.margin).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        seconds = time.perf_counter() - tg
        total = float(loss.detach()) * len(step)
        del f0, g0, loss, ba, bb
        release_memory()  # the step's freed temporaries back to the OS (gwcnn_repro.memory)
        return total, seconds

    def _begin(self, epoch: int) -> _OpenEpoch:
        cfg = self.cfg
        if cfg.cold_refresh_every and epoch > 1 and (epoch - 1) % cfg.cold_refresh_every == 0:
            self.layer.reset_warm_starts()
        self.layer.reset_stats()
        pairs = (balanced_epoch_pairs(self.labels, self.rng) if cfg.pairs == "balanced"
                 else epoch_pairs(len(self.train), self.rng))
        return _OpenEpoch(epoch, pairs)

    @property
    def open_steps(self) -> int:
        """The steps of the epoch under way (0 between epochs)."""
        p = self._open
        return 0 if p is None else -(-len(p.pairs) // self.cfg.pairs_per_step)

    def epoch(self, epoch: int,
              between_steps: Callable[[int], None] | None = None) -> EpochRecord:
        """Epoch ``epoch`` (1-based): pairs of a fresh permutation, steps, then the scores.
        ``between_steps(k)`` is called before step k (a safe point: the state is consistent
        there). An epoch that a checkpoint left open goes on from its next step."""
        cfg = self.cfg
        p = self._open if self._open is not None and self._open.epoch == epoch else None
        p = p or self._begin(epoch)
        self._open = p
        p.resumed_at = time.perf_counter()
        pps = cfg.pairs_per_step
        for k in range(p.done_steps, -(-len(p.pairs) // pps)):
            if between_steps is not None:
                between_steps(k)
            loss, seconds = self._step(p.pairs[k * pps : (k + 1) * pps])
            p.losses.append(loss)
            p.gw_s += seconds
            p.done_steps = k + 1
        t0 = p.resumed_at - p.elapsed_s
        rec = self._evaluate(epoch, sum(p.losses) / len(p.pairs), t0, p.gw_s)
        self.history.append(rec)
        self._open = None
        score = selection_loss(rec, cfg.protocol)
        if score < self.best[0]:  # a NaN loss never wins
            self.best = (score, epoch, self.layer.metric().detach().clone())
        val = ("" if cfg.protocol == "paper" else
               f", validation cold {rec.val_loss_cold:.3f} / warm {rec.val_loss_warm:.3f}")
        log.info("metric learning epoch %d/%d: train loss %.3f%s, best epoch %d, %.0f s (%d "
                 "cold / %d warm solves)", epoch, cfg.epochs, rec.train_loss_warm, val,
                 self.best[1], rec.seconds, rec.n_cold, rec.n_warm)
        return rec

    # -- checkpoints ------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything a resumed run needs to go on bit-identically, as plain data
        (``torch.load(weights_only=True)``-safe): the metric and Adam's state, the history,
        the best D0, the margin, the validation pairs, the RNG states, the epoch under way
        (between steps) and the warm-start store (the index of a checkpoint-folder store, whose
        files it pins; the whole store otherwise; nothing once the stage is complete)."""
        p = self._open
        open_epoch = None if p is None else {
            "epoch": p.epoch, "pairs": torch.as_tensor(p.pairs), "done_steps": p.done_steps,
            "losses": list(p.losses), "gw_s": p.gw_s, "stats": dict(self.layer.stats),
            "elapsed_s": p.elapsed_s + time.perf_counter() - p.resumed_at}
        store = self.layer.store
        if self.complete:
            warm = None
        elif isinstance(store, PersistentDiskStore):
            warm = {"kind": "snapshot", **store.snapshot()}
        else:
            warm = {"kind": "full", **store.state_dict()}
        return {
            "version": STATE_VERSION, "protocol": self.cfg.protocol,
            "epochs_done": self.epochs_done,
            "metric": self.layer.metric.state_dict(), "opt": self.opt.state_dict(),
            "history": [asdict(h) for h in self.history], "margin": self.margin,
            "best": {"loss": self.best[0], "epoch": self.best[1], "D0": self.best[2].cpu()},
            "val_idx": torch.as_tensor(self.val_idx), "val_local": torch.as_tensor(self.val_local),
            "rng": rng_state(self.rng), "open": open_epoch, "warm": warm,
        }

    def on_checkpoint(self, state: dict) -> None:
        """``state`` is on disk: the store keeps the files it names (and drops older ones)."""
        warm = state.get("warm")
        if warm is not None and warm["kind"] == "snapshot":
            self.layer.store.pin(warm)

    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict` of a run of the same settings and seed."""
        if state.get("version") != STATE_VERSION:
            raise SettingError(f"Siamese checkpoint version {state.get('version')!r}, this "
                               f"code reads {STATE_VERSION}")
        saved = state.get("protocol", "cold")  # checkpoints made before the setting: "cold"
        if saved != self.cfg.protocol:
            raise SettingError(f"metric_learning.protocol={self.cfg.protocol!r}: the Siamese "
                               f"checkpoint was made under {saved!r}")
        self.layer.metric.load_state_dict(state["metric"])
        self.opt.load_state_dict(state["opt"])
        self.history = [EpochRecord(**h) for h in state["history"]]
        self.margin = float(state["margin"])
        b = state["best"]
        self.best = (float(b["loss"]), int(b["epoch"]), b["D0"].float().to(self.dev))
        self.val_idx = state["val_idx"].numpy()
        self.val_local = state["val_local"].numpy()
        set_rng_state(self.rng, state["rng"])
        o = state["open"]
        self._open = None if o is None else _OpenEpoch(
            int(o["epoch"]), o["pairs"].numpy(), int(o["done_steps"]), list(o["losses"]),
            float(o["gw_s"]), float(o["elapsed_s"]))
        self.layer.stats = Counter(o["stats"]) if o is not None else Counter()
        self.branch_b.stats = self.layer.stats
        warm = state["warm"]
        if warm is None:
            self.layer.store.clear()
        elif warm["kind"] == "snapshot" and isinstance(self.layer.store, PersistentDiskStore):
            self.layer.store.restore(warm)
        else:
            self.layer.store.load_state_dict(warm)

    def result(self) -> MetricLearningResult:
        val = self.val_local
        return MetricLearningResult(
            D0=self.best[2].float().cpu(),
            best_epoch=self.best[1],
            margin=self.margin,
            history=self.history,
            config={**asdict(self.cfg), "solver": asdict(self.settings), "seed": self.seed},
            val_pairs=self.val_idx[val] if len(val) else val,
        )
