"""What scale changes: each cell of Tables 1-4 at two profiles side by side (issue 18 keeps the
``fast`` reports beside the ``paper`` ones "so readers can see what scale changes").

It reads the two report folders' ``table<k>.csv`` (written by ``gwcnn-report --out``, each from
its own MLflow store, with its provenance in the folder's ``README.md``), not the stores: the
fast store is gone once its reports are committed, the reports are what a reader has. Each row
is one of our cells: the paper's figure, ours at either profile (mean, runs), and the change
(larger − smaller profile).

    gwcnn-report --scale reports/fast reports --out reports/scale.md
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

from gwcnn_repro.errors import GWCNNError
from gwcnn_repro.report.paper import TITLES


class ScaleInputError(GWCNNError, ValueError):
    """A report folder without its tables, or a table that is not one ``gwcnn-report`` wrote."""


#: The columns of a table CSV this page reads.
COLUMNS = ("table", "row", "cell", "paper_accuracy", "paper_map", "ours_accuracy_mean",
           "ours_map_mean", "n_seeds", "profile", "folds")


@dataclass(frozen=True)
class Cell:
    """One of our cells in one report folder (accuracy in %, mAP in [0, 1]; NaN: not run)."""

    table: int
    row: str
    cell: str
    paper_acc: float
    paper_map: float
    acc: float
    map: float
    runs: int
    profile: str
    folds: bool


def _f(v: str) -> float:
    try:
        return float(v) if v not in ("", None) else math.nan
    except ValueError:
        return math.nan


def read_cells(folder: str | Path) -> dict[tuple[int, str], Cell]:
    """(table, cell) -> :class:`Cell` from ``folder/table<k>.csv`` for every table."""
    folder = Path(folder)
    out = {}
    for t in sorted(TITLES):
        path = folder / f"table{t}.csv"
        if not path.is_file():
            raise ScaleInputError(f"{path}: no such table (write it with gwcnn-report --out "
                                  f"{folder})")
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        missing = [c for c in COLUMNS if rows and c not in rows[0]]
        if missing:
            raise ScaleInputError(f"{path}: not a gwcnn-report table (no column "
                                  f"{', '.join(missing)})")
        for r in rows:
            if not r["cell"]:
                continue  # the paper's other methods
            n = r["n_seeds"]
            out[(t, r["cell"])] = Cell(
                t, r["row"], r["cell"], _f(r["paper_accuracy"]), _f(r["paper_map"]),
                _f(r["ours_accuracy_mean"]), _f(r["ours_map_mean"]),
                int(n) if n.isdigit() else 0, r["profile"], bool(r.get("folds")))
    return out


def _profile(cells: dict[tuple[int, str], Cell], folder: Path) -> str:
    names = sorted({c.profile for c in cells.values() if c.profile})
    return "/".join(names) or folder.name


def _show(v: float, fmt: str, sign: bool = False) -> str:
    return "–" if math.isnan(v) else format(v, ("+" if sign else "") + fmt)


def _runs(c: Cell | None) -> str:
    if c is None or not c.runs:
        return "none finished"
    return f"{c.runs} {'fold' if c.folds else 'seed'}{'s' * (c.runs != 1)}"


def render_scale(small: str | Path, large: str | Path, provenance: str = "") -> str:
    """The side-by-side page of the report folders ``small`` and ``large``."""
    small, large = Path(small), Path(large)
    a, b = read_cells(small), read_cells(large)
    pa, pb = _profile(a, small), _profile(b, large)
    lines = [f"# What scale changes: profile {pa} against profile {pb}", "",
             f"- the two report folders: `{small}` (profile {pa}) and `{large}` (profile {pb}), "
             "each generated from its own store; their README.md says how", provenance.rstrip(),
             "",
             f"Accuracy in %, mAP in [0, 1], ours the mean over the runs given; change = {pb} − "
             f"{pa}. The settings of each profile: `conf/profile/`.", ""]
    for t, title in sorted(TITLES.items()):
        keys = [k for k in dict.fromkeys([*a, *b]) if k[0] == t]
        lines += [f"## {title}", "",
                  f"| row | cell | the paper's acc. / mAP | profile {pa}: acc. / mAP | runs | "
                  f"profile {pb}: acc. / mAP | runs | change acc. / mAP |",
                  "|---|---|---|---|---|---|---|---|"]
        for k in keys:
            ca, cb = a.get(k), b.get(k)
            ref = cb or ca
            da = (cb.acc - ca.acc) if ca and cb else math.nan
            dm = (cb.map - ca.map) if ca and cb else math.nan
            lines.append(
                f"| {ref.row} | `{ref.cell}` | {_show(ref.paper_acc, '.1f')} / "
                f"{_show(ref.paper_map, '.2f')} | "
                f"{_show(ca.acc if ca else math.nan, '.1f')} / "
                f"{_show(ca.map if ca else math.nan, '.2f')} | {_runs(ca)} | "
                f"{_show(cb.acc if cb else math.nan, '.1f')} / "
                f"{_show(cb.map if cb else math.nan, '.2f')} | {_runs(cb)} | "
                f"{_show(da, '.1f', True)} / {_show(dm, '.2f', True)} |")
        lines.append("")
    return "\n".join(line for line in lines if line is not None)


def write_scale(small: str | Path, large: str | Path, out: str | Path,
                provenance: str = "") -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_scale(small, large, provenance) + "\n")
    return out
