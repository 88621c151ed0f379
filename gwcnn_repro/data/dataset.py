"""A lazy, float32 dataset over the shape cache, and the collate that pads shapes into a batch.

Shape legend: S shapes in the dataset, B batch, N points (one shape's, or the batch's largest),
K descriptor channels, R eigenpairs stored per entry, r a shape's factor rank (r_max: the batch's
largest).

The dataset holds records and cache keys only; ``__getitem__`` reads one entry (only the members
it needs: μ, D, f) and returns a :class:`ShapeItem` of tensors. So a pass over SHREC'11 at
N = 1000 holds O(batch) distance matrices instead of every one (4.7 GB in float64).

A missing or corrupt entry at load time raises ``DatasetError`` naming the shape: the dataset is
a reader, it does not know how to prepare a mesh, and a silent recompute inside a ``DataLoader``
worker would hide that the cache was moved, cleaned or built under another code version.
Re-running :func:`~gwcnn_repro.data.preprocess.prepare_lazy_dataset` (or
``preprocess_dataset``) with the same settings refills the cache.

Factored D (issue 16): :meth:`ShapeDataset.with_factors` makes items carry D ≈ U·diag(s)·Uᵀ at a
fixed rank or at the smallest rank within a tolerance, from the eigenpairs every cache entry
stores (``data.cache.EIG_MAX_RANK``); with ``keep_D=False`` the dense D is not even read (a
1000-point item then reads 0.5 MB of U instead of 8 MB of D), and ``collate_shapes`` pads the
factors into a :class:`~gwcnn_repro.gw.lowrank.LowRankMetric`.
"""

from __future__ import annotations

import json
import logging
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from gwcnn_repro.data.cache import (
    EIG_MAX_RANK,
    CorruptEntryError,
    ShapeCache,
    _read_member,
    factored_D,
)
from gwcnn_repro.data.records import SPLITS, ShapeRecord
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.gw.lowrank import LowRankMetric, rank_for_tolerance

if TYPE_CHECKING:
    from gwcnn_repro.geometry import FeatureNormalizer

log = logging.getLogger(__name__)

# Cache members an item needs; points, meta and names stay on disk.
_ITEM_MEMBERS = ("mu", "D", "features")
_FACTOR_MEMBERS = ("eig_s", "eig_U")
_READABLE = ("points", "mu", "D", "features", "feature_names", "meta", *_FACTOR_MEMBERS)

#: Default relative Frobenius error ‖D − D_r‖/‖D‖ of ``rank="auto"``: issue 16 measured D errors
#: of 3.5e-3 to 4.1e-3 at rank 128 (N = 1000, SHREC'11 geodesic) for a Γ error of ~1e-4.
FACTOR_TOL = 5e-3

FactorRank = int | Literal["auto"] | None


@dataclass(frozen=True)
class ShapeItem:
    """One prepared shape, as the metric alignment layer takes it.

    Attributes:
        D: (N,N) distance matrix, max 1; None when the dataset reads factors only
            (``with_factors(..., keep_D=False)``).
        mu: (N,) area measure, sums to 1.
        features: (N,K) descriptors, normalised if the dataset has a normaliser, else raw.
        label: class index.
        shape_id: the record's id (unique within one dataset only).
        key: the cache key (sha256 of the file's bytes, every preparation setting and the code
            version): it identifies the exact (D, μ, f) problem, e.g. as a warm-start fingerprint.
        U: (N,r) eigenvectors of D's r largest-|λ| eigenvalues, or None (no factors asked).
        s: (r,) those eigenvalues, largest |λ| first, or None; D ≈ U·diag(s)·Uᵀ.
    """

    D: Tensor | None
    mu: Tensor
    features: Tensor
    label: int
    shape_id: str
    key: str
    U: Tensor | None = None
    s: Tensor | None = None

    @property
    def rank(self) -> int | None:
        """r, the factors' rank, or None without factors."""
        return None if self.s is None else int(self.s.shape[0])

    @property
    def factors(self) -> LowRankMetric | None:
        """``LowRankMetric(U, s)``, or None without factors."""
        return None if self.U is None or self.s is None else LowRankMetric(self.U, self.s)


@dataclass(frozen=True)
class ShapeBatch:
    """Shapes padded to the batch's largest N; padding is inert for ``gw_solve(mask=...)``.

    Attributes:
        D: (B,N,N), 0 on padded rows and columns; None when the items carry no D.
        mu: (B,N), 0 on padding (each row sums to 1 over its real points).
        features: (B,N,K), 0 on padding.
        mask: (B,N) bool, False on padding.
        labels: (B,) int64.
        shape_ids: B record ids.
        keys: B cache keys (see :class:`ShapeItem`).
        factors: the items' D ≈ U·diag(s)·Uᵀ, or None: U (B,N,r_max), 0 on padded rows and on
            the columns past a shape's own rank; s (B,r_max), 0 past each shape's rank (so
            ``factors.dense()[b]`` is shape b's rank-r approximation, 0 on padding).
        ranks: B ranks of the items' factors (r_max = their max), or None without factors.
    """

    D: Tensor | None
    mu: Tensor
    features: Tensor
    mask: Tensor
    labels: Tensor
    shape_ids: list[str]
    keys: list[str]
    factors: LowRankMetric | None = None
    ranks: list[int] | None = None

    @property
    def metric(self) -> Tensor | LowRankMetric:
        """D as the metric alignment layer takes it: the factors when the items carry them
        (the GW products then cost O(M·N·r)), else the dense (B,N,N) D."""
        return self.factors if self.factors is not None else self.D

    def __len__(self) -> int:
        return len(self.keys)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ShapeBatch:
        """The batch with its tensors (factors included) on ``device``."""
        kw = {"device": device, "non_blocking": non_blocking}
        return ShapeBatch(
            None if self.D is None else self.D.to(**kw), self.mu.to(**kw),
            self.features.to(**kw), self.mask.to(**kw), self.labels.to(**kw),
            list(self.shape_ids), list(self.keys),
            None if self.factors is None else self.factors.to(**kw),
            None if self.ranks is None else list(self.ranks),
        )

    def pin_memory(self) -> ShapeBatch:
        """Called by ``DataLoader(pin_memory=True)``."""
        f = self.factors
        return ShapeBatch(
            None if self.D is None else self.D.pin_memory(), self.mu.pin_memory(),
            self.features.pin_memory(), self.mask.pin_memory(), self.labels.pin_memory(),
            self.shape_ids, self.keys,
            None if f is None else LowRankMetric(f.U.pin_memory(), f.s.pin_memory()), self.ranks,
        )


class ShapeDataset(Dataset):
    """Prepared shapes read from the cache on demand, one entry per item.

    Build it with :func:`~gwcnn_repro.data.preprocess.prepare_lazy_dataset`, which fills the
    cache first, or from records and keys known to be cached. Holds no arrays: it pickles small,
    so ``DataLoader`` workers get it cheaply.

    Args:
        records: the shapes, in index order.
        keys: ``keys[i]`` is the cache key of ``records[i]``.
        cache_dir: the cache folder; default ``settings.cache_root()/"shapes"``.
        normalizer: a fitted ``FeatureNormalizer`` applied to each item's features, or None (raw).
        dtype: dtype of the items' D, μ, features and factors (float32; float64 for gradient
            checks: U is stored in float32, so its float64 items carry float32 rounding).
        factor_rank: the items' factor rank (see :meth:`with_factors`); None: no factors.
        factor_tol: the tolerance of ``factor_rank="auto"``.
        keep_D: read the dense D too; False (only with factors): items and batches have D None.
        dense_d: the items' D is the entry's stored D; False: always U·diag(s)·Uᵀ from every
            eigenpair the entry stores (rank <= ``EIG_MAX_RANK``), whether or not it stores D
            (``data.dense_d``: lean entries, the same D from any cache).

    Raises:
        ValueError: records and keys of different lengths, a non-floating dtype, or bad factor
            settings.
    """

    def __init__(
        self,
        records: Sequence[ShapeRecord],
        keys: Sequence[str],
        cache_dir: str | Path | None = None,
        normalizer: FeatureNormalizer | None = None,
        dtype: torch.dtype = torch.float32,
        factor_rank: FactorRank = None,
        factor_tol: float = FACTOR_TOL,
        keep_D: bool = True,
        dense_d: bool = True,
    ):
        if len(records) != len(keys):
            raise ValueError(f"{len(records)} records but {len(keys)} keys")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be floating point, got {dtype}")
        if normalizer is not None and not normalizer.is_fitted:
            raise ValueError("normalizer must be fitted (see ShapeDataset.fit_normalizer)")
        _check_factor_settings(factor_rank, factor_tol, keep_D)
        self.records = list(records)
        self.keys = [str(k) for k in keys]
        self.cache = ShapeCache(cache_dir)
        self.normalizer = normalizer
        self.dtype = dtype
        self.factor_rank = factor_rank if factor_rank in (None, "auto") else int(factor_rank)
        self.factor_tol = float(factor_tol)
        self.keep_D = bool(keep_D)
        self.dense_d = bool(dense_d)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> ShapeItem:
        r = self.records[i]
        rebuilt_D = self.keep_D and not self.dense_d  # D from the eigenpairs, not the entry
        stored_D = self.keep_D and self.dense_d
        names = _ITEM_MEMBERS if stored_D else tuple(n for n in _ITEM_MEMBERS if n != "D")
        if self.factor_rank is not None or rebuilt_D:
            names = (*names, *_FACTOR_MEMBERS)
        z = self._load(i, names)
        if rebuilt_D:
            z = {**z, "D": factored_D(z["eig_U"], z["eig_s"])}
        f = z["features"]
        if self.normalizer is not None:
            f = self.normalizer.transform(f)
        U, s = self._factors(i, z) if self.factor_rank is not None else (None, None)
        return ShapeItem(
            D=_cast(z["D"], self.dtype) if self.keep_D else None,
            mu=_cast(z["mu"], self.dtype),
            features=_cast(f, self.dtype),
            label=int(r.label),
            shape_id=r.shape_id,
            key=self.keys[i],
            U=U,
            s=s,
        )

    def with_factors(
        self, rank: FactorRank, tol: float = FACTOR_TOL, keep_D: bool = True
    ) -> ShapeDataset:
        """The same shapes, with items carrying D ≈ U·diag(s)·Uᵀ (``ShapeItem.U``, ``.s``).

        Args:
            rank: an int r >= 1 (every shape at rank r; at most the R its entry stores, R =
                min(``EIG_MAX_RANK``, N)); ``"auto"``: per shape, the smallest r whose relative
                Frobenius error ‖D − D_r‖/‖D‖ is <= ``tol`` (``gw.lowrank.rank_for_tolerance``,
                capped at R: a shape whose error at R is above ``tol`` gets R); None: no factors
                (and D is read again).
            tol: the tolerance of ``"auto"`` (default ``FACTOR_TOL``).
            keep_D: also read the dense D; False: items and batches have ``D`` None and the
                entries' D is never read.

        Raises:
            ValueError: a rank that is not None, ``"auto"`` or an int >= 1, a tolerance that is
                not > 0, or ``keep_D=False`` without factors. A rank above an entry's R raises
                ``DatasetError`` when that item is read.
        """
        return self._subset(range(len(self)), self.normalizer, factor_rank=rank, factor_tol=tol,
                            keep_D=True if rank is None else keep_D)

    def _factors(self, i: int, z: dict[str, np.ndarray]) -> tuple[Tensor, Tensor]:
        """(N,r) U and (r,) s of item ``i`` at the dataset's rank, from its entry's members."""
        U_all, s_all = z["eig_U"], z["eig_s"]  # (N,R) float32, (N,) whole spectrum
        R = U_all.shape[1]
        if self.factor_rank == "auto":
            r = rank_for_tolerance(s_all, self.factor_tol, max_rank=R)
        else:
            r = int(self.factor_rank)  # type: ignore[arg-type]
            if r > R:
                rec = self.records[i]
                raise DatasetError(
                    f"shape {rec.shape_id} ({rec.path}): factor rank {r} requested, but its cache "
                    f"entry stores {R} eigenvectors (N = {U_all.shape[0]}, EIG_MAX_RANK = "
                    f"{EIG_MAX_RANK}); ask for a rank <= {R} or rank='auto'"
                )
        return _cast(U_all[:, :r], self.dtype), _cast(s_all[:r], self.dtype)

    @property
    def labels(self) -> np.ndarray:
        """(S,) int64 class labels."""
        return np.array([r.label for r in self.records], dtype=np.int64)

    def split(self, name: str) -> ShapeDataset:
        """The sub-dataset of one split (``"train"``, ``"val"`` or ``"test"``), same normaliser."""
        if name not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
        keep = [i for i, r in enumerate(self.records) if r.split == name]
        return self._subset(keep, self.normalizer)

    def subset(self, idx: Sequence[int]) -> ShapeDataset:
        """Shapes ``idx`` (in that order), with every setting of this dataset: normaliser,
        dtype, factors, ``keep_D`` and ``dense_d`` (a copy that dropped ``dense_d`` would ask
        a lean entry for the D it does not store)."""
        return self._subset(idx, self.normalizer)

    def with_normalizer(self, normalizer: FeatureNormalizer | None) -> ShapeDataset:
        """The same shapes, with items normalised by ``normalizer`` (None: raw features)."""
        return self._subset(range(len(self)), normalizer)

    def read_features(self, i: int) -> tuple[np.ndarray, tuple[str, ...]]:
        """Raw (N,K) float64 descriptors of shape ``i`` and their names, without reading D."""
        z = self._load(i, ("features", "feature_names"))
        return z["features"], tuple(str(s) for s in z["feature_names"])

    def fit_normalizer(
        self, split: str = "train", normalizer: FeatureNormalizer | None = None
    ) -> FeatureNormalizer:
        """A ``FeatureNormalizer`` fitted on the raw descriptors of one split.

        Reads only each entry's features (no D: about 1 % of the bytes at N = 1000 with 3
        channels), shape by shape.

        Args:
            split: the split to fit on (the training split).
            normalizer: an unfitted normaliser to fit (to choose its options); default
                ``FeatureNormalizer(feature_names)``.

        Returns:
            The fitted normaliser (the dataset is unchanged: see :meth:`with_normalizer`).
        """
        from gwcnn_repro.geometry import FeatureNormalizer

        idx = [i for i, r in enumerate(self.records) if r.split == split]
        if not idx:
            raise DatasetError(f"no {split!r} shapes to fit a FeatureNormalizer on")
        feats: list[np.ndarray] = []
        names: tuple[str, ...] | None = None
        for i in idx:
            f, n = self.read_features(i)
            if names is not None and n != names:
                raise DatasetError(
                    f"shape {self.records[i].shape_id} has features {n}, others {names}"
                )
            names = n
            feats.append(f)
        norm = normalizer if normalizer is not None else FeatureNormalizer(names)
        return norm.fit(feats)

    def _subset(
        self, idx: Sequence[int], normalizer: FeatureNormalizer | None, **factor_kw: object
    ) -> ShapeDataset:
        kw = {"factor_rank": self.factor_rank, "factor_tol": self.factor_tol,
              "keep_D": self.keep_D, "dense_d": self.dense_d, **factor_kw}
        return type(self)(
            [self.records[i] for i in idx],
            [self.keys[i] for i in idx],
            cache_dir=self.cache.root,
            normalizer=normalizer,
            dtype=self.dtype,
            **kw,  # type: ignore[arg-type]
        )

    def _load(self, i: int, names: Sequence[str]) -> dict[str, np.ndarray]:
        r = self.records[i]
        try:
            z = read_members(self.cache, self.keys[i], names)
        except LeanEntryError as e:
            raise LeanEntryError(f"shape {r.shape_id} ({r.path}): {e}") from None
        if z is None:
            raise DatasetError(
                f"shape {r.shape_id} ({r.path}): cache entry {self.keys[i][:16]}... under "
                f"{self.cache.root} is missing or corrupt; run prepare_lazy_dataset (or "
                "preprocess_dataset) with the same settings to recompute it"
            )
        return z


def _check_factor_settings(rank: FactorRank, tol: float, keep_D: bool) -> None:
    if rank is not None and rank != "auto":
        if isinstance(rank, bool) or not isinstance(rank, int | np.integer) or rank < 1:
            raise ValueError(f"factor rank must be None, 'auto' or an int >= 1, got {rank!r}")
    if not (isinstance(tol, int | float) and np.isfinite(tol) and tol > 0):
        raise ValueError(f"factor tolerance must be a finite number > 0, got {tol!r}")
    if not keep_D and rank is None:
        raise ValueError("keep_D=False needs factors (a factor rank): items would have no metric")


def _cast(a: np.ndarray, dtype: torch.dtype) -> Tensor:
    """One rounding from the cached float64, so items equal the entry to ``dtype`` rounding."""
    return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)


class LeanEntryError(DatasetError):
    """A lean shape-cache entry (no dense D) was asked for its D: a reader with the wrong
    ``dense_d``, not a corrupt entry."""


def read_members(
    cache: ShapeCache, key: str, names: Sequence[str]
) -> dict[str, np.ndarray] | None:
    """Only the named members of a cache entry, each checked against the entry's manifest.

    Like ``ShapeCache.get``, a corrupt entry (or one holding another key) is logged, deleted and
    reported as a miss; members not asked for are not read (nor checked). A lean entry asked
    for its D raises :class:`LeanEntryError` and is kept: it serves every reader of its
    eigenpairs (other jobs of a campaign among them).

    Args:
        cache: the cache to read.
        key: the entry's key.
        names: members among points, mu, D, features, feature_names, meta.

    Returns:
        ``{name: array}`` (meta as its json text in a 0-d array), or None on a miss.
    """
    unknown = [n for n in names if n not in _READABLE]
    if unknown:
        raise ValueError(f"unknown cache members {unknown}; choose among {_READABLE}")
    p = cache.entry_path(key)
    try:
        with open(p, "rb") as f:
            try:
                infos = {i.filename.removesuffix(".npy"): i for i in zipfile.ZipFile(f).infolist()}
            except zipfile.BadZipFile as e:
                raise CorruptEntryError(f"bad zip directory: {e}") from e
            want = ("key", *names)
            missing = [m for m in (*want, "manifest") if m not in infos]
            if missing == ["D"]:  # a lean entry (data.dense_d false): valid, kept
                raise LeanEntryError(
                    f"shape cache entry {p} is lean (no dense D: made with data.dense_d "
                    "false); read it with dense_d=False (D from its eigenpairs)")
            if missing:
                raise CorruptEntryError(f"missing members {missing}")
            manifest = json.loads(str(_read_member(f, infos["manifest"], None)))
            for name in want:
                if name not in manifest:
                    raise CorruptEntryError(f"manifest lacks {name}")
            out = {name: _read_member(f, infos[name], manifest[name]) for name in want}
        if str(out.pop("key")) != key:
            raise CorruptEntryError("entry holds another key")
    except FileNotFoundError:
        return None
    except LeanEntryError:  # a ValueError too, but not corrupt: kept
        raise
    except (CorruptEntryError, OSError, ValueError) as e:  # JSONDecodeError is a ValueError
        log.warning("cache entry %s is corrupt (%s); deleting it", p, e)
        p.unlink(missing_ok=True)
        return None
    return out


def collate_shapes(items: Sequence[ShapeItem]) -> ShapeBatch:
    """Pad shapes with different N into one batch (``DataLoader(collate_fn=collate_shapes)``).

    Padding is 0 in D, μ and features and False in the mask, so ``gw_solve(..., mask=mask)`` and
    ``MetricAlignment(..., mask=mask)`` give each shape the map it gets alone. Factors, when the
    items carry them, are padded with zero rows (padded points) and zero columns and eigenvalues
    (ranks below r_max), which add nothing to U·diag(s)·Uᵀ.

    Args:
        items: B items sharing K, dtype and device, all with D or all without, all with factors
            or all without.

    Returns:
        A :class:`ShapeBatch` with N the largest of the items' point counts.
    """
    if not items:
        raise ValueError("collate_shapes needs at least one item")
    ks = {it.features.shape[1] for it in items}
    if len(ks) != 1:
        raise ValueError(f"items have different descriptor counts K: {sorted(ks)}")
    for what, has in (("D", [it.D is not None for it in items]),
                      ("factors", [it.U is not None for it in items])):
        if any(has) and not all(has):
            raise ValueError(f"some items carry {what} and some do not: {has}")
    B, N, K = len(items), max(it.mu.shape[0] for it in items), ks.pop()
    like = items[0].mu
    mask = torch.zeros(B, N, dtype=torch.bool, device=like.device)  # (B,N)
    for b, it in enumerate(items):
        mask[b, : it.mu.shape[0]] = True
    return ShapeBatch(
        D=_pad_stack([it.D for it in items], (N, N)) if items[0].D is not None else None,
        mu=_pad_stack([it.mu for it in items], (N,)),
        features=_pad_stack([it.features for it in items], (N, K)),
        mask=mask,
        labels=torch.tensor([it.label for it in items], dtype=torch.long),
        shape_ids=[it.shape_id for it in items],
        keys=[it.key for it in items],
        factors=_pad_factors(items, N) if items[0].U is not None else None,
        ranks=[it.rank for it in items] if items[0].U is not None else None,  # type: ignore[misc]
    )


def _pad_stack(ts: Sequence[Tensor], size: tuple[int, ...]) -> Tensor:
    """(B, *size) the tensors zero-padded at the end of each dim (stacked when none is short)."""
    if all(tuple(t.shape) == size for t in ts):  # no padding: skip the zero fill
        return torch.stack(list(ts))
    out = ts[0].new_zeros(len(ts), *size)
    for b, t in enumerate(ts):
        out[(b, *(slice(0, n) for n in t.shape))] = t
    return out


def _pad_factors(items: Sequence[ShapeItem], N: int) -> LowRankMetric:
    """U (B,N,r_max) and s (B,r_max), zero past each item's N rows and r columns."""
    r_max = max(it.rank for it in items)  # type: ignore[type-var]
    U = _pad_stack([it.U for it in items], (N, r_max))  # type: ignore[misc]
    s = _pad_stack([it.s for it in items], (r_max,))  # type: ignore[misc]
    return LowRankMetric(U, s)
