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
    """

    table: int
    label: str
    cell: str
    gwcnn: Score
    baselines: dict[str, Score] = field(default_factory=dict)
    method: str = "GWCNN"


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
    PaperRow(3, "GC, CF, WKS / geodesic", "split10_learned", (90.3, 0.87)),
    PaperRow(3, "GC, CF, WKS / Euclidean", "split10_euclidean", (84.6, 0.81)),
    PaperRow(3, "GC, CF / geodesic", "split10_gc_cf", (89.3, 0.87)),
    PaperRow(3, "GC / geodesic", "split10_gc", (89.0, 0.84)),
    PaperRow(4, "ModelNet10", "modelnet10", (85.8, 0.74),
             {"SN": (83.5, 0.68), "GI": (88.4, 0.75)}),
    PaperRow(4, "ModelNet10", "modelnet10_baseline", (None, None), method=NO_MAP),
    PaperRow(4, "ModelNet40", "modelnet40", (74.6, 0.59),
             {"SN": (77.0, 0.49), "GI": (83.9, 0.51)}),
    PaperRow(4, "ModelNet40", "modelnet40_baseline", (None, None), method=NO_MAP),
)


def rows_of(table: int) -> list[PaperRow]:
    return [r for r in ROWS if r.table == table]


def tables_of_cell(cell: str) -> list[int]:
    """The tables a cell appears in (a shared cell: several)."""
    return sorted({r.table for r in ROWS if r.cell == cell})
