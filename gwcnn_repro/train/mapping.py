"""Images at a fixed D0, built the same way for every shape: cold solves, cached Γ.

Shape legend: S shapes, B batch, n one shape's points, K channels, k grid side, M = k·k cells.

Once D0 is fixed (a grid, or the output of metric learning) the CNN's training and test images
must come from the same procedure, or the classifier sees one distribution in training and
another at test time. Every shape therefore gets a cold ``n_iter_cold``-iteration solve at that
D0 — test shapes cannot get anything else. Γ depends only on the shape's (D, μ), D0 and the
solver settings, so it is stored on disk under a key of exactly those (the shape's cache key, a
hash of D0's bytes, the settings) and every variant and rerun that shares them reads it back.
Features are applied after loading (images = Γ·diag(μ)·f), so feature normalisation or channel
subsets never invalidate the maps.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwcnn_repro.atomic import atomic_write
from gwcnn_repro.data.dataset import ShapeDataset, collate_shapes
from gwcnn_repro.gw import MetricAlignment
from gwcnn_repro.gw.grid import LearnableMetric, images_from_cells
from gwcnn_repro.gw.settings import GWSettings
from gwcnn_repro.gw.warm_store import tensor_fingerprint
from gwcnn_repro.memory import release_memory

log = logging.getLogger(__name__)

#: Bump when the stored layout or the meaning of a key changes.
MAP_FORMAT = 2


def map_key(shape_key: str, D0_hash: str, settings: GWSettings) -> str:
    """The Γ cache key of one shape's cold map at one D0: the shape's cache key, D0's bytes and
    the solver settings that define Γ (:meth:`GWSettings.key_fields`) with the stored dtype."""
    payload = {"format": MAP_FORMAT, "shape": shape_key, "D0": D0_hash,
               "store_dtype": settings.store_dtype, **settings.key_fields()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


class GammaCache:
    """Γ (M,n) arrays on disk: ``<root>/<key[:2]>/<key>.npy``, written atomically.

    A file whose header disagrees with the expected shape, or that cannot be read, is deleted
    and treated as a miss.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npy"

    def get(self, key: str, shape: tuple[int, int]) -> np.ndarray | None:
        p = self.path(key)
        try:
            a = np.load(p, allow_pickle=False)
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            log.warning("Γ cache entry %s is unreadable (%s); recomputing", p, e)
            p.unlink(missing_ok=True)
            return None
        if a.shape != shape or not np.isfinite(a).all():
            log.warning("Γ cache entry %s has shape %s, expected %s; recomputing", p, a.shape,
                        shape)
            p.unlink(missing_ok=True)
            return None
        return a

    def put(self, key: str, gamma: np.ndarray) -> None:
        atomic_write(self.path(key), lambda f: np.save(f, gamma, allow_pickle=False),
                     prefix=f".{key[:12]}.")


def map_images(
    ds: ShapeDataset,
    D0: Tensor,
    settings: GWSettings,
    *,
    cache_dir: str | Path,
    device: str = "cpu",
    batch_size: int = 8,
    progress: bool = True,
) -> tuple[Tensor, dict]:
    """Cold images of every shape of ``ds`` at the fixed metric D0, through the Γ cache.

    Args:
        ds: shapes (features normalised as the classifier wants them).
        D0: (M,M) the fixed grid metric.
        settings: solver settings (those that define Γ are in the key).
        cache_dir: the Γ cache folder (``paths.gamma``).
        device: where the solves run.
        batch_size: shapes per solve.
        progress: show a tqdm bar.

    Returns:
        ``(images, info)``: (S,K,k,k) float32 images in dataset order, and ``{"hits": h,
        "solved": s, "seconds_per_solve": t}``.
    """
    M = D0.shape[0]
    k = int(round(M**0.5))
    cache = GammaCache(cache_dir)
    # numpy has no bfloat16: such a Γ is stored as float32
    dtype = np.float32 if settings.store_dtype == "bfloat16" else getattr(np, settings.store_dtype)
    D0_hash = tensor_fingerprint(D0.detach().float().cpu())
    layer = MetricAlignment(
        settings, warm_start=False,
        metric=LearnableMetric(D0.detach().float().cpu(), learnable=False),
    ).to(device)
    images: list[Tensor | None] = [None] * len(ds)
    todo: list[int] = []
    hits = 0
    bar = tqdm(total=len(ds), desc="fixed-D0 maps", unit="shape", disable=not progress)
    for i in range(len(ds)):
        item = ds[i]
        n = item.mu.shape[0]
        g = cache.get(map_key(item.key, D0_hash, settings), (M, n))
        if g is None:
            todo.append(i)
            continue
        images[i] = _image(g, item, k)
        hits += 1
        bar.update()
    t_solve = 0.0
    with torch.no_grad():
        for s in range(0, len(todo), batch_size):
            idx = todo[s : s + batch_size]
            items = [ds[i] for i in idx]
            b = collate_shapes(items).to(device)
            t0 = time.perf_counter()
            groups = layer.solve_plans(b.metric, b.mu, mask=b.mask)
            t_solve += time.perf_counter() - t0
            (_, sol), = groups
            gamma = sol.gamma
            for j, (i, item) in enumerate(zip(idx, items, strict=True)):
                n = item.mu.shape[0]
                g = gamma[j, :, :n].cpu().numpy().astype(dtype)
                cache.put(map_key(item.key, D0_hash, settings), g)
                # Images from the stored (rounded) Γ, so a rerun's cache hit gives these exactly.
                images[i] = _image(g, item, k)
            bar.update(len(idx))
            del b, groups, sol, gamma, items
            release_memory()  # the batch's solver temporaries back to the OS
    bar.close()
    info = {
        "hits": hits,
        "solved": len(todo),
        "seconds_per_solve": t_solve / len(todo) if todo else 0.0,
    }
    return torch.stack(images), info  # type: ignore[arg-type]


def _image(gamma: np.ndarray, item, k: int) -> Tensor:
    """(K,k,k) image Γ·diag(μ)·f of one shape from its Γ (M,n)."""
    cells = torch.as_tensor(gamma, dtype=torch.float32) @ (item.mu[:, None] * item.features)
    return images_from_cells(cells[None], k)[0]
