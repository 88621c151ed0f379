"""Training the classifier on fixed mapped images (paper §4, §5), and predicting with it.

Shape legend: S images, B batch, K channels, k grid side, C classes, H descriptor width.

§5 trains the CNN with D0 fixed, with l1 regularisation 1e-4, l2 1e-5 and weight decay 1e-5
for 200 epochs and no validation set (ModelNet: l2 1e-3, weight decay 1e-4). The l1 and l2
terms are explicit penalties on the conv and linear weights; weight decay is Adam's (coupled)
decay on every parameter. Table 2's augmented row feeds all 8 elements of the square's symmetry
group D4 of every training image to the CNN (the training set becomes 8S images).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwcnn_repro.errors import SettingError
from gwcnn_repro.gw.grid import d4_orbit
from gwcnn_repro.nets.classifier import GWCNNClassifier, weight_penalty
from gwcnn_repro.train.config import ModelConfig, TrainerConfig


@dataclass
class ClassifierResult:
    """A trained classifier and its training curve.

    Attributes:
        model: the network, in eval mode.
        losses: mean training loss (cross-entropy + penalties) per epoch.
        train_accuracy: accuracy on the (augmented) training batches per epoch, dropout on.
        epoch_seconds: wall time per epoch.
        n_train_images: images per epoch (8S with D4 augmentation).
        val_accuracy: accuracy on the validation images after each epoch (eval mode), when
            ``train_classifier`` was given some; empty otherwise.
        val_loss: the mean cross-entropy on those images after each epoch (no penalties): a
            score that does not saturate where a small validation split is all right.
        best_epoch: the epoch (1-based) whose weights the model holds: the first epoch with
            the highest validation accuracy, or the last epoch without validation images.
    """

    model: GWCNNClassifier
    losses: list[float] = field(default_factory=list)
    train_accuracy: list[float] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    n_train_images: int = 0
    val_accuracy: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = 0


def train_classifier(
    images: Tensor,
    labels: np.ndarray | Tensor,
    n_classes: int,
    cfg: TrainerConfig,
    model_cfg: ModelConfig | None = None,
    *,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = False,
    val: tuple[Tensor, np.ndarray | Tensor] | None = None,
    hooks=None,
) -> ClassifierResult:
    """Train :class:`GWCNNClassifier` on fixed images (S,K,k,k) with labels (S,).

    Args:
        cfg: the training settings (``trainer``).
        model_cfg: the network (``model``; default :class:`ModelConfig`).
        seed: seeds the initialisation, dropout and the batch order.
        device: "cpu" or "cuda".
        progress: show a tqdm bar.
        val: optional validation images (V,K,k,k) and labels (V,), e.g. the held-out fold of
            ModelNet's 5-fold cross-validation (§5): after each epoch they are classified, and
            the model returned is the one of the first epoch with the best validation accuracy
            (model selection; the test split is never seen). Without them: the last epoch, as
            on SHREC'11 ("no validation set", §5).
        hooks: a :class:`~gwcnn_repro.train.checkpoint.CellHooks`: every epoch's metrics, the
            checkpoints (resumed from when one is saved), stops at epoch ends. None: none.

    Raises:
        SettingError: a bad setting, or images and labels that do not match.
        Preempted: a signal stopped it (its state is checkpointed).
    """
    from gwcnn_repro.train.checkpoint import or_default

    hooks = or_default(hooks)
    state = hooks.load("classifier")
    with hooks.guarded("classifier"):
        run = ClassifierRun(images, labels, n_classes, cfg, model_cfg, seed=seed, device=device,
                            val=val)
        if state is not None:
            run.load_state_dict(state)
        bar = tqdm(range(run.epochs_done, cfg.epochs), desc="classifier", unit="epoch",
                   disable=not progress)
        for epoch in bar:
            post = run.epoch(epoch, between_batches=lambda k, e=epoch + 1: hooks.point(
                "classifier", e, f"batch{k}"))
            hooks.on_epoch_end("classifier", epoch + 1, cfg.epochs, run.epoch_metrics(), run)
            bar.set_postfix(**post)
    return run.result()


#: Bump when :meth:`ClassifierRun.state_dict` changes meaning (older checkpoints are refused).
STATE_VERSION = 1


class ClassifierRun:
    """The state of one classifier training: data on the device, the model, the optimiser and
    its cosine schedule, the batch-order generator, the curves and the selection. :meth:`epoch`
    trains one epoch; :meth:`result` restores the selected epoch's weights;
    :meth:`state_dict` / :meth:`load_state_dict` checkpoint it at an epoch boundary (a resumed
    run continues bit-identically)."""

    def __init__(self, images: Tensor, labels: np.ndarray | Tensor, n_classes: int,
                 cfg: TrainerConfig, model_cfg: ModelConfig | None = None, *, seed: int = 0,
                 device: str = "cpu", val: tuple[Tensor, np.ndarray | Tensor] | None = None):
        model_cfg = model_cfg or ModelConfig()
        cfg.validate()
        model_cfg.validate()
        if images.ndim != 4 or images.shape[-1] != images.shape[-2]:
            raise SettingError(f"classifier images must be (S,K,k,k), got {tuple(images.shape)}")
        y = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        if y.shape != (images.shape[0],):
            raise SettingError(f"{images.shape[0]} images but labels of shape {tuple(y.shape)}")
        self.cfg, self.device = cfg, torch.device(device)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        x = images.float()
        if cfg.augment_d4:
            x = d4_orbit(x).reshape(-1, *x.shape[1:])  # (8S,K,k,k): element-major
            y = y.repeat(8)
        self.x, self.y = x.to(self.device), y.to(self.device)
        self.model = GWCNNClassifier(
            x.shape[1], n_classes, x.shape[-1], model_cfg.channels, model_cfg.hidden,
            model_cfg.dropout,
        ).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr,
                                    weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, T_max=cfg.epochs)
        self.loss_fn = torch.nn.CrossEntropyLoss()
        self.res = ClassifierResult(model=self.model, n_train_images=int(x.shape[0]))
        self.val = None if val is None else self._validation(val)
        self.best_state, self.best_acc = None, -1.0

    def _validation(self, val) -> tuple[Tensor, Tensor]:
        xv = val[0].float().to(self.device)
        yv = torch.as_tensor(np.asarray(val[1]), dtype=torch.long).to(self.device)
        if xv.ndim != 4 or xv.shape[1:] != self.x.shape[1:] or yv.shape != (xv.shape[0],):
            raise SettingError(f"validation images {tuple(xv.shape)} / labels {tuple(yv.shape)} "
                               f"do not match the training images {tuple(self.x.shape[1:])}")
        return xv, yv

    @property
    def epochs_done(self) -> int:
        return len(self.res.losses)

    def epoch(self, epoch: int,
              between_batches: Callable[[int], None] | None = None) -> dict[str, str]:
        """Train epoch ``epoch`` (0-based), then score the validation images; the bar's text.
        ``between_batches(k)`` is called before batch k."""
        t0 = time.perf_counter()
        model, x, y, cfg = self.model, self.x, self.y, self.cfg
        model.train()
        S = x.shape[0]
        perm = torch.randperm(S, generator=self.gen).to(self.device)
        total, correct = 0.0, 0
        for k, s in enumerate(range(0, S, cfg.batch_size)):
            if between_batches is not None:
                between_batches(k)
            idx = perm[s : s + cfg.batch_size]
            if idx.numel() < 2:
                continue  # batch-norm needs two samples; the lone image waits a turn
            logits = model(x[idx])
            loss = self.loss_fn(logits, y[idx]) + weight_penalty(model, cfg.l1, cfg.l2)
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            total += float(loss.detach()) * idx.numel()
            correct += int((logits.argmax(1) == y[idx]).sum())
        self.sched.step()
        self.res.losses.append(total / S)
        self.res.train_accuracy.append(correct / S)
        post = dict(loss=f"{self.res.losses[-1]:.3f}", acc=f"{correct / S:.3f}")
        if self.val is not None:
            post["val"] = f"{self._select(epoch):.3f}"
        self.res.epoch_seconds.append(time.perf_counter() - t0)
        return post

    @torch.no_grad()
    def _select(self, epoch: int) -> float:
        """Validation accuracy after ``epoch``; keeps the weights of the first best epoch."""
        xv, yv = self.val
        self.model.eval()
        logits = torch.cat([self.model(xv[s : s + 256]) for s in range(0, xv.shape[0], 256)])
        acc = float((logits.argmax(1) == yv).float().mean())
        self.res.val_accuracy.append(acc)
        self.res.val_loss.append(float(torch.nn.functional.cross_entropy(logits, yv)))
        if acc > self.best_acc:
            self.best_acc, self.res.best_epoch = acc, epoch + 1
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return acc

    def epoch_metrics(self) -> dict[str, float]:
        """The live metrics of the last epoch (logged with the 1-based epoch as step)."""
        r = self.res
        m = {"train/classifier_loss": r.losses[-1], "train/classifier_accuracy":
             r.train_accuracy[-1], "time/classifier_epoch_s": r.epoch_seconds[-1]}
        if r.val_accuracy:
            m["val/classifier_accuracy"] = r.val_accuracy[-1]
            m["val/classifier_loss"] = r.val_loss[-1]
        return m

    def state_dict(self) -> dict:
        """Model, optimiser, schedule, curves, selection and RNG states (the batch order's
        generator, torch's global one for dropout), ``torch.load(weights_only=True)``-safe."""
        r = self.res
        rng = {"gen": self.gen.get_state(), "torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "version": STATE_VERSION, "epochs_done": self.epochs_done,
            "model": self.model.state_dict(), "opt": self.opt.state_dict(),
            "sched": self.sched.state_dict(), "rng": rng,
            "curves": {"losses": list(r.losses), "train_accuracy": list(r.train_accuracy),
                       "epoch_seconds": list(r.epoch_seconds),
                       "val_accuracy": list(r.val_accuracy), "val_loss": list(r.val_loss)},
            "best_epoch": r.best_epoch, "best_acc": self.best_acc, "best_state": self.best_state,
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict` of a run of the same settings, data and seed."""
        if state.get("version") != STATE_VERSION:
            raise SettingError(f"classifier checkpoint version {state.get('version')!r}, this "
                               f"code reads {STATE_VERSION}")
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["opt"])
        self.sched.load_state_dict(state["sched"])
        self.gen.set_state(state["rng"]["gen"])
        torch.set_rng_state(state["rng"]["torch"])
        if "cuda" in state["rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        c = state["curves"]
        self.res.losses, self.res.train_accuracy = list(c["losses"]), list(c["train_accuracy"])
        self.res.epoch_seconds, self.res.val_accuracy = (list(c["epoch_seconds"]),
                                                         list(c["val_accuracy"]))
        # a checkpoint written before val_loss existed: NaN for its epochs
        self.res.val_loss = list(c.get("val_loss", [math.nan] * len(c["val_accuracy"])))
        self.res.best_epoch, self.best_acc = int(state["best_epoch"]), float(state["best_acc"])
        best = state["best_state"]
        self.best_state = None if best is None else {k: v.to(self.device)
                                                     for k, v in best.items()}

    def result(self) -> ClassifierResult:
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        else:
            self.res.best_epoch = self.cfg.epochs
        self.model.eval()
        return self.res


@torch.no_grad()
def predict(model: GWCNNClassifier, images: Tensor, batch_size: int = 256) -> tuple[Tensor, Tensor]:
    """Predicted classes (S,) and penultimate descriptors (S,H) of images (S,K,k,k)."""
    model.eval()
    device = next(model.parameters()).device
    preds, descs = [], []
    for s in range(0, images.shape[0], batch_size):
        xb = images[s : s + batch_size].float().to(device)
        d = model.descriptor(xb)
        preds.append(model.head(d).argmax(1).cpu())
        descs.append(d.cpu())
    return torch.cat(preds), torch.cat(descs)


@dataclass
class FinetuneResult:
    """End-to-end fine-tuning figures: per epoch the loss, the training accuracy and the wall
    time, split into the GW layer's forward+backward and the rest."""

    losses: list[float] = field(default_factory=list)
    train_accuracy: list[float] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    gw_seconds: list[float] = field(default_factory=list)


def finetune_end_to_end(
    model: GWCNNClassifier,
    layer,
    train,
    cfg: TrainerConfig | None = None,
    epochs: int = 1,
    lr: float = 1e-4,
    batch_size: int = 8,
    seed: int = 0,
    progress: bool = True,
) -> FinetuneResult:
    """Train the CNN and D0 together through the GW layer (the paper found this slow, §4).

    Each step maps a batch of shapes with the layer (warm starts by cache key after the first
    epoch), classifies the images and backpropagates into the CNN and the layer's D0.

    Args:
        model: a trained classifier (its channels match ``train``'s features).
        layer: a :class:`~gwcnn_repro.gw.MetricAlignment` whose metric is learnable.
        train: a dataset of :class:`~gwcnn_repro.data.dataset.ShapeItem` (training split).
        cfg: the trainer settings whose l1 / l2 penalties the loss keeps (default: §5's).
        epochs, lr, batch_size, seed, progress: the loop.
    """
    from gwcnn_repro.data.dataset import collate_shapes

    cfg = cfg or TrainerConfig()
    device = next(model.parameters()).device
    opt = torch.optim.Adam([*model.parameters(), *layer.metric.parameters()], lr=lr)
    loss_fn = torch.nn.CrossEntropyLoss()
    rng = np.random.default_rng(seed)
    out = FinetuneResult()
    for _ in tqdm(range(epochs), desc="end-to-end", unit="epoch", disable=not progress):
        t0 = time.perf_counter()
        model.train()
        order = rng.permutation(len(train))
        total, correct, gw_s = 0.0, 0, 0.0
        for s in range(0, len(order), batch_size):
            idx = order[s : s + batch_size]
            if len(idx) < 2:
                continue
            b = collate_shapes([train[int(i)] for i in idx]).to(device)
            tg = time.perf_counter()
            imgs = layer(b.metric, b.mu, b.features, shape_ids=b.shape_ids, mask=b.mask,
                         fingerprints=b.keys)
            gw_s += time.perf_counter() - tg
            logits = model(imgs)
            loss = loss_fn(logits, b.labels) + weight_penalty(model, cfg.l1, cfg.l2)
            opt.zero_grad()
            tb = time.perf_counter()
            loss.backward()
            gw_s += time.perf_counter() - tb  # the backward is dominated by the GW layer's
            opt.step()
            total += float(loss.detach()) * len(idx)
            correct += int((logits.argmax(1) == b.labels).sum())
        out.losses.append(total / len(order))
        out.train_accuracy.append(correct / len(order))
        out.epoch_seconds.append(time.perf_counter() - t0)
        out.gw_seconds.append(gw_s)
    model.eval()
    return out
