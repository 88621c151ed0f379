"""One cell under two (or more) values of one setting, side by side: ``gwcnn-report --compare``.

Used for the choice of the GW products' form (issue 16: exact against factored D, three seeds
of ``split10_distorted`` at ``profile=fast``): the FINISHED runs of the cell are grouped by the
setting's logged value (a key left out of the config is at its dataclass default), and the
table gives each group's accuracy and mAP (mean ± sample std over seeds), the per-seed values,
and, against the first group, the paired difference over the seeds both have with its 95 %
t-interval. A difference whose interval holds 0 and whose size is within the seeds' spread
is "within the seeds' spread".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from gwcnn_repro.report.tables import mean_std
from gwcnn_repro.tracking.context import run_commit

#: Two-sided 95 % Student t quantiles by degrees of freedom (scipy.stats.t.ppf(0.975, df)).
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
        9: 2.262, 10: 2.228}


@dataclass
class Group:
    """The runs of one value of the compared setting, by seed."""

    value: str
    accuracy: dict[int, float] = field(default_factory=dict)
    map: dict[int, float] = field(default_factory=dict)
    wall_s: dict[int, float] = field(default_factory=dict)
    commits: set[str] = field(default_factory=set)


def _default(key: str) -> str:
    """The dataclass default of a dotted config key, as MLflow logs it (``str``)."""
    import dataclasses

    from gwcnn_repro.train.config import CellConfig

    obj = CellConfig()
    for part in key.split("."):
        obj = getattr(obj, part) if dataclasses.is_dataclass(obj) else None
    return str(obj)


def collect_groups(uri: str, cell: str, key: str, experiment: str = "gwcnn",
                   profile: str | None = None) -> list[Group]:
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import KIND_CELL, search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    flt = (f"tags.kind = '{KIND_CELL}' and attributes.status = 'FINISHED' "
           f"and tags.cell = '{cell}'")
    if profile:
        flt += f" and tags.profile = '{profile}'"
    groups: dict[str, Group] = {}
    keys = key.split(",")  # several settings: one group per combination of their values
    defaults = {k: _default(k) for k in keys}
    default = ", ".join(defaults.values())
    for run in sorted(search_all(client, exp.experiment_id, flt), key=lambda r: r.info.end_time):
        value = ", ".join(run.data.params.get(k, defaults[k]) for k in keys)
        g = groups.setdefault(value, Group(value))
        seed = int(run.data.tags["seed"])
        g.accuracy[seed] = run.data.metrics["test_accuracy"]
        g.map[seed] = run.data.metrics["test_map"]
        g.wall_s[seed] = (run.info.end_time - run.info.start_time) / 1000
        g.commits.add(run_commit(run.data.tags))
    return sorted(groups.values(), key=lambda g: (g.value != default, g.value))


def paired_difference(a: dict[int, float], b: dict[int, float]) -> tuple[float, float, int]:
    """Mean of b − a over the seeds both have, the half-width of its 95 % t-interval (nan for
    one seed), and the number of seeds."""
    seeds = sorted(set(a) & set(b))
    d = [b[s] - a[s] for s in seeds]
    if not d:
        return math.nan, math.nan, 0
    m, sd = mean_std(d)
    n = len(d)
    half = T975.get(n - 1, 1.96) * sd / math.sqrt(n) if n > 1 else math.nan
    return m, half, n


def render_comparison(cell: str, key: str, groups: list[Group], provenance: str = "") -> str:
    lines = [f"# `{cell}`: `{key}` compared", "", provenance.rstrip(), "",
             "Accuracy in %, mAP in [0, 1]; mean ± sample std over seeds. Δ: paired over the "
             "seeds both values ran, against the first row, with its 95 % t-interval.", "",
             f"| `{key}` | seeds | accuracy | mAP | per-seed accuracy | per-seed mAP | "
             "Δ accuracy | Δ mAP | wall time per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    base = groups[0] if groups else None
    for g in groups:
        seeds = sorted(g.accuracy)
        am, asd = mean_std([100 * g.accuracy[s] for s in seeds])
        mm, msd = mean_std([g.map[s] for s in seeds])
        per_a = ", ".join(f"{100 * g.accuracy[s]:.1f}" for s in seeds)
        per_m = ", ".join(f"{g.map[s]:.3f}" for s in seeds)
        da = dm = "–"
        if base is not None and g is not base:
            d, h, _ = paired_difference(base.accuracy, g.accuracy)
            da = f"{100 * d:+.1f} ± {100 * h:.1f}"
            d, h, _ = paired_difference(base.map, g.map)
            dm = f"{d:+.3f} ± {h:.3f}"
        wall = ", ".join(f"{g.wall_s[s] / 60:.1f} min" for s in seeds)
        lines.append(f"| `{g.value}` | {seeds} | {am:.1f} ± {asd:.1f} | {mm:.3f} ± {msd:.3f} | "
                     f"{per_a} | {per_m} | {da} | {dm} | {wall} |")
    lines += ["", "Commits: " + ", ".join(sorted({c for g in groups for c in g.commits}))]
    return "\n".join(lines) + "\n"
