"""Refuse work that would fill the disk: an estimate of what a stage writes, checked against the
free space of the folder it writes to, before the stage starts.

At the paper's size the caches are large (measured on this project's stores): a shape-cache
entry at n = 1000 is 8.6 MB (the dense float64 D is 8 MB of it), a Γ 2 MB (32×32 grid, float16),
so ModelNet40's 12,311 shapes need ~106 GB of shape cache alone. A disk that fills half-way
through a stage fails it with an OSError at some write; this check fails it at once, naming the
folder, the estimate and the free space.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from gwcnn_repro.errors import GWCNNError

#: Space left free beyond any estimate (other jobs, the store, logs).
RESERVE_BYTES = 2 * 1024**3
#: Set to 1 to skip the check (a file system whose free space is not what statvfs reports).
SKIP_ENV = "GWCNN_SKIP_DISK_CHECK"


class DiskSpaceError(GWCNNError):
    """A stage would write more than its folder's free space (less RESERVE_BYTES)."""


def _existing(path: Path) -> Path:
    """The nearest folder of ``path`` that exists (the one statvfs can be asked about)."""
    p = path.resolve()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def gb(nbytes: float) -> str:
    return f"{nbytes / 1e9:.1f} GB"


def require_space(path: str | os.PathLike, nbytes: float, what: str) -> None:
    """Raise :class:`DiskSpaceError` unless ``nbytes`` + RESERVE_BYTES fit in the free space of
    the file system holding ``path`` (which need not exist yet).

    Args:
        path: where the stage writes.
        nbytes: the estimate of what it writes.
        what: the stage and its count, for the message ("preparing 4827 shapes at n = 1000").
    """
    if nbytes <= 0 or os.environ.get(SKIP_ENV) == "1":
        return
    free = shutil.disk_usage(_existing(Path(path))).free
    if nbytes + RESERVE_BYTES > free:
        raise DiskSpaceError(
            f"{path}: {what} writes about {gb(nbytes)}, and {gb(free)} is free (keeping "
            f"{gb(RESERVE_BYTES)} spare); free space, or point GWCNN_CACHE at a larger disk "
            f"({SKIP_ENV}=1 skips this check)")


def shape_entry_bytes(n_points: int, eig_rank: int = 128, dense_d: bool = True) -> int:
    """A shape-cache entry at ``n_points``: the dense float64 D, the float32 eigenvectors up to
    ``eig_rank``, and the small arrays: 8,580,096 bytes at n = 1000 (the measured entries with
    3 features: 8,584,076); without D (``dense_d`` False, a lean entry) 580,096."""
    n = int(n_points)
    return 8 * n * n * dense_d + 4 * n * min(eig_rank, n) + 8 * n * 8 + 4096


def gamma_bytes(n_cells: int, n_points: int, itemsize: int = 2) -> int:
    """One stored Γ (the Γ cache, the warm-start store): (cells, points) at ``itemsize``."""
    return int(n_cells) * int(n_points) * int(itemsize) + 256


def warm_entry_bytes(n_cells: int, n_points: int, itemsize: int = 2) -> int:
    """One warm-start store entry of a learned D0: its Γ and the Schur factor its backward
    keeps (the lower triangle of the smaller side's n×n factor, float16: n(n+1) bytes, 1 MB at
    n = 1000; ``gwcnn_repro/gw/warm_store.py``)."""
    n = min(int(n_cells), int(n_points))
    return gamma_bytes(n_cells, n_points, itemsize) + n * (n + 1) + 256
