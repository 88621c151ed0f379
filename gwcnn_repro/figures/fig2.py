"""Fig. 2: the GW fuzzy map of two nearly isometric shapes onto the grid (paper §3.1).

Shape legend: n points, k grid side, M = k·k cells, p marked points.

A few extremities are marked on each shape (farthest-point sampling on the geodesic D; the two
sets are paired by :func:`~gwcnn_repro.figures.shapes.match_points`, which compares their
pairwise distances and never looks at the grid), and each one's column of Γ — its distribution
over the grid cells — is drawn as a heatmap. If the map is consistent, corresponding points land
on the same cells for both shapes. Measured: for each pair, the distance between the expected
grid positions under the two maps (in cells) and the overlap of the two distributions
(Σ_i μ0_i·min(Γ_A[i,a], Γ_B[i,b]), 1 = identical), beside the overlap of non-corresponding
points as the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.colors import Normalize, to_rgb

from gwcnn_repro.figures import render
from gwcnn_repro.figures.result import FigureResult
from gwcnn_repro.figures.shapes import FigureData, farthest_points, match_points
from gwcnn_repro.gw.grid import apply_d4

PAPER = ("Paper's Fig. 2: the GW fuzzy map of two nearly isometric FAUST humans to a slightly "
         "distorted 2-d grid; left, the shapes with colour-coded points; right, each point's "
         "distribution on the grid (high intensity: high probability of a match), similar for "
         "the two poses.")


@dataclass
class Fig2Config:
    """Settings of Fig. 2.

    Attributes:
        classes: preferred classes (the first the dataset has; else its first class).
        n_marked: p, marked extremities (2 to 7).
        shapes: which training shapes of the class (positions in the class, in index order),
            or () for the most nearly isometric pair among the first ``pool`` (the pair whose
            marked points' geodesic distances match best, :func:`match_points`), as the paper
            picks two nearly isometric shapes.
        pool: shapes searched when ``shapes`` is ().
        up: how the meshes are turned (:class:`~gwcnn_repro.figures.render.View`).
    """

    classes: tuple[str, ...] = ("man", "woman", "biped")
    n_marked: int = 5
    shapes: tuple[int, ...] = ()
    pool: int = 6
    up: str = "pca"

    def validate(self) -> None:
        if not 2 <= self.n_marked <= 7:
            raise ValueError(f"figure.n_marked must be in [2, 7], got {self.n_marked}")
        if self.shapes and (len(self.shapes) != 2 or self.shapes[0] == self.shapes[1]):
            raise ValueError(f"figure.shapes must name two different shapes or be [], got "
                             f"{list(self.shapes)}")
        if self.pool < 2:
            raise ValueError(f"figure.pool must be >= 2, got {self.pool}")


def _expected_position(col: np.ndarray, k: int) -> np.ndarray:
    """(2,) mean (column, row) of a grid density (M,) under μ0 (uniform)."""
    rows, cols = np.divmod(np.arange(k * k), k)
    w = col / col.sum()
    return np.array([w @ cols, w @ rows])


def fig2_fuzzy_map(data: FigureData, cfg: Fig2Config, out_dir: str | Path) -> FigureResult:
    """Draw Fig. 2 to ``out_dir/fig2.png`` at the cell's initial grid (``data.D0_init``)."""
    cfg.validate()
    cls = data.pick_classes(cfg.classes, 1)[0]
    p, k = cfg.n_marked, data.grid_size
    if cfg.shapes:
        pool = data.pick_shapes(cls, max(cfg.shapes) + 1)
        A, B = (data.shape(pool[j]) for j in cfg.shapes)
    else:
        pool = (data.indices(cls) or data.indices(cls, None))[: cfg.pool]
        A, B = _closest_pair([data.shape(i) for i in pool], p)
    pa, pb = farthest_points(A.D, p), farthest_points(B.D, p)
    pb = pb[match_points(A.D[np.ix_(pa, pa)], B.D[np.ix_(pb, pb)], A.points[pa],
                         B.points[pb])]
    gA, gB = data.gammas([A.index, B.index], data.D0_init)
    hA, hB = gA[:, pa].T, gB[:, pb].T  # (p,M) each point's density on the grid

    M = k * k
    shift = _shifts(hA, hB, k)
    overlap = np.minimum(hA[:, None, :], hB[None, :, :]).sum(-1) / M  # (p,p)
    off = overlap[~np.eye(p, dtype=bool)]
    # The same after the symmetry of the square that best aligns B's map with A's: how far the
    # two maps are from agreeing up to a flip or turn the distorted grid failed to rule out.
    d4 = [float(np.mean(_shifts(hA, _d4(hB, g, k), k))) for g in range(8)]
    g_best = int(np.argmin(d4))
    metrics = {
        "grid_shift_cells_mean": float(np.mean(shift)),
        "grid_shift_cells_best_d4": d4[g_best],
        "best_d4_element": float(g_best),
        "grid_shift_cells_max": float(np.max(shift)),
        "overlap_matched_mean": float(np.diag(overlap).mean()),
        "overlap_unmatched_mean": float(off.mean()),
        "gamma_peak_mean": float(np.concatenate([hA, hB]).max(1).mean()),
        "n_points": float(len(A.mu)),
        "grid_size": float(k),
    }

    fig = _draw(data, cfg, cls, (A, B), (pa, pb), (hA, hB), shift)
    caption = (
        f"Fig. 2 (ours): two shapes of the {data.dataset_name} class '{cls}' ({A.shape_id}, "
        f"{B.shape_id}) with "
        f"{p} extremities marked (farthest-point sampling on the geodesic distances, paired "
        f"across the shapes by their pairwise distances), and each point's distribution on the "
        f"grid under Γ (column 'point j': Γ[:, j] as a {k}×{k} image; 'all points': the "
        f"colours mixed). Corresponding points: mean shift of the expected grid position "
        f"{metrics['grid_shift_cells_mean']:.1f} cells (after the best of the square's 8 "
        f"symmetries, element {g_best}{' = identity' if g_best == 0 else ''}: "
        f"{d4[g_best]:.1f} cells), overlap of the distributions "
        f"{metrics['overlap_matched_mean']:.2f} (non-corresponding pairs "
        f"{metrics['overlap_unmatched_mean']:.2f}). " + PAPER
    )
    png = render.save(fig, Path(out_dir) / "fig2.png", caption)
    notes = {"class": cls, "shapes": f"{A.shape_id},{B.shape_id}",
             "points_a": ",".join(map(str, pa)), "points_b": ",".join(map(str, pb))}
    return FigureResult("fig2", {"fig2": png}, caption, metrics, notes)


def _draw(data: FigureData, cfg: Fig2Config, cls: str, shapes, marked, heats, shift):
    """The figure: each shape with its marked points, each point's density on the grid, and
    the densities mixed."""
    (A, B), (pa, pb), (hA, hB) = shapes, marked, heats
    p, k = cfg.n_marked, data.grid_size
    colours = render.POINT_COLOURS[:p]
    vmax = float(max(hA.max(), hB.max()))
    norm = Normalize(0.0, vmax)
    fig = render.new_figure(4.6 + 1.9 * (p + 1), 7.4)
    gs = fig.add_gridspec(2, p + 3, width_ratios=[2.6] + [1.0] * (p + 1) + [0.08],
                          wspace=0.3, hspace=0.35)
    for row, (S, pts, h) in enumerate(((A, pa, hA), (B, pb, hB))):
        ax = render.mesh_axes(fig, gs[row, 0])
        view = render.View(S.vertices, cfg.up)
        render.draw_mesh(ax, S.vertices, S.faces, view=view, title=S.label)
        render.mark_points(ax, S.points[pts], colours, view,
                           labels=[str(j + 1) for j in range(p)])
        for j in range(p):
            hx = fig.add_subplot(gs[row, j + 1])
            render.grid_heatmap(hx, h[j].reshape(k, k), cmap="magma", norm=norm,
                                title=f"point {j + 1}" + (f"\nshift {shift[j]:.1f} cells"
                                                           if row == 1 else ""),
                                axis_labels=(j == 0 and row == 1))
            for s in hx.spines.values():
                s.set_edgecolor(colours[j])
                s.set_linewidth(2.5)
        cx = fig.add_subplot(gs[row, p + 1])
        cx.imshow(_composite(h, colours, k), origin="lower", interpolation="nearest")
        cx.set_xticks([])
        cx.set_yticks([])
        cx.set_title("all points", fontsize=9)
    render.colorbar(fig, None, norm, "magma", "Γ density on the grid (1 = uniform)",
                    cax=fig.add_subplot(gs[:, p + 2]))
    fig.suptitle(f"GW fuzzy map to the {k}×{k} {data.D0_label}: two {cls} shapes "
                 f"(n = {len(A.mu)} points, α = {data.cfg.solver.alpha:g})", fontsize=12)
    return fig


def _shifts(hA: np.ndarray, hB: np.ndarray, k: int) -> list[float]:
    """Distance (cells) between the expected grid positions of each pair of rows (p,M)."""
    return [float(np.linalg.norm(_expected_position(a, k) - _expected_position(b, k)))
            for a, b in zip(hA, hB, strict=True)]


def _d4(h: np.ndarray, g: int, k: int) -> np.ndarray:
    """(p,M) densities with the square's symmetry g applied to each (k,k) image."""
    t = apply_d4(torch.as_tensor(h).reshape(-1, k, k), g)
    return t.reshape(len(h), -1).numpy()


def _closest_pair(shapes: list, p: int) -> tuple:
    """The two shapes whose p extremities have the best-matching pairwise distances."""
    ext = [farthest_points(S.D, p) for S in shapes]
    sub = [S.D[np.ix_(e, e)] for S, e in zip(shapes, ext, strict=True)]
    best, pair = np.inf, (0, 1)
    for a in range(len(shapes)):
        for b in range(a + 1, len(shapes)):
            q = match_points(sub[a], sub[b])
            cost = float(((sub[a] - sub[b][np.ix_(q, q)]) ** 2).sum())
            if cost < best:
                best, pair = cost, (a, b)
    return shapes[pair[0]], shapes[pair[1]]


def _composite(h: np.ndarray, colours, k: int) -> np.ndarray:
    """(k,k,3) the p densities (p,M) in their colours, mixed subtractively on white."""
    img = np.ones((h.shape[1], 3))
    for j in range(len(h)):
        w = (h[j] / h[j].max())[:, None]
        img *= 1.0 - w * (1.0 - np.asarray(to_rgb(colours[j]))[None])
    return img.reshape(k, k, 3)
