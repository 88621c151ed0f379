"""The products of Alg. 1, D0·T·D, and their adjoints, with either metric dense or factored.

Shape legend: B batch, M grid cells, N shape points, r rank of D, q rank of D0.

Each outer iteration forms the log-kernel C = (η/α)·D0·T·D + 1·Gᵀ (G: the warm-start
potentials; the fast loop works in base-2 logs and passes the scale (η/α)·log2(e)). Dense, that
is two GEMMs, 2M²N + 2MN² FLOPs. With D = U·diag(s)·Uᵀ (a
:class:`~gwcnn_repro.gw.lowrank.LowRankMetric`) it is D0·((T·U)·diag(s))·Uᵀ, 2MNr + 2M²r + 2MNr,
and with D0 = U0·diag(s0)·U0ᵀ as well U0·((diag(s0)·U0ᵀ·T·U)·diag(s))·Uᵀ, about 4MNr (Scetbon,
Peyré, Cuturi, ICML 2022, factor the costs the same way; the coupling stays full-rank). In the
factored forms the last GEMM also adds G, as a column of ones on the left and the row Gᵀ on the
right, which saves a (B,M,N) pass over C, and the coupling may stay factored as diag(u)·K·diag(v)
(:class:`~gwcnn_repro.gw._sinkhorn.ScaledKernel`), which saves forming it.

The implicit backward needs, for gA = ∂L/∂(D0·T·D) (B,M,N) at the previous coupling T,

    ∂L/∂D0 = gA·Dᵀ·Tᵀ (dense D0),   ∂L/∂D = (D0·T)ᵀ·gA (dense D),   ∂L/∂T = D0ᵀ·gA·Dᵀ,

and takes them in the form the forward used, so the gradient in a dense D0 is the exact gradient
of the factored problem Γ(D0, U·diag(s)·Uᵀ). Factors are constants: no gradient reaches U, s.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gwcnn_repro.gw._sinkhorn import ScaledKernel
from gwcnn_repro.gw.lowrank import LowRankMetric


class GWProducts:
    """D0·T·D in whichever form each metric comes, for the fast loop and the backward.

    Args:
        D0: (M,M) or (B,M,M) dense grid metric, or None when ``F0`` is given.
        F0: the grid metric factored, U0 (M,q) or (B,M,q) and s0 (q,) or (B,q); or None.
        D: (B,N,N) dense shape metric, or None when ``F`` is given.
        F: the shape metric factored, U (B,N,r) and s (B,r) (zero rows on padding); or None.
        scale: the factor of D0·T·D in the log-kernel: η/α, or η/α·log2(e) for the fast
            loop's base-2 kernel.
    """

    def __init__(
        self,
        D0: Tensor | None,
        F0: LowRankMetric | None,
        D: Tensor | None,
        F: LowRankMetric | None,
        scale: float,
    ):
        if (D0 is None) == (F0 is None) or (D is None) == (F is None):
            raise ValueError("GWProducts: give each metric exactly one form")
        self.D0, self.F0, self.D, self.F, self.scale = D0, F0, D, F, scale
        #: T·U of the last :meth:`kernel_into` in the "left" form (else None): the backward's
        #: gradient in D0 needs T·U at each differentiated coupling, the very product the
        #: forward formed (bit for bit: the same GEMM on the same operands), so the forward keeps
        #: it for the couplings it keeps and :meth:`adjoint` takes it instead of recomputing.
        self.last_TU: Tensor | None = None

    @property
    def dense(self) -> bool:
        return self.F0 is None and self.F is None

    @property
    def fuses_row_shift(self) -> bool:
        """Whether :meth:`kernel_into` adds a row shift f (the factored forms do)."""
        return not self.dense

    # -- the metrics applied to the left (D0) or the right (D) of an (B,M,·) / (B,·,N) block --

    def _d0(self, X: Tensor) -> Tensor:
        """D0·X for X (B,M,k)."""
        if self.F0 is None:
            if self.D0.ndim == 3:
                return torch.bmm(self.D0, X)
            # A shared D0: one (M,M)x(M,B·k) product (matmul's broadcast was 1.7x slower).
            B, M, k = X.shape
            if B == 1:
                return torch.mm(self.D0, X[0])[None]
            Y = torch.mm(self.D0, X.transpose(0, 1).reshape(M, B * k))  # (M,B·k)
            return Y.reshape(M, B, k).transpose(0, 1)
        U0, s0 = self.F0.U, self.F0.s
        return torch.matmul(U0, s0[..., :, None] * torch.matmul(U0.transpose(-1, -2), X))

    def kernel(self, T: Tensor) -> Tensor:
        """(B,M,N) (η/α)·D0·T·D by plain differentiable ops (the unrolled reference)."""
        if self.F is None:
            return torch.matmul(self._d0(T), self.D) * self.scale
        U, s = self.F.U, self.F.s
        X = self._d0(torch.bmm(T, U) * s[:, None, :])  # (B,M,r)
        return torch.bmm(X, U.transpose(1, 2)) * self.scale

    # -- the fast loop ---------------------------------------------------------------------

    def prepare(self, T0: Tensor) -> None:
        """Allocate the work buffers of :meth:`kernel_into` for couplings like T0 (B,M,N).

        The factored forms write C = [L, 1, f]·[R; Gᵀ; 1ᵀ] with one of L, R constant: the
        "left" form L = D0·(T·U) (B,M,r), R = diag(scale·s)·Uᵀ; the "right" form L = U0
        (B,M,q), R = diag(scale·s0)·U0ᵀ·T·D (B,q,N). With both metrics factored, the form of
        the smaller rank is used: its two (M,N)-sized GEMMs cost 2MN·min(q, r) each.
        """
        B, M, N = T0.shape
        if self.dense:
            # η/α folded into D0 once, so the GEMMs need no extra pass.
            D0s = self.D0 * self.scale
            self._D0x = D0s.expand(B, M, M) if self.D0.ndim == 2 else D0s
            self._work = torch.empty_like(T0)  # (B,M,N) D0·T
            return
        q = None if self.F0 is None else self.F0.rank
        r = None if self.F is None else self.F.rank
        self._left = q is None or (r is not None and r < q)
        opts = dict(dtype=T0.dtype, device=T0.device)
        if self._left:
            U, s = self.F.U, self.F.s
            k = r
            self._R = torch.empty(B, k + 2, N, **opts)
            self._R[:, :k, :] = (s * self.scale)[:, :, None] * U.transpose(1, 2)
            self._L = torch.empty(B, M, k + 2, **opts)
        else:
            k = q
            self._L = torch.empty(B, M, k + 2, **opts)
            self._L[:, :, :k] = self.F0.U.expand(B, M, k)
            self._U0t = self._L[:, :, :k].transpose(1, 2).contiguous()  # (B,q,M)
            self._R = torch.empty(B, k + 2, N, **opts)
            self._s0x = (self.F0.s * self.scale).expand(B, k)[:, :, None]  # (B,q,1)
        # The last two columns add the column potentials G and a row shift f in the GEMM.
        self._L[:, :, k] = 1.0
        self._R[:, k + 1, :] = 1.0
        self._k = k

    def kernel_into(
        self, T: Tensor | ScaledKernel, G: Tensor | None, out: Tensor, f: Tensor | None = None
    ) -> Tensor:
        """out (B,M,N) = scale·D0·T·D + 1·Gᵀ (+ f·1ᵀ), no autograd; :meth:`prepare` first.

        With a factored metric, T may stay factored as diag(u)·K·diag(v) (a
        :class:`ScaledKernel`): T·U = u ⊙ (K·(v ⊙ U)) needs only (N,r) and (B,M,r) scalings;
        and a row shift f (B,M) is added inside the GEMM (the dense product ignores f: check
        :attr:`fuses_row_shift`).
        """
        if self.dense:
            if isinstance(T, ScaledKernel):
                raise ValueError("the dense product needs the coupling formed")
            # baddbmm with a broadcast G measured 2.5 ms slower than bmm and an in-place add.
            torch.bmm(self._D0x, T, out=self._work)
            torch.bmm(self._work, self.D, out=out)
            if G is not None:
                out.add_(G[:, None, :])
            return out
        k = self._k
        if self._left:
            self.last_TU = _times(T, self.F.U)
            self._L[:, :, :k] = self._d0(self.last_TU)  # D0·(T·U)
        else:
            Y = _transposed_times(self._U0t, T)  # (B,q,N) U0ᵀ·T
            if self.F is None:
                Y = torch.bmm(Y, self.D)
            else:
                U = self.F.U
                Y = torch.bmm(torch.bmm(Y, U) * self.F.s[:, None, :], U.transpose(1, 2))
            torch.mul(Y, self._s0x, out=self._R[:, :k, :])
        if G is None:
            self._R[:, k, :] = 0.0
        else:
            self._R[:, k, :] = G
        if f is None:
            self._L[:, :, k + 1] = 0.0
        else:
            self._L[:, :, k + 1] = f
        return torch.bmm(self._L, self._R, out=out)

    # -- the backward ----------------------------------------------------------------------

    def adjoint(
        self, gC: Tensor, T: Tensor, gD0: Tensor | None, gD: Tensor | None, need_T: bool,
        out: Tensor | None = None, TU: Tensor | None = None,
    ) -> Tensor | None:
        """Accumulate ∂L/∂D0 into ``gD0`` and ∂L/∂D into ``gD`` (when given) for gC (B,M,N) =
        ∂L/∂C at the coupling T (B,M,N), where C = scale·D0·T·D (so gA = scale·gC is
        ∂L/∂(D0·T·D); the scale is folded into the smaller operands); return
        ∂L/∂T = D0ᵀ·gA·Dᵀ if ``need_T`` (in ``out`` when given). ``TU``: T·U as the forward
        formed it (:attr:`last_TU`), when it kept it."""
        if self.F is None:
            return self._adjoint_dense_d(gC, T, gD0, gD, need_T, out)
        U = self.F.U
        Y = torch.bmm(gC, U).mul_((self.F.s * self.scale)[:, None, :])  # (B,M,r) gA·U·diag(s)
        if gD0 is not None:  # gA·D·Tᵀ = Y·(T·U)ᵀ: an (M,M) product of rank r per shape
            K = torch.bmm(T, U) if TU is None else TU  # (B,M,r), the forward's when kept
            if gD0.ndim == 2:
                M = gD0.shape[0]
                gD0.addmm_(Y.transpose(0, 1).reshape(M, -1), K.transpose(0, 1).reshape(M, -1).T)
            else:
                gD0.baddbmm_(Y, K.transpose(1, 2))
        if not need_T:
            return None
        return torch.bmm(self._d0t(Y), U.transpose(1, 2), out=out)

    def _d0t(self, X: Tensor) -> Tensor:
        """D0ᵀ·X for X (B,M,k) (a factored D0 is symmetric)."""
        if self.F0 is None:
            return torch.matmul(self.D0.transpose(-1, -2), X)
        return self._d0(X)

    def _adjoint_dense_d(self, gC, T, gD0, gD, need_T, out) -> Tensor | None:
        if self.F0 is None:
            D0 = self.D0
            if not hasattr(self, "_Dts"):  # scale·Dᵀ, once per backward
                self._Dts = self.D.transpose(-1, -2) * self.scale
            X = torch.matmul(gC, self._Dts)  # (B,M,N) gA·Dᵀ
            if gD0 is not None:
                if D0.ndim == 2:
                    # Shared D0: accumulate Σ_b X_b·T_bᵀ in place, no (B,M,M) buffer to sum.
                    for xb, tb in zip(X, T, strict=True):
                        gD0.addmm_(xb, tb.T)
                else:
                    gD0.baddbmm_(X, T.transpose(-1, -2))
            if gD is not None:
                gD.add_(torch.matmul(torch.matmul(D0, T).transpose(-1, -2), gC), alpha=self.scale)
            return torch.matmul(D0.transpose(-1, -2), X, out=out) if need_T else None
        U0t = self.F0.U.transpose(-1, -2)  # (q,M) or (B,q,M)
        Z = (self.F0.s * self.scale)[..., :, None] * torch.matmul(U0t, gC)  # (B,q,N)
        if gD is not None:  # (D0·T)ᵀ·gA = (U0ᵀ·T)ᵀ·diag(s0)·U0ᵀ·gA
            gD += torch.matmul(torch.matmul(U0t, T).transpose(-1, -2), Z)
        if not need_T:
            return None
        return torch.matmul(self.F0.U, torch.matmul(Z, self.D.transpose(-1, -2)), out=out)


def _times(T: Tensor | ScaledKernel, X: Tensor) -> Tensor:
    """(B,M,k) T·X for X (B,N,k); a factored T = diag(u)·K·diag(v) is never formed."""
    if isinstance(T, ScaledKernel):
        return torch.bmm(T.K, T.v[:, :, None] * X).mul_(T.u[:, :, None])
    return torch.bmm(T, X)


def _transposed_times(Xt: Tensor, T: Tensor | ScaledKernel) -> Tensor:
    """(B,k,N) Xᵀ·T for Xt = Xᵀ (B,k,M), contiguous (a transposed left operand made the GEMM
    1.4x slower)."""
    if isinstance(T, ScaledKernel):
        return torch.bmm(Xt * T.u[:, None, :], T.K).mul_(T.v[:, None, :])
    return torch.bmm(Xt, T)
