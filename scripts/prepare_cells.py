#!/usr/bin/env python
"""Fill the shared caches for some cells before a sweep: every shape's preprocessing (the shape
cache) and its cold Γ at the cell's initial or fixed D0 (the Γ cache), in parallel, with
progress bars. A sweep started afterwards reads both (a rerun of this script costs only cache
reads), and parallel jobs no longer compute the same uncached shapes twice.

    GWCNN_DATA=../shared/data python scripts/prepare_cells.py cell=modelnet10 profile=fast
    GWCNN_DATA=../shared/data python scripts/prepare_cells.py cell=modelnet40 profile=fast \
        --jobs 2 --threads 2

Arguments after the options are Hydra overrides, as for ``gwcnn-run``. All the folds of a
ModelNet cell share these shapes (the per-class subset does not depend on the fold), so one
call per cell is enough.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=2, help="preprocessing workers")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the Γ solves")
    p.add_argument("overrides", nargs="*", help="Hydra overrides (cell=..., profile=...)")
    args = p.parse_args(argv)

    import os

    import torch
    from hydra import compose, initialize_config_dir

    from gwcnn_repro.cli.cell_config import build_cell_config
    from gwcnn_repro.cli.run import CONF_DIR, resolved
    from gwcnn_repro.data import prepare_lazy_dataset
    from gwcnn_repro.geometry import FeatureNormalizer
    from gwcnn_repro.gw import make_grid_metric
    from gwcnn_repro.train.experiment import ChannelSubset, index_records
    from gwcnn_repro.train.mapping import MapSettings, map_images

    torch.set_num_threads(args.threads)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # paths.output_dir interpolates Hydra's run dir, which a plain compose does not set
        conf = resolved(compose("config", overrides=[*args.overrides,
                                                     "paths.output_dir=outputs/prepare"]))
    os.environ.setdefault("GWCNN_DATA", str(conf["paths"]["data_dir"]))
    os.environ.setdefault("GWCNN_CACHE", str(conf["paths"]["cache_dir"]))
    cfg = build_cell_config(conf)
    t0 = time.perf_counter()
    records = index_records(cfg)
    ds, skipped = prepare_lazy_dataset(records, n_points=cfg.n_points, distance=cfg.distance,
                                       features=cfg.prepare_features, n_jobs=args.jobs)
    t_prep = time.perf_counter() - t0
    print(f"{conf['cell']['name']}: {len(ds)} shapes prepared in {t_prep:.1f} s "
          f"({len(skipped)} skipped)")
    for s in skipped:
        print(f"  skipped {s.path}: {s.reason}")
    if cfg.method != "gwcnn":
        return
    # Γ does not depend on the features' normalisation; any fitted normaliser will do.
    ds = ds.with_normalizer(ds.fit_normalizer("train", FeatureNormalizer(clip=cfg.normalize)))
    channels = [cfg.prepare_features.index(f) for f in cfg.features]
    kind = cfg.metric_learning.grid if cfg.grid == "learned" else cfg.grid
    D0 = make_grid_metric(cfg.grid_size, kind)
    t0 = time.perf_counter()
    _, info = map_images(ChannelSubset(ds, channels), D0,
                         MapSettings(alpha=cfg.alpha, n_iter_cold=cfg.n_iter_cold,
                                     device=cfg.device))
    print(f"cold maps at the {kind} grid: {info['hits']} cached, {info['solved']} solved in "
          f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
