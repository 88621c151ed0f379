"""What the figures read: a cell's prepared data, one shape with its mesh, Γ at a D0, and the
rules that pick classes and feature points deterministically.

Shape legend: S shapes, n one shape's points, K channels, k grid side, M = k·k cells, p marked
points, V / F mesh vertices / faces.

:func:`load_cell_data` is stage 1 of a cell, :func:`~gwcnn_repro.train.experiment.prepare_cell_data`
(index, preprocess through the shared shape cache, normalise on the training split, the cell's
channels, the initial D0 ``cfg.grid.initial``), and :class:`FigureData` *is* that stage's
:class:`~gwcnn_repro.train.experiment.CellData` with the config beside it, so a figure sees
exactly the descriptors a table cell of the same settings sees and can be handed to the other
stages as it is. Images come from stage 3,
:func:`~gwcnn_repro.train.experiment.map_shapes` (restricted to the figure's shapes), and Γ from
the same Γ cache (``cfg.paths.gamma``, keyed by :func:`~gwcnn_repro.train.mapping.map_key` with
``cfg.solver``): a figure drawn after a table cell at the same D0 solves nothing.
``cfg.paths.gamma_readonly`` lists further Γ folders that are only read (entries found there are
copied into ``cfg.paths.gamma`` before mapping), so a figure can reuse another run's maps
without writing into its cache.

The stages are looked up on :mod:`gwcnn_repro.train.experiment` when called (not imported by
name), so there is one wiring, and tests can count that the figures go through it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gwcnn_repro.data.dataset import read_members
from gwcnn_repro.errors import DatasetError
from gwcnn_repro.gw.warm_store import tensor_fingerprint
from gwcnn_repro.train import experiment
from gwcnn_repro.train.config import CellConfig
from gwcnn_repro.train.experiment import CellData, MappedShapes
from gwcnn_repro.train.mapping import GammaCache, map_key

DATASET_NAMES = {"shrec": "SHREC'11", "modelnet": "ModelNet", "synthetic": "synthetic",
                 "folder": "folder"}
#: Marked points compared by exhaustive search over permutations up to this many.
MAX_MATCHED_POINTS = 7
#: Permutations within this share of Σ DA² of the best are "tied" (a mirror image of a pose
#: costs about the same: poses of one class differ by a few % of the distance energy).
SYMMETRY_TIE = 0.02


@dataclass(frozen=True)
class FigureShape:
    """One prepared shape with the mesh it was sampled from, in the same (unit-area) frame.

    Attributes:
        index: position in the cell's dataset.
        shape_id, class_name, split: from the record.
        points: (n,3) sample positions; mu: (n,) area weights; D: (n,n) distances, max 1.
        features: (n,K) descriptors, normalised as the cell's classifier sees them.
        feature_names: K channel names.
        vertices, faces: (V,3), (F,3) the mesh, moved into the points' frame.
    """

    index: int
    shape_id: str
    class_name: str
    split: str
    points: np.ndarray
    mu: np.ndarray
    D: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...]
    vertices: np.ndarray
    faces: np.ndarray

    @property
    def label(self) -> str:
        return f"{self.class_name} {self.shape_id}"


@dataclass
class FigureData(CellData):
    """Stage 1's :class:`~gwcnn_repro.train.experiment.CellData` of a cell, with its config.

    Attributes (besides the stage's ``data``, ``class_names``, ``skipped``, ``D0_init``,
    ``preprocess_s``, ``n_prepared``):
        cfg: the cell's settings: the solver and Γ cache of every map, the classifier of Fig. 9.
    """

    # keyword-only: CellData's last fields have defaults (n_prepared), so a positional field
    # after them is a TypeError when the module is imported
    cfg: CellConfig = dataclasses.field(kw_only=True)

    @classmethod
    def of(cls, data: CellData, cfg: CellConfig) -> FigureData:
        """The stage's result ``data`` of ``cfg``, as a figure reads it."""
        return cls(**{f.name: getattr(data, f.name) for f in dataclasses.fields(CellData)},
                   cfg=cfg)

    @property
    def records(self):
        return self.data.records

    @property
    def grid_size(self) -> int:
        return self.cfg.grid.size

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(self.cfg.features.use)

    @property
    def dataset_name(self) -> str:
        """The dataset as captions name it."""
        return DATASET_NAMES.get(self.cfg.data.dataset, self.cfg.data.dataset)

    @property
    def D0_label(self) -> str:
        """``D0_init`` as captions name it: "distorted grid" or "regular grid"."""
        return f"{self.cfg.grid.initial} grid"

    @property
    def gamma_readonly(self) -> tuple[Path, ...]:
        return tuple(Path(p) for p in self.cfg.paths.gamma_readonly)

    def indices(self, class_name: str, split: str | None = "train") -> list[int]:
        """Dataset positions of a class's shapes (of one split, or all when None), in order."""
        return [i for i, r in enumerate(self.records)
                if r.class_name == class_name and (split is None or r.split == split)]

    def pick_classes(self, preferred: Sequence[str] | None, n: int) -> list[str]:
        """The first ``n`` of ``preferred`` that the dataset has, topped up with the dataset's
        classes by label (so a SHREC'11 setting still draws on the synthetic smoke set)."""
        have = list(self.class_names)
        out = [c for c in (preferred or ()) if c in have][:n]
        out += [c for c in have if c not in out][: n - len(out)]
        if len(out) < n:
            raise DatasetError(f"figure needs {n} classes, the dataset has {len(have)}")
        return out

    def pick_shapes(self, class_name: str, n: int, split: str | None = "train") -> list[int]:
        idx = self.indices(class_name, split) or self.indices(class_name, None)
        if len(idx) < n:
            raise DatasetError(f"class {class_name!r} has {len(idx)} shapes, the figure needs {n}")
        return idx[:n]

    def shape(self, i: int) -> FigureShape:
        """Shape ``i`` with its mesh (read from the record's file and moved into the frame)."""
        from gwcnn_repro.geometry import load_mesh

        ds = self.data.ds
        item = self.data[i]
        z = read_members(ds.cache, ds.keys[i], ("points", "meta"))
        if z is None:
            raise DatasetError(f"cache entry of {self.records[i].shape_id} vanished")
        meta = json.loads(str(z["meta"]))
        mesh = load_mesh(self.records[i].path)
        c = np.asarray(meta.get("frame_center", [0.0, 0.0, 0.0]))
        s = float(meta.get("frame_scale", 1.0))
        r = self.records[i]
        return FigureShape(
            index=i, shape_id=r.shape_id, class_name=r.class_name, split=r.split,
            points=np.asarray(z["points"], float), mu=item.mu.double().numpy(),
            D=item.D.double().numpy(), features=item.features.double().numpy(),
            feature_names=self.feature_names, vertices=(mesh.vertices - c) * s,
            faces=np.asarray(mesh.faces),
        )

    def maps(self, D0: Tensor, idx: Sequence[int] | None = None) -> MappedShapes:
        """Stage 3 (cold maps through the Γ cache) at D0, of every shape or of shapes ``idx``."""
        data = self if idx is None else self.restrict(idx)
        self._copy_readonly(data.data.ds.keys, D0)
        return experiment.map_shapes(data, D0, self.cfg, timings=False)

    def images(self, idx: Sequence[int], D0: Tensor) -> Tensor:
        """(S,K,k,k) cold images of shapes ``idx`` at D0 (through the Γ cache)."""
        return self.maps(D0, idx).images

    def gammas(self, idx: Sequence[int], D0: Tensor) -> list[np.ndarray]:
        """Γ (M,n) float64 of shapes ``idx`` at D0 (a density: Γᵀμ0 = 1, Γμ = 1)."""
        self.maps(D0, idx)
        cache, h, M = GammaCache(self.cfg.paths.gamma), _d0_hash(D0), D0.shape[0]
        out = []
        for i in idx:
            n = len(self.data.ds[i].mu)
            g = cache.get(map_key(self.data.ds.keys[i], h, self.cfg.solver), (M, n))
            if g is None:
                raise DatasetError(f"Γ of {self.records[i].shape_id} missing right after mapping")
            out.append(g.astype(np.float64))
        return out

    def _copy_readonly(self, keys: Sequence[str], D0: Tensor) -> None:
        if not self.gamma_readonly:
            return
        h = _d0_hash(D0)
        dst = GammaCache(self.cfg.paths.gamma)
        for key in keys:
            mk = map_key(key, h, self.cfg.solver)
            if dst.path(mk).exists():
                continue
            for root in self.gamma_readonly:
                src = GammaCache(root).path(mk)
                if src.is_file():
                    dst.path(mk).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src, dst.path(mk))
                    break


def _d0_hash(D0: Tensor) -> str:
    return tensor_fingerprint(D0.detach().float().cpu())  # as map_images keys it


def load_cell_data(cfg: CellConfig) -> FigureData:
    """Stage 1 of the cell ``cfg`` (:func:`~gwcnn_repro.train.experiment.prepare_cell_data`),
    as the figures read it; the Γ folders are ``cfg.paths.gamma`` and ``.gamma_readonly``.

    Raises:
        SettingError: a bad setting; DatasetError: the dataset is missing or a split is empty.
    """
    return FigureData.of(experiment.prepare_cell_data(cfg), cfg)


# --- deterministic point picks ------------------------------------------------------------------


def farthest_points(D: np.ndarray, p: int) -> np.ndarray:
    """(p,) farthest-point sampling on the distance matrix D (n,n): the first point is the most
    eccentric one (largest distance to any other), each next one the farthest from those
    chosen. On a geodesic D these are the shape's extremities (limb tips, head, tail)."""
    D = np.asarray(D)
    chosen = [int(np.argmax(D.max(1)))]
    d = D[chosen[0]].copy()
    for _ in range(1, p):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, D[nxt])
    return np.array(chosen)


def match_points(DA: np.ndarray, DB: np.ndarray, xa: np.ndarray | None = None,
                 xb: np.ndarray | None = None) -> np.ndarray:
    """The permutation π of B's p points whose pairwise distances best match A's:
    argmin_π Σ_ij (DA_ij − DB_π(i)π(j))², by exhaustive search (p <= MAX_MATCHED_POINTS).

    A small GW problem between the two point sets solved exactly: it pairs extremities by what
    they are (the tail is far from both hands) without any map to the grid. Distances cannot
    tell a shape from its mirror image (left hand from right), so when positions ``xa``, ``xb``
    (p,3, in frames centred on each shape) are given, the permutations within
    ``SYMMETRY_TIE`` of the best cost are ranked by handedness: how many triples of points have
    the same orientation (sign of det[x_i, x_j, x_k]) on both shapes.
    """
    p = len(DA)
    if p > MAX_MATCHED_POINTS:
        raise ValueError(f"match_points takes at most {MAX_MATCHED_POINTS} points, got {p}")
    perms = [np.array(q) for q in itertools.permutations(range(p))]
    costs = np.array([((DA - DB[np.ix_(q, q)]) ** 2).sum() for q in perms])
    best = int(np.argmin(costs))
    if xa is None or xb is None or p < 3:
        return perms[best]
    ties = np.flatnonzero(costs <= costs[best] + SYMMETRY_TIE * float((DA**2).sum()))
    triples = list(itertools.combinations(range(p), 3))
    sa = np.array([np.sign(np.linalg.det(xa[list(t)])) for t in triples])

    def handedness(q: np.ndarray) -> float:
        sb = np.array([np.sign(np.linalg.det(xb[q[list(t)]])) for t in triples])
        return float((sa == sb).sum())

    return perms[max(ties, key=lambda i: (handedness(perms[i]), -costs[i]))]


def region(D: np.ndarray, centre: int, radius: float) -> np.ndarray:
    """(n,) float indicator of the points within geodesic ``radius`` (D's units) of ``centre``."""
    return (np.asarray(D)[centre] <= radius).astype(np.float64)


def to_points(gamma: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Per-cell values (M,) or (M,C) back on the shape: (n,) or (n,C) = Γᵀ·diag(μ0)·cells.

    The adjoint of the layer's f0 = Γ·diag(μ)·f (μ0 uniform = 1/M); since Γᵀμ0 = 1 each point
    gets a weighted mean of the cells it is matched to, in the cells' units.
    """
    M = gamma.shape[0]
    return gamma.T @ (np.asarray(cells, np.float64) / M)


def to_grid(gamma: np.ndarray, mu: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-point values (n,) or (n,C) on the grid: (M,) or (M,C) = Γ·diag(μ)·values, the
    layer's map (a constant c maps to c everywhere, since Γμ = 1)."""
    v = np.asarray(values, np.float64)
    w = mu[:, None] * v if v.ndim == 2 else mu * v
    return gamma @ w


def as_tensor(a) -> Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)
