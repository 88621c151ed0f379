"""The paper's claims, one row each, tested on the runs of one profile: ``gwcnn-report --claims``.

A claim is one or more *links*. A link is a difference, ours(a) − ours(b) between two of our
cells, or ours(a) − the paper's figure for a method we do not run (GI), and the claim puts it
above (or below) a threshold: 0 for "a > b", −COMPETITIVE_MAP for "competitive",
(ABOUT_FACTOR − 1) × the paper's time for "takes about". Its 95 % interval:

- paired t (``compare.paired_difference``): the two cells' runs share at least MIN_PAIRS
  (seed, fold) keys: same seed, same split draw (SHREC'11 split 10 draws it from the seed) and
  the same ModelNet fold; the interval is over the per-key differences;
- one-sample t, against a paper figure: over our runs, with the figure as every run's partner;
- percentile bootstrap: the cells have MIN_RUNS runs or more each but share fewer than
  MIN_PAIRS keys, so nothing pairs them: BOOTSTRAP_RESAMPLES resamples of each cell's runs,
  seed BOOTSTRAP_SEED, the 2.5 and 97.5 percentiles of the difference of the means. With so few
  runs a t-interval assumes normal differences, the bootstrap assumes nothing but is narrow
  (with 2-3 runs it is about the range of the values); neither is exact, the method is named;
- t with the other cell's spread (:func:`borrowed_spread_difference`): one cell has a single
  run (Table 3's cells: one seed, as the issue plans), the other MIN_RUNS or more, and nothing
  pairs them. One run has no spread of its own, so the replicated cell's sample sd s stands for
  both (the two cells' seed-to-seed spreads are assumed equal: same data, split draws and
  training schedule); the interval is d ± t(0.975, n − 1)·s·√(1 + 1/n), n the replicated
  cell's runs, the prediction interval of a new run's difference from that cell's mean;
- bootstrap over the test shapes (:func:`shape_terms`), where a side has a single run and none
  of the above applies (a cell of one seed against the paper's GI figure; two cells of one seed
  each): each shape's term of the measure (1 or 0 for a correct or wrong prediction, times
  100; its AP as a retrieval query, as the whole test set ranked it: the queries are
  resampled, not the database each ranks) is resampled, BOOTSTRAP_RESAMPLES times, seed
  BOOTSTRAP_SEED, the 2.5 and 97.5 percentiles of the difference of the means. Two runs on the
  same test set (the same seed's split-10 draw, the same fold), each with its
  ``predictions.csv``, are resampled together, shape by shape (paired); otherwise each on its
  own. The accuracy's terms follow from the logged ``test_accuracy`` and ``n_test`` alone (k
  ones and n − k zeros), so runs made before ``predictions.csv`` existed have them for the
  unpaired and the one-run cases; the mAP's need the file. This interval holds the test set's
  sampling spread only, not the seed-to-seed spread (split draws, initialisations), so it is
  narrower than an interval over seeds would be; the method is named in each row;
- none below MIN_RUNS runs (or pairs) on both sides, and no test shapes to resample.

The verdict of a link: "reproduced" when the interval lies entirely on the claimed side of the
threshold, "not reproduced" when entirely on the other side, "inconclusive" when it holds the
threshold or there is no interval. A chained claim (a > b > c, or several rows) is reproduced
when every link is, not reproduced when any link is not, and inconclusive otherwise.

Runs: the FINISHED cell runs of one profile (``--profile``, or that of the cell run that ended
last), each on its cell's data (``data.name`` shrec / modelnet10 / modelnet40 and the real
``data.dataset``; the smoke profile's synthetic stand-ins under ``profile=smoke`` only); per
cell the settings whose latest run ended last, one run per (seed, fold), as the tables.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from gwcnn_repro.provenance import portable_uris
from gwcnn_repro.report.compare import T975, paired_difference
from gwcnn_repro.report.paper import ROWS, TITLES
from gwcnn_repro.report.tables import sweep_commands
from gwcnn_repro.tracking.context import run_commit
from gwcnn_repro.tracking.usage import ATTEMPT_TAG, run_wall_s

if TYPE_CHECKING:
    import pandas as pd

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
#: Shared (seed, fold) keys needed to pair two cells' runs (a t-interval needs 2 differences).
MIN_PAIRS = 2
#: Runs (or pairs) needed for any interval: one run has no spread.
MIN_RUNS = 2
#: The unpaired percentile bootstrap: resamples and their fixed seed (the report regenerates
#: to the same digits).
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
#: "Competitive retrieval" (claim 5): our mAP at most this far (0.05 = 5 points) below GI's.
COMPETITIVE_MAP = 0.05
#: "Takes about T" (claim 6): our time at most this multiple of the paper's (faster counts).
ABOUT_FACTOR = 2.0


@dataclass(frozen=True)
class Measure:
    """A logged metric, shown as ``scale`` × its value in ``unit`` with format ``fmt``."""

    name: str
    metric: str
    scale: float = 1.0
    unit: str = ""
    fmt: str = ".2f"
    #: the column of a run's ``predictions.csv`` holding each test shape's term of the metric
    #: (None: a figure of the whole run, e.g. a time)
    per_shape: str | None = None

    def show(self, v: float | None, sign: bool = False) -> str:
        if v is None or not math.isfinite(v):
            return "–"
        return format(v, ("+" if sign else "") + self.fmt)


ACC = Measure("accuracy, %", "test_accuracy", 100.0, "%", ".1f", per_shape="correct")
MAP = Measure("mAP", "test_map", 1.0, "", ".3f", per_shape="ap")


@dataclass(frozen=True)
class Link:
    """One comparison: a − b (b: our cells, or None for the paper's figure ``paper_b``),
    claimed above ``threshold`` (side +1) or below it (side −1)."""

    text: str
    measure: Measure
    a: tuple[str, ...]
    b: tuple[str, ...] | None
    paper_a: float | None
    paper_b: float | None
    threshold: float = 0.0
    side: int = 1
    #: the profile whose settings the paper's figure is for (None: any): a time at other
    #: points or epochs tests nothing, so elsewhere the link has no interval
    profile: str | None = None

    @property
    def claimed(self) -> str:
        t = "0" if self.threshold == 0 else self.measure.show(self.threshold, True)
        return f"{'>' if self.side > 0 else '<'} {t}"


@dataclass(frozen=True)
class Claim:
    number: str
    text: str
    links: tuple[Link, ...]


def _paper(cell: str, table: int, what: int, method: str | None = None) -> float | None:
    """The paper's accuracy (what=0) or mAP (1) of our cell's row, or of a baseline method."""
    for r in ROWS:
        if r.cell == cell and r.table == table:
            return (r.baselines[method] if method else r.gwcnn)[what]
    raise KeyError((cell, table))


def _order(measure: Measure, table: int, cells: list[tuple[str, str]]) -> tuple[Link, ...]:
    """The chain cells[0] > cells[1] > ... of one table: one link per neighbour pair."""
    i = 0 if measure is ACC else 1
    return tuple(Link(f"{na} − {nb}", measure, (a,), (b,), _paper(a, table, i),
                      _paper(b, table, i)) for (a, na), (b, nb)
                 in zip(cells[:-1], cells[1:], strict=True))


#: SHREC'11 GWCNN cells whose per-shape GW timings are pooled; the paper-protocol cells
#: that train as the paper timed it (100 Siamese, 200 classifier epochs at profile paper).
SHREC_GWCNN = ("split16_learned", "split10_learned_paper", "split10_learned", "split10_distorted",
               "split10_euclidean", "split10_gc_cf", "split10_gc")
SHREC_PAPER = ("split16_learned", "split10_learned_paper")


def _timing(text: str, measure: Measure, cells: tuple[str, ...], paper: float) -> Link:
    return Link(text, measure, cells, None, None, paper, (ABOUT_FACTOR - 1) * paper, side=-1,
                profile="paper")


def paper_claims() -> tuple[Claim, ...]:
    """The claims of the paper (§5, Tables 1-4 and the timing paragraph)."""
    ours16 = [_paper("split16_learned", 1, i) for i in (0, 1)]
    gi16 = [_paper("split16_learned", 1, i, "GI") for i in (0, 1)]
    hours = Measure("h (siamese_total_s)", "siamese_total_s", 1 / 3600, "h", ".1f")
    minutes = Measure("min (classifier_total_s)", "classifier_total_s", 1 / 60, "min", ".1f")
    return (
        Claim("1", "Table 2: learned > distorted > D4-augmented grid (split 10, accuracy; "
              "learned under the paper's protocol)", _order(ACC, 2, [
                  ("split10_learned_paper", "learned (paper's protocol)"),
                  ("split10_distorted", "distorted"), ("split10_augmented", "D4-augmented")])),
        Claim("1b", "Table 2: the same, learned under our protocol", _order(ACC, 2, [
            ("split10_learned", "learned (our protocol)"), ("split10_distorted", "distorted"),
            ("split10_augmented", "D4-augmented")])),
        Claim("2", "Table 3: geodesic > Euclidean distances (GC+CF+WKS, accuracy)", _order(
            ACC, 3, [("split10_learned_paper", "geodesic"), ("split10_euclidean", "Euclidean")])),
        Claim("3", "Table 3: GC+CF+WKS > GC+CF > GC (geodesic, accuracy)", _order(ACC, 3, [
            ("split10_learned_paper", "GC+CF+WKS"), ("split10_gc_cf", "GC+CF"),
            ("split10_gc", "GC")])),
        Claim("4", "Table 1: GWCNN ≥ GI on SHREC'11 split 16 (GI: the paper's figures)", (
            Link("GWCNN − GI, accuracy", ACC, ("split16_learned",), None, ours16[0], gi16[0]),
            Link("GWCNN − GI, mAP", MAP, ("split16_learned",), None, ours16[1], gi16[1]))),
        Claim("5", f"Table 4: ModelNet retrieval competitive with GI (mAP at most "
              f"{COMPETITIVE_MAP:g} below GI's)", tuple(
                  Link(f"GWCNN − GI, mAP, {c}", MAP, (c,), None, _paper(c, 4, 1),
                       _paper(c, 4, 1, "GI"), -COMPETITIVE_MAP) for c in ("modelnet10",
                                                                          "modelnet40"))),
        Claim("6", f"§5 timing: each figure at most {ABOUT_FACTOR:g} × the paper's (its 2017 "
              "GPU; ours: the runs' device)", (
                  _timing("initial Γ, 50 iterations", _per_shape("gw_initial_s"), SHREC_GWCNN,
                          1.0),
                  _timing("warm Γ, 5 iterations", _per_shape("gw_step_s"), SHREC_GWCNN, 0.2),
                  _timing("gradient w.r.t. D0", _per_shape("gw_grad_s"), SHREC_GWCNN, 1.0),
                  _timing("Siamese stage, SHREC'11", hours, SHREC_PAPER, 12.0),
                  _timing("classifier, SHREC'11", minutes, SHREC_PAPER, 6.0),
                  _timing("Siamese stage, ModelNet40", hours, ("modelnet40",), 25.0),
                  _timing("classifier, ModelNet40", minutes, ("modelnet40",), 20.0))),
    )


def _per_shape(metric: str) -> Measure:
    return Measure(f"s per shape ({metric})", metric, 1.0, "s", ".2f")


# --- the runs -----------------------------------------------------------------------------------


@dataclass
class Run:
    """One FINISHED cell run, as the claims read it."""

    cell: str
    seed: int
    fold: int  # -1 without folds
    metrics: dict[str, float]
    params: dict[str, str]
    tags: dict[str, str]
    start_ms: int
    end_ms: int
    #: reads the run's ``predictions.csv`` (None: it has none); :meth:`predictions` calls it once
    load_predictions: Callable[[], pd.DataFrame | None] | None = field(default=None, repr=False)
    _predictions: object = field(default=None, repr=False)

    def predictions(self) -> pd.DataFrame | None:
        """The run's per-test-shape table (``shape_id``, ``label``, ``predicted``,
        ``correct``, ``ap``; :data:`~gwcnn_repro.train.artifacts.PREDICTIONS_FILE`), or None."""
        if self._predictions is None:  # not read yet; False: read, and there is none
            table = self.load_predictions() if self.load_predictions else None
            self._predictions = False if table is None else table
        return None if self._predictions is False else self._predictions

    @property
    def wall_s(self) -> float:
        """The seconds it ran (:func:`~gwcnn_repro.tracking.usage.run_wall_s`)."""
        return run_wall_s(self.metrics, self.start_ms, self.end_ms) or 0.0

    @property
    def wall_has_stops(self) -> bool:
        """Its wall time is end − start of a resumed run: it includes the time it lay stopped
        (runs made before ``wall_s`` was logged)."""
        return "wall_s" not in self.metrics and int(self.tags.get("resume_count", "0") or 0) > 0


def cell_data(cell: str, profile: str) -> tuple[str, str]:
    """(data.name, data.dataset) a cell's claim runs must have."""
    # a ModelNet cell's data.name is its dataset's: modelnet10_baseline reads modelnet10
    name = cell.split("_")[0] if cell.startswith("modelnet") else "shrec"
    if profile == "smoke":
        return name, "synthetic"
    return name, "modelnet" if name.startswith("modelnet") else "shrec"


def select_runs(runs: Iterable[Run], profile: str) -> dict[str, list[Run]]:
    """Cell -> its runs of ``profile`` on its data: the settings whose latest run ended last,
    the latest run per (seed, fold). Tuned runs (a validation split held out of training:
    :func:`~gwcnn_repro.report.tables.is_tuned`) are never a claim's."""
    from gwcnn_repro.report.tables import is_tuned

    groups: dict[tuple[str, str], dict[tuple[int, int], Run]] = {}
    for r in runs:
        want = cell_data(r.cell, profile)
        if r.tags.get("profile") != profile or (
                r.params.get("data.name"), r.params.get("data.dataset")) != want:
            continue
        if "test_accuracy" not in r.metrics or is_tuned(r.params):
            continue
        g = groups.setdefault((r.cell, r.tags.get("settings_hash", "")), {})
        key = (r.seed, r.fold)
        if key not in g or r.end_ms > g[key].end_ms:
            g[key] = r
    out: dict[str, list[Run]] = {}
    for (cell, _), g in groups.items():
        chosen = [g[k] for k in sorted(g)]
        if cell not in out or max(r.end_ms for r in chosen) > max(r.end_ms for r in out[cell]):
            out[cell] = chosen
    return out


def read_runs(uri: str, experiment: str = "gwcnn") -> list[Run]:
    """Every FINISHED cell run of the store's experiment."""
    from mlflow import MlflowClient

    from gwcnn_repro.tracking.runs import KIND_CELL, search_all

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    flt = f"tags.kind = '{KIND_CELL}' and attributes.status = 'FINISHED'"
    return [Run(cell=r.data.tags.get("cell", "?"), seed=int(r.data.tags.get("seed", -1)),
                fold=int(r.data.tags.get("fold", -1)), metrics=dict(r.data.metrics),
                params=dict(r.data.params), tags=dict(r.data.tags),
                start_ms=r.info.start_time or 0, end_ms=r.info.end_time or 0,
                load_predictions=_predictions_loader(client, r.info.run_id))
            for r in search_all(client, exp.experiment_id, flt)]


def _predictions_loader(client, run_id: str) -> Callable[[], pd.DataFrame | None]:
    """Reads the run's ``predictions.csv`` artifact when asked; None where it has none."""
    from gwcnn_repro.train.artifacts import PREDICTIONS_FILE, has_predictions, read_predictions

    def load() -> pd.DataFrame | None:
        if not has_predictions(client, run_id):
            return None
        import tempfile

        from gwcnn_repro.tracking.store import quiet_downloads

        # one small file per run: no progress bar each time in the report's output
        with quiet_downloads(), tempfile.TemporaryDirectory() as tmp:
            return read_predictions(client.download_artifacts(run_id, PREDICTIONS_FILE, tmp))

    return load


def latest_profile(runs: list[Run]) -> str | None:
    """The profile of the cell run that ended last."""
    return max(runs, key=lambda r: r.end_ms).tags.get("profile") if runs else None


# --- intervals and verdicts ---------------------------------------------------------------------


def bootstrap_difference(a: list[float], b: list[float], resamples: int = BOOTSTRAP_RESAMPLES,
                         seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """mean(a) − mean(b) and its 95 % percentile-bootstrap interval, each sample resampled
    on its own (unpaired)."""
    rng = np.random.default_rng(seed)
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    mx = x[rng.integers(len(x), size=(resamples, len(x)))].mean(1)  # (resamples,)
    my = y[rng.integers(len(y), size=(resamples, len(y)))].mean(1)
    lo, hi = np.percentile(mx - my, [2.5, 97.5])
    return float(x.mean() - y.mean()), float(lo), float(hi)


def borrowed_spread_difference(single: float, many: list[float], single_is_a: bool
                               ) -> tuple[float, float, float]:
    """a − b and its 95 % interval where one cell has one run (``single``) and the other
    ``many`` (2+): the module docstring's "t with the other cell's spread"."""
    n = len(many)
    m = sum(many) / n
    s = math.sqrt(sum((x - m) ** 2 for x in many) / (n - 1))
    half = T975.get(n - 1, 1.96) * s * math.sqrt(1 + 1 / n)
    d = single - m if single_is_a else m - single
    return d, d - half, d + half


def shape_terms(run: Run, m: Measure) -> tuple[np.ndarray, list[str] | None] | None:
    """Each test shape's term of ``m`` (scaled; its mean is the run's figure) and the shapes'
    ids, from the run's ``predictions.csv``; for the accuracy without the file, the terms the
    logged ``test_accuracy`` and ``n_test`` give (k ones, n − k zeros; ids None: they cannot
    be paired). None: the measure has no per-shape terms, or the run gives none."""
    if m.per_shape is None:
        return None
    table = run.predictions()
    if table is not None and m.per_shape in table:
        col = table[m.per_shape].to_numpy(dtype=float)
        keep = np.isfinite(col)  # a query with no other shape of its class has no AP
        if keep.sum() >= MIN_RUNS:
            return m.scale * col[keep], [str(x) for x in table["shape_id"][keep]]
    if m.per_shape == "correct":
        n, acc = run.metrics.get("n_test"), run.metrics.get(m.metric)
        if n is not None and acc is not None and math.isfinite(acc) and n >= MIN_RUNS:
            n = int(round(n))
            k = int(round(acc * n))
            return m.scale * np.r_[np.ones(k), np.zeros(n - k)], None
    return None


def bootstrap_mean(terms: np.ndarray, reference: float, resamples: int = BOOTSTRAP_RESAMPLES,
                   seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """mean(terms) − reference and its 95 % percentile-bootstrap interval over the terms."""
    rng = np.random.default_rng(seed)
    x = np.asarray(terms, dtype=float)
    means = x[rng.integers(len(x), size=(resamples, len(x)))].mean(1)
    lo, hi = np.percentile(means - reference, [2.5, 97.5])
    return float(x.mean() - reference), float(lo), float(hi)


def paired_shape_bootstrap(a: dict[str, float], b: dict[str, float],
                           resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
                           ) -> tuple[float, float, float, int]:
    """mean(a) − mean(b) over the shapes both have, and its 95 % percentile-bootstrap interval,
    the shapes resampled together (paired); also the number of shared shapes."""
    ids = sorted(set(a) & set(b))
    d = np.array([a[i] - b[i] for i in ids], dtype=float)
    diff, lo, hi = bootstrap_mean(d, 0.0, resamples, seed)
    return diff, lo, hi, len(ids)


def _single_run(runs: dict[str, list[Run]], cells: tuple[str, ...], m: Measure) -> Run | None:
    """The one run of ``cells`` with the metric (None unless exactly one)."""
    have = [r for c in cells for r in runs.get(c, [])
            if r.metrics.get(m.metric) is not None and math.isfinite(r.metrics[m.metric])]
    return have[0] if len(have) == 1 else None


def _shape_interval(link: Link, runs: dict[str, list[Run]]):
    """The test-shape bootstrap of a link with a single run on a side (module docstring):
    (diff, lo, hi, shapes, method), or None when the runs give no terms."""
    m = link.measure
    ra = _single_run(runs, link.a, m)
    ta = shape_terms(ra, m) if ra is not None else None
    if ta is None:
        return None
    if link.b is None:
        d, lo, hi = bootstrap_mean(ta[0], link.paper_b)
        return d, lo, hi, len(ta[0]), f"bootstrap over {len(ta[0])} test shapes (1 run)"
    rb = _single_run(runs, link.b, m)
    tb = shape_terms(rb, m) if rb is not None else None
    if tb is None:
        return None
    same_set = (ra.seed, ra.fold) == (rb.seed, rb.fold)
    if same_set and ta[1] is not None and tb[1] is not None:
        d, lo, hi, n = paired_shape_bootstrap(dict(zip(ta[1], ta[0], strict=True)),
                                              dict(zip(tb[1], tb[0], strict=True)))
        if n >= MIN_RUNS:
            return d, lo, hi, n, f"bootstrap over {n} test shapes (paired, 1 + 1 runs)"
    d, lo, hi = bootstrap_difference(list(ta[0]), list(tb[0]))
    return (d, lo, hi, min(len(ta[0]), len(tb[0])),
            f"bootstrap over {len(ta[0])} + {len(tb[0])} test shapes (unpaired, 1 + 1 runs)")


def verdict(lo: float, hi: float, threshold: float, side: int, n: int) -> str:
    """The rule of the module's docstring for one link."""
    if n < MIN_RUNS or not (math.isfinite(lo) and math.isfinite(hi)):
        return INCONCLUSIVE
    above, below = lo > threshold, hi < threshold
    if side < 0:
        above, below = below, above
    return REPRODUCED if above else NOT_REPRODUCED if below else INCONCLUSIVE


def combine(verdicts: Iterable[str]) -> str:
    """A chained claim: every link reproduced, or any not reproduced, else inconclusive."""
    vs = list(verdicts)
    if vs and all(v == REPRODUCED for v in vs):
        return REPRODUCED
    return NOT_REPRODUCED if NOT_REPRODUCED in vs else INCONCLUSIVE


@dataclass
class LinkResult:
    """A link on our runs: our means (display units), the difference and its interval."""

    link: Link
    ours_a: float | None
    ours_b: float | None
    diff: float
    lo: float
    hi: float
    n: int
    n_a: int
    n_b: int
    method: str
    runs: list[Run] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        return verdict(self.lo, self.hi, self.link.threshold, self.link.side, self.n)


def _values(runs: dict[str, list[Run]], cells: tuple[str, ...], m: Measure
            ) -> dict[tuple, float]:
    """Key -> the scaled metric: (seed, fold) for one cell, (cell, seed, fold) pooled."""
    out = {}
    for c in cells:
        for r in runs.get(c, []):
            v = r.metrics.get(m.metric)
            if v is not None and math.isfinite(v):
                key = (r.seed, r.fold) if len(cells) == 1 else (c, r.seed, r.fold)
                out[key] = m.scale * v
    return out


def _mean(v: dict) -> float | None:
    return sum(v.values()) / len(v) if v else None


def evaluate_link(link: Link, runs: dict[str, list[Run]], profile: str | None = None
                  ) -> LinkResult:
    """Our means, the difference a − b and its 95 % interval (module docstring), for the runs
    of ``profile``."""
    a = _values(runs, link.a, link.measure)
    used = [r for c in link.a + (link.b or ()) for r in runs.get(c, [])]
    if link.profile is not None and profile != link.profile:
        d = _mean(a) - link.paper_b if a and link.b is None else math.nan
        return LinkResult(link, _mean(a), link.paper_b, d, math.nan, math.nan, 0, len(a), 0,
                          f"– (profile {link.profile} only)", used)
    if link.b is None:
        d, half, n = paired_difference({k: link.paper_b for k in a}, a)
        if n < MIN_RUNS and (shapes := _shape_interval(link, runs)) is not None:
            d, lo, hi, n, method = shapes
            return LinkResult(link, _mean(a), link.paper_b, d, lo, hi, n, len(a), 0, method,
                              used)
        method = "one-sample t" if n >= MIN_RUNS else "–"
        return LinkResult(link, _mean(a), link.paper_b, d, d - half, d + half, n, len(a), 0,
                          method, used)
    b = _values(runs, link.b, link.measure)
    ma, mb = _mean(a), _mean(b)
    if len(set(a) & set(b)) >= MIN_PAIRS:
        d, half, n = paired_difference(b, a)  # mean over the shared keys of a − b
        lo, hi, method = d - half, d + half, "paired t"
    elif len(a) >= MIN_RUNS and len(b) >= MIN_RUNS:
        d, lo, hi = bootstrap_difference(list(a.values()), list(b.values()))
        n, method = min(len(a), len(b)), "bootstrap (unpaired)"
    elif sorted((len(a), len(b)))[0] == 1 and max(len(a), len(b)) >= MIN_RUNS:
        one, many = (a, b) if len(a) == 1 else (b, a)
        d, lo, hi = borrowed_spread_difference(next(iter(one.values())), list(many.values()),
                                               single_is_a=len(a) == 1)
        n, method = len(many), "t, 1 run + the other's spread"
    elif len(a) == 1 and len(b) == 1 and (shapes := _shape_interval(link, runs)) is not None:
        d, lo, hi, n, method = shapes
    else:
        d = ma - mb if ma is not None and mb is not None else math.nan
        lo = hi = math.nan
        n, method = min(len(a), len(b)), "–"
    return LinkResult(link, ma, mb, d, lo, hi, n, len(a), len(b), method, used)


# --- compute ------------------------------------------------------------------------------------

#: What the paper says its training cost (§5 Timing; one 2017 GPU), per table.
PAPER_COMPUTE = {
    1: "12 h Siamese (100 epochs) + 6 min classifier per SHREC'11 network; no total given",
    2: "as Table 1 (per learned network); the fixed grids: the classifier only",
    3: "as Table 1, per row",
    4: "ModelNet40: 25 h Siamese + 20 min classifier; ModelNet10: not given",
}


@dataclass
class Compute:
    """The compute of a table's runs: wall hours (:attr:`Run.wall_s`, summed), core-hours
    (measured ``cpu_s`` where logged, else wall × ``resources.torch_threads``), the largest peak
    RSS."""

    label: str
    runs: int = 0
    wall_h: float = 0.0
    core_h: float = 0.0
    measured: int = 0
    peak_gib: float | None = None
    paper: str = ""
    #: measured runs whose cpu_s is their last attempt's only (resumed, no usage tags)
    last_attempt_only: int = 0
    #: runs whose wall time includes the time they lay stopped (:attr:`Run.wall_has_stops`)
    wall_with_stops: int = 0

    def add(self, r: Run) -> None:
        self.runs += 1
        self.wall_h += r.wall_s / 3600
        self.wall_with_stops += r.wall_has_stops
        if "cpu_s" in r.metrics:
            self.core_h += r.metrics["cpu_s"] / 3600
            self.measured += 1
            if int(r.tags.get("resume_count", "0") or 0) > 0 and \
                    ATTEMPT_TAG.format(0) not in r.tags:
                self.last_attempt_only += 1
        else:
            threads = r.params.get("resources.torch_threads", "1")
            self.core_h += r.wall_s / 3600 * (int(threads) if threads.isdigit() else 1)
        if "peak_rss_mb" in r.metrics:
            gib = r.metrics["peak_rss_mb"] / 1024
            self.peak_gib = gib if self.peak_gib is None else max(self.peak_gib, gib)


def compute_used(runs: dict[str, list[Run]]) -> list[Compute]:
    """Per table (a shared cell's runs count in each of its tables), then all distinct runs."""
    out = []
    for t in sorted(TITLES):
        c = Compute(f"Table {t}", paper=PAPER_COMPUTE[t])
        for cell in dict.fromkeys(r.cell for r in ROWS if r.table == t):
            for r in runs.get(cell, []):
                c.add(r)
        out.append(c)
    total = Compute("all tables (each run once)")
    for rs in runs.values():
        for r in rs:
            total.add(r)
    return [*out, total]


# --- the report ---------------------------------------------------------------------------------


def _rules() -> list[str]:
    return [
        "## How to read it", "",
        "- Each claim is one or more links: a difference *a − b* between two of our cells, or "
        "between one of our cells and the paper's figure for a method we do not run (GI), or a "
        "time of ours against the paper's. The claim puts the difference above (or below) a "
        "threshold: 0 for *a > b* and *a ≥ b*; "
        f"−{COMPETITIVE_MAP:g} for \"competitive\" (our mAP at most {COMPETITIVE_MAP:g}, "
        f"i.e. {100 * COMPETITIVE_MAP:g} points, below GI's); (ABOUT_FACTOR − 1) × the paper's "
        f"time for \"takes about\" (ours at most {ABOUT_FACTOR:g} × the paper's; faster "
        "counts).",
        "- 95 % interval of the difference, over seeds or folds: **paired t** where the two "
        f"cells' runs share at least {MIN_PAIRS} (seed, fold) keys (same seed: same split-10 "
        "draw; same ModelNet fold), over the per-key differences; **one-sample t** against a "
        "paper figure, over our runs; **percentile bootstrap** (unpaired, "
        f"{BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}) where both cells have "
        f"{MIN_RUNS}+ runs but too few shared keys to pair them; **t, 1 run + the other's "
        "spread** where one cell has a single run and the other 2+: the replicated cell's "
        "sample sd s stands for both (equal seed-to-seed spread assumed), interval "
        "d ± t(0.975, n − 1)·s·√(1 + 1/n) over its n runs; **bootstrap over the test "
        "shapes** where a side has a single run and nothing above applies (one run against "
        "a paper figure, or one on each side): each test shape's term (100 or 0 points for a "
        "right or wrong prediction; its AP as a query, the APs kept as the full test set gave "
        "them), resampled with the same seed, paired shape by "
        "shape when both runs share a test set and have their `predictions.csv`; the "
        "accuracy's terms follow from the logged accuracy and test count, the mAP's need the "
        "file. It holds the test set's sampling spread only, not the seed-to-seed spread, so "
        "it is narrower than an interval over seeds; none without test shapes to resample. "
        "With 2-5 runs every interval leans on its assumptions (t: normal differences; the "
        "bootstrap: about the range of the runs), so the method is named in each row.",
        "- Verdict of a link: **reproduced** when the interval lies entirely on the claimed "
        "side of the threshold; **not reproduced** when entirely on the other side; "
        "**inconclusive** when it holds the threshold, or without an interval (one run on "
        "each side and no test shapes to resample, or none). "
        "A claim of several links (a > b > c): reproduced when every link is, not reproduced "
        "when any link is not, else inconclusive.",
        "- Accuracy in % points, mAP in [0, 1], times in the units shown. Paper: the paper's "
        "own figures; ours: the mean over our runs. The times (claim 6) are tested at profile "
        "`paper` only (the paper's points, epochs and set sizes); elsewhere they are shown "
        "without a verdict.", ""]


def _paper_col(r: LinkResult) -> str:
    lk, m = r.link, r.link.measure
    if lk.paper_a is None or lk.paper_b is None:
        return m.show(lk.paper_b)
    diff = lk.paper_a - lk.paper_b
    return f"{m.show(lk.paper_a)} − {m.show(lk.paper_b)} = {m.show(diff, True)}"


def _ours_col(r: LinkResult) -> str:
    m = r.link.measure
    if r.link.b is None:
        return m.show(r.ours_a)
    return f"{m.show(r.ours_a)} − {m.show(r.ours_b)}"


def runs_col(r: LinkResult) -> str:
    if r.method == "paired t":
        return f"{r.n} pairs ({r.n_a} + {r.n_b} runs)"
    if r.link.b is None:
        return f"{r.n_a} run" + ("" if r.n_a == 1 else "s")
    return f"{r.n_a} + {r.n_b} runs"


def _link_row(number: str, r: LinkResult) -> str:
    m = r.link.measure
    interval = (f"({m.show(r.lo, True)}, {m.show(r.hi, True)})" if math.isfinite(r.lo)
                and math.isfinite(r.hi) else "–")
    return (f"| {number} | {r.link.text} | {m.name} | {_paper_col(r)} | {_ours_col(r)} | "
            f"{m.show(r.diff, True)} | {interval} | {r.link.claimed} | {r.method} | "
            f"{runs_col(r)} | {r.verdict} |")


def _claims_tables(results: list[tuple[Claim, list[LinkResult]]], figure: str | None = None
                   ) -> list[str]:
    lines = ["## Claims", "", "| # | claim | verdict | its links |", "|---|---|---|---|"]
    for claim, rs in results:
        links = ", ".join(r.verdict for r in rs)
        lines.append(f"| {claim.number} | {claim.text} | **{combine(r.verdict for r in rs)}** "
                     f"| {links} |")
    if figure:
        lines += ["", f"![every link: ours, its interval, the paper's, the claimed side]"
                  f"({figure})", "", "Each row is a link of the table below: the dot is our "
                  "difference (coloured by its verdict), the bar its 95 % interval, the hollow "
                  "diamond the paper's, the shaded band the side the claim puts it on."]
    lines += ["", "## Links", "",
              "| # | link (a − b) | measure | paper | ours | Δ ours | 95 % interval | claimed "
              "| interval by | runs | verdict |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for claim, rs in results:
        lines += [_link_row(claim.number, r) for r in rs]
    timing = [run for claim, rs in results if claim.number == "6" for r in rs for run in r.runs]
    if timing:
        def seen(key: str) -> str:
            return ", ".join(sorted({r.params.get(key, "?") for r in timing}))
        lines += ["", f"Claim 6's runs: device {seen('resources.device')}, "
                  f"{seen('data.n_points')} points per shape (the paper: about 1000), torch "
                  f"threads {seen('resources.torch_threads')}; the paper's figures are on one "
                  "2017 GPU (Torch, cuDNN, MAGMA)."]
    return lines + [""]


def _compute_table(runs: dict[str, list[Run]]) -> list[str]:
    lines = ["## Compute used", "",
             "Wall time: the seconds each run ran (`wall_s`: its attempts' wall times "
             "summed), else its end − start, which for a resumed run made before `wall_s` was "
             "logged includes the time it lay stopped (the column says how many such runs). "
             "Core-hours: the CPU seconds a run logged (`cpu_s`: user + system "
             "time of the job's process and its ended children, summed over a resumed run's "
             "attempts, each killed attempt short of at most its last minute; a resumed run "
             "without `usage.attempt<k>` tags, made before they existed, counts its last "
             "attempt only, and the column says how many), else its wall time × "
             "`resources.torch_threads` (the cores it was given). Peak RSS: the largest "
             "`peak_rss_mb` of the table's runs. A cell in two tables counts in both.", "",
             "| | runs | wall time, h | core-hours | (measured / all) | peak RSS, GiB | "
             "the paper (one GPU) |", "|---|---|---|---|---|---|---|"]
    for c in compute_used(runs):
        peak = "–" if c.peak_gib is None else f"{c.peak_gib:.2f}"
        partial = f", {c.last_attempt_only} last attempt only" if c.last_attempt_only else ""
        stops = f" ({c.wall_with_stops} with stopped time)" if c.wall_with_stops else ""
        lines.append(f"| {c.label} | {c.runs} | {c.wall_h:.2f}{stops} | {c.core_h:.2f} | "
                     f"{c.measured} / {c.runs}{partial} | {peak} | {c.paper or '–'} |")
    return lines + [""]


def _made_by(runs: dict[str, list[Run]]) -> list[str]:
    lines = ["## The runs", ""]
    if not runs:
        lines.append("- no FINISHED cell run of this profile on the claims' data in the store")
    for cell in sorted(runs):
        rs = runs[cell]
        folds = sorted({r.fold for r in rs if r.fold >= 0})
        commits = sorted({run_commit(r.tags) for r in rs})
        protocol = sorted({r.params.get("metric_learning.protocol", "cold") for r in rs
                           if r.params.get("grid.kind") == "learned"})
        commands = sweep_commands(sorted({r.tags["command"] for r in rs
                                          if r.tags.get("command")}))
        lines.append(f"- `{cell}`: {len(rs)} run{'s' if len(rs) > 1 else ''}, seeds "
                     f"{sorted({r.seed for r in rs})}" + (f", folds {folds}" if folds else "")
                     + (f", protocol {', '.join(protocol)}" if protocol else "")
                     + f", settings hash `{rs[0].tags.get('settings_hash', '?')}`, commit "
                     + ", ".join(f"`{c}`" for c in commits))
        lines += [f"  - command: `{portable_uris(c)}`" for c in commands]
    return lines + [""]


def claim_results(claims: Iterable[Claim], runs: dict[str, list[Run]], profile: str | None
                  ) -> list[tuple[Claim, list[LinkResult]]]:
    """Each claim with its links evaluated on ``runs`` (:func:`evaluate_link`)."""
    return [(c, [evaluate_link(lk, runs, profile) for lk in c.links]) for c in claims]


def render_claims(claims: Iterable[Claim], runs: dict[str, list[Run]], profile: str | None,
                  provenance: str = "", store: str = "", figure: str | None = None,
                  results: list[tuple[Claim, list[LinkResult]]] | None = None) -> str:
    """The claims report (Markdown) of ``runs`` (those of one profile, :func:`select_runs`);
    ``figure``: the file name of its forest plot, shown under the claims' table; ``results``:
    :func:`claim_results` of these, when the caller has them already."""
    lines = ["# The paper's claims, tested on our runs", ""]
    if profile == "smoke":
        lines += ["> Profile `smoke`: synthetic shapes, tiny settings. These verdicts show that "
                  "the report runs; they say nothing about the paper's claims.", ""]
    n = sum(len(rs) for rs in runs.values())
    lines += [f"- runs: the FINISHED cell runs of profile `{profile}` only ({n} runs of "
              f"{len(runs)} cells), each on its cell's data; store {store}",
              provenance.rstrip(), "", *_rules()]
    if results is None:
        results = claim_results(claims, runs, profile)
    lines += _claims_tables(results, figure) + _compute_table(runs) + _made_by(runs)
    return "\n".join(line for line in lines if line is not None) + "\n"


def write_claims(uri: str, out, experiment: str = "gwcnn", profile: str | None = None,
                 provenance: str = ""):
    """Write the claims report of the store's runs of ``profile`` (default: the profile of
    the cell run that ended last) to the file ``out``; returns its path."""
    from pathlib import Path

    all_runs = read_runs(uri, experiment)
    profile = profile or latest_profile(all_runs)
    runs = select_runs(all_runs, profile) if profile else {}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from gwcnn_repro.report.claims_figure import plot_claims

    claims = paper_claims()
    n = sum(len(rs) for rs in runs.values())
    results = claim_results(claims, runs, profile)  # once: the bootstraps are not free
    fig = plot_claims(results, out.with_suffix(".png"),
                      f"The paper's claims on our runs: profile {profile}, {n} runs")
    out.write_text(render_claims(claims, runs, profile, provenance,
                                 f"`{portable_uris(uri)}`, experiment `{experiment}`", fig.name,
                                 results))
    return out
