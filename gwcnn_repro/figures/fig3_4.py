"""Figs. 3 and 4: the toy experiment of paper §3.1, learning D0 for consistency.

Shape legend: n points, k grid side, M = k·k cells.

Fig. 3: a descriptor f on shape A and f̃ on shape B (two classes, not isometric), their images on
the grid before and after D0* = argmin_D0 ‖Γ(D, D0)·diag(μ)·f − Γ(D̃, D0)·diag(μ̃)·f̃‖²
(:func:`gwcnn_repro.toy.run_toy_experiment`, Adam from the distorted grid, D0 kept by the loss
on cold solves), and the loss curve. Fig. 4: an indicator of one region of A (the points within
a geodesic radius of one extremity) mapped to the grid through Γ_A and back onto B through Γ_Bᵀ,
with the initial and with the learned D0. Measured: the consistency loss before and after; the
share of the transferred indicator's mass that lands in B's matched region, before and after.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.colors import Normalize

from gwcnn_repro.figures import render
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import (
    FigureData,
    FigureShape,
    farthest_points,
    match_points,
    region,
    to_grid,
    to_points,
)
from gwcnn_repro.geometry.types import PreparedShape

PAPER3 = ("Paper's Fig. 3: a one-headed and a two-headed bunny with WKS descriptors f, f̃ (left, "
          "right); their embeddings to the canonical domain (centre) before (top) and after "
          "(bottom) optimising the target metric D0 for consistency.")
PAPER4 = ("Paper's Fig. 4: an indicator of the heads of the two-headed bunny (left) mapped to the "
          "one-headed bunny through the original domain (centre: the heads land on the tail) and "
          "through the optimised one (right: they land on the head).")


@dataclass
class Fig34Config:
    """Settings of Figs. 3-4.

    Attributes:
        classes_a, classes_b: preferred classes of shapes A and B (the first the dataset has;
            else its first / second class). The paper: a two-headed and a one-headed bunny; ours
            by default a centaur and a horse, the closest SHREC'11 pair of that kind.
        feature: the descriptor channel (paper: WKS); one of the cell's features.
        steps, lr, cold_every: the optimisation (see ``run_toy_experiment``).
        n_marked: extremities found on each shape (farthest-point sampling, paired by
            ``match_points``).
        region_point: which of A's extremities the indicator surrounds (0: the most eccentric).
        region_radius: its geodesic radius, in units of A's diameter (D's max = 1).
        up: how the meshes are turned (:class:`~gwcnn_repro.figures.render.View`).
    """

    classes_a: tuple[str, ...] = ("centaur", "biped")
    classes_b: tuple[str, ...] = ("horse", "quadruped")
    feature: str = "wks"
    steps: int = 20
    lr: float = 0.05
    cold_every: int = 5
    n_marked: int = 5
    region_point: int = 0
    region_radius: float = 0.2
    up: str = "pca"

    def validate(self) -> None:
        if self.steps < 1 or self.cold_every < 1:
            raise ValueError("figure.steps and figure.cold_every must be >= 1")
        if not 0 <= self.region_point < self.n_marked <= 7:
            raise ValueError(f"figure.region_point must be in [0, n_marked={self.n_marked}) and "
                             "n_marked <= 7")
        if not 0 < self.region_radius < 1:
            raise ValueError(f"figure.region_radius must be in (0, 1), got {self.region_radius}")


def _prepared(S: FigureShape, channel: int, name: str) -> PreparedShape:
    return PreparedShape(points=S.points, mu=S.mu, D=S.D, features=S.features[:, [channel]],
                         feature_names=(name,), meta={"source": S.label})


def fig3_4_toy(data: FigureData, cfg: Fig34Config, out_dir: str | Path,
               progress: bool = False) -> FigureResult:
    """Run the toy experiment on two of the cell's shapes; draw ``fig3.png`` and ``fig4.png``."""
    from gwcnn_repro.toy import run_toy_experiment

    cfg.validate()
    if cfg.feature not in data.feature_names:
        raise ValueError(f"figure.feature {cfg.feature!r} is not among the cell's features "
                         f"{list(data.feature_names)}")
    ch = data.feature_names.index(cfg.feature)
    ca = data.pick_classes(cfg.classes_a, 1)[0]
    cb = next(c for c in data.pick_classes(cfg.classes_b, len(data.class_names)) if c != ca)
    A = data.shape(data.pick_shapes(ca, 1)[0])
    B = data.shape(data.pick_shapes(cb, 1)[0])
    r = run_toy_experiment(
        _prepared(A, ch, cfg.feature), _prepared(B, ch, cfg.feature), grid_size=data.grid_size,
        settings=data.cfg.solver, steps=cfg.steps, lr=cfg.lr, cold_every=cfg.cold_every,
        seed=data.cfg.seed, progress=progress,
    )
    metrics = {
        "loss_before": r.loss_before, "loss_after": r.loss_after,
        "loss_ratio": r.loss_after / r.loss_before, "best_step": float(r.best_step),
        "loss_last_cold": r.loss_last_cold, "d0_change": r.d0_change,
        "gamma_max_before": r.gamma_max_before, "gamma_max_after": r.gamma_max_after,
        "step_s_median": float(np.median(r.step_seconds)), "steps": float(cfg.steps),
    }

    # Fig. 4: the indicator of one of A's extremities, through either D0, onto B.
    pa, pb = farthest_points(A.D, cfg.n_marked), farthest_points(B.D, cfg.n_marked)
    pb = pb[match_points(A.D[np.ix_(pa, pa)], B.D[np.ix_(pb, pb)], A.points[pa], B.points[pb])]
    ind_a = region(A.D, pa[cfg.region_point], cfg.region_radius)
    ind_b = region(B.D, pb[cfg.region_point], cfg.region_radius)
    moved, grids = {}, {}
    for when, D0 in (("before", r.D0_initial), ("after", r.D0_learned)):
        gA, gB = data.gammas([A.index, B.index], D0)
        grids[when] = to_grid(gA, A.mu, ind_a)  # (M,)
        moved[when] = to_points(gB, grids[when])  # (n_B,)
        mass = B.mu * moved[when]
        metrics[f"region_share_{when}"] = float(mass[ind_b > 0].sum() / mass.sum())
        # Which of B's extremities the transferred indicator peaks nearest to (1-based).
        peak = int(np.argmax(moved[when]))
        metrics[f"peak_extremity_{when}"] = float(np.argmin(B.D[peak, pb]) + 1)
    metrics["region_area_b"] = float(B.mu[ind_b > 0].sum())

    out_dir = Path(out_dir)
    names = (A.label, B.label)
    cap3 = (
        f"Fig. 3 (ours): the {cfg.feature.upper()} descriptor on {names[0]} (left) and "
        f"{names[1]} (right, another class: the shapes are not isometric), their images on the "
        f"{data.grid_size}×{data.grid_size} grid and |difference| before (top, the distorted "
        f"grid) and after (bottom) {cfg.steps} Adam steps on D0 for consistency; the kept D0 "
        f"(step {r.best_step}) has the smallest loss on cold solves. Consistency loss "
        f"‖f0 − f̃0‖²: {r.loss_before:.2f} → {r.loss_after:.2f} (×{metrics['loss_ratio']:.2f})."
        f" " + PAPER3
    )
    p3 = _draw_fig3(A, B, ch, r, data.grid_size, cfg, out_dir / "fig3.png", cap3)
    cap4 = (
        f"Fig. 4 (ours): an indicator of the points within {cfg.region_radius:g} (of the "
        f"diameter) of one extremity of {names[0]} (left), mapped to the grid through Γ_A and "
        f"back onto {names[1]} through Γ_Bᵀ with the initial distorted grid (centre) and the "
        f"learned D0 of Fig. 3 (right); below, the indicator's image on the grid and B's matched "
        f"region (the {cfg.n_marked} extremities of each shape, numbered, are paired by their "
        f"pairwise geodesic distances; the region surrounds A's extremity "
        f"{cfg.region_point + 1}). The transferred indicator peaks nearest B's extremity "
        f"{metrics['peak_extremity_before']:.0f} before and "
        f"{metrics['peak_extremity_after']:.0f} after; its mass inside B's matched region: "
        f"{metrics['region_share_before']:.2f} before, {metrics['region_share_after']:.2f} "
        f"after (the region's area share: {metrics['region_area_b']:.2f}). " + PAPER4
    )
    p4 = _draw_fig4(A, B, ind_a, ind_b, moved, grids, data.grid_size, cfg, pa, pb,
                    out_dir / "fig4.png", cap4)
    notes = {"shape_a": A.label, "shape_b": B.label, "feature": cfg.feature,
             "cold_losses": ", ".join(f"{s}: {v:.3g}" for s, v in r.cold_losses)}
    return FigureResult("fig3_4", {"fig3": p3, "fig4": p4}, cap3 + "\n\n" + cap4, metrics, notes)


def _draw_fig3(A, B, ch, r, k, cfg, path, caption) -> Path:
    fig = render.new_figure(20.0, 7.8)
    gs = fig.add_gridspec(2, 8, width_ratios=[2.2, 1, 1, 1, 0.07, 2.2, 0.15, 1.9], wspace=0.35,
                          hspace=0.45)
    fnorm = Normalize(float(min(A.features[:, ch].min(), B.features[:, ch].min())),
                      float(max(A.features[:, ch].max(), B.features[:, ch].max())))
    for col, S in ((0, A), (5, B)):
        ax = render.mesh_axes(fig, gs[:, col])
        render.draw_mesh(ax, S.vertices, S.faces, S.points, S.features[:, ch], cmap="coolwarm",
                         norm=fnorm, view=render.View(S.vertices, cfg.up),
                         title=f"{S.label}: {cfg.feature.upper()} (normalised)")
    render.colorbar(fig, None, fnorm, "coolwarm", f"{cfg.feature.upper()} on the shapes",
                    cax=fig.add_axes([0.06, 0.12, 0.12, 0.02]), orientation="horizontal")
    imgs = np.concatenate([r.images_before, r.images_after])
    inorm = Normalize(float(imgs.min()), float(imgs.max()))
    diffs = [np.abs(r.images_before[0] - r.images_before[1]),
             np.abs(r.images_after[0] - r.images_after[1])]
    dnorm = Normalize(0.0, float(max(d.max() for d in diffs)))
    rows = (("initial D0", r.images_before, r.loss_before, diffs[0]),
            (f"learned D0 (step {r.best_step})", r.images_after, r.loss_after, diffs[1]))
    for row, (when, im, loss, diff) in enumerate(rows):
        for j, S in enumerate((A, B)):
            ax = fig.add_subplot(gs[row, 1 + j])
            render.grid_heatmap(ax, im[j], cmap="viridis", norm=inorm,
                                title=f"{S.class_name}\n{when}", axis_labels=(row == 1 and j == 0))
        ax = fig.add_subplot(gs[row, 3])
        render.grid_heatmap(ax, diff, cmap="Greys", norm=dnorm,
                            title=f"|difference|\nloss {loss:.2f}")
    render.colorbar(fig, None, inorm, "viridis", "mapped descriptor f0 = Γ·diag(μ)·f",
                    cax=fig.add_subplot(gs[:, 4]))
    ax = fig.add_subplot(gs[:, 7])
    steps = np.arange(1, len(r.losses) + 1)
    ax.plot(steps, r.losses, label="warm-started solves (optimised)")
    cs, cl = zip(*r.cold_losses, strict=True)
    ax.plot(cs, cl, "o-", label="cold solves (selection)")
    ax.axvline(r.best_step, color="grey", ls=":", label=f"kept D0 (step {r.best_step})")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("consistency loss ‖f0 − f̃0‖²")
    ax.set_title("optimisation of D0", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle("Toy experiment (§3.1): learning the grid metric D0 so that two shapes map "
                 "consistently", fontsize=12)
    return render.save(fig, path, caption)


def _draw_fig4(A, B, ind_a, ind_b, moved, grids, k, cfg, pa, pb, path, caption) -> Path:
    fig = render.new_figure(14.0, 9.0)
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 0.05], height_ratios=[2.2, 1],
                          wspace=0.2, hspace=0.2)
    va, vb = render.View(A.vertices, cfg.up), render.View(B.vertices, cfg.up)
    inorm = Normalize(0.0, 1.0)
    ax = render.mesh_axes(fig, gs[0, 0])
    render.draw_mesh(ax, A.vertices, A.faces, A.points, ind_a, cmap="inferno", norm=inorm,
                     view=va, title=f"{A.label}: indicator of a region")
    labels = [str(j + 1) for j in range(len(pa))]
    colours = ["#2ca02c" if j == cfg.region_point else "white" for j in range(len(pa))]
    render.mark_points(ax, A.points[pa], colours, va, size=35, labels=labels)
    tnorm = Normalize(0.0, float(max(m.max() for m in moved.values())))
    gnorm = Normalize(0.0, float(max(g.max() for g in grids.values())))
    for col, when, title in ((1, "before", "initial D0"), (2, "after", "learned D0")):
        ax = render.mesh_axes(fig, gs[0, col])
        render.draw_mesh(ax, B.vertices, B.faces, B.points, moved[when], cmap="inferno",
                         norm=tnorm, view=vb, title=f"on {B.label}, through the {title}")
        render.mark_points(ax, B.points[pb], colours, vb, size=35, labels=labels)
        bx = fig.add_subplot(gs[1, col])
        render.grid_heatmap(bx, grids[when].reshape(k, k), cmap="inferno", norm=gnorm,
                            title=f"indicator on the grid, {title}", axis_labels=(col == 1))
    render.colorbar(fig, None, tnorm, "inferno",
                    "transferred indicator Γ_Bᵀ·diag(μ0)·Γ_A·diag(μ)·1_R",
                    cax=fig.add_subplot(gs[0, 3]))
    render.colorbar(fig, None, gnorm, "inferno", "Γ_A·diag(μ)·1_R on the grid",
                    cax=fig.add_subplot(gs[1, 3]))
    ax = render.mesh_axes(fig, gs[1, 0])
    render.draw_mesh(ax, B.vertices, B.faces, B.points, ind_b, cmap="inferno", norm=inorm,
                     view=vb, title=f"{B.label}: matched region (reference)")
    render.mark_points(ax, B.points[pb], colours, vb, size=25, labels=labels)
    fig.suptitle("Toy experiment (§3.1): a region of shape A mapped onto shape B through the "
                 "grid", fontsize=12)
    return render.save(fig, path, caption)
