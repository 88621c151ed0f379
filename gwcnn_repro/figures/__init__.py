"""The paper's figures (2, 3/4, 7, 8, 9) drawn from this project's pipeline.

Public API:

- :func:`load_cell_data`: stage 1 of a cell
  (:func:`~gwcnn_repro.train.experiment.prepare_cell_data`) as a :class:`FigureData` (the stage's
  ``CellData`` with the config): its shapes with their meshes, images and Γ at any D0 through
  stage 3 (``map_shapes``) and the shared Γ cache.
- One function per figure, each taking the data, a config dataclass and an output folder, and
  returning a :class:`FigureResult` (the PNGs, the caption, the measured numbers):
  :func:`fig2_fuzzy_map`, :func:`fig3_4_toy`, :func:`fig7_images`, :func:`fig8_tsne`,
  :func:`fig9_features`. Figs. 7-9 also take the learned D0.
- :func:`make_figure`: the same by name, with the settings as a plain dict (what the Hydra
  cells of ``experiment=figures`` call).
- :func:`write_sidecar` / :func:`write_readme`: ``reports/figures/README.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from torch import Tensor

from gwcnn_repro.figures.fig2 import Fig2Config, fig2_fuzzy_map
from gwcnn_repro.figures.fig3_4 import Fig34Config, fig3_4_toy
from gwcnn_repro.figures.fig7 import Fig7Config, fig7_images
from gwcnn_repro.figures.fig8 import Fig8Config, fig8_tsne
from gwcnn_repro.figures.fig9 import Fig9Config, fig9_features
from gwcnn_repro.figures.readme import write_readme, write_sidecar
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import FigureData, load_cell_data


@dataclass(frozen=True)
class FigureSpec:
    """A figure: its settings type, its function, and whether it needs a learned D0."""

    config: type
    draw: Callable[..., FigureResult]
    needs_d0: bool


FIGURES: dict[str, FigureSpec] = {
    "fig2": FigureSpec(Fig2Config, fig2_fuzzy_map, False),
    "fig3_4": FigureSpec(Fig34Config, fig3_4_toy, False),
    "fig7": FigureSpec(Fig7Config, fig7_images, True),
    "fig8": FigureSpec(Fig8Config, fig8_tsne, True),
    "fig9": FigureSpec(Fig9Config, fig9_features, True),
}


#: The figures that draw a trained CNN, and so can take the table cell's logged model.
MODEL_FIGURES = ("fig9",)


def figure_config(name: str, settings: Mapping[str, object]):
    """The figure's config dataclass from a plain dict (unknown keys are an error; lists
    become tuples)."""
    if name not in FIGURES:
        raise ValueError(f"unknown figure {name!r}; have {sorted(FIGURES)}")
    cls = FIGURES[name].config
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(settings) - fields)
    if unknown:
        raise ValueError(f"figure {name}: unknown settings {unknown}; known: {sorted(fields)}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
    return cls(**kw)


def make_figure(name: str, data: FigureData, settings: Mapping[str, object], out_dir: str | Path,
                D0: Tensor | None = None, d0_label: str = "learned D0",
                model=None) -> FigureResult:
    """Draw figure ``name`` into ``out_dir`` (Figs. 7-9 need ``D0``; Fig. 9 takes a logged
    ``model``, :class:`~gwcnn_repro.predict.GWCNNPredictor`, instead of training a CNN)."""
    cfg = figure_config(name, settings)
    spec = FIGURES[name]
    if not spec.needs_d0:
        return spec.draw(data, cfg, out_dir)
    if model is not None:
        if name not in MODEL_FIGURES:
            raise ValueError(f"figure {name} draws no classifier; only {MODEL_FIGURES} take "
                             "a model")
        return spec.draw(data, model.D0, cfg, out_dir, d0_label=d0_label, model=model)
    if D0 is None:
        raise ValueError(f"figure {name} needs a learned D0")
    return spec.draw(data, D0, cfg, out_dir, d0_label=d0_label)


__all__ = [
    "FIGURES",
    "MODEL_FIGURES",
    "Fig2Config",
    "Fig34Config",
    "Fig7Config",
    "Fig8Config",
    "Fig9Config",
    "FigureData",
    "FigureResult",
    "FigureSpec",
    "fig2_fuzzy_map",
    "fig3_4_toy",
    "fig7_images",
    "fig8_tsne",
    "fig9_features",
    "figure_config",
    "load_cell_data",
    "make_figure",
    "write_readme",
    "write_sidecar",
]
