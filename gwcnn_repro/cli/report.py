"""``gwcnn-report --tracking-uri URI --out DIR``: table1.md … table4.md, .csv and README.md.

``gwcnn-report --compare solver.d_rank --cell split10_distorted --out FILE.md``: one cell under
each value of one setting, side by side (gwcnn_repro/report/compare.py).

``gwcnn-report --profile paper --claims reports/claims.md``: the paper's claims, one per row, with
their 95 % intervals and verdicts, and the compute per table, from the runs of one profile
(gwcnn_repro/report/claims.py); with ``--out DIR`` too, the tables and the claims at once.

``gwcnn-report --progress reports/paper_progress.md``: where each job of the paper-size
campaign (scripts/paper_plan.yaml) stands and what is left, estimated from the runs' own pace
(gwcnn_repro/report/progress.py), with a figure beside it.

``gwcnn-report --scale reports/fast reports --out reports/scale.md``: each cell at two profiles
side by side, from the two report folders' tables (gwcnn_repro/report/scale.py).

``gwcnn-report --register --table 2 --profile fast``: the runs that table reports, one
registered model version each (``gwcnn-<cell>``; a rerun adds none;
gwcnn_repro/report/register.py)."""

from __future__ import annotations

import argparse
import os

# These machines reach no outside service: MLflow's usage telemetry stays off unless the
# user turns it on (MLFLOW_DISABLE_TELEMETRY=false). Set before any job imports mlflow.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")


def _provenance() -> str:
    """The report's own provenance lines: its command, the code's commit, the machine."""
    from pathlib import Path

    from gwcnn_repro.provenance import CODE_PATHS, command_line, git_commit, machine_summary

    commit = git_commit(cwd=Path(__file__).resolve().parents[2], paths=CODE_PATHS)
    return (f"- report made by: `{command_line()}` at commit `{commit}`\n"
            f"- machine: {machine_summary()}\n")


def main(argv: list[str] | None = None) -> int:
    from pathlib import Path

    from gwcnn_repro.report import write_reports

    p = argparse.ArgumentParser(prog="gwcnn-report", description=__doc__)
    p.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI",
                                                            "sqlite:///mlflow.db"),
                   help="MLflow store (default: $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    p.add_argument("--out", default=None,
                   help="output folder of the tables (with --compare: the markdown file)")
    p.add_argument("--claims", default=None, metavar="FILE",
                   help="write the claims report here and its figure beside it (.png); the "
                        "runs of --profile, default: of the profile of the cell run that "
                        "ended last")
    p.add_argument("--scale", nargs=2, default=None, metavar=("SMALL_DIR", "LARGE_DIR"),
                   help="compare the tables of two report folders (e.g. reports/fast reports), "
                        "written to --out FILE")
    p.add_argument("--compare", default=None, metavar="KEY",
                   help="compare the runs of --cell by this setting (e.g. solver.d_rank)")
    p.add_argument("--cell", default=None, help="the cell of --compare")
    p.add_argument("--experiment", default="gwcnn", help="MLflow experiment name")
    p.add_argument("--profile", default=None,
                   help="only runs of this profile (default: each cell's latest settings)")
    p.add_argument("--progress", default=None, metavar="FILE",
                   help="write the campaign's progress here (and FILE's stem .png)")
    p.add_argument("--plan", default=None, metavar="YAML",
                   help="the campaign's plan of --progress (default: scripts/paper_plan.yaml)")
    p.add_argument("--register", action="store_true",
                   help="register the logged models of the reported runs (one registered "
                        "model gwcnn-<cell>, a version per run)")
    p.add_argument("--table", type=int, default=None, choices=(1, 2, 3, 4),
                   help="with --register: only the cells of this table (default: all)")
    args = p.parse_args(argv)
    if args.scale:
        from gwcnn_repro.report.scale import ScaleInputError, write_scale

        if not args.out:
            p.error("--scale needs --out FILE")
        try:
            print(write_scale(*args.scale, args.out, _provenance()))
        except ScaleInputError as e:
            p.error(str(e))
        return 0
    if not (args.out or args.claims or args.register or args.progress):
        p.error("give --out DIR (the tables), --claims FILE, --progress FILE, --register, "
                "or several")
    if args.plan and not args.progress:
        p.error("--plan goes with --progress")
    if args.table is not None and not args.register:
        p.error("--table goes with --register")
    if args.register:
        from gwcnn_repro.report.register import register_table, render_registrations

        print(render_registrations(register_table(args.tracking_uri, args.table,
                                                  args.experiment, args.profile)))
    prov = _provenance()
    if args.compare:
        from gwcnn_repro.report.compare import collect_groups, render_comparison

        if not args.cell or not args.out:
            p.error("--compare needs --cell and --out FILE")
        groups = collect_groups(args.tracking_uri, args.cell, args.compare, args.experiment,
                                args.profile)
        if not groups:
            p.error(f"no FINISHED run of cell {args.cell!r} in {args.tracking_uri}")
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(render_comparison(args.cell, args.compare, groups, prov))
        print(out)
        return 0
    if args.out:
        scale = Path(args.out) / "scale.md"  # gwcnn-report --scale's page, if written there
        see_also = {"the paper's claims, tested: verdicts, intervals, compute used": args.claims,
                    "the campaign's progress and what is left": args.progress,
                    "what scale changes (another profile's tables beside these)":
                        scale if scale.is_file() else None}
        for path in write_reports(args.tracking_uri, args.out, args.experiment, args.profile,
                                  provenance=prov, see_also=see_also):
            print(path)
    if args.claims:
        from gwcnn_repro.report.claims import write_claims

        print(write_claims(args.tracking_uri, args.claims, args.experiment, args.profile,
                           provenance=prov))
    if args.progress:
        from gwcnn_repro.report.progress import PLAN_FILE, PlanError, write_progress

        try:
            print(write_progress(args.tracking_uri, args.progress, args.plan or PLAN_FILE,
                                 args.experiment, provenance=prov))
        except PlanError as e:
            p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
