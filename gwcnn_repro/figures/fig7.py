"""Fig. 7: one descriptor's images before and after metric learning, 2 classes × 3 meshes.

Shape legend: S shapes, K channels, k grid side.

The same shapes mapped at the cell's initial grid (``cfg.grid.initial``, the distorted grid of the
paper: the initial D0 of metric learning) and at a
learned D0. Measured on every shape of the two classes in the figure's split (not only the six
drawn): the mean distance between images of different classes over the mean distance between
images of one class, for both D0s (larger: better separated), on the drawn channel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.colors import Normalize
from torch import Tensor

from gwcnn_repro.figures import render
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import FigureData

PAPER = ("Paper's Fig. 7: a single descriptor embedded before (top) and after (bottom) metric "
         "learning, for two categories of SHREC'11, 3 meshes each: after learning the images of "
         "one category are similar to one another and dissimilar across categories.")


@dataclass
class Fig7Config:
    """Settings of Fig. 7.

    Attributes:
        classes: preferred two classes (topped up with the dataset's first classes).
        channel: the descriptor drawn (one of the cell's features).
        n_meshes: meshes per class.
        split: the split the shapes come from ("test": shapes metric learning never saw).
        up: how the meshes are turned.
    """

    classes: tuple[str, ...] = ("man", "horse")
    channel: str = "wks"
    n_meshes: int = 3
    split: str = "test"
    up: str = "pca"


def separation(images: Tensor, labels: np.ndarray) -> float:
    """Mean distance between images of different classes / mean distance within a class."""
    x = images.flatten(1).double()
    d = torch.cdist(x, x).numpy()
    same = labels[:, None] == labels[None, :]
    off = ~np.eye(len(labels), dtype=bool)
    return float(d[~same].mean() / d[same & off].mean())


def fig7_images(data: FigureData, D0: Tensor, cfg: Fig7Config, out_dir: str | Path,
                d0_label: str = "learned D0") -> FigureResult:
    """Draw ``fig7.png``: the channel's images at the initial grid ``data.D0_init`` (top) and at
    ``D0`` (bottom)."""
    if cfg.channel not in data.feature_names:
        raise ValueError(f"figure.channel {cfg.channel!r} is not among the cell's features "
                         f"{list(data.feature_names)}")
    ch = data.feature_names.index(cfg.channel)
    classes = data.pick_classes(cfg.classes, 2)
    pools = [data.indices(c, cfg.split) or data.indices(c, None) for c in classes]
    idx = [i for pool in pools for i in pool]
    labels = np.array([j for j, pool in enumerate(pools) for _ in pool])
    before = data.images(idx, data.D0_init)[:, ch : ch + 1]
    after = data.images(idx, D0)[:, ch : ch + 1]
    metrics = {"separation_grid": separation(before, labels),
               "separation_learned": separation(after, labels),
               "n_shapes": float(len(idx))}
    shown = [pos for j in range(2) for pos in np.flatnonzero(labels == j)[: cfg.n_meshes]]
    per_class = min(int((labels == j).sum()) for j in range(2))
    per_class = min(per_class, cfg.n_meshes)

    n = len(shown)
    fig = render.new_figure(2.5 * n + 1.0, 8.2)
    gs = fig.add_gridspec(3, n + 1, width_ratios=[1.0] * n + [0.06],
                          height_ratios=[1.3, 1, 1], wspace=0.15, hspace=0.3)
    imgs = torch.cat([before[shown], after[shown]])
    norm = Normalize(float(imgs.min()), float(imgs.max()))
    shapes = [data.shape(idx[pos]) for pos in shown]
    fnorm = Normalize(float(min(S.features[:, ch].min() for S in shapes)),
                      float(max(S.features[:, ch].max() for S in shapes)))
    for col, (pos, S) in enumerate(zip(shown, shapes, strict=True)):
        ax = render.mesh_axes(fig, gs[0, col])
        render.draw_mesh(ax, S.vertices, S.faces, S.points, S.features[:, ch], cmap="coolwarm",
                         norm=fnorm, view=render.View(S.vertices, cfg.up), title=S.label)
        for row, (what, im) in enumerate(((data.D0_label, before), (d0_label, after))):
            hx = fig.add_subplot(gs[1 + row, col])
            render.grid_heatmap(hx, im[pos, 0].numpy(), cmap="viridis", norm=norm,
                                axis_labels=(col == 0 and row == 1))
            if col == 0:
                hx.set_title(what, fontsize=9, loc="left")
    render.colorbar(fig, None, norm, "viridis", f"mapped {cfg.channel.upper()}",
                    cax=fig.add_subplot(gs[1:, n]))
    fig.suptitle(f"{cfg.channel.upper()} mapped to the {data.grid_size}×{data.grid_size} grid "
                 f"before (middle) and after (bottom) metric learning: {classes[0]} and "
                 f"{classes[1]}", fontsize=12)
    caption = (
        f"Fig. 7 (ours): the {cfg.channel.upper()} descriptor of {per_class} {cfg.split} "
        f"meshes each of '{classes[0]}' and '{classes[1]}' (top, on the mesh), mapped at the "
        f"fixed {data.D0_label} (middle) and at the {d0_label} (bottom), one colour scale. "
        f"Between-class / within-class mean image distance over all "
        f"{len(idx)} {cfg.split} shapes of the two classes: {metrics['separation_grid']:.2f} "
        f"at the grid, {metrics['separation_learned']:.2f} at the learned D0. " + PAPER
    )
    png = render.save(fig, Path(out_dir) / "fig7.png", caption)
    notes = {"classes": ",".join(classes), "shapes": ",".join(S.shape_id for S in shapes)}
    return FigureResult("fig7", {"fig7": png}, caption, metrics, notes)
