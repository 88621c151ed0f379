"""The solver's settings, in one place: every default of the GW layer is written here only.

After OTT-JAX's split (``ott/solvers/quadratic/gromov_wasserstein.py``) between the problem
(the metrics and measures: :func:`gw_solve`'s arguments), the solver's settings (this
dataclass) and the output (:class:`~gwcnn_repro.gw.GWSolution`). The Hydra group ``solver``
holds exactly these keys (``conf/solver/paper.yaml``), the layer, the fixed-D0 maps and the
Siamese stage take one ``GWSettings``, and :meth:`GWSettings.key_fields` is the one place that
says which settings define a Γ (the Γ cache and the warm-start fingerprints both use it).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING

from gwcnn_repro.errors import SettingError

if TYPE_CHECKING:
    import torch

#: dtypes a stored Γ may take (the Siamese warm-start store, the fixed-D0 Γ cache).
STORE_DTYPES = ("float16", "bfloat16", "float32", "float64")


@dataclass(frozen=True)
class GWSettings:
    """Settings of the entropic GW solve (Solomon et al. 2016, Alg. 1; paper §3.2).

    Attributes:
        alpha: entropic regularisation α of Eq. 1 (paper: 0.005, with both metrics normalised
            to a maximum of 1).
        n_iter_cold: outer iterations from the product coupling: a shape's first map, and every
            fixed-D0 map (paper: 50).
        n_iter_warm: outer iterations from a stored Γ (paper: 5, warm-started from the previous
            epoch).
        n_iter_grad: how many of the last outer iterations a backward differentiates, cold or
            warm; None: ``n_iter_warm`` (the paper differentiates its 5 warm iterations; a cold
            solve then differentiates its last 5 from the 45th iterate, at a ninth of the memory
            and backward time of all 50). ``n_iter_cold`` differentiates a cold chain whole.
        eta: step size η of Alg. 1 in (0, 1]; 1 is the plain fixed-point iteration.
        sinkhorn_tol: relative L1 marginal error at which each Sinkhorn projection stops.
        sinkhorn_max_iter: cap on the scaling iterations of one projection.
        store_dtype: dtype of a stored Γ (warm-start store, fixed-D0 Γ cache): float16 (2 MB a
            1000-point shape on a 32×32 grid) changes images by < 1e-3 relative.
        d_rank: the shape metric D in the GW products: None (dense), "auto" (the truncated
            eigendecomposition with the smallest rank whose relative Frobenius error is at most
            ``d_rank_tol``) or an int (that rank).
        d_rank_tol: the relative Frobenius error ``d_rank="auto"`` allows.
        d0_rank: the same for a *fixed* grid metric D0 (cold maps, fixed-grid cells); a learned
            D0 is always dense.
    """

    alpha: float = 0.005
    n_iter_cold: int = 50
    n_iter_warm: int = 5
    n_iter_grad: int | None = None
    eta: float = 1.0
    sinkhorn_tol: float = 1e-6
    sinkhorn_max_iter: int = 2000
    store_dtype: str = "float16"
    d_rank: int | str | None = None
    d_rank_tol: float = 5e-3
    d0_rank: int | str | None = None

    def __post_init__(self) -> None:
        self.validate()

    # -- checks --------------------------------------------------------------------------------

    def validate(self, prefix: str = "solver") -> None:
        """Raise :class:`SettingError` naming the first bad field, its value and what is allowed."""

        def bad(name: str, allowed: str) -> SettingError:
            return SettingError(
                f"{prefix}.{name}={getattr(self, name)!r} is not allowed: {allowed}"
            )

        if not _is_real(self.alpha) or not self.alpha > 0:
            raise bad("alpha", "a number > 0 (paper: 0.005)")
        for name in ("n_iter_cold", "n_iter_warm", "sinkhorn_max_iter"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise bad(name, "an integer >= 1")
        if self.n_iter_grad is not None and (
            not _is_int(self.n_iter_grad) or not 1 <= self.n_iter_grad
        ):
            raise bad("n_iter_grad", "null (= n_iter_warm) or an integer >= 1")
        if not _is_real(self.eta) or not 0 < self.eta <= 1:
            raise bad("eta", "a number in (0, 1]")
        if not _is_real(self.sinkhorn_tol) or not 0 < self.sinkhorn_tol < 1:
            raise bad("sinkhorn_tol", "a number in (0, 1)")
        if self.store_dtype not in STORE_DTYPES:
            raise bad("store_dtype", f"one of {STORE_DTYPES}")
        for name in ("d_rank", "d0_rank"):
            v = getattr(self, name)
            if not (v is None or v == "auto" or (_is_int(v) and v >= 1)):
                raise bad(name, "null (dense), 'auto' or an integer >= 1")
        if not _is_real(self.d_rank_tol) or not 0 < self.d_rank_tol < 1:
            raise bad("d_rank_tol", "a number in (0, 1)")

    # -- derived -------------------------------------------------------------------------------

    @property
    def grad_iters(self) -> int:
        """Outer iterations a backward differentiates (``n_iter_grad`` or ``n_iter_warm``)."""
        return self.n_iter_warm if self.n_iter_grad is None else self.n_iter_grad

    def grad_iters_for(self, n_iter: int) -> int:
        """Iterations differentiated in a solve of ``n_iter`` outer iterations."""
        return min(self.grad_iters, n_iter)

    @property
    def store_torch_dtype(self) -> torch.dtype:
        import torch  # here, so that reading and checking settings never imports torch

        return getattr(torch, self.store_dtype)

    def key_fields(self) -> dict:
        """The settings that define a Γ, by name: the one source of the Γ cache keys and of
        the warm-start fingerprints. The backward's ``n_iter_grad`` never changes a Γ, and
        neither does the store dtype of the warm-start store (the Γ cache adds it itself)."""
        d = asdict(self)
        d.pop("n_iter_grad")
        d.pop("store_dtype")
        if self.d_rank != "auto" and self.d0_rank != "auto":
            d.pop("d_rank_tol")
        return d

    def key(self) -> str:
        """16 hex digits of :meth:`key_fields` (stable across processes and versions of Python)."""
        text = json.dumps(self.key_fields(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
