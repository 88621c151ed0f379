"""Fig. 9: features of the first and the last conv layer, mapped back onto the shapes.

Shape legend: n points, k grid side, M = k·k cells, c a layer's channels, h its side.

The classifier is the table cell's own when its run logged one (``model``: the run's GWCNN
model, :func:`gwcnn_repro.predict.load_model`, with the D0 its images were mapped at); else one
is trained here on the training split's images at D0 by the cell's own stages (the cold maps of
:func:`~gwcnn_repro.train.experiment.map_shapes`, then ``classify`` and ``evaluate``, with the
cell's settings; no fine-tuning). The caption and the ``classifier`` note say which. Either way
it is evaluated on the cell's test images. For a shape, each conv block's activations
(after ReLU, (c,h,h)) are brought to the k×k grid (each activation covers the (k/h)² cells under
it) and mapped back onto the shape's points through Γᵀ·diag(μ0), the adjoint of the layer's map
Γ·diag(μ) (paper §5: "we map the output of each convolution layer back to the shape using the
GW map, generating a shape descriptor with 320 values for each vertex"). Then, as in the paper,
the l2 distance in that feature space from a chosen point p of shape A to every point of A, of
B (A's class) and of C (another class); each shape's features come through its own Γ.
Measured, per layer: the mean distance to p's feature on B and on C relative to A's, and the
test accuracy of the classifier (a sanity check that the features are those of a working net).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.colors import Normalize
from torch import Tensor

from gwcnn_repro.figures import render
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import FigureData, farthest_points, to_points
from gwcnn_repro.train.experiment import MappedShapes

PAPER = ("Paper's Fig. 9: features of the first (top) and the last (bottom) convolution layer of "
         "the SHREC'11 classifier, as the distance from a selected point (tip of the nose or of "
         "the wing) of a bird to the other points of the same shape, of another shape of its "
         "class and of a bird of another class: first-layer features are symmetric and similar "
         "for points of similar function, last-layer features tell the two wings apart and "
         "differ between the bird classes.")


@dataclass
class Fig9Config:
    """Settings of Fig. 9.

    Attributes:
        classes: preferred (A's class, C's class) (the paper: two kinds of bird).
        point: p, as an index into A's extremities (farthest-point sampling; 0 = the most
            eccentric point, e.g. a wing tip).
        n_marked: extremities computed to choose p from.
        epochs: classifier epochs; None: the cell's.
        up: how the meshes are turned.
    """

    classes: tuple[str, ...] = ("bird1", "bird2")
    point: int = 0
    n_marked: int = 5
    epochs: int | None = None
    up: str = "pca"


def point_features(model, image: Tensor, gamma: np.ndarray) -> list[np.ndarray]:
    """Per-point features (n,c) of every conv block, from one image (K,k,k) and its Γ (M,n)."""
    k = image.shape[-1]
    with torch.no_grad():
        acts = model.conv_activations(image[None].float())  # [(1,c,h,h)]
    out = []
    for a in acts:
        up = torch.nn.functional.interpolate(a, size=(k, k), mode="nearest")[0]  # (c,k,k)
        cells = up.flatten(1).T.double().numpy()  # (M,c), row-major cells as gw.grid
        out.append(to_points(gamma, cells))
    return out


@dataclass
class Fig9Classifier:
    """The network Fig. 9 draws: the CNN (CPU, eval mode), the maps it classifies (at its D0),
    its test accuracy, and how it was obtained (``how``: for the caption; ``note``: a tag)."""

    cnn: torch.nn.Module
    maps: MappedShapes
    test_accuracy: float
    how: str
    note: str
    epochs: int | None = None


def model_matches(model, data: FigureData) -> bool:
    """Whether a logged model can draw on ``data``: the same classes and image shape (K,k,k)."""
    k = data.grid_size
    return (tuple(model.class_names) == tuple(data.class_names)
            and tuple(model.spec.image_shape) == (len(data.cfg.features.use), k, k))


def fig9_classifier(data: FigureData, D0: Tensor, cfg: Fig9Config,
                    model=None) -> Fig9Classifier:
    """The logged model's CNN at its own D0 (``model``: a
    :class:`~gwcnn_repro.predict.GWCNNPredictor`), else one trained here at ``D0`` (stages 3-5
    of the cell, no fine-tuning, ``cfg.epochs`` or the cell's)."""
    from gwcnn_repro.train import experiment
    from gwcnn_repro.train.classifier import ClassifierResult

    ccfg = dataclasses.replace(data.cfg,
                               resources=dataclasses.replace(data.cfg.resources, progress=False))
    if model is not None:
        maps = data.maps(model.D0)  # every shape, as the logged CNN saw them
        clf = experiment.Classification(result=ClassifierResult(model=model.cnn), maps=maps)
        acc = experiment.evaluate(data, clf, ccfg).test_accuracy
        return Fig9Classifier(model.cnn.cpu().eval(), maps, acc,
                              f"the table cell's logged classifier ({model.uri})",
                              f"logged model {model.uri}")
    maps = data.maps(D0)  # every shape, as the cell's classifier sees them
    trainer = dataclasses.replace(data.cfg.trainer, finetune_epochs=0)
    if cfg.epochs is not None:
        trainer = dataclasses.replace(trainer, epochs=int(cfg.epochs))
    ccfg = dataclasses.replace(ccfg, trainer=trainer)
    clf = experiment.classify(data, maps, ccfg)
    acc = experiment.evaluate(data, clf, ccfg).test_accuracy
    return Fig9Classifier(clf.result.model.cpu().eval(), maps, acc,
                          f"a classifier trained here ({trainer.epochs} epochs)",
                          f"trained here, {trainer.epochs} epochs", trainer.epochs)


def fig9_features(data: FigureData, D0: Tensor, cfg: Fig9Config, out_dir: str | Path,
                  d0_label: str = "learned D0", model=None) -> FigureResult:
    """Draw ``fig9.png`` with the classifier of :func:`fig9_classifier`: the logged ``model``
    (at its own D0) when given, else one trained at ``D0``."""
    net = fig9_classifier(data, D0, cfg, model)
    if model is not None:
        D0 = model.D0
    acc, images = net.test_accuracy, net.maps.images

    ca, cc = data.pick_classes(cfg.classes, 2)
    ia, ib = data.pick_shapes(ca, 2, split=None)
    ic = data.pick_shapes(cc, 1, split=None)[0]
    shapes = [data.shape(i) for i in (ia, ib, ic)]
    gammas = data.gammas([ia, ib, ic], D0)
    feats = [point_features(net.cnn, images[S.index], g) for S, g in
             zip(shapes, gammas, strict=True)]  # [shape][layer] (n,c)
    A = shapes[0]
    p = int(farthest_points(A.D, cfg.n_marked)[cfg.point])
    layers = {"first": 0, "last": len(feats[0]) - 1}
    dist = {name: [np.linalg.norm(f[li] - feats[0][li][p], axis=1) for f in feats]
            for name, li in layers.items()}
    metrics = {"test_accuracy": acc, "classifier_logged": float(net.epochs is None)}
    if net.epochs is not None:
        metrics["classifier_epochs"] = float(net.epochs)
    for name, ds in dist.items():
        base = float(ds[0].mean())
        metrics[f"{name}_same_class_ratio"] = float(ds[1].mean()) / base
        metrics[f"{name}_other_class_ratio"] = float(ds[2].mean()) / base
        metrics[f"{name}_channels"] = float(feats[0][layers[name]].shape[1])

    fig = render.new_figure(17.0, 9.4)
    gs = fig.add_gridspec(2, 5, width_ratios=[1, 1, 1, 1, 0.05], wspace=0.12, hspace=0.15)
    views = [render.View(S.vertices, cfg.up) for S in shapes]
    for row, (name, li) in enumerate(layers.items()):
        f = feats[0][li]
        # The layer's features on A, summarised by their first principal component.
        fc = f - f.mean(0)
        pc = fc @ np.linalg.svd(fc, full_matrices=False)[2][0] if fc.any() else fc[:, 0]
        ax = render.mesh_axes(fig, gs[row, 0])
        render.draw_mesh(ax, A.vertices, A.faces, A.points, pc, cmap="PiYG", view=views[0],
                         title=f"{name} conv layer ({f.shape[1]} ch.): 1st PC on {A.label}")
        norm = Normalize(0.0, float(max(d.max() for d in dist[name])))
        for col, (S, d) in enumerate(zip(shapes, dist[name], strict=True)):
            ax = render.mesh_axes(fig, gs[row, col + 1])
            what = ("same shape", "same class", "other class")[col]
            render.draw_mesh(ax, S.vertices, S.faces, S.points, d, cmap="viridis_r", norm=norm,
                             view=views[col], title=f"{name} layer, {what}: {S.label}")
            if col == 0:
                render.mark_points(ax, A.points[[p]], ["#d62728"], views[0], size=90,
                                   labels=["p"])
        render.colorbar(fig, None, norm, "viridis_r", f"‖feature − feature(p)‖, {name} layer",
                        cax=fig.add_subplot(gs[row, 4]))
    fig.suptitle(f"Conv features mapped back to the shapes through Γᵀ ({d0_label}; classifier "
                 f"test accuracy {acc:.2f}): distance to point p", fontsize=12)
    caption = (
        f"Fig. 9 (ours): {net.how}, on the images at the {d0_label}; the activations of its "
        f"first ({metrics['first_channels']:.0f} channels) "
        f"and last ({metrics['last_channels']:.0f}) conv layers mapped back to the points "
        f"through Γᵀ·diag(μ0). Left: the layer's first principal component on {A.label}; then "
        f"the distance in that feature space from point p (red, A's extremity {cfg.point + 1} "
        f"by farthest-point sampling) to all points of {A.label}, {shapes[1].label} (same "
        f"class) and {shapes[2].label} (other class). Mean distance relative to A's: first "
        f"layer {metrics['first_same_class_ratio']:.2f} (same class), "
        f"{metrics['first_other_class_ratio']:.2f} (other); last layer "
        f"{metrics['last_same_class_ratio']:.2f}, {metrics['last_other_class_ratio']:.2f}. "
        + PAPER
    )
    png = render.save(fig, Path(out_dir) / "fig9.png", caption)
    notes = {"shapes": ",".join(S.label for S in shapes), "point": str(p),
             "classifier": net.note}
    return FigureResult("fig9", {"fig9": png}, caption, metrics, notes)
