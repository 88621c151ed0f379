"""Fill the shared caches for some cells before a sweep: every shape's preprocessing (the shape
cache) and its cold Γ at the cell's initial D0 (the Γ cache), with progress bars. A sweep
started afterwards reads both (a rerun costs only cache reads), and parallel jobs no longer
compute the same uncached shapes twice.

    GWCNN_DATA=../shared/data python scripts/prepare_cells.py cell=modelnet10 profile=fast
    GWCNN_DATA=../shared/data python scripts/prepare_cells.py cell=modelnet40 profile=fast \\
        --jobs 2 --threads 2

Arguments after the options are Hydra overrides, as for ``gwcnn-run``. All the folds of a
ModelNet cell share these shapes (the per-class subset does not depend on the fold), so one
call per cell is enough.

It runs the cell's own stages (:mod:`gwcnn_repro.train.experiment`): ``prepare_cell_data``
(index, preprocess, normalise, channels, the initial D0 ``grid.initial``), then, for a GWCNN
cell, ``map_shapes`` at that D0 (``timings=False``): exactly the shapes and Γ a cell reads.
"""

from __future__ import annotations

import argparse
import dataclasses

from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig


def cell_config(overrides: list[str], jobs: int, threads: int,
                progress: bool = True) -> tuple[str, CellConfig]:
    """(the cell's name, its typed config) from Hydra overrides, composed as ``gwcnn-run``
    composes them; ``jobs`` preprocessing workers, ``threads`` torch threads."""
    from hydra import compose, initialize_config_dir

    from gwcnn_repro.cli.run import CONF_DIR, resolved

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # paths.output_dir interpolates Hydra's run dir, which a plain compose does not set
        conf = resolved(compose("config", overrides=[*overrides,
                                                     "paths.output_dir=outputs/prepare"]))
    cfg = CellConfig.from_dict(conf)
    res = dataclasses.replace(cfg.resources, n_jobs=jobs, torch_threads=threads,
                              progress=progress)
    return str(conf["cell"]["name"]), dataclasses.replace(cfg, resources=res)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prepare_cells.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=2, help="preprocessing workers")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the Γ solves")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="Hydra overrides (cell=..., profile=...)")
    args = p.parse_args(argv)

    import torch

    from gwcnn_repro.errors import GWCNNError

    try:
        name, cfg = cell_config(args.overrides, args.jobs, args.threads, not args.no_progress)
        torch.set_num_threads(args.threads)
        data = experiment.prepare_cell_data(cfg)
    except GWCNNError as e:  # a bad setting, or a dataset it cannot use (names the problem)
        p.error(str(e).splitlines()[0])
    print(f"{name}: {len(data.data)} shapes prepared in {data.preprocess_s:.1f} s "
          f"({len(data.skipped)} skipped)")
    for path, reason in data.skipped:
        print(f"  skipped {path}: {reason}")
    if cfg.model.kind != "gwcnn":
        return 0
    maps = experiment.map_shapes(data, data.D0_init, cfg, timings=False)
    print(f"cold maps at the {cfg.grid.initial} grid: {maps.hits} cached, {maps.solved} solved "
          f"in {maps.seconds:.1f} s")
    return 0
