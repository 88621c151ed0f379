"""Report tables from the MLflow store: the paper's value, ours (mean ± std over seeds), the
difference, and the number of seeds, under the commit and command that made them.

A cell's runs are the FINISHED child runs with its ``cell`` tag, grouped by the data they read
(their ``data.name`` / ``data.dataset`` / ``data.root`` params: :func:`data_group`). The paper's
tables report only the runs on the paper's data (SHREC'11 for Tables 1-3, ModelNet10 / 40 for
Table 4; in the smoke profile their synthetic stand-ins); the runs on any other data (a
``data=folder`` sweep, a synthetic set) get a table of their own per dataset
(:func:`render_dataset`: no paper column, no Δ). When the store holds a cell on one data under
several settings (two profiles, a changed setting), the report uses the settings whose latest
run ended last (or those of ``profile`` when one is given), and the seeds of those.

Runs with a validation split held out of the training split (``data.val_fraction`` > 0: the
trials of a hyper-parameter search, conf/hparams_search/) never enter the paper's tables: they
trained on fewer shapes and their settings were chosen on that split. They form the group
``search:<data>`` with a row per trial (:func:`render_search`), the report's "tuned" runs.

A parent run summarises its sweep's share when the sweep ends (:func:`summarise_parent`).
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from gwcnn_repro.provenance import portable_uris
from gwcnn_repro.report.paper import (
    ROWS,
    TITLES,
    PaperRow,
    cell_data,
    on_paper_data,
    rows_of,
    table_data,
)

CSV_COLUMNS = (
    "table", "row", "method", "cell", "paper_accuracy", "paper_map", "ours_accuracy_mean",
    "ours_accuracy_std", "ours_map_mean", "ours_map_std", "diff_accuracy", "diff_map",
    "n_seeds", "seeds", "profile", "settings_hash", "git_commits", "commands", "folds",
)

#: The data group of the runs on the paper's data (or, in the smoke profile, its stand-ins).
PAPER = ""
#: The prefix of the data group of tuned runs (a validation split: :func:`is_tuned`).
SEARCH = "search:"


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
    #: the data group (:func:`data_group`: :data:`PAPER` or the data's name) and its root
    dataset: str = PAPER
    data_label: str = ""
    data_root: str = "None"
    #: per seed: the validation accuracy and loss at the kept classifier epoch (tuned runs:
    #: what a search scored), if logged
    val_accuracy: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    #: the metric a search optimised (tag ``optimized_metric``), "" outside a search
    optimized_metric: str = ""
    #: the params of the first run (a search's report shows those its trials vary)
    params: dict = field(default_factory=dict)


def is_tuned(params: dict) -> bool:
    """Whether a run held a validation split out of its training split (``data.val_fraction``
    > 0, as every hyper-parameter search's trial does): never a row of the paper's tables."""
    try:
        return float(params.get("data.val_fraction", 0) or 0) > 0
    except ValueError:
        return False


def solver_form(params: dict) -> str:
    """How a run's GW products took D and D0, from its logged ``solver.*`` params (a key left
    out of the config is at its default: dense); a run without a GW map (``model.kind`` not
    gwcnn: the no-map baselines) has none."""
    if params.get("model.kind", "gwcnn") != "gwcnn":
        return "no GW map (the solver settings are not used)"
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


def data_group(cell: str, params: dict, tags: dict) -> str:
    """:data:`PAPER` when a run of ``cell`` read the paper's dataset of the cell's rows (or in
    the smoke profile its synthetic stand-in), else the name of its data
    (:func:`~gwcnn_repro.tracking.inputs.data_label`: ``folder:mymeshes``, ``synthetic-...``)."""
    from gwcnn_repro.tracking.inputs import data_from_params, data_label

    d = data_from_params(params)
    if is_tuned(params):
        return SEARCH + data_label(d)
    want = cell_data(cell)
    if want is not None and d.get("name") == want and on_paper_data(
            want, d.get("dataset"), tags.get("profile")):
        return PAPER
    return data_label(d)


def _finished_runs(client, experiment_id: str, profile: str | None,
                   sweep_group: str | None) -> list:
    from gwcnn_repro.tracking.runs import KIND_CELL, search_all

    flt = f"tags.kind = '{KIND_CELL}' and attributes.status = 'FINISHED'"
    if profile:
        flt += f" and tags.profile = '{profile}'"
    if sweep_group:
        flt += " and tags.sweep_group = '{}'".format(sweep_group.replace("'", "\\'"))
    return [r for r in search_all(client, experiment_id, flt) if "test_accuracy" in r.data.metrics]


def group_runs(client, runs: list) -> dict[str, dict[str, CellRuns]]:
    """Data group (:func:`data_group`) -> cell -> its runs: per cell and data the settings
    whose latest run ended last, the latest run of each (seed, fold). In a search group
    (:data:`SEARCH`) every settings hash is a trial and keeps its own entry,
    ``<cell>.<hash[:8]>`` (a valid MLflow metric prefix)."""
    from gwcnn_repro.tracking.inputs import data_from_params, data_label

    # Replicates of a cell: its seeds, and for ModelNet its cross-validation folds.
    groups: dict[tuple[str, str, str], dict[tuple[int, int], object]] = {}
    for run in runs:
        t = run.data.tags
        key = (data_group(t["cell"], run.data.params, t), t["cell"], t["settings_hash"])
        by_seed = groups.setdefault(key, {})
        seed = (int(t["seed"]), int(t.get("fold", -1)))
        if seed not in by_seed or run.info.end_time > by_seed[seed].info.end_time:
            by_seed[seed] = run
    parent_commands: dict[str, str] = {}
    out: dict[str, dict[str, CellRuns]] = {}
    for (data, cell, sh), by_seed in groups.items():
        cr = _cell_runs(client, cell, sh, [by_seed[s] for s in sorted(by_seed)],
                        parent_commands)
        cr.dataset = data
        cr.data_label = data or data_label(data_from_params(by_seed[min(by_seed)].data.params))
        cells = out.setdefault(data, {})
        if data.startswith(SEARCH):
            cells[f"{cell}.{sh[:8]}"] = cr
        elif cell not in cells or cr.last_end > cells[cell].last_end:
            cells[cell] = cr
    return out


def sweep_covers(command: str, cell: str) -> bool:
    """Whether a parent's ``command`` is a sweep that ran ``cell``: a multirun (``-m``) whose
    ``cell=`` override, if any, lists it. A parent is shared by every later call with its
    sweep group, so its command may be another call's (a single run of another cell, say);
    then the job's own command is the one that made it."""
    words = command.split()
    if "-m" not in words and "--multirun" not in words:
        return False
    cells = [w.split("=", 1)[1] for w in words if w.startswith("cell=")]
    return not cells or any(cell in c.split(",") for c in cells)


def _cell_runs(client, cell: str, sh: str, runs: list, parent_commands: dict[str, str]
               ) -> CellRuns:
    """The CellRuns of one cell's replicates (``parent_commands``: a cache of parents' tags)."""
    from gwcnn_repro.tracking.context import run_commit
    from gwcnn_repro.tracking.usage import run_wall_s

    cr = CellRuns(cell, sh, runs[0].data.tags.get("profile", "?"),
                  data_root=runs[0].data.params.get("data.root", "None"))
    for run in runs:
        t, m, par = run.data.tags, run.data.metrics, run.data.params
        cr.seeds.append(int(t["seed"]))
        if "fold" in t:
            cr.folds.append(int(t["fold"]))
        cr.accuracy.append(m["test_accuracy"])
        cr.map.append(m["test_map"])
        cr.run_ids.append(run.info.run_id)
        if "val_accuracy" in m:
            cr.val_accuracy.append(m["val_accuracy"])
        if "val_loss" in m:
            cr.val_loss.append(m["val_loss"])
        cr.optimized_metric = cr.optimized_metric or t.get("optimized_metric", "")
        if not cr.params:
            cr.params = dict(par)
        if "siamese_best_epoch" in m:
            cr.siamese_epochs.append(int(par.get("metric_learning.epochs", -1)))
            cr.kept_epoch.append(int(m["siamese_best_epoch"]))
            cr.val_cold.append((m.get("siamese_val_cold_initial", math.nan),
                                m.get("siamese_val_cold_best", math.nan)))
        form = solver_form(par)
        if form not in cr.solver_forms:
            cr.solver_forms.append(form)
        wall = run_wall_s(m, run.info.start_time, run.info.end_time)
        if wall is not None:
            cr.wall_s.append(wall)
        cr.last_end = max(cr.last_end, run.info.end_time or 0)
        commit = run_commit(t)
        if commit != "?" and commit not in cr.git_commits:
            cr.git_commits.append(commit)
        pid = t.get("mlflow.parentRunId")
        if pid and pid not in parent_commands:
            try:
                parent_commands[pid] = client.get_run(pid).data.tags.get("command", "")
            except Exception:  # a deleted parent: fall back to the job's own command
                parent_commands[pid] = ""
        parent_cmd = parent_commands.get(pid, "") if pid else ""
        cmd = parent_cmd if sweep_covers(parent_cmd, cell) else t.get("command", "") or parent_cmd
        if cmd and cmd not in cr.commands:
            cr.commands.append(cmd)
    cr.commands = sweep_commands(cr.commands)
    return cr


def sweep_commands(commands: list[str]) -> list[str]:
    """:func:`merge_seed_commands` over the seeds, then over the ModelNet folds."""
    return merge_seed_commands(merge_seed_commands(commands, "seed"), "data.fold")


def merge_seed_commands(commands: list[str], key: str = "seed") -> list[str]:
    """Commands that differ only in their ``<key>=`` value (``seed``, or ``data.fold``), as one
    sweep over those values: ``gwcnn-run cell=a seed=0`` and ``... seed=1`` become
    ``gwcnn-run -m cell=a seed=0,1`` (what reruns them all). Others, and a lone command, stay
    as they are, in their order."""
    groups: dict[tuple, list[tuple[int, str]]] = {}
    for i, cmd in enumerate(commands):
        words = cmd.split()
        at = [j for j, w in enumerate(words) if w.startswith(f"{key}=")]
        if len(at) != 1 or "gwcnn-run" not in words:
            groups[(cmd,)] = [(i, "")]
            continue
        shape = tuple(w if j != at[0] else f"{key}=*" for j, w in enumerate(words))
        groups.setdefault(shape, []).append((i, words[at[0]].split("=", 1)[1]))
    out = []
    for shape, members in groups.items():
        if len(members) == 1:
            out.append((members[0][0], commands[members[0][0]]))
            continue
        values = sorted({v for _, vs in members for v in vs.split(",")},
                        key=lambda v: (not v.isdigit(), int(v) if v.isdigit() else 0, v))
        words = [f"{key}={','.join(values)}" if w == f"{key}=*" else w for w in shape]
        if "-m" not in words and "--multirun" not in words:
            words.insert(words.index("gwcnn-run") + 1, "-m")
        out.append((members[0][0], " ".join(words)))
    return [cmd for _, cmd in sorted(out)]


def collect_all(uri: str, experiment: str = "gwcnn", profile: str | None = None,
                sweep_group: str | None = None) -> dict[str, dict[str, CellRuns]]:
    """Data group -> cell -> its runs, from the FINISHED child runs of the store (of one sweep
    with ``sweep_group``); :data:`PAPER` holds the runs the paper's tables report."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return {}
    return group_runs(client, _finished_runs(client, exp.experiment_id, profile, sweep_group))


def collect(uri: str, experiment: str = "gwcnn", profile: str | None = None,
            sweep_group: str | None = None) -> dict[str, CellRuns]:
    """Cell name -> its runs on the paper's data (what the paper's tables report)."""
    return collect_all(uri, experiment, profile, sweep_group).get(PAPER, {})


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
        commands=" | ".join(portable_uris(c) for c in cr.commands),
    )
    return r


def _ours(r: dict, pending: Mapping[str, list[str]] | None = None
          ) -> tuple[str, str, str, str, str]:
    if not r["cell"]:  # a method the paper reports and we do not rerun
        return "", "", "", "", ""
    if not r["n_seeds"]:
        what = "in progress" if pending and pending.get(r["cell"]) else "not run"
        return what, what, "–", "–", "0"
    one = r["n_seeds"] == 1  # no spread from one seed
    acc = f"{r['ours_accuracy_mean']:.1f} ± " + ("–" if one else f"{r['ours_accuracy_std']:.1f}")
    mp = f"{r['ours_map_mean']:.2f} ± " + ("–" if one else f"{r['ours_map_std']:.2f}")
    da = "–" if r["diff_accuracy"] is None else f"{r['diff_accuracy']:+.1f}"
    dm = "–" if r["diff_map"] is None else f"{r['diff_map']:+.2f}"
    if r.get("folds"):  # ModelNet: one run per cross-validation fold
        n_folds = len(r["folds"].split())
        return acc, mp, da, dm, f"{n_folds} fold{'s' if n_folds > 1 else ''}"
    return acc, mp, da, dm, str(r["n_seeds"])


def render_markdown(table: int, rows: list[dict], cells: dict[str, CellRuns],
                    pending: Mapping[str, list[str]] | None = None) -> str:
    """Table ``table`` in markdown. ``pending``: cell -> its runs started and not finished
    (:func:`gwcnn_repro.report.progress.unfinished_runs`): such a cell with no finished run
    reads "in progress", and a section lists where each of those runs is."""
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
        acc, mp, da, dm, n = _ours(r, pending)
        method = f"**{r['method']}** (`{r['cell']}`)" if r["cell"] else r["method"]
        lines.append(
            f"| {r['row']} | {method} | {_paper(r['paper_accuracy'], 'acc')} | "
            f"{_paper(r['paper_map'], 'map')} | {acc} | {mp} | {da} | {dm} | {n} |"
        )
    started = [(c, pending[c]) for c in dict.fromkeys(r["cell"] for r in rows if r["cell"])
               if pending and pending.get(c)]
    if started:
        lines += ["", "## Not finished yet", "",
                  "Runs started and not finished (not in the figures above), as the store has "
                  "them when this report was made:", ""]
        lines += [f"- `{c}`: " + "; ".join(what) for c, what in started]
    lines += ["", "## Made by", ""]
    if not used:
        lines.append("- no finished run of this table's cells in the store")
    lines += _made_by(used)
    return "\n".join(lines) + "\n"


def _made_by(used: list[CellRuns]) -> list[str]:
    """The provenance lines of the cells' runs: profile, seeds, hash, commit, command."""
    lines = []
    for c in used:
        folds = f", folds {c.folds}" if c.folds else ""
        seeds = sorted(set(c.seeds))  # one per run: a seed repeats over the folds
        lines.append(f"- `{c.cell}`: profile `{c.profile}`, seeds {seeds}{folds}, settings hash "
                     f"`{c.settings_hash}`, commit {', '.join(f'`{g}`' for g in c.git_commits)}")
        if c.solver_forms:
            lines.append(f"  - solver: {'; '.join(c.solver_forms)}")
        for cmd in c.commands:
            lines.append(f"  - command: `{portable_uris(cmd)}`")
        how = _how_it_ran(c)
        if how:
            lines.append(f"  - {how}")
    return lines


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
        parts.append(f"wall time per {per} " + ", ".join(duration(w) for w in c.wall_s))
    return "; ".join(parts)


def duration(seconds: float) -> str:
    """``"25 s"`` under a minute (a cached baseline seed), else whole minutes (``"98 min"``):
    a run of 25 s is not "0 min"."""
    return f"{seconds:.0f} s" if seconds < 59.5 else f"{seconds / 60:.0f} min"


def render_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r[k] is None else round(r[k], 4) if isinstance(r[k], float)
                    else r[k] for k in CSV_COLUMNS})
    return buf.getvalue()


# --- runs on other data ------------------------------------------------------------------------

#: The suffix of our no-map baseline cells (``split10_baseline``, ``modelnet10_baseline``).
BASELINE = "_baseline"


def dataset_file(label: str) -> str:
    """The report file of one dataset's table (``folder:mymeshes``:
    ``dataset_folder_mymeshes.md``)."""
    return "dataset_" + re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") + ".md"


def no_map_cell(cell: str, cells: dict[str, CellRuns]) -> str | None:
    """The no-map baseline that ran beside ``cell`` on the same data: ``<prefix>_baseline``
    (split10_distorted -> split10_baseline, modelnet10 -> modelnet10_baseline), else the only
    baseline of ``cells``."""
    if cell.endswith(BASELINE):
        return None
    own = cell.split("_")[0] + BASELINE
    if own in cells:
        return own
    baselines = [c for c in cells if c.endswith(BASELINE)]
    return baselines[0] if len(baselines) == 1 else None


def _spread(values: list[float], scale: float, digits: int) -> str:
    """``mean ± std`` (``± –`` for one value)."""
    m, sd = mean_std([scale * v for v in values])
    return f"{m:.{digits}f} ± " + ("–" if len(values) == 1 else f"{sd:.{digits}f}")


def _replicates(c: CellRuns) -> str:
    n = len(c.folds)
    return f"{n} fold{'s' if n > 1 else ''}" if n else str(len(c.seeds))


def render_dataset(cells: dict[str, CellRuns]) -> str:
    """The table of one dataset that is not the paper's: a row per cell (mean ± std over
    seeds), the no-map baseline beside it where it ran, and no paper column."""
    first = next(iter(cells.values()))
    label = first.data_label
    if label.startswith(SEARCH):
        return render_search(cells)
    order = {r.cell: i for i, r in enumerate(ROWS)}
    beside = {no_map_cell(c, cells) for c in cells} - {None}
    rows = sorted((c for c in cells if c not in beside), key=lambda c: (order.get(c, 99), c))
    root = "" if first.data_root in ("None", "null", "") else f" (root `{first.data_root}`)"
    lines = [f"# Our runs on `{label}`", "",
             f"Not the paper's data{root}: no paper number and no Δ stands beside these runs. "
             "Accuracy in %, mAP in [0, 1], mean ± sample std over seeds, or over the "
             "cross-validation folds where the column says folds (– for one run). No map: our "
             "baseline without any GW map (histograms + logistic regression) on the same data, "
             "where it ran.", "",
             "| cell | acc. | mAP | seeds | no map | no map acc. | no map mAP |",
             "|---|---|---|---|---|---|---|"]
    for cell in rows:
        c, base = cells[cell], no_map_cell(cell, cells)
        b = cells[base] if base else None
        lines.append(f"| `{cell}` | {_spread(c.accuracy, 100, 1)} | {_spread(c.map, 1, 2)} | "
                     f"{_replicates(c)} | " + (f"`{base}` | {_spread(b.accuracy, 100, 1)} | "
                                               f"{_spread(b.map, 1, 2)} |" if b else "– | – | – |"))
    lines += ["", "## Made by", "", *_made_by([cells[c] for c in sorted(cells)])]
    return "\n".join(lines) + "\n"


#: params a search's trials differ in that are not what it searched (bookkeeping)
_NOT_SEARCHED = ("seed", "paths.", "tracking.", "hydra.", "data.root")


def render_search(cells: dict[str, CellRuns]) -> str:
    """The tuned runs on one dataset (a :data:`SEARCH` group): a row per trial, best score
    first (the lowest ``val_loss`` where the trials were scored by it, else the highest
    validation accuracy), with the params its trials vary, the validation figures it was
    chosen on and its test accuracy / mAP (which the search never saw)."""
    first = next(iter(cells.values()))
    label = first.data_label.removeprefix(SEARCH)
    keys = sorted({k for c in cells.values() for k in c.params}
                  - {k for k in first.params if k.startswith(_NOT_SEARCHED)})
    varied = [k for k in keys if len({c.params.get(k) for c in cells.values()}) > 1]
    fractions = sorted({c.params.get("data.val_fraction", "?") for c in cells.values()})
    by_loss = any(c.optimized_metric == "val_loss" for c in cells.values())

    def score(c: CellRuns) -> float:  # lower is better
        if by_loss:
            return min(c.val_loss) if c.val_loss else math.inf
        return -max(c.val_accuracy) if c.val_accuracy else math.inf

    def fmt(values: list[float], scale: float, digits: int) -> str:
        return f"{scale * values[0]:.{digits}f}" if values else "–"

    def param(c: CellRuns, k: str) -> str:  # 3 significant digits for a number
        v = c.params.get(k, "–")
        try:
            return f"{float(v):.3g}" if "." in v or "e" in v else v
        except ValueError:
            return v

    trials = sorted(cells.items(), key=lambda kv: (score(kv[1]), kv[0]))
    metric = "validation loss (`val_loss`)" if by_loss else "validation accuracy"
    lines = [f"# Tuned runs on `{label}`: hyper-parameter search trials", "",
             "Each run trained on the training split minus a stratified validation share "
             f"(`data.val_fraction` = {', '.join(fractions)}); the classifier epoch (the first "
             "of best validation accuracy) and the search's choice were made on that share. "
             "The test split never entered the search; its accuracy is shown for reading "
             "only. These runs are not in the paper's tables. Accuracy in %, mAP in [0, 1]; "
             f"best {metric} first.", "",
             "| cell | " + " | ".join(f"`{k}`" for k in varied)
             + " | val loss | val acc. | test acc. | test mAP | run |",
             "|---|" + "---|" * len(varied) + "---|---|---|---|---|"]
    for i, (_, c) in enumerate(trials):
        best = " (best)" if i == 0 and math.isfinite(score(c)) else ""
        lines.append(f"| `{c.cell}`{best} | " + " | ".join(param(c, k) for k in varied)
                     + f" | {fmt(c.val_loss, 1, 3)} | {fmt(c.val_accuracy, 100, 1)} | "
                     f"{_spread(c.accuracy, 100, 1)} | {_spread(c.map, 1, 2)} | "
                     f"`{c.run_ids[0][:8]}` |")
    made = _made_by([trials[0][1]])  # the trials differ only in the searched params
    lines += ["", "## Made by", "", f"{len(trials)} trials, one settings hash each; the best:",
              *made]
    others = sorted({cmd for _, c in trials for cmd in c.commands} - set(trials[0][1].commands))
    lines += [f"- also by: `{cmd}`" for cmd in others]
    return "\n".join(lines) + "\n"


# --- a parent run's summary ---------------------------------------------------------------------


def parent_tags(key: str, data: dict, profile: str, group: str) -> dict[str, str]:
    """The name, ``dataset`` and description of the parent of table (or sweep) ``key`` whose
    cells read ``data`` (the sweep's ``data`` settings as a dict)."""
    from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME, MLFLOW_RUN_NOTE

    from gwcnn_repro.tracking.inputs import data_label
    from gwcnn_repro.tracking.runs import parent_run_name

    table = int(key) if key.isdigit() and int(key) in TITLES else None
    paper = on_paper_data(data.get("name"), data.get("dataset"), profile)
    dataset = data_label(data)
    if paper and table:
        dataset = table_data(table) + (" (synthetic stand-ins)"
                                       if data.get("dataset") == "synthetic" else "")
    return {MLFLOW_RUN_NAME: parent_run_name(key, profile, group, None if paper else dataset),
            "dataset": dataset, MLFLOW_RUN_NOTE: parent_note(table, dataset, paper, profile)}


def parent_note(table: int | None, dataset: str, paper: bool, profile: str) -> str:
    """A parent's description: the paper's numbers for its table's cells (only when its runs
    read the paper's data), and where its own numbers go when the sweep ends."""
    ours = ("When the sweep ends, this run logs each cell's `<cell>/test_accuracy_mean`, "
            "`_std`, `<cell>/test_map_mean`, `_std` and `<cell>/n_runs` (accuracy as a "
            "fraction), and its report table under `report/`.")
    if table is None:
        return f"Sweep on `{dataset}`, profile `{profile}`. {ours}"
    if not paper:
        return (f"Table {table}'s cells on `{dataset}`, profile `{profile}`: not the paper's "
                f"data ({table_data(table)}), so no paper number is compared. {ours}")
    lines = [f"**{TITLES[table]}**, profile `{profile}`, data `{dataset}`.", "",
             "The paper's numbers for this table's cells (accuracy %, mAP):", "",
             "| row | method | cell | paper acc. | paper mAP |", "|---|---|---|---|---|"]
    for r in rows_of(table):
        lines.append(f"| {r.label} | {r.method} | `{r.cell}` | {_paper(r.gwcnn[0], 'acc')} | "
                     f"{_paper(r.gwcnn[1], 'map')} |")
    return "\n".join([*lines, "", ours])


def parent_metrics(groups: dict[str, dict[str, CellRuns]]) -> dict[str, float]:
    """``<cell>/test_accuracy_mean`` and ``_std``, ``<cell>/test_map_mean`` and ``_std`` (sample
    std over seeds or folds), ``<cell>/n_runs``; a cell that ran on two data groups is
    prefixed by its data's name beyond the first."""
    out: dict[str, float] = {}
    for cells in groups.values():
        for cell, c in cells.items():
            name = cell if f"{cell}/n_runs" not in out else f"{c.data_label}/{cell}"
            for metric, values in (("test_accuracy", c.accuracy), ("test_map", c.map)):
                m, sd = mean_std(values)
                out[f"{name}/{metric}_mean"], out[f"{name}/{metric}_std"] = m, sd
            out[f"{name}/n_runs"] = float(len(c.run_ids))
    return out


def summarise_parent(client, parent) -> None:
    """What a parent logs as its sweep ends (the ``summarise`` of
    :func:`~gwcnn_repro.tracking.runs.close_parents`): :func:`parent_metrics` of the sweep's
    FINISHED runs of its table's cells (every cell run of the sweep for a parent without a
    table), and the report of those runs: ``report/table<t>.md`` for the runs on the paper's
    data, ``report/dataset_<name>.md`` for any other data."""
    import time

    from mlflow.entities import Metric

    t = parent.data.tags
    key, group = t.get("table", ""), t.get("sweep_group", "")
    runs = _finished_runs(client, parent.info.experiment_id, None, group)
    if key.isdigit():
        runs = [r for r in runs if key in r.data.tags.get("tables", "").split(",")]
    groups = group_runs(client, runs)
    now = int(time.time() * 1000)
    have = parent.data.metrics
    metrics = [Metric(k, v, now, 0) for k, v in parent_metrics(groups).items()
               if have.get(k) != v]  # a reopened parent logs only what changed
    if metrics:
        client.log_batch(parent.info.run_id, metrics=metrics)
    for data, cells in groups.items():
        if data == PAPER and key.isdigit() and int(key) in TITLES:
            table = int(key)
            text, name = render_markdown(table, table_rows(table, cells), cells), f"table{key}.md"
        else:
            text, name = render_dataset(cells), dataset_file(next(iter(cells.values())).data_label)
        client.log_text(parent.info.run_id, text, f"report/{name}")


def write_reports(uri: str, out: str | Path, experiment: str = "gwcnn",
                  profile: str | None = None, provenance: str = "",
                  see_also: Mapping[str, str | Path | None] | None = None) -> list[Path]:
    """``table1.md`` … ``table4.md`` and their ``.csv`` (the runs on the paper's data), a
    ``dataset_<name>.md`` per other dataset (:func:`render_dataset`), and an index
    ``README.md`` under ``out``.

    Args:
        provenance: markdown lines (command, commit, machine) of the report itself.
        see_also: link text -> path (None: left out) of the reports written beside the
            tables (the claims, the progress page), linked from the index.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = collect_all(uri, experiment, profile)
    cells = groups.get(PAPER, {})
    pending = None
    if profile:  # the runs of one profile: say which of its cells are under way
        from gwcnn_repro.report.progress import unfinished_runs

        pending = unfinished_runs(uri, profile, experiment)
    written = []
    index = ["# GWCNN reproduction: tables from the MLflow store", "",
             f"- store: `{portable_uris(uri)}`, experiment `{experiment}`"
             + (f", profile `{profile}`" if profile else ""), provenance.rstrip(), "",
             "| table | cells run | seeds | profiles |", "|---|---|---|---|"]
    for t in sorted(TITLES):
        rows = table_rows(t, cells)
        for name, text in ((f"table{t}.md", render_markdown(t, rows, cells, pending)),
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
    others = {data: c for data, c in sorted(groups.items()) if data != PAPER}
    if others:
        index += ["", "Runs on other data than the paper's (no paper numbers beside them):", "",
                  "| data | cells run | seeds | profiles |", "|---|---|---|---|"]
    for data, dcells in others.items():
        name = dataset_file(data)
        (out / name).write_text(render_dataset(dcells))
        written.append(out / name)
        seeds = sorted({len(c.run_ids) for c in dcells.values()})
        profiles = sorted({c.profile for c in dcells.values()})
        index.append(f"| [{data}]({name}) | {len(dcells)} | {', '.join(map(str, seeds))} | "
                     f"{', '.join(profiles)} |")
    links = [(text, Path(os.path.relpath(Path(path).resolve(), out.resolve())).as_posix())
             for text, path in (see_also or {}).items() if path]
    if links:
        index += ["", "See also:", ""] + [f"- [{text}]({rel})" for text, rel in links]
    (out / "README.md").write_text("\n".join(line for line in index if line is not None) + "\n")
    written.append(out / "README.md")
    return written
