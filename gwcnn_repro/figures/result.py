"""What every figure function returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class FigureResult:
    """One figure (one or more PNGs), its caption and the numbers it measured.

    Attributes:
        name: the figure's cell name ("fig2", "fig3_4", ...).
        pngs: panel name -> PNG written ("fig3", "fig4" for the two of the toy cell).
        caption: what the PNG shows here, then what the paper's version shows.
        metrics: measured numbers (finite floats), logged as MLflow metrics.
        notes: plain-text facts (shapes used, where D0 came from), logged as tags.
    """

    name: str
    pngs: dict[str, Path]
    caption: str
    metrics: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
