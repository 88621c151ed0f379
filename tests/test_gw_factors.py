"""Schur factors kept across solves (issue 18: gwcnn_repro/gw/_implicit.py, warm_store.py,
layer.py): the factor one backward made preconditions the next solve's first system; rows without
a fitting factor are factorised directly, row by row; the store keeps the factors with the warm
starts, in its state and its checkpoint snapshots. The gradients must equal the direct solve's."""

from __future__ import annotations

import pytest
import torch
from test_gw_solver import rand_measure, rand_metric

from gwcnn_repro.gw import GWSettings, MetricAlignment, _implicit, gw_solve, layer
from gwcnn_repro.gw._implicit import (
    SchurFactor,
    assemble_factor,
    pack_factor,
    sinkhorn_implicit_vjp,
)
from gwcnn_repro.gw.warm_store import DiskWarmStartStore, PersistentDiskStore, WarmStartStore

# float64: CG stops at 100·eps relative residual, so the CG and direct gradients agree to
# ~1e-12 relative; 1e-9 leaves room for cond(S) ~ 1e2–1e4 (as tests/test_gw_pcg.py).
FLOAT64_PCG_VS_DIRECT_RTOL = 1e-9
# float16 keeps 11 significant bits: a packed entry is within 2^-11 of its value relative to
# the largest entry (the scale), plus float32's rounding of the product.
FLOAT16_PACK_RTOL = 2.0 ** -11


@pytest.fixture(autouse=True)
def pcg_on(monkeypatch):
    monkeypatch.setattr(_implicit, "PCG_ENABLED", True)
    monkeypatch.setattr(layer, "FACTORS_IN_STORE", True)


def reset_stats():
    _implicit.SOLVE_STATS.__init__()
    return _implicit.SOLVE_STATS


def _spd_factor(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    return torch.linalg.cholesky(A @ A.T + n * torch.eye(n, dtype=torch.float64))


def test_a_packed_factor_comes_back_within_float16_and_lacking_rows_get_the_identity():
    L = _spd_factor(12, 0)
    packed, scale = pack_factor(L)
    assert packed.dtype == torch.float16 and packed.numel() == 12 * 13 // 2
    assert scale == pytest.approx(float(L.abs().max()))
    f = assemble_factor([(packed, scale), None], 12, "N", torch.float64, "cpu")
    assert f.side == "N" and f.have.tolist() == [True, False]
    assert torch.allclose(f.L[0], L, rtol=0, atol=FLOAT16_PACK_RTOL * scale)
    assert torch.equal(f.L[0].triu(1), torch.zeros(12, 12, dtype=torch.float64))
    assert torch.equal(f.L[1], torch.eye(12, dtype=torch.float64))
    assert assemble_factor([None, None], 12, "N", torch.float64, "cpu") is None
    full = assemble_factor([(packed, scale)], 12, "N", torch.float64, "cpu")
    assert full.have is None  # every row has one


def _problem(B: int, M: int, N: int, seed: int):
    """Converged couplings of B shapes against one grid, and their warm starts."""
    D0 = rand_metric(M, 2, seed)
    D = torch.stack([rand_metric(N, 3, seed + 1 + b) for b in range(B)])
    mu0 = rand_measure(M, seed + 10)
    mu = torch.stack([rand_measure(N, seed + 20 + b) for b in range(B)])
    return D0, D, mu0, mu


KW = dict(alpha=0.02, sinkhorn_tol=1e-13, sinkhorn_max_iter=100_000)


def _grad(D0, D, mu0, mu, w, init=None, n_iter=5, precond=None, on_factor=None):
    D0 = D0.clone().requires_grad_()
    sol = gw_solve(D0, D, mu0, mu, GWSettings(**KW), n_iter=n_iter, init=init,
                   precond=precond, on_factor=on_factor)
    (sol.plan * w).sum().backward()
    return D0.grad, sol


def test_a_previous_solves_factor_preconditions_the_next_and_the_gradient_is_the_same():
    """Solve 1 factorises (once) and hands its factor out; solve 2, at a moved D0 from solve
    1's warm start, factorises nothing and its gradient equals the all-direct one."""
    M, N, B = 16, 12, 2
    D0, D, mu0, mu = _problem(B, M, N, 0)
    w = torch.randn(B, M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    handed: list[SchurFactor] = []
    stats = reset_stats()
    _, first = _grad(D0, D, mu0, mu, w, n_iter=30, on_factor=handed.append)
    assert stats.direct == 1 and stats.rows_direct == B
    assert len(handed) == 1 and handed[0].fresh.tolist() == [True, True]
    moved = D0 * (1 + 0.05 * rand_metric(M, 2, 7))
    moved = (moved + moved.T) / 2
    moved.fill_diagonal_(0)
    stats = reset_stats()
    again: list[SchurFactor] = []
    g_pre, _ = _grad(moved, D, mu0, mu, w, init=first.warm_start(), precond=handed[0],
                     on_factor=again.append)
    assert stats.direct == 0 and stats.rows_direct == 0 and stats.rows_pcg == 5 * B
    assert again == []  # nothing factorised afresh: nothing to hand out
    stats = reset_stats()
    g_dir, _ = _grad(moved, D, mu0, mu, w, init=first.warm_start())
    assert stats.direct == 1
    assert torch.allclose(g_pre, g_dir, rtol=FLOAT64_PCG_VS_DIRECT_RTOL,
                          atol=1e-14 * g_dir.abs().max())


def test_rows_without_a_factor_or_with_a_poor_one_are_factorised_alone():
    M, N, B = 16, 12, 3
    D0, D, mu0, mu = _problem(B, M, N, 30)
    sol = gw_solve(D0, D, mu0, mu, GWSettings(**KW), n_iter=30)
    P, a, b = sol.plan, sol.row_marginal, sol.col_marginal
    W = P * torch.randn(B, M, N, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    stats = reset_stats()
    ref, fac = sinkhorn_implicit_vjp(P, a, b, W.clone(), return_factor=True)
    assert stats.direct == 1 and fac.fresh.all()
    # row 0: its own factor; row 1: none; row 2: another shape's factor (too far for 2 CG steps)
    L = torch.stack([fac.L[0], torch.eye(N, dtype=torch.float64), fac.L[0]])
    pre = SchurFactor(L, "N", have=torch.tensor([True, False, True]))
    stats = reset_stats()
    _implicit.PCG_MAX_ITER, saved = 2, _implicit.PCG_MAX_ITER
    try:
        got, out = sinkhorn_implicit_vjp(P, a, b, W.clone(), precond=pre, return_factor=True)
    finally:
        _implicit.PCG_MAX_ITER = saved
    assert stats.rows_pcg == 1 and stats.rows_direct == 2 and stats.fallback == 1
    assert out.fresh.tolist() == [False, True, True] and out.have is None
    assert torch.equal(out.L[0], fac.L[0])  # kept
    assert torch.allclose(out.L[1:], fac.L[1:], rtol=1e-12, atol=1e-14)  # made afresh
    assert torch.equal(pre.L[1], torch.eye(N, dtype=torch.float64))  # the input is not touched
    assert torch.allclose(got, ref, rtol=FLOAT64_PCG_VS_DIRECT_RTOL, atol=1e-14 * ref.abs().max())


def test_a_factor_of_the_wrong_size_or_side_is_ignored():
    M, N, B = 16, 12, 1
    D0, D, mu0, mu = _problem(B, M, N, 40)
    sol = gw_solve(D0, D, mu0, mu, GWSettings(**KW), n_iter=20)
    P, a, b = sol.plan, sol.row_marginal, sol.col_marginal
    W = P.clone()
    for bad in (SchurFactor(torch.eye(N + 1, dtype=torch.float64)[None], "N"),
                SchurFactor(torch.eye(N, dtype=torch.float64)[None], "M")):
        stats = reset_stats()
        sinkhorn_implicit_vjp(P, a, b, W.clone(), precond=bad)
        assert stats.direct == 1 and stats.rows_pcg == 0


def _layer_epochs(D, mu, f, ids, epochs: int, factors: bool, monkeypatch):
    """A learned-D0 layer over the same shapes ``epochs`` times, one optimiser step each; the
    gradients and the solve counts of each epoch."""
    monkeypatch.setattr(layer, "FACTORS_IN_STORE", factors)
    torch.manual_seed(0)
    lay = MetricAlignment(GWSettings(n_iter_cold=20, n_iter_warm=5, alpha=0.02,
                                     sinkhorn_tol=1e-12, sinkhorn_max_iter=100_000),
                          grid_size=4).double()
    opt = torch.optim.SGD(lay.metric.parameters(), lr=0.05)
    out = []
    for _ in range(epochs):
        stats = reset_stats()
        opt.zero_grad()
        lay(D, mu, f, shape_ids=ids).square().sum().backward()
        out.append((lay.metric.W.grad.clone(), stats.rows_direct, stats.rows_pcg,
                    dict(lay.stats)))
        opt.step()
    return out, lay


def test_the_layer_keeps_each_shapes_factor_and_the_next_epoch_factorises_nothing(monkeypatch):
    B, N = 3, 14
    g = torch.Generator().manual_seed(1)
    X = torch.rand(B, N, 3, generator=g, dtype=torch.float64)
    D = torch.cdist(X, X)
    D = D / D.amax(dim=(1, 2), keepdim=True)
    mu = torch.full((B, N), 1.0 / N, dtype=torch.float64)
    f = torch.randn(B, N, 2, generator=g, dtype=torch.float64)
    ids = ["a", "b", "c"]
    on, lay = _layer_epochs(D, mu, f, ids, 3, True, monkeypatch)
    off, _ = _layer_epochs(D, mu, f, ids, 3, False, monkeypatch)
    assert on[0][1] == B and on[0][3]["factors_kept"] == B  # epoch 1: cold, factorised, kept
    assert lay.store.n_factors() == B
    for e in (1, 2):
        assert on[e][1] == 0 and on[e][2] == 5 * B  # warm: every system by CG
        assert off[e][1] == B  # without: one factorisation per shape and epoch
    assert on[2][3]["factors_in"] == 2 * B
    for (g_on, *_), (g_off, *_) in zip(on, off, strict=True):
        assert torch.allclose(g_on, g_off, rtol=FLOAT64_PCG_VS_DIRECT_RTOL,
                              atol=1e-13 * g_off.abs().max())
    with torch.no_grad():  # a solve that is not differentiated neither reads nor keeps any
        stats = dict(lay.stats)
        lay(D, mu, f, shape_ids=ids)
        assert lay.stats["factors_in"] == stats["factors_in"]


def _stores(tmp_path):
    return {"memory": WarmStartStore(torch.float16),
            "disk": DiskWarmStartStore(torch.float16, directory=tmp_path / "d"),
            "persistent": PersistentDiskStore(tmp_path / "p", torch.float16)}


@pytest.mark.parametrize("kind", ["memory", "disk", "persistent"])
def test_the_store_keeps_a_factor_with_its_entry_and_in_its_state(tmp_path, kind):
    st = _stores(tmp_path)[kind]
    L = _spd_factor(6, 1).float()
    gamma, pot = torch.rand(4, 6), torch.rand(6)
    assert not st.put_factor("s", "fp", "N", L)  # no entry yet: not kept
    st.put("s", "fp", gamma, pot)
    assert st.put_factor("s", "fp", "N", L)
    assert not st.put_factor("s", "other", "N", L)  # another problem's
    packed, scale = st.factor("s", "fp", "N", 6)
    want, want_scale = pack_factor(L)
    assert torch.equal(packed, want) and scale == want_scale
    assert st.factor("s", "fp", "M", 6) is None and st.factor("s", "fp", "N", 7) is None
    assert st.factor("s", "other", "N", 6) is None
    st.put("s", "fp", gamma * 0.5, pot)  # a new Γ of the same problem keeps the factor
    assert st.factor("s", "fp", "N", 6) is not None
    state = st.state_dict()
    back = WarmStartStore(torch.float16)
    back.load_state_dict(state)
    assert torch.equal(back.factor("s", "fp", "N", 6)[0], want)
    st.put("s", "fp2", gamma, pot)  # the problem changed: its factor goes
    assert st.factor("s", "fp2", "N", 6) is None and st.n_factors() == 0
    st.put_factor("s", "fp2", "N", L)
    st.clear()
    assert st.n_factors() == 0
    if kind != "memory":
        assert not list(st.directory.glob("*.L"))


def test_a_checkpoint_snapshot_brings_back_its_factor_files_bit_for_bit(tmp_path):
    st = PersistentDiskStore(tmp_path / "warm", torch.float16)
    L1, L2 = _spd_factor(6, 2).float(), _spd_factor(6, 3).float()
    st.put("s", "fp", torch.rand(4, 6), torch.rand(6))
    st.put("t", "fp", torch.rand(4, 6), torch.rand(6))
    st.put_factor("s", "fp", "N", L1)
    snap = st.snapshot()
    st.pin(snap)
    from gwcnn_repro.diskspace import gamma_bytes, warm_entry_bytes

    # the factor file is what the disk estimates count: n(n+1) bytes of float16 triangle
    assert (tmp_path / "warm" / snap["factors"][0]["file"]).stat().st_size == 6 * 7
    assert warm_entry_bytes(1024, 1000) == gamma_bytes(1024, 1000) + 1000 * 1001 + 256
    st.put_factor("s", "fp", "N", L2)  # a later epoch's factor, after the checkpoint
    st.put_factor("t", "fp", "N", L2)
    assert torch.equal(st.factor("s", "fp", "N", 6)[0], pack_factor(L2)[0])
    back = PersistentDiskStore(tmp_path / "warm", torch.float16)  # the resumed process
    back.restore(snap)
    assert torch.equal(back.factor("s", "fp", "N", 6)[0], pack_factor(L1)[0])
    assert back.factor("t", "fp", "N", 6) is None  # it had none at the checkpoint
    assert len(list((tmp_path / "warm").glob("*.L"))) == 1  # the later files are gone
    # a factor file lost with the machine: the entry stays, its factor is made again
    (tmp_path / "warm" / snap["factors"][0]["file"]).unlink()
    third = PersistentDiskStore(tmp_path / "warm", torch.float16)
    third.restore(snap)
    assert "s" in third and third.factor("s", "fp", "N", 6) is None


@pytest.mark.parametrize("n_iter,n_grad", [(5, 5), (12, 4)])
def test_the_forwards_T_times_U_gives_the_backward_the_same_gradient_bit_for_bit(
        monkeypatch, n_iter, n_grad):
    """The backward takes T·U from the forward (``_solver.KEEP_TU``) instead of forming it: the
    same GEMM on the same operands, so the gradient in D0 is identical, not merely close."""
    from gwcnn_repro.gw import _solver
    from gwcnn_repro.gw.lowrank import factor_metric

    M, N = 25, 30
    D0 = rand_metric(M, 2, 50, torch.float32)
    F = factor_metric(rand_metric(N, 3, 51, torch.float32), 8)
    mu0, mu = rand_measure(M, 52, torch.float32), rand_measure(N, 53, torch.float32)
    w = torch.randn(M, N, generator=torch.Generator().manual_seed(54))
    init = gw_solve(D0, F, mu0, mu, GWSettings(alpha=0.02), n_iter=20).warm_start()

    def grad(keep: bool):
        monkeypatch.setattr(_solver, "KEEP_TU", keep)
        D0g = D0.clone().requires_grad_()
        sol = gw_solve(D0g, F, mu0, mu, GWSettings(alpha=0.02), n_iter=n_iter,
                       n_iter_grad=n_grad, init=init)
        todo, n_tu = [sol.plan.grad_fn], None
        while todo and n_tu is None:  # the GW node of the graph (as saved_couplings finds it)
            fn = todo.pop()
            n_tu = getattr(fn, "n_tu", None)
            todo += [nxt for nxt, _ in fn.next_functions if nxt is not None]
        (sol.plan * w).sum().backward()
        return D0g.grad, n_tu

    (g_keep, n_keep), (g_form, n_form) = grad(True), grad(False)
    assert n_keep == n_grad and n_form == 0  # one T·U per differentiated iteration, or none
    assert torch.equal(g_keep, g_form)
