"""Fig. 8: tSNE of the mapped descriptors at the fixed grid and at the learned D0.

Shape legend: S shapes, K channels, M = k·k cells.

Every shape of the first classes (train and test), its K-channel image flattened to K·M values,
embedded in 2-d by tSNE (:func:`gwcnn_repro.evaluation.tsne_embedding`, one seed), one panel per
D0. The clustering is also measured where tSNE cannot distort it, in the K·M-dimensional image
space: leave-one-out 1-nearest-neighbour accuracy and the silhouette score (Euclidean).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.lines import Line2D
from torch import Tensor

from gwcnn_repro.evaluation import tsne_embedding
from gwcnn_repro.figures import render
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import FigureData

PAPER = ("Paper's Fig. 8: tSNE of mapped descriptors of the first 10 SHREC'11 classes (one dot "
         "per shape, colour = class) for geometry images [SBR16] (left), GW mapping to a fixed "
         "2-d grid (centre) and GW mapping with a learned metric (right); after metric learning "
         "the classes are nicely clustered. Geometry images are not part of this project: the "
         "left panel has no counterpart here.")

#: The first 10 classes of SHREC'11 in its label file's order (shrec11_labels/categories.txt).
SHREC11_FIRST10 = ("alien", "ants", "armadillo", "bird1", "bird2", "camel", "cat", "centaur",
                   "two_balls", "dinosaur")


@dataclass
class Fig8Config:
    """Settings of Fig. 8.

    Attributes:
        classes: preferred classes (the paper: SHREC'11's first 10), topped up with the
            dataset's first classes up to ``n_classes``.
        n_classes: how many classes (fewer when the dataset has fewer).
        seed: the tSNE seed.
    """

    classes: tuple[str, ...] = SHREC11_FIRST10
    n_classes: int = 10
    seed: int = 0


def knn1_accuracy(x: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out 1-nearest-neighbour accuracy (Euclidean) of rows x (S,d)."""
    from scipy.spatial.distance import cdist

    d = cdist(x, x)  # (S,S), without an (S,S,d) intermediate (1 GB for SHREC's 200 x 3072)
    np.fill_diagonal(d, np.inf)
    return float((labels[np.argmin(d, 1)] == labels).mean())


def fig8_tsne(data: FigureData, D0: Tensor, cfg: Fig8Config, out_dir: str | Path,
              d0_label: str = "learned D0") -> FigureResult:
    """Draw ``fig8.png``: two tSNE panels, the initial grid ``data.D0_init`` and ``D0``."""
    from sklearn.metrics import silhouette_score

    classes = data.pick_classes(cfg.classes, min(cfg.n_classes, len(data.class_names)))
    pools = [data.indices(c, None) for c in classes]
    idx = [i for pool in pools for i in pool]
    labels = np.array([j for j, pool in enumerate(pools) for _ in pool])
    panels = ((f"fixed {data.D0_label}", "grid", data.D0_init), (d0_label, "learned", D0))
    fig = render.new_figure(15.0, 6.6)
    axes = fig.subplots(1, 2)
    metrics = {"n_shapes": float(len(idx)), "n_classes": float(len(classes))}
    cmap = colormaps["tab10" if len(classes) <= 10 else "tab20"]
    for ax, (title, key, D) in zip(axes, panels, strict=True):
        x = data.images(idx, D).flatten(1).double().numpy()
        metrics[f"knn1_{key}"] = knn1_accuracy(x, labels)
        metrics[f"silhouette_{key}"] = float(silhouette_score(x, labels))
        emb = tsne_embedding(x, cfg.seed)
        for j in range(len(classes)):
            m = labels == j
            ax.scatter(emb[m, 0], emb[m, 1], s=30, color=cmap(j), edgecolors="black",
                       linewidths=0.3)
        ax.set_title(f"{title}\nleave-one-out 1-NN accuracy {metrics[f'knn1_{key}']:.2f}, "
                     f"silhouette {metrics[f'silhouette_{key}']:.2f} (image space)", fontsize=10)
        ax.set_xlabel("tSNE 1")
        ax.set_ylabel("tSNE 2")
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Line2D([], [], ls="", marker="o", color=cmap(j), markeredgecolor="black",
                      markeredgewidth=0.3, label=c) for j, c in enumerate(classes)]
    fig.legend(handles=handles, loc="center right", bbox_to_anchor=(1.0, 0.5), frameon=False,
               fontsize=9, title="class")
    fig.subplots_adjust(right=0.86, wspace=0.08)
    fig.suptitle(f"tSNE of the mapped descriptors ({'+'.join(data.feature_names)}, "
                 f"{data.grid_size}×{data.grid_size}), {len(idx)} shapes of {len(classes)} "
                 "classes", fontsize=12)
    caption = (
        f"Fig. 8 (ours): tSNE (seed {cfg.seed}) of the {len(data.feature_names)}-channel images "
        f"of all {len(idx)} shapes (train and test) of the classes {', '.join(classes)}, "
        f"mapped at the fixed {data.D0_label} (left) and at the {d0_label} (right). In the "
        f"image space itself, 1-NN accuracy {metrics['knn1_grid']:.2f} → "
        f"{metrics['knn1_learned']:.2f}, silhouette {metrics['silhouette_grid']:.2f} → "
        f"{metrics['silhouette_learned']:.2f}. " + PAPER
    )
    png = render.save(fig, Path(out_dir) / "fig8.png", caption)
    return FigureResult("fig8", {"fig8": png}, caption, metrics, {"classes": ",".join(classes)})
