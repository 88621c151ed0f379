"""The files a cell writes beside its metrics: confusion matrix, tSNEs, a grid of mapped images.

Shape legend: S shapes, K channels, k grid side.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from gwcnn_repro.train.config import CellConfig


def write_artifacts(out: Path, cfg: CellConfig, res) -> dict[str, str]:
    """PNGs of a finished :class:`~gwcnn_repro.train.experiment.CellResult` under ``out``;
    returns name -> path."""
    from gwcnn_repro.evaluation import plot_confusion

    names = res.class_names
    acc = res.evaluation.test_accuracy
    if res.classification is None:  # the no-map baseline
        split = cfg.data.split
        p = plot_confusion(res.confusion, names, out / "confusion.png",
                           title=f"no-map baseline, split {split}: accuracy {100 * acc:.1f} %")
        return {"confusion": str(p)}
    arts = {}
    if res.d0 is not None and res.d0.learned is not None:
        arts["d0"] = str(res.d0.learned.save(out / "learned_D0.pt"))
    p = out / "confusion.png"
    plot_confusion(res.confusion, names, str(p), title=f"test confusion, accuracy {acc:.3f}")
    arts["confusion"] = str(p)
    arts.update(_tsnes(out, cfg, res))
    arts["images"] = str(_image_grid(out, cfg, res))
    return arts


def _tsnes(out: Path, cfg: CellConfig, res) -> dict[str, str]:
    """tSNE of the mapped descriptors at the cell's D0 and, when learned, at the initial grid."""
    from gwcnn_repro.evaluation import plot_tsne
    from gwcnn_repro.train.experiment import map_shapes

    images, labels, names = res.classification.maps.images, res.data.labels, res.class_names
    learned = cfg.grid.kind == "learned"
    p = out / ("tsne_learned.png" if learned else f"tsne_{cfg.grid.kind}.png")
    what = f"{cfg.grid.kind} D0"
    if learned:
        best = res.d0.learned.best_epoch
        what += f" (kept epoch {best}{': the initial grid' if best == 0 else ''})"
    plot_tsne(images.flatten(1).numpy(), labels, names, str(p),
              title=f"tSNE of the mapped descriptors, {what}")
    arts = {"tsne": str(p)}
    if learned:
        quiet = dataclasses.replace(cfg, resources=dataclasses.replace(cfg.resources,
                                                                        progress=False))
        grid = map_shapes(res.data, res.data.D0_init, quiet, timings=False)
        p = out / "tsne_grid.png"
        plot_tsne(grid.images.flatten(1).numpy(), labels, names, str(p),
                  title=f"tSNE of the mapped descriptors, fixed {cfg.grid.init} grid")
        arts["tsne_grid"] = str(p)
    return arts


def _image_grid(out: Path, cfg: CellConfig, res) -> Path:
    """One test shape per class (up to 8 classes), all channels."""
    from gwcnn_repro.evaluation import plot_image_grid

    images, labels, names = res.classification.maps.images, res.data.labels, res.class_names
    te_idx = np.flatnonzero(res.data.mask(cfg.eval_split))
    idx = [int(te_idx[labels[te_idx] == c][0]) for c in np.unique(labels[te_idx])[:8]]
    p = out / "mapped_images.png"
    plot_image_grid(images[idx].numpy(), [names[labels[i]] for i in idx], str(p),
                    channel_names=list(cfg.features.use))
    return p
