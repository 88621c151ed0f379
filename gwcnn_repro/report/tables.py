"""Report tables from the MLflow store: the paper's value, ours (mean ± std over seeds), the
difference, and the number of seeds, under the commit and command that made them.

A cell's runs are the FINISHED child runs with its ``cell`` tag. When the store holds the cell
under several settings (two profiles, a changed setting), the report uses the settings whose
latest run ended last (or those of ``profile`` when one is given), and the seeds of those.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

from gwcnn_repro.report.paper import TITLES, PaperRow, rows_of

CSV_COLUMNS = (
    "table", "row", "method", "cell", "paper_accuracy", "paper_map", "ours_accuracy_mean",
    "ours_accuracy_std", "ours_map_mean", "ours_map_std", "diff_accuracy", "diff_map",
    "n_seeds", "seeds", "profile", "settings_hash", "git_commits", "commands", "folds",
)


@dataclass
class CellRuns:
    """The runs a report averages for one cell (one settings hash, one run per seed).

    Attributes:
        accuracy, map: test accuracy (fraction) and retrieval mAP, one per seed.
    """

    cell: str
    settings_hash: str
    profile: str
    seeds: list[int] = field(default_factory=list)
    accuracy: list[float] = field(default_factory=list)
    map: list[float] = field(default_factory=list)
    run_ids: list[str] = field(default_factory=list)
    #: the cross-validation fold of each run (ModelNet), empty for cells without folds
    folds: list[int] = field(default_factory=list)
    git_commits: list[str] = field(default_factory=list)
    commands: list[str] = field(default_factory=list)
    last_end: int = 0
    #: per seed: Siamese epochs run, the kept epoch (0: the initial grid), the cold validation
    #: loss at the initial and the kept D0, and the run's wall seconds (empty when unknown)
    siamese_epochs: list[int] = field(default_factory=list)
    kept_epoch: list[int] = field(default_factory=list)
    val_cold: list[tuple[float, float]] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    #: how the GW products took the metrics (:func:`solver_form`), one per distinct value
    solver_forms: list[str] = field(default_factory=list)


def solver_form(params: dict) -> str:
    """How a run's GW products took D and D0, from its logged ``solver.*`` params (a key left
    out of the config is at its default: dense)."""
    d = params.get("solver.d_rank", "None")
    d0 = params.get("solver.d0_rank", "None")
    tol = params.get("solver.d_rank_tol", "0.005")
    if d in ("None", "null") and d0 in ("None", "null"):
        return "exact GW products (dense D and D0)"
    parts = []
    if d not in ("None", "null"):
        parts.append(f"D factored (rank {d}" + (f", tolerance {tol})" if d == "auto" else ")"))
    if d0 not in ("None", "null"):
        parts.append(f"fixed D0 factored (rank {d0})")
    return "low-rank GW products: " + ", ".join(parts)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value)."""
    n = len(values)
    m = sum(values) / n
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return m, s


def collect(uri: str, experiment: str = "gwcnn", profile: str | None = None
            ) -> dict[str, CellRuns]:
    """Cell name -> its runs, from the FINISHED child runs of the store."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import KIND_CELL, search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return {}
    flt = f"tags.kind = '{KIND_CELL}' and attributes.status = 'FINISHED'"
    if profile:
        flt += f" and tags.profile = '{profile}'"
    # Replicates of a cell: its seeds, and for ModelNet its cross-validation folds.
    groups: dict[tuple[str, str], dict[tuple[int, int], object]] = {}
    for run in search_all(client, exp.experiment_id, flt):
        t = run.data.tags
        if "test_accuracy" not in run.data.metrics:
            continue
        by_seed = groups.setdefault((t["cell"], t["settings_hash"]), {})
        seed = (int(t["seed"]), int(t.get("fold", -1)))
        if seed not in by_seed or run.info.end_time > by_seed[seed].info.end_time:
            by_seed[seed] = run
    parent_commands: dict[str, str] = {}
    out: dict[str, CellRuns] = {}
    for (cell, sh), by_seed in groups.items():
        runs = [by_seed[s] for s in sorted(by_seed)]
        cr = CellRuns(cell, sh, runs[0].data.tags.get("profile", "?"))
        for run in runs:
            t = run.data.tags
            cr.seeds.append(int(t["seed"]))
            if "fold" in t:
                cr.folds.append(int(t["fold"]))
            cr.accuracy.append(run.data.metrics["test_accuracy"])
            cr.map.append(run.data.metrics["test_map"])
            cr.run_ids.append(run.info.run_id)
            m, par = run.data.metrics, run.data.params
            if "siamese_best_epoch" in m:
                cr.siamese_epochs.append(int(par.get("metric_learning.epochs", -1)))
                cr.kept_epoch.append(int(m["siamese_best_epoch"]))
                cr.val_cold.append((m.get("siamese_val_cold_initial", math.nan),
                                    m.get("siamese_val_cold_best", math.nan)))
            form = solver_form(par)
            if form not in cr.solver_forms:
                cr.solver_forms.append(form)
            if run.info.end_time and run.info.start_time:
                cr.wall_s.append((run.info.end_time - run.info.start_time) / 1000)
            cr.last_end = max(cr.last_end, run.info.end_time or 0)
            if t.get("git_commit") and t["git_commit"] not in cr.git_commits:
                cr.git_commits.append(t["git_commit"])
            pid = t.get("mlflow.parentRunId")
            if pid and pid not in parent_commands:
                try:
                    parent_commands[pid] = client.get_run(pid).data.tags.get("command", "")
                except Exception:  # a deleted parent: fall back to the job's own command
                    parent_commands[pid] = ""
            cmd = (parent_commands.get(pid) if pid else "") or t.get("command", "")
            if cmd and cmd not in cr.commands:
                cr.commands.append(cmd)
        if cell not in out or cr.last_end > out[cell].last_end:
            out[cell] = cr
    return out


# --- formatting ---------------------------------------------------------------------------------


def _paper(v: float | None, kind: str) -> str:
    if v is None:
        return "–"
    return f"{v:g}" if kind == "acc" else f"{v:.2f}"


def table_rows(table: int, cells: dict[str, CellRuns]) -> list[dict]:
    """One dict per (row, method) of a table, with the CSV_COLUMNS keys (numbers unformatted)."""
    out = []
    for pr in rows_of(table):
        for method, (acc, mp) in pr.baselines.items():
            out.append(_row(pr, method, acc, mp, None, measured=False))
        out.append(_row(pr, pr.method, *pr.gwcnn, cells.get(pr.cell)))
    return out


def _row(pr: PaperRow, method: str, acc, mp, cr: CellRuns | None, measured: bool = True
         ) -> dict:
    """A row; ``measured`` rows (GWCNN, or an extra method of ours) carry our runs."""
    r = {k: None for k in CSV_COLUMNS}
    r.update(table=pr.table, row=pr.label, method=method, paper_accuracy=acc, paper_map=mp)
    if not measured:
        return r
    r["cell"] = pr.cell
    if cr is None:
        r["n_seeds"] = 0
        return r
    am, as_ = mean_std([100 * a for a in cr.accuracy])
    mm, ms = mean_std(cr.map)
    r.update(
        ours_accuracy_mean=am, ours_accuracy_std=as_, ours_map_mean=mm, ours_map_std=ms,
        diff_accuracy=None if acc is None else am - acc,
        diff_map=None if mp is None else mm - mp,
        n_seeds=len(cr.seeds), seeds=" ".join(map(str, cr.seeds)), profile=cr.profile,
        folds=" ".join(map(str, cr.folds)) or None,
        settings_hash=cr.settings_hash, git_commits=" ".join(cr.git_commits),
        commands=" | ".join(cr.commands),
    )
    return r


def _ours(r: dict) -> tuple[str, str, str, str, str]:
    if not r["cell"]:  # a method the paper reports and we do not rerun
        return "", "", "", "", ""
    if not r["n_seeds"]:
        return "not run", "not run", "–", "–", "0"
    one = r["n_seeds"] == 1  # no spread from one seed
    acc = f"{r['ours_accuracy_mean']:.1f} ± " + ("–" if one else f"{r['ours_accuracy_std']:.1f}")
    mp = f"{r['ours_map_mean']:.2f} ± " + ("–" if one else f"{r['ours_map_std']:.2f}")
    da = "–" if r["diff_accuracy"] is None else f"{r['diff_accuracy']:+.1f}"
    dm = "–" if r["diff_map"] is None else f"{r['diff_map']:+.2f}"
    if r.get("folds"):  # ModelNet: one run per cross-validation fold
        n_folds = len(r["folds"].split())
        return acc, mp, da, dm, f"{n_folds} fold{'s' if n_folds > 1 else ''}"
    return acc, mp, da, dm, str(r["n_seeds"])


def render_markdown(table: int, rows: list[dict], cells: dict[str, CellRuns]) -> str:
    lines = [f"# {TITLES[table]}", ""]
    used = [cells[c] for c in dict.fromkeys(r["cell"] for r in rows if r["cell"]) if c in cells]
    profiles = sorted({c.profile for c in used})
    if "smoke" in profiles:
        lines += ["> Profile `smoke`: synthetic shapes, tiny settings. These numbers show that "
                  "the pipeline runs end to end; they say nothing about the paper's.", ""]
    lines += [
        "Accuracy in %, mAP in [0, 1]. Ours: mean ± sample std over seeds, or over the "
        "cross-validation folds where the last column says folds (– for one run); "
        "Δ = ours − paper. "
        "Only GWCNN is reproduced; the other methods are the paper's numbers, except rows "
        "marked (ours), which the paper does not have.", "",
        "| row | method | paper acc. | paper mAP | ours acc. | ours mAP | Δ acc. | Δ mAP | seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        acc, mp, da, dm, n = _ours(r)
        method = f"**{r['method']}** (`{r['cell']}`)" if r["cell"] else r["method"]
        lines.append(
            f"| {r['row']} | {method} | {_paper(r['paper_accuracy'], 'acc')} | "
            f"{_paper(r['paper_map'], 'map')} | {acc} | {mp} | {da} | {dm} | {n} |"
        )
    lines += ["", "## Made by", ""]
    if not used:
        lines.append("- no finished run of this table's cells in the store")
    for c in used:
        folds = f", folds {c.folds}" if c.folds else ""
        lines.append(f"- `{c.cell}`: profile `{c.profile}`, seeds {c.seeds}{folds}, settings hash "
                     f"`{c.settings_hash}`, commit {', '.join(f'`{g}`' for g in c.git_commits)}")
        if c.solver_forms:
            lines.append(f"  - solver: {'; '.join(c.solver_forms)}")
        for cmd in c.commands:
            lines.append(f"  - command: `{cmd}`")
        how = _how_it_ran(c)
        if how:
            lines.append(f"  - {how}")
    return "\n".join(lines) + "\n"


def _how_it_ran(c: CellRuns) -> str:
    """Siamese epochs, the kept epoch and its cold validation loss, wall time per seed."""
    parts = []
    for ep, kept, (v0, vk) in zip(c.siamese_epochs, c.kept_epoch, c.val_cold, strict=False):
        what = "the initial grid" if kept == 0 else "a learned D0"
        if math.isnan(v0) and math.isnan(vk):  # protocol paper: no cold validation pairs
            parts.append(f"{ep} Siamese epochs, kept epoch {kept} ({what}; the smallest "
                         "training loss, the paper's protocol)")
            continue
        parts.append(f"{ep} Siamese epochs, kept epoch {kept} ({what}; cold validation loss "
                     f"{v0:.2f} at the initial D0, {vk:.2f} at the kept one)")
    if c.wall_s:
        per = "run" if c.folds else "seed"
        parts.append(f"wall time per {per} " + ", ".join(f"{w / 60:.0f} min" for w in c.wall_s))
    return "; ".join(parts)


def render_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r[k] is None else round(r[k], 4) if isinstance(r[k], float)
                    else r[k] for k in CSV_COLUMNS})
    return buf.getvalue()


def write_reports(uri: str, out: str | Path, experiment: str = "gwcnn",
                  profile: str | None = None, provenance: str = "") -> list[Path]:
    """``table1.md`` … ``table4.md``, their ``.csv``, and an index ``README.md`` under ``out``.

    Args:
        provenance: markdown lines (command, commit, machine) of the report itself.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = collect(uri, experiment, profile)
    written = []
    index = ["# GWCNN reproduction: tables from the MLflow store", "",
             f"- store: `{uri}`, experiment `{experiment}`"
             + (f", profile `{profile}`" if profile else ""), provenance.rstrip(), "",
             "| table | cells run | seeds | profiles |", "|---|---|---|---|"]
    for t in sorted(TITLES):
        rows = table_rows(t, cells)
        for name, text in ((f"table{t}.md", render_markdown(t, rows, cells)),
                           (f"table{t}.csv", render_csv(rows))):
            (out / name).write_text(text)
            written.append(out / name)
        ours = [r for r in rows if r["cell"]]
        ran = [r for r in ours if r["n_seeds"]]
        seeds = sorted({int(r["n_seeds"]) for r in ran})
        profiles = sorted({r["profile"] for r in ran})
        index.append(f"| [{TITLES[t]}](table{t}.md) ([csv](table{t}.csv)) | "
                     f"{len(ran)} / {len(ours)} | {', '.join(map(str, seeds)) or '–'} | "
                     f"{', '.join(profiles) or '–'} |")
    (out / "README.md").write_text("\n".join(line for line in index if line is not None) + "\n")
    written.append(out / "README.md")
    return written
