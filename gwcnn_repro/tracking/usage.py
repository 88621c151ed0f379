"""What one cell cost the machine, logged with its result (metrics at step 0):

    cpu_s        user + system CPU seconds of the job's process, and of its children that ended
                 and were waited for, during the cell: core-seconds, whatever the threads
    wall_s       the wall seconds the cell ran, its attempts summed: not the time a killed
                 run lay stopped before its resume (which the run's end − start includes);
                 logged only when every earlier attempt left its wall time in its tag
    peak_rss_mb  the peak resident set of the process during the cell (Linux: its high-water
                 mark, reset when the cell starts through /proc/self/clear_refs, so a launcher
                 process that runs several cells reports each one's own), or the largest
                 child's that ended during the cell, if larger (a child's peak cannot be
                 reset: one that ended before the cell, however large, is not counted)

Elsewhere than Linux the peak is the process's since it started (``ru_maxrss``). A resumed run
logs the sum of its attempts' CPU and wall seconds and the largest of their peaks: while a cell
runs, :func:`usage_recorder` keeps its attempt's figures so far in the run's tag
``usage.attempt<k>`` (``"<cpu_s> <peak_rss_mb> <wall_s>"``, when the attempt starts, every 60 s
and when it stops), so a SIGKILLed attempt loses at most a minute to the count. Tags written
before the wall time was kept have two fields (``"<cpu_s> <peak_rss_mb>"``): such an attempt's
wall time is unknown (:func:`attempts_wall_s` says None). ``gwcnn-report --claims`` sums them
per table, and ``--progress`` counts a running job's wall time from them.
"""

from __future__ import annotations

import re
import resource
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

#: The tag of attempt k's figures so far: "<cpu_s> <peak_rss_mb> <wall_s>".
ATTEMPT_TAG = "usage.attempt{}"
_ATTEMPT_RE = re.compile(r"usage\.attempt(\d+)$")


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _reset_peak() -> bool:
    """Reset the process's peak RSS (Linux >= 4.0: "5" to clear_refs); False where it cannot."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


#: ru_maxrss is in KiB on Linux (which also resets it with clear_refs), bytes on macOS
_UNIT = 1.0 if sys.platform == "darwin" else 1024.0


def _kids_peak() -> int:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss


@dataclass
class UsageMeter:
    """Started before a cell; :meth:`metrics` after it gives ``cpu_s`` and ``peak_rss_mb``."""

    cpu0: float
    #: the ended children's largest peak at the start (theirs, not the cell's)
    kids0: int = 0
    #: time.monotonic() at the start
    wall0: float = 0.0

    @classmethod
    def start(cls) -> UsageMeter:
        _reset_peak()
        return cls(_cpu_s(), _kids_peak(), time.monotonic())

    def metrics(self) -> dict[str, float]:
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        kids = _kids_peak()
        peak = max(own, kids) if kids > self.kids0 else own  # a larger child ended since
        return {"cpu_s": _cpu_s() - self.cpu0, "peak_rss_mb": peak * _UNIT / 2**20,
                "wall_s": time.monotonic() - self.wall0}


def parse_attempt(key: str, value: str) -> tuple[float, float, float | None]:
    """(cpu_s, peak_rss_mb, wall_s or None) of one ``usage.attempt<k>`` tag: three fields, or
    the two of a tag written before the wall time was kept. Anything else raises ValueError
    naming the tag."""
    try:
        fields = [float(x) for x in str(value).split()]
    except ValueError:
        fields = []
    if len(fields) not in (2, 3):
        raise ValueError(f"run tag {key}={value!r}: not '<cpu_s> <peak_rss_mb> [<wall_s>]'")
    return fields[0], fields[1], fields[2] if len(fields) == 3 else None


def _attempt_tags(tags: Mapping[str, str]) -> dict[int, tuple[float, float, float | None]]:
    out = {}
    for key, value in tags.items():
        m = _ATTEMPT_RE.match(key)
        if m:
            out[int(m.group(1))] = parse_attempt(key, value)
    return out


def earlier_attempts(tags: Mapping[str, str], attempt: int) -> tuple[float, float]:
    """(CPU seconds summed, largest peak RSS in MB) of a run's attempts before ``attempt``,
    from their ``usage.attempt<k>`` tags; (0, 0) for a first attempt. A malformed tag raises
    ValueError naming it."""
    cpu, peak = 0.0, 0.0
    for k, (c, p, _) in _attempt_tags(tags).items():
        if k < attempt:
            cpu, peak = cpu + c, max(peak, p)
    return cpu, peak


def attempts_wall_s(tags: Mapping[str, str], attempts: int) -> float | None:
    """The wall seconds of a run's attempts 0 .. ``attempts`` − 1 summed, from their
    ``usage.attempt<k>`` tags; None when one of them left no wall time (no tag, or a two-field
    tag from before it was kept): then only the run's end − start is known, which includes the
    time a stopped run lay idle. 0 for ``attempts`` = 0."""
    known = _attempt_tags(tags)
    walls = [known[k][2] if k in known else None for k in range(attempts)]
    if any(w is None for w in walls):
        return None
    return float(sum(walls))  # type: ignore[arg-type]


def run_wall_s(metrics: Mapping[str, float], start_ms: int | None, end_ms: int | None
               ) -> float | None:
    """A FINISHED run's wall seconds: its logged ``wall_s`` (the attempts' wall times), else
    end − start (for a resumed run made before ``wall_s`` was logged, that includes the time
    it lay stopped); None without both times."""
    if "wall_s" in metrics:
        return metrics["wall_s"]
    if start_ms is None or end_ms is None:
        return None
    return max(0, end_ms - start_ms) / 1000


def usage_recorder(client, run_id: str, attempt: int, meter: UsageMeter):
    """A thread that keeps attempt ``attempt``'s figures so far in the run's tag
    ``usage.attempt<k>`` (``"<cpu_s> <peak_rss_mb> <wall_s>"``): when it starts (so an attempt
    killed within its first minute still has a tag), every HEARTBEAT_S seconds, and once more
    when it is stopped. Start it, and ``stop()`` it when the cell ends or is stopped."""
    from gwcnn_repro.tracking.runs import PeriodicTag

    def value() -> str:
        m = meter.metrics()
        return f"{m['cpu_s']:.1f} {m['peak_rss_mb']:.1f} {m['wall_s']:.1f}"

    return PeriodicTag(client, run_id, ATTEMPT_TAG.format(attempt), value, final=True,
                       initial=True)
