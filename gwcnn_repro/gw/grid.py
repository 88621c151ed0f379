"""The canonical domain Σ0: a k×k grid, its (distorted) metric D0, D4 symmetries, learnable D0.

Shape legend: k grid side, M = k·k cells, cell index m = r·k + c for row r and column c (so a
length-M vector reshapes row-major to a (k,k) image).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from gwcnn_repro.errors import GWInputError


def grid_points(
    k: int,
    distortion: tuple[float, float] = (1.0, 1.0),
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Cell centres of a k×k grid on [0,1]², optionally distorted (paper §4).

    With ``distortion`` = (sx, sy) the centres move to x' = x·(1 + (sx − 1)·y) and
    y' = y·(1 + (sy − 1)·x), applied to the original coordinates; (1, 1) gives the regular
    grid. The paper uses (1.1, 1.2) to break the grid's symmetries, which would otherwise make
    the GW map ambiguous. (The paper calls these factors αx, αy; they are unrelated to the
    solver's entropic α.)

    Returns:
        (M, 2) points, column 0 = x (grows with c), column 1 = y (grows with r).
    """
    if k < 1:
        raise GWInputError(f"grid size must be >= 1, got {k}")
    sx, sy = _distortion(distortion)
    t = torch.linspace(0.0, 1.0, k, dtype=torch.float64) if k > 1 else torch.zeros(1)
    y, x = torch.meshgrid(t, t, indexing="ij")  # (k,k): y varies along rows
    x, y = x.reshape(-1), y.reshape(-1)
    xd = x * (1.0 + (sx - 1.0) * y)
    yd = y * (1.0 + (sy - 1.0) * x)
    return torch.stack([xd, yd], dim=-1).to(dtype=dtype, device=device)


def _distortion(distortion: Sequence[float]) -> tuple[float, float]:
    try:
        sx, sy = (float(v) for v in distortion)
    except (TypeError, ValueError):
        raise GWInputError(f"distortion must be a pair (sx, sy), got {distortion!r}") from None
    if not (sx > 0 and sy > 0):
        raise GWInputError(f"distortion factors must be positive, got {distortion!r}")
    return sx, sy


def grid_metric(points: Tensor, normalize: bool = True) -> Tensor:
    """Euclidean distance matrix (M,M) of grid points, divided by its maximum (paper §3.2)."""
    D0 = torch.cdist(points.double(), points.double())
    if normalize and D0.max() > 0:
        D0 = D0 / D0.max()
    return D0.to(points.dtype)


def make_grid_metric(
    k: int = 32,
    kind: str = "distorted",
    distortion: tuple[float, float] = (1.1, 1.2),
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """D0 for ``kind`` "regular" or "distorted" (``distortion`` = (sx, sy) only used for the
    latter, see :func:`grid_points`)."""
    if kind == "regular":
        pts = grid_points(k, (1.0, 1.0), dtype, device)
    elif kind == "distorted":
        pts = grid_points(k, distortion, dtype, device)
    else:
        raise GWInputError(f"grid kind must be 'regular' or 'distorted', got {kind!r}")
    return grid_metric(pts)


# The dihedral group D4 of the square as (number of quarter turns, transpose first).
D4: tuple[tuple[int, bool], ...] = tuple((r, t) for t in (False, True) for r in range(4))


def apply_d4(images: Tensor, element: int) -> Tensor:
    """Apply the ``element``-th of the 8 symmetries of the square to (..., k, k) images."""
    if not 0 <= element < 8:
        raise GWInputError(f"D4 has 8 elements, got index {element}")
    turns, transpose = D4[element]
    out = images.transpose(-1, -2) if transpose else images
    return torch.rot90(out, turns, dims=(-2, -1))


def d4_orbit(images: Tensor) -> Tensor:
    """All 8 symmetric copies: (..., k, k) -> (8, ..., k, k), for augmentation (paper Table 2)."""
    return torch.stack([apply_d4(images, g) for g in range(8)])


def d4_cell_permutation(k: int, element: int) -> Tensor:
    """Permutation p of the M cells with apply_d4(x.view(k,k)).reshape(-1) == x[p]."""
    idx = torch.arange(k * k).reshape(k, k)
    return apply_d4(idx, element).reshape(-1)


def _softplus_inverse(x: Tensor) -> Tensor:
    # log(exp(x) − 1), written stably for large x.
    return x + torch.log(-torch.expm1(-x))


class LearnableMetric(nn.Module):
    """A learnable grid metric D0 that stays symmetric, non-negative and zero on the diagonal.

    D0 = softplus((W + Wᵀ)/2) ⊙ (1 − I). W is initialised so that D0 equals ``init`` exactly
    (off the diagonal), and every gradient step keeps the three properties by construction.

    Args:
        init: (M,M) initial metric (e.g. :func:`make_grid_metric`); must be symmetric with
            positive off-diagonal entries.
        learnable: if False, W is a buffer and D0 stays fixed (the "no learning" rows of
            Table 2).
    """

    def __init__(self, init: Tensor, learnable: bool = True):
        super().__init__()
        if init.ndim != 2 or init.shape[0] != init.shape[1]:
            raise GWInputError(f"initial metric must be square, got {tuple(init.shape)}")
        M = init.shape[0]
        off = ~torch.eye(M, dtype=torch.bool, device=init.device)
        if M > 1 and not bool((init[off] > 0).all()):
            raise GWInputError("initial metric must be positive off the diagonal")
        if not torch.allclose(init, init.T):
            raise GWInputError("initial metric must be symmetric")
        W = torch.where(off, _softplus_inverse(init.clamp_min(1e-12)), torch.zeros_like(init))
        if learnable:
            self.W = nn.Parameter(W)
        else:
            self.register_buffer("W", W)
        self.register_buffer("offdiag", off.to(init.dtype))

    @property
    def size(self) -> int:
        return int(self.W.shape[0])

    def forward(self) -> Tensor:
        """(M,M) the current D0."""
        S = 0.5 * (self.W + self.W.T)
        return nn.functional.softplus(S) * self.offdiag

    @classmethod
    def grid(cls, k: int = 32, kind: str = "distorted", learnable: bool = True, **kw):
        """A LearnableMetric initialised from a (distorted) k×k grid."""
        return cls(make_grid_metric(k, kind, **kw), learnable=learnable)


def images_from_cells(values: Tensor, k: int) -> Tensor:
    """(B, M, K) per-cell values -> (B, K, k, k) images."""
    B, M, K = values.shape
    if M != k * k:
        raise GWInputError(f"{M} cells do not form a {k}x{k} grid")
    return values.transpose(1, 2).reshape(B, K, k, k)


__all__: Sequence[str] = (
    "D4",
    "LearnableMetric",
    "apply_d4",
    "d4_cell_permutation",
    "d4_orbit",
    "grid_metric",
    "grid_points",
    "images_from_cells",
    "make_grid_metric",
)
