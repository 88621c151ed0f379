#!/usr/bin/env python
"""Benchmark: prepare all SHREC'11 meshes cold into a fresh cache, then again from the cache.

Goals (2 cores): cold pass <= 3 min, cache-hit pass <= 5 s, for 600 meshes at N = 1000,
geodesic D, GC/CF/WKS descriptors, 2 workers.

Usage::

    GWCNN_DATA=../shared/data gwcnn-bench preprocess
    gwcnn-bench preprocess --limit 20 --n-points 200 --report /tmp/bench.md  # quick

Prints a table and writes a markdown report (default ``reports/preprocess_benchmark.md``) whose
numbers all come from the run.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from gwcnn_repro import __version__
from gwcnn_repro.bench._report import commit_of, machine_facts
from gwcnn_repro.data import index_shrec, preprocess_dataset
from gwcnn_repro.data.cache import code_version
from gwcnn_repro.settings import data_root

GOAL_COLD_S = 180.0
GOAL_HIT_S = 5.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", default=None, help="shrec_16 folder (default $GWCNN_DATA/shrec_16)")
    p.add_argument("--n-points", type=int, default=1000)
    p.add_argument("--distance", default="geodesic", choices=("geodesic", "euclidean"))
    p.add_argument("--features", default="gc,cf,wks", help="comma-separated descriptor names")
    p.add_argument("--n-jobs", type=int, default=2)
    p.add_argument("--limit", type=int, default=None, help="only the first N meshes (quick runs)")
    p.add_argument("--report", default="reports/preprocess_benchmark.md")
    p.add_argument("--keep-cache", action="store_true", help="do not delete the temporary cache")


def _maxrss_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # Linux reports KiB


def _shutdown_workers() -> None:
    """Stop joblib's reusable worker pool, so that the workers count in RUSAGE_CHILDREN."""
    from joblib.externals.loky import get_reusable_executor

    get_reusable_executor().shutdown(wait=True)


def _dir_size_mib(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*.npz")) / 1024 ** 2


_PATHS = ("gwcnn_repro/data", "gwcnn_repro/geometry", "gwcnn_repro/bench/preprocess.py")


def add_parser(sub) -> None:
    p = sub.add_parser("preprocess", help="SHREC'11 cold into a fresh cache, then from it")
    add_arguments(p)
    p.set_defaults(run=run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    from gwcnn_repro.geometry import GEOMETRY_VERSION

    root = Path(args.root) if args.root else data_root() / "shrec_16"
    records = index_shrec(root)
    if args.limit is not None:
        records = records[: args.limit]
    features = tuple(f for f in args.features.split(",") if f)
    machine = machine_facts()
    cache_dir = Path(tempfile.mkdtemp(prefix="gwcnn-bench-cache-"))
    kw = {
        "n_points": args.n_points, "distance": args.distance, "features": features,
        "n_jobs": args.n_jobs, "cache_dir": str(cache_dir), "progress": True,
    }
    try:
        t0 = time.perf_counter()
        cold = preprocess_dataset(records, **kw)
        t_cold = time.perf_counter() - t0
        n_cold, n_skipped, hits_cold = len(cold), len(cold.skipped), cold.n_cache_hits
        skipped = [f"{s.path}: {s.reason}" for s in cold.skipped]
        del cold
        _shutdown_workers()
        rss_self_cold = _maxrss_mib(resource.RUSAGE_SELF)
        rss_child = _maxrss_mib(resource.RUSAGE_CHILDREN)
        cache_mib = _dir_size_mib(cache_dir)

        t0 = time.perf_counter()
        hit = preprocess_dataset(records, **kw)
        t_hit = time.perf_counter() - t0
        n_hit, hits = len(hit), hit.n_cache_hits
        d_dtype = str(hit.shapes[0].D.dtype) if hit.shapes else "-"
        del hit
        rss_self = _maxrss_mib(resource.RUSAGE_SELF)
    finally:
        if not args.keep_cache:
            shutil.rmtree(cache_dir, ignore_errors=True)

    rows = [
        ("meshes", f"{len(records)} from {root}"),
        ("settings", f"N={args.n_points}, {args.distance}, features={','.join(features)}, "
                     f"n_jobs={args.n_jobs}"),
        ("cold pass: wall time", f"{t_cold:.1f} s ({t_cold / max(len(records), 1):.3f} s/mesh; "
                                 f"goal <= {GOAL_COLD_S:.0f} s)"),
        ("cold pass: prepared / skipped / hits", f"{n_cold} / {n_skipped} / {hits_cold}"),
        ("peak RSS, main process (cold pass)", f"{rss_self_cold:.0f} MiB"),
        ("peak RSS, largest worker", f"{rss_child:.0f} MiB"),
        ("peak RSS, self + children (getrusage)", f"{rss_self_cold + rss_child:.0f} MiB"),
        ("cache on disk", f"{cache_mib:.0f} MiB ({args.n_points}x{args.n_points} {d_dtype} D)"),
        ("cache-hit pass: wall time", f"{t_hit:.2f} s (goal <= {GOAL_HIT_S:.0f} s)"),
        ("cache-hit pass: shapes / hits", f"{n_hit} / {hits}"),
        ("peak RSS, main process (whole run)", f"{rss_self:.0f} MiB"),
    ]
    width = max(len(k) for k, _ in rows)
    print()
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    if skipped:
        print("skipped:", *skipped, sep="\n  ")

    from gwcnn_repro.provenance import command_line

    command = command_line()
    lines = [
        "# Preprocessing benchmark (SHREC'11)",
        "",
        "Generated by `gwcnn-bench preprocess`; every number below comes from the run.",
        "",
        f"- command: `GWCNN_DATA={os.environ.get('GWCNN_DATA', '')} {command}`",
        f"- git commit: `{commit_of(_PATHS)}`",
        f"- gwcnn_repro {__version__}, GEOMETRY_VERSION {GEOMETRY_VERSION}, cache code version "
        f"`{code_version()}`",
        *[f"- {k}: {v}" for k, v in machine.items()],
        "",
        "| measure | value |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in rows],
        "",
        "Peak RSS is `resource.getrusage(...).ru_maxrss`: for children it is the largest single",
        "worker (the pool is shut down before reading it), so the sum is a lower bound of the",
        "total. The cache-hit pass hashes every mesh file (sha256) and loads every entry in this",
        "process, checking it as `gwcnn_repro/data/cache.py` does: the manifest member by its zip",
        "CRC-32, then every other member against the manifest's dtype, shape and 64-bit word-sum",
        "checksum (`_fast_checksum`), not by a CRC-32 of its own. The machine is shared: see the",
        "load average above.",
    ]
    if skipped:
        lines += ["", "Skipped meshes:", "", *[f"- {s}" for s in skipped]]
    report = Path(args.report)
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(lines) + "\n")
    print(f"\nreport written to {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
