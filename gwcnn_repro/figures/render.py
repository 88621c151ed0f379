"""Drawing helpers of the paper's figures: shaded meshes coloured by a scalar, grid heatmaps.

Shape legend: V vertices, F faces, n sampled points, k grid side, M = k·k cells.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas (no pyplot, no display,
no global backend switch), as in :mod:`gwcnn_repro.evaluation.plots`. Meshes are drawn with
``Poly3DCollection``: the per-point values of the sampled points are carried to the mesh's
vertices by inverse-distance weighting of the nearest samples (after one or two midpoint
subdivisions, so a coarse SHREC'11 mesh of 500 faces shows the values smoothly), each face takes
the mean of its vertices, and a Lambertian factor shades it so the shape reads as 3-d.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

DPI = 110
#: Subdivide a mesh until it has at least this many faces (at most twice), for smooth colours.
MIN_RENDER_FACES = 3000
#: Samples that share in each vertex's colour (inverse-distance weights).
IDW_NEIGHBOURS = 3
#: Marker colours of feature points (tab10 without grey, which the unlit mesh uses).
POINT_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
                 "#17becf", "#bcbd22")
_UP = {"x": (1, 2, 0), "y": (0, 2, 1), "z": (0, 1, 2)}


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: str | Path, caption: str = "") -> Path:
    """Write the PNG, with ``caption`` wrapped under the panels."""
    if caption:
        fig.text(0.01, 0.0, "\n".join(textwrap.wrap(caption, 150)), ha="left", va="top",
                 fontsize=8.5, color="#333333")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=DPI, bbox_inches="tight", format="png")
    return p


class View:
    """How a shape is turned for drawing: ``up`` = "x", "y" or "z" puts that axis vertical;
    "pca" (SHREC'11's meshes have no common up axis) shows the shape face-on to its two largest
    principal axes, the largest one horizontal, each axis's sign chosen so the vertices' third
    moment along it is positive (deterministic, and a mirror image is never drawn)."""

    def __init__(self, vertices: np.ndarray, up: str = "pca"):
        if up not in (*_UP, "pca"):
            raise ValueError(f"up must be one of x, y, z, pca; got {up!r}")
        self.centre = vertices.mean(0)
        if up == "pca":
            x = vertices - self.centre
            _, vecs = np.linalg.eigh(x.T @ x)
            e1, e2 = vecs[:, 2], vecs[:, 1]
            e1 = e1 * (np.sign(((x @ e1) ** 3).sum()) or 1.0)
            e2 = e2 * (np.sign(((x @ e2) ** 3).sum()) or 1.0)
            # plot axes (X right, Y depth, Z up) = (e1, e3, e2); Y = Z × X keeps it right-handed
            self.R = np.stack([e1, np.cross(e2, e1), e2])  # (3,3) rows: plot X, Y, Z
        else:
            a, b, c = _UP[up]
            R = np.eye(3)[[a, b, c]]
            if np.linalg.det(R) < 0:
                R[1] *= -1
            self.R = R

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        """(…,3) coordinates in the plot frame."""
        return (np.asarray(xyz) - self.centre) @ self.R.T


def subdivide(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint-subdivide (V,3)/(F,3) until F >= MIN_RENDER_FACES (at most twice)."""
    import trimesh.remesh

    v, f = vertices, faces
    for _ in range(2):
        if len(f) >= MIN_RENDER_FACES:
            break
        v, f = trimesh.remesh.subdivide(v, f)
    return np.asarray(v), np.asarray(f)


def points_to_vertices(points: np.ndarray, values: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(V,) values at mesh vertices from (n,) values at sample points (n,3): IDW of the
    ``IDW_NEIGHBOURS`` nearest samples."""
    from scipy.spatial import cKDTree

    k = min(IDW_NEIGHBOURS, len(points))
    d, idx = cKDTree(points).query(vertices, k=k)
    d, idx = d.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    w = 1.0 / np.maximum(d, 1e-9) ** 2
    return (w * values[idx]).sum(1) / w.sum(1)


def mesh_axes(fig: Figure, spec) -> object:
    ax = fig.add_subplot(spec, projection="3d")
    ax.computed_zorder = False  # markers drawn after (over) the surface
    return ax


def draw_mesh(
    ax,
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray | None = None,
    values: np.ndarray | None = None,
    *,
    cmap: str = "viridis",
    norm: Normalize | None = None,
    view: View | None = None,
    elev: float = 10.0,
    azim: float = -80.0,
    title: str = "",
) -> Normalize | None:
    """Draw a shaded mesh on a 3-d axes, coloured by per-point ``values`` at ``points``.

    Args:
        ax: a 3-d axes (:func:`mesh_axes`).
        vertices, faces: (V,3), (F,3) the mesh, in the frame of ``points``.
        points, values: (n,3) sample positions and their (n,) scalar; None draws a grey mesh.
        cmap, norm: the colour map and its normalisation (default: the values' range).
        view: how the mesh is turned (default ``View(vertices)``: face-on, PCA axes).
        elev, azim: the camera (the default looks at the plot frame's X–Z plane, face-on).
        title: the axes title.

    Returns:
        The normalisation used (for a shared colour bar), or None for a grey mesh.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v, f = subdivide(np.asarray(vertices, float), np.asarray(faces, np.int64))
    if values is not None:
        vals = points_to_vertices(np.asarray(points, float), np.asarray(values, float), v)
        if norm is None:
            norm = Normalize(float(np.min(values)), float(np.max(values)))
        rgb = colormaps[cmap](norm(vals[f].mean(1)))[:, :3]  # (F,3)
    else:
        rgb = np.tile(np.array([[0.78, 0.78, 0.78]]), (len(f), 1))
    view = view or View(np.asarray(vertices, float))
    pv = view(v)
    tri = pv[f]  # (F,3,3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = _view_direction(elev + 25.0, azim - 30.0)
    shade = 0.45 + 0.55 * np.abs(n @ light)  # two-sided Lambert
    colours = np.clip(rgb * shade[:, None], 0, 1)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors="none",
                                         linewidths=0.0))
    lo, hi = pv.min(0), pv.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 0.92
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.3)
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=10)
    return norm


def mark_points(ax, xyz: np.ndarray, colours: Sequence[str], view: View, size: float = 70,
                labels: Sequence[str] | None = None) -> None:
    """Big round markers (black rim) at (p,3) positions on a mesh axes drawn with ``view``."""
    p = view(np.atleast_2d(xyz))
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=size, c=list(colours), edgecolors="black",
               linewidths=1.0, depthshade=False, zorder=10)
    for i, lab in enumerate(labels or ()):
        ax.text(p[i, 0], p[i, 1], p[i, 2], f" {lab}", fontsize=8, zorder=11)


def _view_direction(elev: float, azim: float) -> np.ndarray:
    e, a = np.deg2rad(elev), np.deg2rad(azim)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def grid_heatmap(ax, image: np.ndarray, *, cmap: str = "viridis", norm: Normalize | None = None,
                 title: str = "", axis_labels: bool = False):
    """A k×k grid image, row 0 at the bottom (grid y grows upwards, as in gw.grid_points)."""
    k = image.shape[-1]
    im = ax.imshow(image, cmap=cmap, norm=norm, origin="lower", interpolation="nearest")
    ticks = [0, k // 2, k - 1] if k > 2 else [0, k - 1]
    ax.set_xticks(ticks)
    ax.set_yticks(ticks)
    ax.tick_params(labelsize=7, length=2)
    if axis_labels:
        ax.set_xlabel("grid column (x)", fontsize=8)
        ax.set_ylabel("grid row (y)", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return im


def colorbar(fig: Figure, axes, norm: Normalize, cmap: str, label: str, **kw):
    sm = ScalarMappable(norm=norm, cmap=cmap)
    if "cax" not in kw:
        kw = {"fraction": 0.03, "pad": 0.02, **kw}
    cb = fig.colorbar(sm, ax=axes, **kw)
    cb.set_label(label, fontsize=9)
    cb.ax.tick_params(labelsize=8)
    return cb
