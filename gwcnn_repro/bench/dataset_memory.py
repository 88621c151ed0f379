#!/usr/bin/env python
"""Benchmark: peak RSS and load time of a pass over SHREC'11 through the lazy ``ShapeDataset``.

Goal: a pass over all 600 shapes at N = 1000 (geodesic D, GC/CF/WKS) through
``DataLoader(batch_size=16, collate_fn=collate_shapes)`` peaks at <= 1.5 GB RSS. Holding every
shape instead (``preprocess_dataset``) takes 600 x 8 MB of float64 D alone.

Steps: (a) ``prepare_lazy_dataset`` fills (or reuses) the cache with ``n_jobs`` workers; (b) a fresh
interpreter per DataLoader setting fits the normaliser by streaming the training features, then
reads every shape once, timing each ``__getitem__`` and reading its own peak RSS; (c) a markdown
report with the command, the git commit and the machine.

Usage::

    GWCNN_DATA=../shared/data GWCNN_CACHE=.cache/gwcnn gwcnn-bench dataset-memory
    gwcnn-bench dataset-memory --limit 20 --n-points 200 --report /tmp/mem.md  # quick
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gwcnn_repro import __version__
from gwcnn_repro.bench._report import commit_of, machine_facts
from gwcnn_repro.data import index_shrec, prepare_lazy_dataset
from gwcnn_repro.data.records import ShapeRecord
from gwcnn_repro.settings import cache_root, data_root

GOAL_RSS_MIB = 1.5 * 1000**3 / 2**20  # 1.5 GB
_PATHS = ("gwcnn_repro/data", "gwcnn_repro/geometry", "gwcnn_repro/bench/dataset_memory.py")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", default=None, help="shrec_16 folder (default $GWCNN_DATA/shrec_16)")
    p.add_argument("--n-points", type=int, default=1000)
    p.add_argument("--distance", default="geodesic", choices=("geodesic", "euclidean"))
    p.add_argument("--features", default="gc,cf,wks", help="comma-separated descriptor names")
    p.add_argument("--n-jobs", type=int, default=2, help="preprocessing workers")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--num-workers", default="0,2",
                   help="comma-separated DataLoader num_workers; one fresh process each")
    p.add_argument("--limit", type=int, default=None, help="only the first N meshes (quick runs)")
    p.add_argument("--cache-dir", default=None, help="default $GWCNN_CACHE/shapes")
    p.add_argument("--report", default="reports/dataset_memory.md")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)  # internal: the pass


def _rss_mib() -> dict[str, float]:
    """Current (VmRSS) and peak (VmHWM, ru_maxrss) resident memory of this process, MiB."""
    out = {"maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line.split(":")[0]] = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out


def _child(spec_path: str) -> int:
    """The measured pass (a fresh interpreter): normaliser fit, then one read of every shape."""
    spec = json.loads(Path(spec_path).read_text())
    import torch
    from torch.utils.data import DataLoader

    from gwcnn_repro.data import ShapeDataset, collate_shapes

    class TimedDataset(ShapeDataset):
        """Records each ``__getitem__``'s wall time (in the process that loads: workers too)."""

        def __getitem__(self, i):
            t0 = time.perf_counter()
            item = super().__getitem__(i)
            self.times.append(time.perf_counter() - t0)
            return item

    torch.set_num_threads(1)
    records = [ShapeRecord(**r) for r in spec["records"]]
    ds = TimedDataset(records, spec["keys"], cache_dir=spec["cache_dir"])
    ds.times = []
    rss_start = _rss_mib()
    t0 = time.perf_counter()
    norm = ds.fit_normalizer("train")
    t_fit = time.perf_counter() - t0
    n_train = sum(r.split == "train" for r in records)
    ds = ds.with_normalizer(norm)
    ds.times = []
    nw = spec["num_workers"]
    loader = DataLoader(
        ds, batch_size=spec["batch_size"], shuffle=True, collate_fn=collate_shapes,
        num_workers=nw, generator=torch.Generator().manual_seed(0),
    )
    n_seen, n_max, checksum = 0, 0, 0.0
    t0 = time.perf_counter()
    for batch in loader:
        n_seen += len(batch)
        n_max = max(n_max, batch.D.shape[1])
        checksum += float(batch.features.sum())  # touch the batch, as a consumer would
    t_pass = time.perf_counter() - t0
    times = np.asarray(ds.times)  # empty with workers: they time in their own copies
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    out = {
        "num_workers": nw,
        "n_shapes": n_seen,
        "n_max": n_max,
        "dtype": str(batch.D.dtype),
        "rss_after_imports": rss_start,
        "rss_end": _rss_mib(),
        "children_maxrss": children,
        "t_fit": t_fit,
        "n_train": n_train,
        "t_pass": t_pass,
        "load_ms": None if times.size == 0 else {
            "mean": 1e3 * float(times.mean()), "median": 1e3 * float(np.median(times)),
            "p95": 1e3 * float(np.percentile(times, 95)), "max": 1e3 * float(times.max()),
        },
    }
    print("RESULT " + json.dumps(out))
    return 0


def _run_child(spec: dict) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(spec, f)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "gwcnn_repro.bench.dataset_memory", "--child", f.name],
            capture_output=True, text=True, check=False,
        )
    finally:
        os.unlink(f.name)
    if proc.returncode != 0:
        raise RuntimeError(f"the measured pass failed:\n{proc.stderr[-4000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def add_parser(sub) -> None:
    p = sub.add_parser('dataset-memory', help="memory of a lazy pass over SHREC'11")
    add_arguments(p)
    p.set_defaults(run=run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    if args.child:
        return _child(args.child)
    from gwcnn_repro.data.cache import code_version

    root = Path(args.root) if args.root else data_root() / "shrec_16"
    records = index_shrec(root)
    if args.limit is not None:
        records = records[: args.limit]
    features = tuple(f for f in args.features.split(",") if f)
    cache_dir = Path(args.cache_dir) if args.cache_dir else cache_root() / "shapes"
    import torch

    machine = machine_facts(torch=torch.__version__)
    before = {p.stem for p in cache_dir.rglob("*.npz")} if cache_dir.exists() else set()

    code = code_version()  # before the pass: others editing geometry would change it later
    t0 = time.perf_counter()
    ds, skipped = prepare_lazy_dataset(
        records, n_points=args.n_points, distance=args.distance, features=features,
        n_jobs=args.n_jobs, cache_dir=str(cache_dir), progress=True,
    )
    t_prep = time.perf_counter() - t0
    n_reused = sum(k in before for k in ds.keys)
    rss_parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    spec = {
        "records": [vars(r) for r in ds.records], "keys": ds.keys, "cache_dir": str(cache_dir),
        "batch_size": args.batch_size,
    }
    results = [
        _run_child({**spec, "num_workers": int(nw)}) for nw in args.num_workers.split(",") if nw
    ]

    rows = [
        ("meshes", f"{len(records)} from {root}"),
        ("settings", f"N={args.n_points}, {args.distance}, features={','.join(features)}, "
                     f"batch_size={args.batch_size}"),
        ("cache", f"{cache_dir} ({n_reused} of {len(ds)} entries reused)"),
        ("(a) prepare_lazy_dataset: wall time",
         f"{t_prep:.1f} s (n_jobs={args.n_jobs}; {len(ds)} shapes, {len(skipped)} skipped)"),
        ("(a) peak RSS of the preparing process", f"{rss_parent:.0f} MiB"),
    ]
    for r in results:
        nw = r["num_workers"]
        tag = f"(b) num_workers={nw}"
        peak = r["rss_end"].get("VmHWM", r["rss_end"]["maxrss"])
        total = peak + (r["children_maxrss"] if nw else 0.0)
        verdict = "meets" if total <= GOAL_RSS_MIB else "MISSES"
        rows += [
            (f"{tag}: shapes / largest N / dtype",
             f"{r['n_shapes']} / {r['n_max']} / {r['dtype'].removeprefix('torch.')}"),
            (f"{tag}: RSS after imports", f"{r['rss_after_imports']['maxrss']:.0f} MiB"),
            (f"{tag}: peak RSS, main process (VmHWM)", f"{peak:.0f} MiB"),
        ]
        if nw:
            rows.append((f"{tag}: peak RSS, largest loader worker",
                         f"{r['children_maxrss']:.0f} MiB (sum with main: {total:.0f} MiB)"))
        rows += [
            (f"{tag}: goal <= {GOAL_RSS_MIB:.0f} MiB (1.5 GB)", f"{verdict} ({total:.0f} MiB)"),
            (f"{tag}: normaliser fit (streamed features of {r['n_train']} train shapes)",
             f"{r['t_fit']:.2f} s"),
            (f"{tag}: pass wall time",
             f"{r['t_pass']:.2f} s ({1e3 * r['t_pass'] / max(r['n_shapes'], 1):.1f} ms/shape)"),
        ]
        if r["load_ms"]:
            ms = r["load_ms"]
            rows.append((f"{tag}: per-shape load (`__getitem__`)",
                         f"mean {ms['mean']:.1f} ms, median {ms['median']:.1f}, "
                         f"p95 {ms['p95']:.1f}, max {ms['max']:.1f}"))
    width = max(len(k) for k, _ in rows)
    print()
    for k, v in rows:
        print(f"{k:<{width}}  {v}")

    env = " ".join(f"{k}={os.environ[k]}" for k in ("GWCNN_DATA", "GWCNN_CACHE") if k in os.environ)
    from gwcnn_repro.provenance import command_line

    command = command_line()
    dbytes = args.n_points**2 * 8 * len(ds)
    lines = [
        "# Lazy dataset memory benchmark (SHREC'11)",
        "",
        "Generated by `gwcnn-bench dataset-memory`; every number below comes from the run.",
        "",
        f"- command: `{(env + ' ' + command).strip()}`",
        f"- git commit: `{commit_of(_PATHS)}`",
        f"- gwcnn_repro {__version__}, cache code version `{code}`",
        *[f"- {k}: {v}" for k, v in machine.items()],
        "",
        "| measure | value |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in rows],
        "",
        "Each (b) row comes from a fresh interpreter that imports torch, builds a `ShapeDataset`",
        "from the records and cache keys, fits the `FeatureNormalizer` by reading only the",
        "training features, then reads every shape once through",
        f"`DataLoader(batch_size={args.batch_size}, shuffle=True, collate_fn=collate_shapes)`.",
        "Peak RSS is `VmHWM` of that process (`ru_maxrss` agrees); with loader workers the",
        "largest worker's `ru_maxrss` (RUSAGE_CHILDREN) is added. Per-shape load time is the",
        "wall time of `__getitem__` (read mu, D, features; check each member's checksum; cast to",
        "float32; normalise), timed in the main process, so only for num_workers=0.",
        "With workers the sum counts the pages they share with the main process (torch's",
        "libraries) twice, so it is an upper bound.",
        f"For comparison, holding every shape's float64 D as `preprocess_dataset` does takes "
        f"{dbytes / 1e6:.0f} MB for these {len(ds)} shapes, before the other arrays.",
        "The machine is shared with other sessions: see the load average above.",
    ]
    if skipped:
        lines += ["", "Skipped meshes:", "", *[f"- {s.path}: {s.reason}" for s in skipped]]
    report = Path(args.report)
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(lines) + "\n")
    print(f"\nreport written to {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
