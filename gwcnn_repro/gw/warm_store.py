"""Per-shape warm starts of the GW layer (paper §3.2: Γ of the previous epoch), keyed safely.

Shape legend: M grid cells, n one shape's points (unpadded).

An entry is (fingerprint, Γ (M,n), potentials (n,)). A warm start is used only when the shape
id *and* the fingerprint match: the fingerprint names the exact problem (the shape's cache key,
or a hash of its D and μ) together with the layer settings that define Γ (the grid and
``GWSettings.key()``: α, η, iterations, ranks). Anything else (another
shape under the same id, the same mesh resampled, Euclidean instead of geodesic D) starts cold.
Measured before fingerprints: such stale starts were accepted silently and left Γ 0.42–0.77 away
(total variation) from a cold solve.

An entry may also hold the Cholesky factor of the shape's Schur complement that the GW backward
made at its last direct solve (:meth:`WarmStartStore.put_factor`, packed as float16, 1 MB at
n = 1000): the next epoch's backward uses it as a preconditioner instead of factorising again
(``gwcnn_repro/gw/_implicit.py``). It belongs to the entry's fingerprint and goes with it; it is
part of the store's state and of a checkpoint's snapshot, so a resumed run solves the same
systems the same way as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import weakref
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gwcnn_repro.errors import GWInputError


@dataclass
class WarmEntry:
    """One stored warm start.

    Attributes:
        fingerprint: identifies the problem (shape and layer settings) that Γ solves.
        gamma: (M,n) Γ in the store's dtype, on the store's device.
        potentials: (n,) float32 column potentials of the last projection.
    """

    fingerprint: str
    gamma: Tensor
    potentials: Tensor


@dataclass
class FactorEntry:
    """A shape's stored Schur factor (see the module docstring).

    Attributes:
        fingerprint: the entry's problem (a factor never outlives a change of it).
        side: the Schur system's side ("N" or "M"); n: its size.
        scale: the packed triangle's scale (:func:`~gwcnn_repro.gw._implicit.pack_factor`).
        packed: the (n(n+1)/2,) float16 triangle on the CPU (None where a file holds it).
    """

    fingerprint: str
    side: str
    n: int
    scale: float
    packed: Tensor | None


def tensor_fingerprint(*tensors: Tensor) -> str:
    """Hex blake2b digest of the tensors' shapes, dtypes and bytes (moved to the CPU).

    Costs one device-to-host copy and ~1 GB/s of hashing: about 4 ms for a 1000-point D. Datasets
    that know a shape's cache key should pass it instead (see ``MetricAlignment.forward``).
    """
    h = hashlib.blake2b(digest_size=16)
    for t in tensors:
        t = t.detach().contiguous().cpu()
        h.update(f"{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class WarmStartStore:
    """Warm starts by shape id, on one device, in one dtype; see the module docstring.

    Args:
        dtype: storage dtype of Γ. float16 (the default) halves memory (2 MB per 1000-point
            shape at M = 1024) and changes Γ by < 1e-3 relative; measured on a SHREC'11 shape
            its first warm projection took 7 Sinkhorn steps, as with float32, against 12 for
            bfloat16 (whose 8-bit mantissa perturbs Γ's row sums by ~0.4 %).
        device: where entries live (the layer's device; ``MetricAlignment`` keeps it in step).
    """

    def __init__(self, dtype: torch.dtype = torch.float16, device: torch.device | str = "cpu"):
        if not dtype.is_floating_point:
            raise GWInputError(f"warm-start store dtype must be floating point, got {dtype}")
        self.dtype = dtype
        self.device = torch.device(device)
        self._entries: dict[Hashable, WarmEntry] = {}
        self._factors: dict[Hashable, FactorEntry] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, shape_id: Hashable) -> bool:
        return shape_id in self._entries

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self._entries)

    def clear(self) -> None:
        self._entries.clear()
        self._factors.clear()

    # -- Schur factors (module docstring) -------------------------------------------------------

    def put_factor(self, shape_id: Hashable, fingerprint: str, side: str, L: Tensor) -> bool:
        """Keep the (n,n) lower-triangular factor ``L`` with the entry of ``shape_id`` if that
        entry solves ``fingerprint``'s problem; returns whether it was kept."""
        from gwcnn_repro.gw._implicit import pack_factor

        e = self._entries.get(shape_id)
        if e is None or e.fingerprint != fingerprint:
            return False
        packed, scale = pack_factor(L)
        self._write_factor(shape_id, FactorEntry(fingerprint, side, int(L.shape[-1]), scale,
                                                 packed))
        return True

    def _write_factor(self, shape_id: Hashable, f: FactorEntry) -> None:
        self._factors[shape_id] = f

    def _read_factor(self, shape_id: Hashable) -> Tensor | None:
        return self._factors[shape_id].packed

    def _drop_factor(self, shape_id: Hashable) -> None:
        self._factors.pop(shape_id, None)

    def factor(self, shape_id: Hashable, fingerprint: str, side: str,
               n: int) -> tuple[Tensor, float] | None:
        """(packed, scale) of the factor stored for this problem and system, else None."""
        f = self._factors.get(shape_id)
        if f is None or f.fingerprint != fingerprint or f.side != side or f.n != n:
            return None
        packed = self._read_factor(shape_id)
        return None if packed is None else (packed, f.scale)

    def n_factors(self) -> int:
        return len(self._factors)

    def lookup(self, shape_id: Hashable, fingerprint: str, n_points: int) -> WarmEntry | None:
        """The entry for ``shape_id`` if it solves the same problem, else None.

        Raises:
            GWInputError: an entry with this id and fingerprint has another point count (a
                fingerprint collision or a caller passing one key for two shapes).
        """
        e = self._entries.get(shape_id)
        if e is None or e.fingerprint != fingerprint:
            return None
        if e.gamma.shape[1] != n_points:
            raise GWInputError(
                f"warm start for shape {shape_id!r}: fingerprint matches but the stored map has "
                f"{e.gamma.shape[1]} points, the input {n_points}"
            )
        return e

    def is_stale(self, shape_id: Hashable, fingerprint: str) -> bool:
        """True if ``shape_id`` is stored for a different problem."""
        e = self._entries.get(shape_id)
        return e is not None and e.fingerprint != fingerprint

    def put(
        self, shape_id: Hashable, fingerprint: str, gamma: Tensor, potentials: Tensor
    ) -> None:
        """Store detached copies of Γ (M,n) and the potentials (n,) (a stored factor stays
        while the fingerprint does)."""
        self._keep_factor_if(shape_id, fingerprint)
        self._entries[shape_id] = WarmEntry(
            fingerprint,
            gamma.detach().to(self.device, self.dtype),
            potentials.detach().to(self.device, torch.float32),
        )

    def _keep_factor_if(self, shape_id: Hashable, fingerprint: str) -> None:
        f = self._factors.get(shape_id)
        if f is not None and f.fingerprint != fingerprint:
            self._drop_factor(shape_id)

    def apply(self, fn: Callable[[Tensor], Tensor]) -> None:
        """Apply a module's ``_apply`` function (a move) to every entry, keeping the dtypes."""
        moved_device = None
        for e in self._entries.values():
            e.gamma = fn(e.gamma).to(self.dtype)
            e.potentials = fn(e.potentials).to(torch.float32)
            moved_device = e.gamma.device
        if moved_device is None:
            moved_device = fn(torch.empty(0, device=self.device)).device
        self.device = moved_device

    def state_dict(self) -> dict:
        """Plain, ``torch.load(weights_only=True)``-safe state: ids, fingerprints, tensors."""
        return {
            "dtype": str(self.dtype).removeprefix("torch."),
            "ids": list(self._entries),
            "fingerprints": [e.fingerprint for e in self._entries.values()],
            "gammas": [e.gamma for e in self._entries.values()],
            "potentials": [e.potentials for e in self._entries.values()],
            "factors": [self._factor_dict(i) for i in self._entries],
        }

    def _factor_dict(self, shape_id: Hashable) -> dict | None:
        f = self._factors.get(shape_id)
        return None if f is None else {"side": f.side, "n": f.n, "scale": f.scale,
                                       "packed": self._read_factor(shape_id)}

    def _load_factors(self, ids: list, fps: list, factors: list | None) -> None:
        """Put back the factors of a state (a list parallel to ``ids``; None: none)."""
        if factors is None:
            return
        if len(factors) != len(ids):
            raise GWInputError("bad warm-start store state: lists of different lengths")
        for sid, fp, f in zip(ids, fps, factors, strict=True):
            if f is None:
                continue
            try:
                entry = FactorEntry(fp, str(f["side"]), int(f["n"]), float(f["scale"]),
                                    f["packed"].to("cpu", torch.float16))
            except (KeyError, TypeError, AttributeError) as e:
                raise GWInputError(f"bad warm-start store state: factor of {sid!r}: {e}") \
                    from None
            self._write_factor(sid, entry)

    def load_state_dict(self, state: dict) -> None:
        """Replace the entries with those of :meth:`state_dict` output, on this store's device."""
        try:
            ids, fps = state["ids"], state["fingerprints"]
            gammas, pots = state["gammas"], state["potentials"]
        except (KeyError, TypeError) as e:
            raise GWInputError(f"bad warm-start store state: missing {e}") from None
        if not len(ids) == len(fps) == len(gammas) == len(pots):
            raise GWInputError("bad warm-start store state: lists of different lengths")
        self._entries = {
            i: WarmEntry(f, g.to(self.device, self.dtype), p.to(self.device, torch.float32))
            for i, f, g, p in zip(ids, fps, gammas, pots, strict=True)
        }
        self._factors = {}
        self._load_factors(ids, fps, state.get("factors"))

    def nbytes(self) -> int:
        """Bytes held by the entries' tensors (the factors' too)."""
        return sum(
            e.gamma.numel() * e.gamma.element_size()
            + e.potentials.numel() * e.potentials.element_size()
            for e in self._entries.values()
        ) + sum(f.packed.numel() * 2 for f in self._factors.values() if f.packed is not None)


STORE_BACKINGS = ("memory", "disk")


class DiskWarmStartStore(WarmStartStore):
    """A :class:`WarmStartStore` whose Γ entries live in files, so the process holds none of them.

    Why: at n = 1000 and M = 1024 a float16 Γ is 2 MB, so the in-memory store of SHREC'11 split
    16 (480 training shapes) is 0.98 GB and that of ModelNet40 (9,843) 20 GB; the training
    process should hold O(batch) maps (issue 7's ≤ 2.5 GB and issue 10's ≤ 4 GB peak RSS).
    Each entry is one raw file ``<slot>.bin`` of Γ's bytes in the store's dtype, written at
    :meth:`put` and read back at :meth:`lookup`; reads come from the OS page cache, which is not
    part of the process's RSS. The column potentials (n float32, 4 kB a shape) and the
    fingerprints stay in memory. The values are bit-identical to the in-memory store's (the same
    cast to ``dtype``; tested), so switching the backing never changes a result.

    Args:
        dtype, device: as for :class:`WarmStartStore`; looked-up entries are moved to ``device``.
        directory: parent folder of the store's private temporary folder (default: the system's
            temp folder, ``$TMPDIR``). The folder is deleted when the store is garbage-collected
            or the interpreter exits.
    """

    def __init__(
        self,
        dtype: torch.dtype = torch.float16,
        device: torch.device | str = "cpu",
        directory: str | os.PathLike | None = None,
    ):
        super().__init__(dtype, device)
        if directory is not None:
            Path(directory).mkdir(parents=True, exist_ok=True)
        self.directory = Path(tempfile.mkdtemp(prefix="gwcnn-warm-", dir=directory))
        self._finalizer = weakref.finalize(self, shutil.rmtree, str(self.directory), True)
        self._slots: dict[Hashable, int] = {}
        self._shapes: dict[Hashable, tuple[int, int]] = {}

    def _path(self, shape_id: Hashable) -> Path:
        return self.directory / f"{self._slots[shape_id]}.bin"

    def _factor_path(self, shape_id: Hashable) -> Path:
        return self.directory / f"{self._slots[shape_id]}.L"

    def _write_factor(self, shape_id: Hashable, f: FactorEntry) -> None:
        f.packed.contiguous().view(torch.uint8).numpy().tofile(self._factor_path(shape_id))
        self._factors[shape_id] = FactorEntry(f.fingerprint, f.side, f.n, f.scale, None)

    def _read_factor(self, shape_id: Hashable) -> Tensor | None:
        f = self._factors[shape_id]
        try:
            raw = np.fromfile(self._factor_path(shape_id), dtype=np.uint8)
        except OSError:
            return None
        if raw.size != f.n * (f.n + 1):  # n(n+1)/2 float16 values
            return None
        return torch.from_numpy(raw).view(torch.float16)

    def _drop_factor(self, shape_id: Hashable) -> None:
        if self._factors.pop(shape_id, None) is not None:
            self._factor_path(shape_id).unlink(missing_ok=True)

    def _read(self, shape_id: Hashable) -> Tensor:
        raw = np.fromfile(self._path(shape_id), dtype=np.uint8)
        gamma = torch.from_numpy(raw).view(self.dtype).reshape(self._shapes[shape_id])
        return gamma.to(self.device)

    def clear(self) -> None:
        for sid in list(self._slots):
            self._path(sid).unlink(missing_ok=True)
        for sid in list(self._factors):
            self._drop_factor(sid)
        self._entries.clear()
        self._slots.clear()
        self._shapes.clear()

    def lookup(self, shape_id: Hashable, fingerprint: str, n_points: int) -> WarmEntry | None:
        e = super().lookup(shape_id, fingerprint, n_points)
        return None if e is None else WarmEntry(e.fingerprint, self._read(shape_id), e.potentials)

    def put(
        self, shape_id: Hashable, fingerprint: str, gamma: Tensor, potentials: Tensor
    ) -> None:
        g = gamma.detach().to("cpu", self.dtype).contiguous()
        if shape_id not in self._slots:
            self._slots[shape_id] = len(self._slots)
        self._keep_factor_if(shape_id, fingerprint)
        g.view(torch.uint8).numpy().tofile(self._path(shape_id))
        self._shapes[shape_id] = tuple(g.shape)
        # The entry keeps an empty placeholder for Γ with the right column count for lookup's
        # point-count check; the bytes are on disk.
        placeholder = torch.empty(0, g.shape[1], dtype=self.dtype)
        self._entries[shape_id] = WarmEntry(
            fingerprint, placeholder, potentials.detach().to(self.device, torch.float32)
        )

    def apply(self, fn: Callable[[Tensor], Tensor]) -> None:
        for e in self._entries.values():
            e.potentials = fn(e.potentials).to(torch.float32)
        self.device = fn(torch.empty(0, device=self.device)).device

    def state_dict(self) -> dict:
        """As :meth:`WarmStartStore.state_dict`; this reads every Γ into memory."""
        state = super().state_dict()
        state["gammas"] = [self._read(i) for i in self._entries]
        return state

    def load_state_dict(self, state: dict) -> None:
        plain = WarmStartStore(self.dtype, self.device)
        plain.load_state_dict(state)  # validates
        self.clear()
        for sid, e in plain._entries.items():
            self.put(sid, e.fingerprint, e.gamma, e.potentials)
        for sid, f in plain._factors.items():
            self._write_factor(sid, f)

    def nbytes(self) -> int:
        """Bytes held in memory (the potentials); :meth:`disk_bytes` counts the files."""
        return sum(
            e.potentials.numel() * e.potentials.element_size() for e in self._entries.values()
        )

    def disk_bytes(self) -> int:
        return sum(
            int(np.prod(s)) * torch.empty(0, dtype=self.dtype).element_size()
            for s in self._shapes.values()
        ) + sum(f.n * (f.n + 1) for f in self._factors.values())


class PersistentDiskStore(DiskWarmStartStore):
    """A :class:`DiskWarmStartStore` in a folder of the caller's that outlives the process, with
    snapshots a checkpoint can hold (issue 17: ``train/checkpoint.py``).

    Each :meth:`put` writes a new file ``<slot>_<version>.bin`` (never rewrites one), so the
    files a :meth:`snapshot` names stay as they were while later epochs replace the entries: once
    the checkpoint holding the snapshot is on disk, :meth:`pin` keeps exactly its files (and the
    current ones) and removes the files of the previous snapshot. :meth:`restore` brings the store
    back to a snapshot (bit-identical warm starts) and removes the files a killed process wrote
    after it. The folder is never removed by the store (the checkpoint owner does that). Γ files
    are not fsynced: they survive a killed process (the page cache), not a crashed machine; a
    missing or short file at :meth:`restore` drops that entry (a cold start) with a warning.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        dtype: torch.dtype = torch.float16,
        device: torch.device | str = "cpu",
    ):
        WarmStartStore.__init__(self, dtype, device)
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._slots: dict[Hashable, int] = {}
        self._shapes: dict[Hashable, tuple[int, int]] = {}
        self._files: dict[Hashable, str] = {}
        self._factor_files: dict[Hashable, str] = {}
        self._pinned: set[str] = set()
        self._version = self._next_version()

    def _next_version(self) -> int:
        versions = [int(p.stem.rsplit("_", 1)[-1]) for suffix in ("bin", "L")
                    for p in self.directory.glob(f"*_*.{suffix}")
                    if p.stem.rsplit("_", 1)[-1].isdigit()]
        return max(versions, default=-1) + 1

    def _path(self, shape_id: Hashable) -> Path:
        return self.directory / self._files[shape_id]

    def _drop_file(self, name: str | None) -> None:
        if name and name not in self._pinned:
            (self.directory / name).unlink(missing_ok=True)

    def _factor_path(self, shape_id: Hashable) -> Path:
        return self.directory / self._factor_files[shape_id]

    def _write_factor(self, shape_id: Hashable, f: FactorEntry) -> None:
        name = f"{self._slots[shape_id]}_{self._version}.L"  # a new file, as put()'s
        self._version += 1
        f.packed.contiguous().view(torch.uint8).numpy().tofile(self.directory / name)
        old, self._factor_files[shape_id] = self._factor_files.get(shape_id), name
        self._drop_file(old)
        self._factors[shape_id] = FactorEntry(f.fingerprint, f.side, f.n, f.scale, None)

    def _drop_factor(self, shape_id: Hashable) -> None:
        if self._factors.pop(shape_id, None) is not None:
            self._drop_file(self._factor_files.pop(shape_id, None))

    def clear(self) -> None:
        for sid in list(self._factors):
            self._drop_factor(sid)
        for name in self._files.values():
            self._drop_file(name)
        self._entries.clear()
        self._slots.clear()
        self._shapes.clear()
        self._files.clear()

    def put(
        self, shape_id: Hashable, fingerprint: str, gamma: Tensor, potentials: Tensor
    ) -> None:
        g = gamma.detach().to("cpu", self.dtype).contiguous()
        if shape_id not in self._slots:
            self._slots[shape_id] = len(self._slots)
        self._keep_factor_if(shape_id, fingerprint)
        name = f"{self._slots[shape_id]}_{self._version}.bin"
        self._version += 1
        g.view(torch.uint8).numpy().tofile(self.directory / name)
        old, self._files[shape_id] = self._files.get(shape_id), name
        self._drop_file(old)
        self._shapes[shape_id] = tuple(g.shape)
        placeholder = torch.empty(0, g.shape[1], dtype=self.dtype)
        self._entries[shape_id] = WarmEntry(
            fingerprint, placeholder, potentials.detach().to(self.device, torch.float32)
        )

    def snapshot(self) -> dict:
        """The index as plain data (``torch.load(weights_only=True)``-safe): ids, fingerprints,
        potentials, file names, shapes; the Γ bytes stay in the files it names."""
        ids = list(self._entries)
        return {
            "dtype": str(self.dtype).removeprefix("torch."),
            "ids": ids,
            "fingerprints": [self._entries[i].fingerprint for i in ids],
            "potentials": [self._entries[i].potentials.cpu() for i in ids],
            "files": [self._files[i] for i in ids],
            "shapes": [list(self._shapes[i]) for i in ids],
            "slots": [self._slots[i] for i in ids],
            "factors": [None if i not in self._factors else {
                "side": self._factors[i].side, "n": self._factors[i].n,
                "scale": self._factors[i].scale, "file": self._factor_files[i]} for i in ids],
            "version": self._version,
        }

    def pin(self, snap: dict) -> None:
        """``snap`` is now held by a checkpoint on disk: keep its files until the next pin."""
        keep = set(snap["files"]) | {f["file"] for f in snap.get("factors") or [] if f}
        current = set(self._files.values()) | set(self._factor_files.values())
        for name in self._pinned - keep - current:
            (self.directory / name).unlink(missing_ok=True)
        self._pinned = keep

    def restore(self, snap: dict) -> None:
        """Back to ``snap`` (and pinned to it); files not named by it are removed."""
        import logging

        self._entries.clear()
        self._slots.clear()
        self._shapes.clear()
        self._files.clear()
        self._factors.clear()
        self._factor_files.clear()
        size = torch.empty(0, dtype=self.dtype).element_size()
        factors = snap.get("factors") or [None] * len(snap["ids"])
        rows = zip(snap["ids"], snap["fingerprints"], snap["potentials"], snap["files"],
                   snap["shapes"], snap["slots"], factors, strict=True)
        for sid, fp, pot, name, shape, slot, fac in rows:
            p = self.directory / name
            if not p.is_file() or p.stat().st_size != int(np.prod(shape)) * size:
                logging.getLogger(__name__).warning(
                    "warm start of shape %r: %s is missing or short; it starts cold", sid, p)
                continue
            self._slots[sid], self._files[sid], self._shapes[sid] = slot, name, tuple(shape)
            self._entries[sid] = WarmEntry(
                fp, torch.empty(0, shape[1], dtype=self.dtype), pot.to(self.device, torch.float32)
            )
            fpath = None if not fac else self.directory / fac["file"]
            if fpath is not None and fpath.is_file() \
                    and fpath.stat().st_size == int(fac["n"]) * (int(fac["n"]) + 1):
                # a factor only preconditions: one that is gone is made again, silently
                self._factor_files[sid] = fac["file"]
                self._factors[sid] = FactorEntry(fp, str(fac["side"]), int(fac["n"]),
                                                 float(fac["scale"]), None)
        self._pinned = set(self._files.values()) | set(self._factor_files.values())
        self._version = max(int(snap["version"]), self._next_version())
        for suffix in ("bin", "L"):
            for p in self.directory.glob(f"*.{suffix}"):
                if p.name not in self._pinned:
                    p.unlink(missing_ok=True)


def make_store(
    backing: str = "memory",
    dtype: torch.dtype = torch.float16,
    device: torch.device | str = "cpu",
    directory: str | os.PathLike | None = None,
) -> WarmStartStore:
    """A warm-start store with the named backing ("memory" or "disk", see STORE_BACKINGS)."""
    if backing == "memory":
        return WarmStartStore(dtype, device)
    if backing == "disk":
        return DiskWarmStartStore(dtype, device, directory)
    raise GWInputError(f"store backing must be one of {STORE_BACKINGS}, got {backing!r}")
