"""``gwcnn-report --register [--table N] [--profile P]``: a table's finished cells as registered
model versions.

One registered model per cell, ``gwcnn-<cell>``. Each run the table reports (the runs
:func:`~gwcnn_repro.report.tables.collect` picks: the cell's latest settings, or those of
``--profile``, one run per seed and fold) becomes one version, made from the run's logged model
(``models:/<model id>``, :mod:`gwcnn_repro.tracking.model`) and tagged ``seed``, ``profile``,
``config_hash``, ``table`` (the table asked for, else the cell's first), ``tables`` (all of the
cell's) and ``fold`` where there is one. A run that already has a version under that name is
left as it is, so a rerun adds none; the registering runs under the store's lock, so two at once
do not both add one. Runs without a logged model (the no-map baselines, runs made before the
models were logged) are reported, not registered.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The registered model of cell ``c`` is ``gwcnn-c``.
PREFIX = "gwcnn-"
#: Run tags copied onto each version.
VERSION_TAGS = ("seed", "profile", "config_hash", "settings_hash", "tables", "fold")


@dataclass(frozen=True)
class Registration:
    """What ``--register`` did with one run: ``status`` "registered" (a new ``version``),
    "already" (its existing ``version``) or "no model" (``version`` None)."""

    cell: str
    run_id: str
    name: str
    version: str | None
    status: str


def registered_name(cell: str) -> str:
    return f"{PREFIX}{cell}"


def register_table(uri: str, table: int | None = None, experiment: str = "gwcnn",
                   profile: str | None = None) -> list[Registration]:
    """Register the runs of every cell of ``table`` (None: of every table) that the report
    shows; see the module docstring. Returns one :class:`Registration` per run."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.paper import tables_of_cell
    from gwcnn_repro.report.tables import collect
    from gwcnn_repro.tracking.model import _tracking_uri
    from gwcnn_repro.tracking.store import store_lock

    cells = collect(uri, experiment, profile)
    client = MlflowClient(tracking_uri=uri, registry_uri=uri)
    out = []
    # The registry looks a version's models:/ source up in the global tracking store.
    with store_lock(uri), _tracking_uri(uri):
        for cell in sorted(cells):
            tables = tables_of_cell(cell)
            if table is not None and table not in tables:
                continue
            tag = str(table if table is not None else (tables or ["-"])[0])
            out += [_register_run(client, cell, run_id, tag) for run_id in cells[cell].run_ids]
    return out


def _register_run(client, cell: str, run_id: str, table: str) -> Registration:
    from gwcnn_repro.tracking.model import run_model

    name = registered_name(cell)
    done = client.search_model_versions(f"name = '{name}' and run_id = '{run_id}'")
    if done:
        return Registration(cell, run_id, name, str(done[0].version), "already")
    logged = run_model(client, run_id)
    if logged is None:
        return Registration(cell, run_id, name, None, "no model")
    _ensure_registered_model(client, name, cell)
    run_tags = client.get_run(run_id).data.tags
    tags = {k: run_tags[k] for k in VERSION_TAGS if k in run_tags}
    mv = client.create_model_version(
        name, source=f"models:/{logged.model_id}", run_id=run_id, model_id=logged.model_id,
        tags={**tags, "table": table},
        description=f"run {run_id}, seed {tags.get('seed', '?')}, profile "
                    f"{tags.get('profile', '?')}")
    return Registration(cell, run_id, name, str(mv.version), "registered")


def _ensure_registered_model(client, name: str, cell: str) -> None:
    from mlflow.exceptions import MlflowException

    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, tags={"cell": cell}, description=(
            f"The GWCNN of cell {cell}: the CNN with its D0, feature normaliser and settings, "
            f"one version per seed. Load a version with gwcnn_repro.predict.load_model("
            f"'models:/{name}/<version>'), then predict_mesh(model, 'shape.obj')."))


def render_registrations(regs: list[Registration]) -> str:
    """One line per run: the registered model and version, or why it has none."""
    lines = []
    for r in regs:
        where = f"{r.name} version {r.version}" if r.version else r.name
        lines.append(f"{r.status:10s} {where}  (run {r.run_id})")
    n = sum(r.status == "registered" for r in regs)
    lines.append(f"{n} new version(s), {sum(r.status == 'already' for r in regs)} already "
                 f"registered, {sum(r.status == 'no model' for r in regs)} run(s) without a "
                 "model")
    return "\n".join(lines)
