#!/usr/bin/env python
"""Peak RSS over consecutive Siamese steps at n = 1000 (pairs of 8 SHREC'11 shapes, cold
solves): it must grow only by the warm-start store (about 31 MiB a step), not by the graphs.

    GWCNN_DATA=../shared/data gwcnn-bench step-memory
"""

from __future__ import annotations

import resource

from gwcnn_repro.data import collate_shapes, index_shrec, prepare_lazy_dataset
from gwcnn_repro.geometry import FeatureNormalizer
from gwcnn_repro.gw import MetricAlignment
from gwcnn_repro.settings import data_root


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(steps: int = 6, pairs: int = 8) -> None:
    recs = [r for r in index_shrec(data_root() / "shrec_16", split="16") if r.split == "train"]
    recs = recs[::5][: 2 * pairs * steps]
    ds, _ = prepare_lazy_dataset(recs, n_points=1000, progress=False)
    ds = ds.with_normalizer(ds.fit_normalizer("train", FeatureNormalizer()))
    layer = MetricAlignment()
    twin = layer.twin()
    for s in range(steps):
        lo = 2 * pairs * s
        b = collate_shapes([ds[i] for i in range(lo, lo + pairs)])
        c = collate_shapes([ds[i] for i in range(lo + pairs, lo + 2 * pairs)])
        f0 = layer(b.D, b.mu, b.features, shape_ids=b.shape_ids, fingerprints=b.keys)
        g0 = twin(c.D, c.mu, c.features, shape_ids=c.shape_ids, fingerprints=c.keys)
        ((f0 - g0) ** 2).sum().backward()
        print(f"step {s}: peak RSS {peak_mib():.0f} MiB, warm store "
              f"{layer.store.nbytes() / 2**20:.0f} MiB", flush=True)


def add_parser(sub) -> None:
    p = sub.add_parser("step-memory", help="peak RSS over consecutive Siamese steps at n = 1000")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--pairs", type=int, default=8)
    p.set_defaults(run=lambda args: measure(args.steps, args.pairs) or 0)
