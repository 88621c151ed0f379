"""Report tables (Markdown and CSV) from the MLflow store, beside the paper's numbers, and the
claims report (each claim of the paper with its interval and verdict)."""

from gwcnn_repro.report.claims import write_claims
from gwcnn_repro.report.paper import ROWS, TITLES, PaperRow, tables_of_cell
from gwcnn_repro.report.tables import collect, write_reports

__all__ = ["ROWS", "TITLES", "PaperRow", "collect", "tables_of_cell", "write_claims",
           "write_reports"]
