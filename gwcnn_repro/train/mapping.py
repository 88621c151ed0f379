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

Parallel jobs of a sweep that share a D0 (every fixed-grid cell, every seed of one) fill each
missing Γ once: a job solves only the entries whose lock (:func:`gwcnn_repro.atomic.entry_lock`,
``<key>.lock`` beside the entry) it takes without waiting, leaves the others to their holders,
and at the end waits for those, reads them, and solves any whose holder died before storing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gwcnn_repro.atomic import EntryLock, atomic_write, entry_lock
from gwcnn_repro.data.dataset import ShapeDataset, collate_shapes
from gwcnn_repro.diskspace import gamma_bytes, require_space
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

    def lock(self, key: str, wait: bool = False) -> EntryLock | None:
        """The entry's fill lock (``<key>.lock`` beside it); None if taken and not ``wait``."""
        return entry_lock(self.root / key[:2] / f"{key}.lock", wait)

    def put(self, key: str, gamma: np.ndarray) -> None:
        atomic_write(self.path(key), lambda f: np.save(f, gamma, allow_pickle=False),
                     prefix=f".{key[:12]}.")


class ImageCache(GammaCache):
    """The images Γ·diag(μ)·f (K,k,k) float32 instead of Γ, as ``<key>.img.npy``: what a run
    keeps of the maps at its own (learned) D0, for a resume (12 KB a shape against 2 MB a Γ
    at n = 1000; its features are fixed within the run, so the images are all it needs)."""

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.img.npy"


def map_images(
    ds: ShapeDataset,
    D0: Tensor,
    settings: GWSettings,
    *,
    cache_dir: str | Path,
    device: str = "cpu",
    batch_size: int = 8,
    progress: bool = True,
    keep: str = "gamma",
    on_solved: Callable[[int, int], None] | None = None,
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
        keep: ``"gamma"``: store each solved Γ (a cache any dataset with other features or
            channels shares); ``"images"``: store only its image (:class:`ImageCache`, a run's
            own maps: the same images, from the same rounded Γ).
        on_solved: called after each solved batch with (maps solved so far, maps to solve:
            those the cache did not have) for a progress line.

    Returns:
        ``(images, info)``: (S,K,k,k) float32 images in dataset order, and ``{"hits": h,
        "solved": s, "seconds_per_solve": t}``.
    """
    M = D0.shape[0]
    D0_hash = tensor_fingerprint(D0.detach().float().cpu())
    layer = MetricAlignment(
        settings, warm_start=False,
        metric=LearnableMetric(D0.detach().float().cpu(), learnable=False),
    ).to(device)
    if keep not in ("gamma", "images"):
        raise ValueError(f"keep must be 'gamma' or 'images', got {keep!r}")
    cache = GammaCache(cache_dir) if keep == "gamma" else ImageCache(cache_dir)
    fill = _Filler(ds, layer, cache, settings, D0_hash, M, device, batch_size)
    bar = tqdm(total=len(ds), desc="fixed-D0 maps", unit="shape", disable=not progress)
    todo = fill.read_hits(bar)
    fill.on_solved = None if on_solved is None else (lambda k: on_solved(k, len(todo)))
    if todo and keep == "gamma":
        n = int(ds[todo[0]].mu.shape[-1])
        require_space(cache_dir, len(todo) * gamma_bytes(M, n, np.dtype(fill.dtype).itemsize),
                      f"storing {len(todo)} maps of {M} x {n} (Γ cache)")
    with torch.no_grad():
        busy = fill.solve(todo, bar, wait=False)  # the entries no other job is solving
        fill.solve(busy, bar, wait=True)  # then wait for those others, solve what they left
    bar.close()
    info = {
        "hits": fill.hits,
        "solved": fill.solved,
        "filled_elsewhere": fill.filled,
        "seconds_per_solve": fill.t_solve / fill.solved if fill.solved else 0.0,
    }
    return torch.stack(fill.images), info  # type: ignore[arg-type]


class _Filler:
    """The cold maps of one dataset at one D0: cache reads, then locked solves (module doc)."""

    def __init__(self, ds, layer, cache: GammaCache, settings: GWSettings, D0_hash: str,
                 M: int, device: str, batch_size: int) -> None:
        self.ds, self.layer, self.cache, self.device = ds, layer, cache, device
        self.M, self.k, self.batch_size = M, int(round(M**0.5)), batch_size
        self.key = lambda item: map_key(item.key, D0_hash, settings)
        # numpy has no bfloat16: such a Γ is stored as float32
        self.dtype = (np.float32 if settings.store_dtype == "bfloat16"
                      else getattr(np, settings.store_dtype))
        self.images: list[Tensor | None] = [None] * len(ds)
        self.hits = self.solved = self.filled = 0
        self.t_solve = 0.0
        self.on_solved: Callable[[int], None] | None = None

    @property
    def _keeps_images(self) -> bool:
        return isinstance(self.cache, ImageCache)

    def _lookup(self, i: int, item) -> bool:
        if self._keeps_images:
            img = self.cache.get(self.key(item), (item.features.shape[1], self.k, self.k))
            if img is not None:
                self.images[i] = torch.as_tensor(img)
            return img is not None
        g = self.cache.get(self.key(item), (self.M, item.mu.shape[0]))
        if g is not None:
            self.images[i] = _image(g, item, self.k)
        return g is not None

    def read_hits(self, bar) -> list[int]:
        """Read every cached Γ; return the indices of the missing ones."""
        todo = []
        for i in range(len(self.ds)):
            if self._lookup(i, self.ds[i]):
                self.hits += 1
                bar.update()
            else:
                todo.append(i)
        return todo

    def solve(self, todo: list[int], bar, wait: bool) -> list[int]:
        """Solve and store the entries of ``todo`` whose lock this job gets (waiting for it if
        ``wait``), in batches; an entry found stored under its lock is read instead. Returns
        the entries left because another job held them."""
        busy, held = [], []  # held: (index, item, lock) taken, not yet solved
        for i in todo:
            item = self.ds[i]
            lock = self.cache.lock(self.key(item))
            if lock is None and not wait:
                busy.append(i)
                continue
            if lock is None:  # never block while holding locks: two waiting jobs could deadlock
                if held:
                    self._solve_batch(held, bar)
                    held = []
                lock = self.cache.lock(self.key(item), wait=True)
            if self._lookup(i, item):  # the holder stored it while we looked
                lock.release()
                self.filled += 1
                bar.update()
                continue
            held.append((i, item, lock))
            if len(held) == self.batch_size:
                self._solve_batch(held, bar)
                held = []
        if held:
            self._solve_batch(held, bar)
        return busy

    def _solve_batch(self, held: list, bar) -> None:
        items = [item for _, item, _ in held]
        b = collate_shapes(items).to(self.device)
        t0 = time.perf_counter()
        (_, sol), = self.layer.solve_plans(b.metric, b.mu, mask=b.mask)
        self.t_solve += time.perf_counter() - t0
        for j, (i, item, lock) in enumerate(held):
            g = sol.gamma[j, :, : item.mu.shape[0]].cpu().numpy().astype(self.dtype)
            # Images from the stored (rounded) Γ, so a rerun's cache hit gives these exactly.
            self.images[i] = _image(g, item, self.k)
            kept = self.images[i].numpy() if self._keeps_images else g
            self.cache.put(self.key(item), kept)
            lock.release()
        self.solved += len(held)
        bar.update(len(held))
        if self.on_solved is not None:
            self.on_solved(self.solved)
        del b, sol
        release_memory()  # the batch's solver temporaries back to the OS


def _image(gamma: np.ndarray, item, k: int) -> Tensor:
    """(K,k,k) image Γ·diag(μ)·f of one shape from its Γ (M,n)."""
    cells = torch.as_tensor(gamma, dtype=torch.float32) @ (item.mu[:, None] * item.features)
    return images_from_cells(cells[None], k)[0]
