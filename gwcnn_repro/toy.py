"""The toy experiment of paper §3.1 (Fig. 3): learn D0 so that two shapes map consistently.

    D0* = argmin_D0 ‖Γ(D, D0)·diag(μ)·f − Γ(D̃, D0)·diag(μ̃)·f̃‖²

Two shapes of different classes are prepared by the geometry pipeline; D0 starts as the
distorted 32×32 grid and is optimised by gradient descent through the implicit GW backward, on
warm-started maps (``settings.n_iter_warm`` = 5 iterations from the previous step's Γ, paper
§3.2). The warm chain can drift from what a fresh solve gives at the same D0 (measured: warm
34.9 against cold 51.5 at the last step), so every ``cold_every`` steps the loss is also
measured with fresh cold solves (``settings.n_iter_cold`` outer iterations), and the D0 kept is
the one with the smallest *cold* loss;
``cold_refresh_every`` optionally restarts the warm chain cold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from gwcnn_repro.geometry import FeatureNormalizer, prepare_shape
from gwcnn_repro.geometry.types import PreparedShape
from gwcnn_repro.gw import GWSettings, MetricAlignment


@dataclass
class ToyResult:
    """Figures of one run.

    Attributes:
        loss_before, loss_after: consistency loss with cold solves, initial and selected D0.
        losses: loss at each optimisation step (warm-started solves).
        cold_losses: (step, loss) with cold solves, every ``cold_every`` steps (step 0: initial).
        best_step: the step whose D0 is kept (smallest cold loss; 0 = the initial D0).
        loss_last_cold: cold loss at the last step's D0 (beside ``losses[-1]``, its warm loss).
        step_seconds: wall time of each step (two forward + backward passes).
        images_before, images_after: (2, k, k) mapped descriptor of both shapes.
        gamma_max_before, gamma_max_after: sharpness of the maps (max of Γ; 1 = uniform).
        d0_change: ‖D0* − D0‖_F / ‖D0‖_F.
        D0_initial, D0_learned: (M, M) the initial and the kept D0 (to map other functions
            through either domain, paper Fig. 4).
    """

    loss_before: float
    loss_after: float
    losses: list[float] = field(default_factory=list)
    cold_losses: list[tuple[int, float]] = field(default_factory=list)
    best_step: int = 0
    loss_last_cold: float = float("nan")
    step_seconds: list[float] = field(default_factory=list)
    images_before: np.ndarray | None = None
    images_after: np.ndarray | None = None
    gamma_max_before: float = float("nan")
    gamma_max_after: float = float("nan")
    d0_change: float = float("nan")
    D0_initial: torch.Tensor | None = None
    D0_learned: torch.Tensor | None = None


def _tensors(shapes: list[PreparedShape], features: list[np.ndarray], dtype: torch.dtype):
    D = torch.as_tensor(np.stack([s.D for s in shapes]), dtype=dtype)
    mu = torch.as_tensor(np.stack([s.mu for s in shapes]), dtype=dtype)
    f = torch.as_tensor(np.stack(features), dtype=dtype)
    return D, mu, f


def consistency_loss(images: torch.Tensor) -> torch.Tensor:
    """‖f0 − f̃0‖² summed over cells and channels, for images (2, K, k, k)."""
    return (images[0] - images[1]).square().sum()


def run_toy_experiment(
    shape_a: str | PreparedShape,
    shape_b: str | PreparedShape,
    *,
    n_points: int = 1000,
    feature: str = "wks",
    grid_size: int = 32,
    settings: GWSettings | None = None,
    steps: int = 40,
    lr: float = 0.05,
    cold_every: int = 5,
    cold_refresh_every: int = 0,
    seed: int = 0,
    progress: bool = True,
) -> ToyResult:
    """Optimise D0 for consistency of two shapes' mapped descriptor (paper Fig. 3).

    ``settings`` are the GW layer's (None: ``GWSettings()``, the paper's α = 0.005 and 50 cold /
    5 warm outer iterations).
    """
    shapes = [
        s
        if isinstance(s, PreparedShape)
        else prepare_shape(s, n_points=n_points, features=(feature,), seed=seed)
        for s in (shape_a, shape_b)
    ]
    norm = FeatureNormalizer().fit([s.features for s in shapes])
    feats = [norm.transform(s.features) for s in shapes]
    # Both shapes have the same number of points here, so no padding mask is needed.
    if shapes[0].n_points != shapes[1].n_points:
        raise ValueError("toy experiment expects both shapes prepared with the same n_points")
    D, mu, f = _tensors(shapes, feats, torch.float32)
    layer = MetricAlignment(settings, grid_size=grid_size)
    D0_init = layer.metric().detach().clone()

    def cold_eval() -> tuple[float, np.ndarray, float]:
        with torch.no_grad():
            layer.reset_warm_starts()
            img = layer(D, mu, f)
            gmax = max(float(s.gamma.max()) for s in layer.last_solutions)
            layer.reset_warm_starts()
        return float(consistency_loss(img)), img[:, 0].numpy(), gmax

    loss0, img0, g0 = cold_eval()
    opt = torch.optim.Adam(layer.metric.parameters(), lr=lr)
    result = ToyResult(
        loss_before=loss0, loss_after=float("nan"), images_before=img0, gamma_max_before=g0
    )
    result.cold_losses.append((0, loss0))
    best = (loss0, 0, layer.metric.W.detach().clone())
    ids = ["a", "b"]
    for step in tqdm(range(1, steps + 1), desc="toy D0 optimisation", disable=not progress):
        t0 = time.perf_counter()
        if cold_refresh_every and step > 1 and (step - 1) % cold_refresh_every == 0:
            layer.reset_warm_starts()
        opt.zero_grad()
        loss = consistency_loss(layer(D, mu, f, shape_ids=ids))
        loss.backward()
        opt.step()
        result.step_seconds.append(time.perf_counter() - t0)
        result.losses.append(float(loss.detach()))
        if step % cold_every == 0 or step == steps:
            store = layer.store.state_dict()  # the cold check must not touch the warm chain
            cold, _, _ = cold_eval()
            layer.store.load_state_dict(store)
            result.cold_losses.append((step, cold))
            if cold < best[0]:
                best = (cold, step, layer.metric.W.detach().clone())
    result.loss_last_cold = result.cold_losses[-1][1]
    with torch.no_grad():
        layer.metric.W.copy_(best[2])
    result.best_step = best[1]
    result.loss_after, result.images_after, result.gamma_max_after = cold_eval()
    D0 = layer.metric().detach()
    result.d0_change = float((D0 - D0_init).norm() / D0_init.norm())
    result.D0_initial, result.D0_learned = D0_init, D0.clone()
    return result


def plot_toy(result: ToyResult, path: str, titles: tuple[str, str] = ("shape A", "shape B")):
    """Fig. 3-style figure: both images before and after, and the loss curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(11, 7))
    vmin = min(result.images_before.min(), result.images_after.min())
    vmax = max(result.images_before.max(), result.images_after.max())
    rows = [
        (result.images_before, "initial D0", result.loss_before),
        (result.images_after, f"learned D0 (step {result.best_step})", result.loss_after),
    ]
    for row, (imgs, when, loss) in enumerate(rows):
        for col in range(2):
            ax = axes[row, col]
            ax.imshow(imgs[col], vmin=vmin, vmax=vmax, cmap="viridis")
            ax.set_title(f"{titles[col]}, {when}")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[row, 0].set_ylabel(f"consistency loss {loss:.2f}\n(cold solves)", fontsize=11)
    steps = range(1, len(result.losses) + 1)
    axes[0, 2].plot(steps, result.losses, label="warm-started solves (what the optimiser sees)")
    cs, cl = zip(*result.cold_losses, strict=True)
    axes[0, 2].plot(cs, cl, "o-", label="fresh cold solves")
    axes[0, 2].axvline(
        result.best_step, color="grey", ls=":", label=f"kept D0 (step {result.best_step})"
    )
    axes[0, 2].set_xlabel("step")
    axes[0, 2].set_ylabel("consistency loss")
    axes[0, 2].set_title("optimisation")
    axes[0, 2].legend(fontsize=8)
    axes[1, 2].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
