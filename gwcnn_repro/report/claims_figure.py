"""The claims report's figure (``claims.png`` beside ``claims.md``): every link of every claim
as a row of a forest plot, so a reader sees at a glance which side of its threshold each one
falls and how wide its interval is.

Three panels, one per kind of link:

- accuracy links: Δ = a − b in % points;
- mAP links: Δ in mAP;
- timing links: ours ÷ the paper's time, on a log axis (1: as fast as the paper's GPU).

In each row the filled dot is our difference (its colour the link's verdict), the bar its 95 %
interval (none below 2 runs), the hollow diamond the paper's own difference (or 1 for a time),
and the shaded band the side of the threshold the claim puts it on. A row without runs says so.
"""

from __future__ import annotations

import math
from pathlib import Path

from gwcnn_repro.report.claims import (
    ACC,
    INCONCLUSIVE,
    MAP,
    NOT_REPRODUCED,
    REPRODUCED,
    Claim,
    LinkResult,
    runs_col,
)

COLOURS = {REPRODUCED: "#2a9d8f", NOT_REPRODUCED: "#e76f51", INCONCLUSIVE: "#8d8d8d"}
#: A time interval's lower end may be at or below 0 (one-sample t on few runs); a log axis
#: cannot show that, so it is drawn from this fraction of the paper's time.
MIN_RATIO = 0.02


def _kind(r: LinkResult) -> str:
    m = r.link.measure
    return "acc" if m is ACC else "map" if m is MAP else "time"


def _finite(*v: float | None) -> bool:
    return all(x is not None and math.isfinite(x) for x in v)


def row_values(r: LinkResult) -> dict:
    """What a row draws, in its panel's units: ``ours``, ``lo``, ``hi`` (NaN when missing),
    ``paper`` (None when the paper gives no difference) and ``threshold``."""
    lk = r.link
    if _kind(r) == "time":
        ref = lk.paper_b

        def ratio(d: float) -> float:
            return max(1 + d / ref, MIN_RATIO) if math.isfinite(d) else math.nan
        return {"ours": ratio(r.diff), "lo": ratio(r.lo), "hi": ratio(r.hi), "paper": 1.0,
                "threshold": 1 + lk.threshold / ref}
    paper = lk.paper_a - lk.paper_b if _finite(lk.paper_a, lk.paper_b) else None
    return {"ours": r.diff, "lo": r.lo, "hi": r.hi, "paper": paper, "threshold": lk.threshold}


PANELS = (("acc", "accuracy links: Δ (a − b), % points"),
          ("map", "mAP links: Δ (a − b)"),
          ("time", "timing links: ours ÷ the paper's time (log axis)"))


def plot_claims(results: list[tuple[Claim, list[LinkResult]]], out: str | Path,
                title: str = "") -> Path:
    """Draw the forest plot of ``results`` (:func:`~gwcnn_repro.report.claims.claim_results`)
    at ``out`` (PNG); returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {k: [(c, r) for c, rs in results for r in rs if _kind(r) == k] for k, _ in PANELS}
    panels = [(k, label) for k, label in PANELS if rows[k]]
    if not panels:
        raise ValueError("plot_claims: no links to draw")
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 0.36 * sum(len(rows[k]) for k, _ in
                                                                       panels) + 1.3 * len(panels)),
                             gridspec_kw={"height_ratios": [len(rows[k]) + 1 for k, _ in panels]},
                             squeeze=False)
    for ax, (kind, label) in zip(axes[:, 0], panels, strict=True):
        _panel(ax, kind, rows[kind])
        ax.set_title(label, fontsize=9, loc="left")
    handles = [plt.Line2D([], [], marker="o", ls="", color=c, label=f"ours: {v}")
               for v, c in COLOURS.items()]
    handles += [plt.Line2D([], [], color="grey", lw=2, label="95 % interval over seeds or folds"),
                plt.Line2D([], [], color="grey", lw=2, ls=(0, (3, 1.5)),
                           label="over one run's test shapes"),
                plt.Line2D([], [], marker="D", ls="", mfc="none", color="black",
                           label="the paper"),
                plt.Rectangle((0, 0), 1, 1, color="#2a9d8f", alpha=0.12,
                              label="the claimed side")]
    fig.legend(handles=handles, fontsize=7, loc="lower center", ncol=4,
               frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))  # two legend rows below
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def is_shape_interval(r: LinkResult) -> bool:
    """The link's interval is the bootstrap over single runs' test shapes (not over seeds)."""
    return r.method.startswith("bootstrap over") and "test shapes" in r.method


def _panel(ax, kind: str, rows: list[tuple[Claim, LinkResult]]) -> None:
    vals = [row_values(r) for _, r in rows]
    xs = [v[k] for v in vals for k in ("ours", "lo", "hi", "paper", "threshold")
          if v[k] is not None and math.isfinite(v[k])]
    lo, hi = min(xs), max(xs)
    if kind == "time":
        ax.set_xscale("log")
        lo, hi = lo / 1.6, hi * 1.6
    else:
        pad = 0.12 * (hi - lo) or 1.0
        lo, hi = lo - pad, hi + pad
    for y, ((_, r), v) in enumerate(zip(rows, vals, strict=True)):
        thr, side = v["threshold"], r.link.side
        ax.fill_betweenx([y - 0.42, y + 0.42], thr, hi if side > 0 else lo, color="#2a9d8f",
                         alpha=0.12, lw=0)
        ax.plot([thr, thr], [y - 0.42, y + 0.42], color="#2a9d8f", lw=1)
        colour = COLOURS[r.verdict]
        shapes = is_shape_interval(r)
        if _finite(v["lo"], v["hi"]):
            # dashed: an interval over the test shapes of single runs (not over seeds)
            ax.plot([v["lo"], v["hi"]], [y, y], color=colour, lw=2, solid_capstyle="butt",
                    ls=(0, (3, 1.5)) if shapes else "-")
            for end in (v["lo"], v["hi"]):
                ax.plot([end, end], [y - 0.15, y + 0.15], color=colour, lw=1.5)
        if v["paper"] is not None:
            ax.plot(v["paper"], y, marker="D", mfc="none", color="black", ms=6)
        if math.isfinite(v["ours"]):
            ax.plot(v["ours"], y, marker="o", color=colour, ms=6)
            note = f" {runs_col(r)}" + (", test-shape spread" if shapes else "")
        else:
            note = "  no runs yet" if r.n_a == 0 else f"  {runs_col(r)}: no difference"
        ax.annotate(note + f" · {r.verdict}", (1.0, y), xycoords=("axes fraction", "data"),
                    fontsize=7, va="center", color=colour)
    ax.set_xlim(lo, hi)
    if kind == "time":  # plain factors, not powers of ten
        ticks = [t for t in (0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50) if lo <= t <= hi]
        ax.set_xticks(ticks, [f"{t:g}×" for t in ticks])
        ax.minorticks_off()
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_yticks(range(len(rows)), [f"{c.number}: {r.link.text}" for c, r in rows],
                  fontsize=7)
    ax.tick_params(axis="x", labelsize=7)
    ax.grid(axis="x", color="#dddddd", lw=0.6)
