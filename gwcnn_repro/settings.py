"""Where the project reads data and writes caches. Nothing here is written under ``GWCNN_DATA``."""

from __future__ import annotations

import os
from pathlib import Path


def data_root() -> Path:
    """Root of the read-only datasets: ``$GWCNN_DATA``, falling back to ``./data``."""
    return Path(os.environ.get("GWCNN_DATA", "data"))


def cache_root() -> Path:
    """Root of the on-disk caches: ``$GWCNN_CACHE``, falling back to ``./.cache/gwcnn``."""
    return Path(os.environ.get("GWCNN_CACHE", ".cache/gwcnn"))
