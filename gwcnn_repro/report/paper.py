"""The paper's numbers (accuracy %, retrieval mAP) and which of our cells each row compares.

Source: docs/facts.md#paper-numbers. Table 1's split-10 row is lost from the
seed text: its SG/SN/GI accuracies come from MeshCNN's comparison table (Hanocka et al. 2019),
GWCNN's 0.87 from the paper's Table 2; the baselines' split-10 mAP is unknown ("–").
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: (accuracy %, mAP); None where the paper (or what survives of it) gives no value.
Score = tuple[float | None, float | None]


@dataclass(frozen=True)
class PaperRow:
    """One row of a paper table.

    Attributes:
        table: 1-4.
        label: the row as the paper names it.
        cell: our cell (``conf/cell/<cell>.yaml``) that reproduces the GWCNN entry.
        gwcnn: the paper's GWCNN (accuracy %, mAP).
        baselines: the other methods of the row, by name (Tables 1 and 4).
        method: the name of the row's measured method: GWCNN, or an extra method of ours
            (the no-map baseline) that the paper does not have (its ``gwcnn`` is then empty).
        data: the ``data.name`` of the paper's dataset the row is on (:data:`PAPER_DATA`).
    """

    table: int
    label: str
    cell: str
    gwcnn: Score
    baselines: dict[str, Score] = field(default_factory=dict)
    method: str = "GWCNN"
    data: str = "shrec"


TITLES = {
    1: "Table 1: SHREC'11 classification accuracy % / retrieval mAP",
    2: "Table 2: metric learning on SHREC'11, split 10 / 10",
    3: "Table 3: input features and distances on SHREC'11, split 10 / 10",
    4: "Table 4: ModelNet classification accuracy % / retrieval mAP",
}

#: The extra method of ours in Table 1: no GW map at all (gwcnn_repro.baseline).
NO_MAP = "no map: histograms + logistic regression (ours)"

ROWS: tuple[PaperRow, ...] = (
    PaperRow(1, "16 train / 4 test", "split16_learned", (96.6, 0.96),
             {"SG": (70.8, 0.74), "SN": (48.4, 0.13), "GI": (96.6, 0.72)}),
    # Extra rows (ours, not in the paper), below each split's GWCNN row: what the descriptors'
    # distributions alone achieve without any map, so readers see what the GW map adds.
    PaperRow(1, "16 train / 4 test", "split16_baseline", (None, None), method=NO_MAP),
    PaperRow(1, "10 train / 10 test", "split10_learned_paper", (90.3, 0.87),
             {"SG": (62.6, None), "SN": (52.7, None), "GI": (88.6, None)}),
    PaperRow(1, "10 train / 10 test", "split10_baseline", (None, None), method=NO_MAP),
    # The learned row under both protocols (metric_learning.protocol): the paper's (warm starts,
    # the smallest training loss; Table 1's) and ours (cold validation maps select D0).
    PaperRow(2, "learned metric, the paper's protocol", "split10_learned_paper", (90.3, 0.87)),
    PaperRow(2, "learned metric, our protocol", "split10_learned", (90.3, 0.87)),
    PaperRow(2, "distorted grid, no learning", "split10_distorted", (88.66, 0.85)),
    PaperRow(2, "plain grid + D4 augmentation, no learning", "split10_augmented", (86.66, 0.87)),
    PaperRow(3, "GC, CF, WKS / geodesic", "split10_learned_paper", (90.3, 0.87)),
    PaperRow(3, "GC, CF, WKS / Euclidean", "split10_euclidean", (84.6, 0.81)),
    PaperRow(3, "GC, CF / geodesic", "split10_gc_cf", (89.3, 0.87)),
    PaperRow(3, "GC / geodesic", "split10_gc", (89.0, 0.84)),
    PaperRow(4, "ModelNet10", "modelnet10", (85.8, 0.74),
             {"SN": (83.5, 0.68), "GI": (88.4, 0.75)}, data="modelnet10"),
    PaperRow(4, "ModelNet10", "modelnet10_baseline", (None, None), method=NO_MAP,
             data="modelnet10"),
    PaperRow(4, "ModelNet40", "modelnet40", (74.6, 0.59),
             {"SN": (77.0, 0.49), "GI": (83.9, 0.51)}, data="modelnet40"),
    PaperRow(4, "ModelNet40", "modelnet40_baseline", (None, None), method=NO_MAP,
             data="modelnet40"),
)


def rows_of(table: int) -> list[PaperRow]:
    return [r for r in ROWS if r.table == table]


def tables_of_cell(cell: str) -> list[int]:
    """The tables a cell appears in (a shared cell: several)."""
    return sorted({r.table for r in ROWS if r.cell == cell})


# --- the paper's datasets -----------------------------------------------------------------------

#: ``data.name`` -> ``data.dataset`` of the paper's datasets (SHREC'11 for Tables 1-3, ModelNet
#: for Table 4). Runs on any other data are never reported beside the paper's numbers.
PAPER_DATA = {"shrec": "shrec", "modelnet10": "modelnet", "modelnet40": "modelnet"}


def cell_data(cell: str) -> str | None:
    """The ``data.name`` of the paper's dataset a cell's rows are on (None: not a paper cell)."""
    return next((r.data for r in ROWS if r.cell == cell), None)


def on_paper_data(name: str | None, dataset: str | None, profile: str | None) -> bool:
    """Whether data (``data.name``, ``data.dataset``) is one of the paper's datasets, or, in
    the smoke profile, its synthetic stand-in (the cell keeps its ``data.name``)."""
    if name not in PAPER_DATA:
        return False
    return dataset == PAPER_DATA[name] or (profile == "smoke" and dataset == "synthetic")


def table_data(table: int) -> str:
    """The paper's datasets of a table, by name: ``shrec11``, ``modelnet10, modelnet40``."""
    names = dict.fromkeys(r.data for r in rows_of(table))
    return ", ".join("shrec11" if n == "shrec" else n for n in names)
