"""Evaluation of the paper's tables and figures (§5): accuracy, confusion, retrieval mAP, tSNE.

Public API:

- :func:`accuracy`, :func:`confusion_matrix` (rows true, columns predicted).
- :func:`retrieval_map`: mean average precision of leave-one-out retrieval by Euclidean distance,
  ties grouped as scikit-learn's ``average_precision_score`` groups them; :func:`retrieval_ap`
  gives each query's AP.
- :func:`tsne_embedding`, :func:`plot_tsne` (Fig. 8), :func:`plot_confusion`,
  :func:`plot_image_grid` (mapped descriptor images): PNGs through matplotlib's Agg canvas.
"""

from gwcnn_repro.evaluation.metrics import (
    accuracy,
    confusion_matrix,
    mean_ap,
    retrieval_ap,
    retrieval_map,
)
from gwcnn_repro.evaluation.plots import (
    plot_confusion,
    plot_image_grid,
    plot_tsne,
    tsne_embedding,
)

__all__ = [
    "accuracy",
    "confusion_matrix",
    "mean_ap",
    "plot_confusion",
    "plot_image_grid",
    "plot_tsne",
    "retrieval_ap",
    "retrieval_map",
    "tsne_embedding",
]
