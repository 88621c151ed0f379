"""The Siamese stage's learning curves of a campaign's runs, finished and running, for the
progress page (``<stem>_siamese.png`` and a table): where each learned D0 is, which epoch its
protocol keeps, and whether the loss it selects on still falls.

Per epoch a run logs (``metric_learning.epoch_metrics``) its training loss at the warm maps
(``train/siamese_loss_warm``; epoch 0, the initial D0, has none) and, under the ``cold``
protocol, the validation pairs' loss at cold and warm maps (``val/siamese_loss_cold``,
``val/siamese_loss_warm``). The kept epoch is the one
:class:`~gwcnn_repro.train.metric_learning.SiameseRun` keeps, by the same rule
(``selection_loss``; only a strictly smaller loss replaces the kept one): the first epoch of
the smallest training loss (``paper``), or of the smallest cold validation loss, the initial
D0 included (``cold``). A finished run also logged ``siamese_best_epoch``; the page says so
should the two differ.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

TRAIN, VAL_COLD, VAL_WARM = ("train/siamese_loss_warm", "val/siamese_loss_cold",
                             "val/siamese_loss_warm")
KEYS = (TRAIN, VAL_COLD, VAL_WARM)


@dataclass
class Curve:
    """One run's Siamese curves: metric key -> {epoch: value} (finite values only)."""

    label: str
    protocol: str  # "paper" or "cold"
    finished: bool
    epochs_total: int | None
    series: dict[str, dict[int, float]] = field(default_factory=dict)
    logged_best: int | None = None  # siamese_best_epoch of a finished run
    #: the progress page's word for the run: finished, running, stopped (resumable), failed
    state: str = ""

    @property
    def status(self) -> str:
        return self.state or ("finished" if self.finished else "running")

    @property
    def selects_on(self) -> str:
        return TRAIN if self.protocol == "paper" else VAL_COLD

    @property
    def epochs_done(self) -> int:
        return max((e for s in self.series.values() for e in s), default=0)

    def kept_epoch(self) -> int | None:
        """The epoch the run keeps (so far): the first of the smallest selection loss; under
        ``paper`` epoch 0 has no training loss, so with no epoch trained yet, epoch 0 (the
        initial grid); None when nothing is logged."""
        s = self.series.get(self.selects_on, {})
        if not s:
            return 0 if self.protocol == "paper" and self.series else None
        return min(sorted(s), key=lambda e: s[e])

    def kept_vs_trend(self) -> float:
        """How far the kept epoch's selection loss lies from its trend (the running mean of
        :data:`SMOOTH` epochs), in standard deviations of all epochs' deviations from it: near
        0 when the kept epoch is typical of its stretch, far below 0 when the rule kept an
        epoch whose loss was low by the noise of its pairs. NaN below SMOOTH epochs."""
        s = self.series.get(self.selects_on, {})
        k = self.kept_epoch()
        if len(s) < SMOOTH or k not in s:
            return math.nan
        e = sorted(s)
        v = [s[i] for i in e]
        dev = [a - b for a, b in zip(v, running_mean(v), strict=True)]
        sd = math.sqrt(sum(d * d for d in dev) / (len(dev) - 1))
        return dev[e.index(k)] / sd if sd > 0 else math.nan

    def kept_loss(self) -> float:
        k = self.kept_epoch()
        return self.series.get(self.selects_on, {}).get(k, math.nan) if k is not None else \
            math.nan


def read_curves(uri: str, runs: Iterable[tuple[str, object]]) -> list[Curve]:
    """The curves of ``runs`` ((label, :class:`~gwcnn_repro.report.progress.RunState`)), those
    that have a Siamese stage with a loss logged (the no-map and fixed-grid cells have none; a
    paper-protocol run has none before its epoch 1)."""
    from mlflow import MlflowClient

    from gwcnn_repro.report.progress import _status

    client = MlflowClient(tracking_uri=uri)
    out = []
    for label, st in runs:
        p = st.params
        if not st.siamese_epoch_s:
            continue
        total = p.get("metric_learning.epochs", "")
        c = Curve(label, p.get("metric_learning.protocol", "cold"), st.status == "FINISHED",
                  int(total) if str(total).isdigit() else None, state=_status(st))
        for k in KEYS:
            vals = {int(m.step): float(m.value) for m in client.get_metric_history(st.run_id, k)}
            vals = {e: v for e, v in vals.items() if math.isfinite(v)}
            if vals:
                c.series[k] = vals
        if not c.series:  # only epoch 0 so far (the initial D0's scoring): nothing to draw
            continue
        best = st.metrics.get("siamese_best_epoch")
        c.logged_best = int(best) if c.finished and best is not None else None
        out.append(c)
    return out


def curve_lines(curves: list[Curve], figure: str | None) -> list[str]:
    """The progress page's section: the figure and a row per run."""
    if not curves:
        return []
    lines = ["## Siamese training curves", "",
             "The loss each run's protocol selects on: the training loss at the warm maps "
             "(`paper`: the epoch of the smallest is kept) or the validation pairs' loss at cold "
             "maps (`cold`: likewise, the initial D0 included, so a run may keep the grid). "
             f"\"vs the trend\": the kept loss less its running mean of {SMOOTH} epochs, in "
             "standard deviations of every epoch's such deviation; far below 0, the rule kept "
             "an epoch whose pairs happened to be easy rather than a better D0.", ""]
    if figure:
        lines += [f"![Siamese curves]({figure})", ""]
    lines += ["| run | protocol | epochs | kept epoch (so far) | its loss | its loss vs the "
              "trend, sd | last loss | epochs since it |", "|---|---|---|---|---|---|---|---|"]
    for c in curves:
        k = c.kept_epoch()
        s = c.series.get(c.selects_on, {})
        last = s[max(s)] if s else math.nan
        kept = "–" if k is None else str(k)
        if c.logged_best is not None and c.logged_best != k:
            kept += f" (the run logged {c.logged_best})"
        total = f" of {c.epochs_total}" if c.epochs_total else ""
        since = "–" if k is None else str(c.epochs_done - k)
        lines.append(f"| `{c.label}`{'' if c.finished else f' ({c.status})'} | {c.protocol} | "
                     f"{c.epochs_done}{total} | {kept} | {_num(c.kept_loss())} | "
                     f"{_num(c.kept_vs_trend(), '+.1f')} | {_num(last)} | {since} |")
    return lines + [""]


def _num(v: float, fmt: str = ".3f") -> str:
    return "–" if not math.isfinite(v) else format(v, fmt)


STYLE: Mapping[str, dict] = {
    TRAIN: {"color": "#264653", "label": "training loss (warm maps)"},
    VAL_COLD: {"color": "#e76f51", "label": "validation loss, cold maps"},
    VAL_WARM: {"color": "#f4a261", "ls": "--", "label": "validation loss, warm maps"},
}


#: Epochs in the running mean drawn under the selection loss (its trend; the kept epoch is
#: still the raw minimum, as the run chose it).
SMOOTH = 9


def running_mean(v: list[float], width: int = SMOOTH) -> list[float]:
    """The centred mean over ``width`` values (fewer at the ends, where the window is cut)."""
    h = width // 2
    return [sum(v[max(0, i - h):i + h + 1]) / len(v[max(0, i - h):i + h + 1])
            for i in range(len(v))]


#: Mantissas of the labelled ticks of a log axis, sparse first: the sparsest set that puts at
#: least two labels inside the axis's span is used (a run 6 epochs in spans 2.0-4.1: only 3 and
#: 4 of the ticks 1..9 fall inside). Where not even 1..9 puts two inside (a span under a factor
#: of 4/3 to 2), the axis is drawn linear: over so short a span the two scales look alike.
LABELLED_MANTISSAS = ((1.0,), (1.0, 2.0, 5.0), (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0))


def _mantissa(v: float) -> float:
    return round(v / 10 ** math.floor(math.log10(v)), 6)


def labelled_mantissas(lo: float, hi: float) -> tuple[float, ...] | None:
    """The sparsest of ``LABELLED_MANTISSAS`` with two ticks within [lo, hi] (a log axis's
    limits); None where none has two (draw the axis linear)."""
    if not (0 < lo < hi):
        return None
    for ms in LABELLED_MANTISSAS:
        inside = [m * 10 ** k for k in range(math.floor(math.log10(lo)),
                                             math.floor(math.log10(hi)) + 1)
                  for m in ms if lo <= m * 10 ** k <= hi]
        if len(inside) >= 2:
            return ms
    return None


def _tick_label(ms: tuple[float, ...]):
    """A formatter that labels the ticks whose mantissa is in ``ms``, no others."""
    def label(v: float, _pos=None) -> str:
        return f"{v:g}" if v > 0 and _mantissa(v) in ms else ""
    return label


LEGEND_ROW_IN = 0.26  # height of one legend row at fontsize 7, with its spacing, in inches


def trend_legend(curves: list[Curve]) -> list[tuple[str, str]]:
    """(metric key, legend label) of each trend line the figure draws: one per loss its panels
    select on, in the order met, drawn in that loss's colour. The ``paper`` protocol selects
    on the training loss, ``cold`` on the cold validation loss, so a figure of both protocols
    has two trend entries."""
    keys = dict.fromkeys(c.selects_on for c in curves)
    return [(k, f"running mean of {SMOOTH} epochs of the {STYLE[k]['label']}, which selects "
                f"the epoch") for k in keys]


def plot_curves(curves: list[Curve], out: str | Path) -> Path:
    """A panel per run: its losses by epoch (log axis), the kept epoch marked."""
    if not curves:
        raise ValueError("plot_curves: no run has Siamese epochs")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    cols = 2  # always two wide, so the legend has the width of two panels even for one run
    rows = math.ceil(len(curves) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 2.9 * rows), squeeze=False)
    for ax, c in zip(axes.flat, curves, strict=False):
        for k in KEYS:
            s = c.series.get(k)
            if not s:
                continue
            e = sorted(s)
            ax.plot(e, [s[i] for i in e], lw=0.9, alpha=0.8, **STYLE[k])
            if k == c.selects_on and len(e) >= SMOOTH:  # its trend, under the epochs' noise
                ax.plot(e, running_mean([s[i] for i in e]), lw=2.2, alpha=0.45,
                        color=STYLE[k]["color"])
        kept = c.kept_epoch()
        if kept is not None:
            ax.axvline(kept, color="#2a9d8f", lw=1, ls=":")
            y = c.kept_loss()
            if math.isfinite(y):
                ax.plot(kept, y, "o", color="#2a9d8f", ms=5)
        if c.epochs_total:
            ax.set_xlim(0, c.epochs_total)
        ax.set_yscale("log")
        ms = labelled_mantissas(*ax.get_ylim())
        if ms is None:
            ax.set_yscale("linear")
        else:
            ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(ticker.FuncFormatter(_tick_label(ms)))
        state = "finished" if c.finished else f"{c.status}, epoch {c.epochs_done}"
        ax.set_title(f"{c.label}: protocol {c.protocol}, {state}; kept epoch {kept}",
                     fontsize=8)
        ax.set_xlabel("Siamese epoch", fontsize=7)
        ax.set_ylabel("contrastive loss", fontsize=7)
        ax.tick_params(which="both", labelsize=7)
        ax.grid(color="#eeeeee", lw=0.6)
    for ax in list(axes.flat)[len(curves):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], lw=1.2, **STYLE[k]) for k in KEYS]
    for k, label in trend_legend(curves):
        handles.append(plt.Line2D([], [], lw=2.2, alpha=0.45, color=STYLE[k]["color"],
                                  label=label))
    handles.append(plt.Line2D([], [], color="#2a9d8f", ls=":", marker="o",
                              label="the kept epoch (so far)"))
    ncol = min(len(handles), 3)
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False)
    # the legend's rows take LEGEND_ROW_IN inches each at the bottom, whatever the figure's height
    legend_in = LEGEND_ROW_IN * math.ceil(len(handles) / ncol)
    fig.tight_layout(rect=(0, min(0.3, legend_in / fig.get_figheight()), 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
