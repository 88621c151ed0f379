"""Checkpoints of a long cell, and the hooks through which a cell logs and may stop (issue 17).

A cell's checkpoints live under ``cfg.paths.cache_dir/checkpoints/<run hash>/``:

    manifest.json   the run they belong to: {"run_id", "config_hash", "store"}
    siamese.pt      :meth:`SiameseRun.state_dict` at an epoch boundary (or, on a stop, at a step
                    boundary): the learnable metric and Adam's state, the history, the best D0
                    and its loss, the margin, the validation pairs, the RNG states (torch,
                    numpy's Generator, python) and the warm-start store's index and potentials
    warm/           the Siamese warm-start store's Γ files (disk backing), kept for siamese.pt
                    (:class:`~gwcnn_repro.gw.warm_store.PersistentDiskStore`); removed when the
                    stage ends
    classifier.pt   :meth:`ClassifierRun.state_dict` at an epoch boundary: model, optimiser,
                    schedule, curves, selection (best weights, best accuracy) and RNG states

Cold maps need no checkpoint: every solved Γ is in the Γ cache already. Each ``.pt`` is written
atomically (a temporary file in the same folder, fsync, ``os.replace``, fsync of the folder), so a
kill while writing leaves the previous checkpoint intact. Every state carries a ``label``:
``"siamese:3"`` (3 epochs done), ``"siamese:2:step1"`` (in epoch 2, one step done: a stop between
steps), ``"classifier:12"``.

:class:`CellHooks` is what :func:`~gwcnn_repro.train.experiment.run_cell` is given by the CLI
(without, the stages get hooks that save and log nothing: :func:`or_default`). After every
epoch a stage calls :meth:`CellHooks.on_epoch_end`, which logs the epoch's metrics with the epoch
as step, writes a progress line and saves the stage's state when it is due
(``resources.checkpoint_every_s``); between steps it calls :meth:`CellHooks.safe_point`, which
also saves inside a long epoch every ``resources.checkpoint_within_epoch_s`` (a SIGKILL then
loses at most that much of it). A stop asked for by a signal (:func:`stop_on_signals`: SIGTERM,
SIGINT and, under submitit, SIGUSR2) is carried out there: the state is saved and
:class:`Preempted` raised.

Test hook (for the tests only): ``GWCNN_TEST_KILL_AT=<stage>:<epoch>:<point>[:<SIGNAL>]`` makes
the first attempt of a run (``resume_count`` 0) send itself SIGNAL (default KILL) at that point:

    siamese:<e>:step<k>     before step k (0-based) of Siamese epoch e (1-based)
    siamese:<e>:end         after Siamese epoch e was logged and (if due) checkpointed
    maps:0:item<k>          at the k-th shape read of the cold maps (0-based; map_images reads
                            every shape once to look its Γ up, then the missing ones again)
    classifier:<e>:batch<k> before batch k (0-based) of classifier epoch e (1-based)
    classifier:<e>:end      after classifier epoch e
    ckpt:<stage>:<e>        half-way through writing the checkpoint of epoch e of the stage
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

from gwcnn_repro.atomic import fsync_dir

log = logging.getLogger(__name__)

#: Stages that write checkpoints, in the order a cell runs them.
STAGES = ("siamese", "classifier")
KILL_ENV = "GWCNN_TEST_KILL_AT"
MANIFEST = "manifest.json"
#: Seconds between two progress lines of one stage (the first and last epochs always log).
PROGRESS_EVERY_S = 10.0
#: Seconds between two progress lines inside one long epoch or the maps (:meth:`CellHooks.within`):
#: a ModelNet Siamese epoch takes 30-75 min and a cell's maps an hour, silent otherwise.
WITHIN_PROGRESS_EVERY_S = 300.0
#: A stage's last epoch is saved (so that a kill later in the cell does not redo the stage) when
#: at least this much work (or ``every_s``, if less) was done since its last save.
FINAL_SAVE_S = 10.0
#: Seconds between two batches of live metrics (a stage's last epoch, a checkpoint and a stop
#: always send what is buffered).
FLUSH_EVERY_S = 2.0


class Preempted(Exception):  # noqa: N818 (what happened to the run, not an error of its own)
    """A signal asked the cell to stop; its state was checkpointed where it stopped.

    Attributes:
        signum: the signal.
        where: the label of the point it stopped at ("siamese:2:step1"), or None.
    """

    def __init__(self, signum: int, where: str | None = None):
        self.signum, self.where = signum, where
        super().__init__(f"stopped by {_signame(signum)}" + (f" at {where}" if where else ""))

    def __reduce__(self):  # a sweep's job sends it back to the launching process pickled
        return (Preempted, (self.signum, self.where))


def _signame(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def checkpoint_dir(cache_dir: str | os.PathLike, run_hash: str) -> Path:
    """``<cache_dir>/checkpoints/<run hash>``: one folder per cell x seed."""
    return Path(cache_dir) / "checkpoints" / run_hash


class Checkpointer:
    """Named states in one folder, each saved atomically.

    Args:
        directory: the folder (created on the first save).
    """

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.pt"

    def save(self, name: str, state: dict, halfway: Callable[[], None] | None = None) -> int:
        """Write ``state`` (torch-serialisable, ``weights_only``-safe) as ``<name>.pt``: a
        temporary file in the folder, flushed and fsynced, then renamed over the old one. Returns
        its size in bytes. ``halfway`` (tests): called after half of the bytes are written."""
        import torch

        self.dir.mkdir(parents=True, exist_ok=True)
        target = self.path(name)
        tmp = self.dir / f".{name}.pt.{os.getpid()}.tmp"
        try:
            with open(tmp, "wb") as f:
                if halfway is None:
                    torch.save(state, f)
                else:
                    buf = io.BytesIO()
                    torch.save(state, buf)
                    data = buf.getvalue()
                    f.write(data[: len(data) // 2])
                    f.flush()
                    halfway()
                    f.write(data[len(data) // 2:])
                f.flush()
                os.fsync(f.fileno())
            size = tmp.stat().st_size
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_dir(self.dir)
        return size

    def load(self, name: str) -> dict | None:
        """The state saved as ``name``, or None. Temporary files that a killed writer left are
        removed; an unreadable file is reported and ignored (the stage then starts afresh)."""
        import torch

        for stale in self.dir.glob(f".{name}.pt.*.tmp"):
            stale.unlink(missing_ok=True)
        p = self.path(name)
        if not p.is_file():
            return None
        try:
            return torch.load(p, weights_only=True, map_location="cpu")
        except Exception as e:  # a truncated file cannot come from save(); say so, go on
            log.warning("checkpoint %s is unreadable (%s: %s); ignoring it", p,
                        type(e).__name__, e)
            return None

    def label(self, name: str) -> str | None:
        """The ``label`` of the state saved as ``name`` (tensors not read), or None."""
        import torch

        p = self.path(name)
        if not p.is_file():
            return None
        try:
            return str(torch.load(p, weights_only=True, mmap=True, map_location="cpu")["label"])
        except Exception:
            return None

    def latest(self) -> str | None:
        """The label of the furthest stage saved ("classifier:12" over "siamese:100")."""
        for name in reversed(STAGES):
            lab = self.label(name)
            if lab is not None:
                return lab
        return None

    def remove(self, name: str) -> None:
        """Drop one entry: ``<name>.pt``, or the folder ``name``."""
        self.path(name).unlink(missing_ok=True)
        shutil.rmtree(self.dir / name, ignore_errors=True)

    def clear(self) -> None:
        """Remove the whole folder."""
        shutil.rmtree(self.dir, ignore_errors=True)

    # -- which run the folder belongs to ----------------------------------------------------

    def manifest(self) -> dict:
        try:
            return json.loads((self.dir / MANIFEST).read_text())
        except (OSError, ValueError):
            return {}

    def start(self, run_id: str, **info: str) -> None:
        """A new run owns the folder: whatever was there is removed, the manifest written."""
        self.clear()
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".{MANIFEST}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps({"run_id": run_id, **info}, indent=1))
        os.replace(tmp, self.dir / MANIFEST)

    def resume_label(self, run_id: str) -> str | None:
        """The label to resume ``run_id`` from: its furthest saved stage, or None when the
        folder holds no state of that run."""
        if self.manifest().get("run_id") != run_id:
            return None
        return self.latest()


# --- the test hook ------------------------------------------------------------------------------


@dataclass(frozen=True)
class KillPoint:
    """Where ``GWCNN_TEST_KILL_AT`` asks a first attempt to signal itself (module docstring)."""

    stage: str
    epoch: int
    point: str
    signum: int = signal.SIGKILL

    @classmethod
    def from_env(cls, text: str | None = None) -> KillPoint | None:
        text = os.environ.get(KILL_ENV, "") if text is None else text
        if not text:
            return None
        parts = text.split(":")
        if len(parts) not in (3, 4):
            raise ValueError(f"{KILL_ENV}={text!r}: expected stage:epoch:point[:SIGNAL]")
        sig = signal.SIGKILL
        if len(parts) == 4:
            sig = getattr(signal, "SIG" + parts[3].upper().removeprefix("SIG"))
        if parts[0] == "ckpt":  # ckpt:<stage>:<epoch>
            return cls("ckpt", int(parts[2]), parts[1], sig)
        return cls(parts[0], int(parts[1]), parts[2], sig)

    def matches(self, stage: str, epoch: int, point: str) -> bool:
        return (self.stage, self.epoch, self.point) == (stage, epoch, point)


# --- the hooks ----------------------------------------------------------------------------------


class CellHooks:
    """What a cell's stages call at their epoch and step boundaries (module docstring).

    Args:
        checkpointer: where states go (None: no checkpoints; metrics and stops still work).
        log_metrics: called with ``[(key, value, step), ...]`` for every epoch (None: not
            logged).
        every_s: save a stage's state at an epoch end when this many seconds have passed since
            its last save (or its start; 0: every epoch); a stage's last epoch saves after
            FINAL_SAVE_S of unsaved work (or every_s, if less); a stop always saves.
        within_epoch_s: also save at a safe point inside an epoch (one that is given the
            stage's ``run``: the Siamese stage's steps) once this many seconds passed since the
            last save (0: never), labelled as a stop's save is (``siamese:3:step40``), so a
            SIGKILL loses at most this much of a long epoch; the run goes on unchanged.
        attempt: 0 for a run's first attempt, n for its n-th resume (the test hook fires only on
            attempt 0).
        kill_at: the test hook (the CLI passes :meth:`KillPoint.from_env`; default none).
    """

    def __init__(self, checkpointer: Checkpointer | None = None,
                 log_metrics: Callable[[list[tuple[str, float, int]]], None] | None = None,
                 every_s: float = 0.0, attempt: int = 0, kill_at: KillPoint | None = None,
                 within_epoch_s: float = 0.0):
        self.checkpointer = checkpointer
        self.log_metrics = log_metrics
        self.every_s = float(every_s)
        self.within_epoch_s = float(within_epoch_s)
        self.attempt = attempt
        self.kill_at = kill_at
        self.stop_signal: int | None = None
        self._chained: Callable | None = None
        self._guarded = 0  # > 0 inside a stage whose safe points carry out a stop
        self._last_save: dict[str, float] = {}
        self._clock: dict[str, tuple] = {}  # stage: (t0, epoch at t0, time of the last line)
        self._within: dict[str, tuple] = {}  # what: (t0, done at t0, time of the last line)
        #: per stage: [(label, seconds, bytes)] of every save of this attempt
        self.saves: dict[str, list[tuple[str, float, int]]] = {}
        self.resumed: dict[str, str] = {}
        self._buffer: list[tuple[str, float, int]] = []
        self._flushed = 0.0
        self._complete: set[str] = set()  # stages whose last epoch is saved

    # -- state in and out -------------------------------------------------------------------

    def load(self, stage: str) -> dict | None:
        """The stage's saved state, or None (no checkpointer, nothing saved)."""
        if self.checkpointer is None:
            return None
        state = self.checkpointer.load(stage)
        if state is not None:
            self.resumed[stage] = str(state.get("label"))
            log.info("%s: resuming from checkpoint %s", stage, state.get("label"))
        return state

    def scratch_dir(self, name: str) -> Path | None:
        """A folder of the checkpoint (the Siamese warm-start store's files), or None."""
        return None if self.checkpointer is None else self.checkpointer.dir / name

    def save(self, stage: str, run, label: str) -> None:
        """Save ``run.state_dict()`` as the stage's checkpoint, labelled; then
        ``run.on_checkpoint(state)`` (the warm store pins the files the state names)."""
        self.flush()  # what the checkpoint covers is in the store before it
        t0 = time.perf_counter()
        state = run.state_dict()
        state["label"] = label
        halfway = None
        k = self.kill_at
        if k is not None and self.attempt == 0 and k.stage == "ckpt" and k.point == stage:
            epoch = int(label.split(":")[1])
            if epoch == k.epoch:
                halfway = lambda: os.kill(os.getpid(), k.signum)  # noqa: E731
        size = self.checkpointer.save(stage, state, halfway=halfway)
        hook = getattr(run, "on_checkpoint", None)
        if hook is not None:
            hook(state)
        self._last_save[stage] = time.perf_counter()
        seconds = self._last_save[stage] - t0
        self.saves.setdefault(stage, []).append((label, seconds, size))
        log.debug("checkpoint %s: %d bytes in %.3f s", label, size, seconds)
        step = int(label.split(":")[1])
        self._buffer += [(f"checkpoint/{stage}_s", seconds, step),
                         (f"checkpoint/{stage}_bytes", float(size), step)]

    def stage_done(self, stage: str, scratch: str | None = None) -> None:
        """A stage ended: its scratch folder (if any) is not needed any more once its complete
        state is saved (else an earlier checkpoint of it may still need the folder; the run's
        end removes it)."""
        if self.checkpointer is not None and scratch and stage in self._complete:
            self.checkpointer.remove(scratch)

    # -- the boundaries ---------------------------------------------------------------------

    @contextlib.contextmanager
    def guarded(self, stage: str) -> Iterator[None]:
        """Inside, a stop waits for the stage's next safe point (outside it is immediate)."""
        self._guarded += 1
        self._clock.setdefault(stage, (time.perf_counter(), None, 0.0))
        self._last_save.setdefault(stage, time.perf_counter())
        try:
            yield
        finally:
            self._guarded -= 1

    def point(self, stage: str, epoch: int, where: str) -> None:
        """A point the test hook may name (no stop is carried out here)."""
        k = self.kill_at
        if k is not None and self.attempt == 0 and k.matches(stage, epoch, where):
            log.warning("%s: test hook sends %s at %s:%d:%s", KILL_ENV, _signame(k.signum),
                        stage, epoch, where)
            os.kill(os.getpid(), k.signum)

    def safe_point(self, stage: str, epoch: int, where: str, run=None) -> None:
        """A point where the stage may stop: on a stop request, ``run``'s state (if given) is
        saved with the label ``stage:epoch:where`` and :class:`Preempted` raised. Without one,
        the state is saved under that label when ``within_epoch_s`` passed since the last
        save, and the stage goes on."""
        self.point(stage, epoch, where)
        label = f"{stage}:{epoch}:{where}"
        can_save = run is not None and self.checkpointer is not None
        if self.stop_signal is not None:
            if can_save:
                self.save(stage, run, label)
            self._stop_now(label)
        if can_save and self.within_epoch_s > 0:
            now = time.perf_counter()
            if now - self._last_save.setdefault(stage, now) >= self.within_epoch_s:
                self.save(stage, run, label)

    def within(self, what: str, done: int, total: int, unit: str) -> None:
        """A progress line inside a long epoch or stage ("siamese epoch 5: step 1200 of 1571,
        1.05 s a step, expected end 00:41"), at most every ``WITHIN_PROGRESS_EVERY_S``; ``done``
        of ``total`` units are done. The pace is this attempt's, from the first call for
        ``what``: a resumed epoch's steps before the resume are not counted."""
        now = time.perf_counter()
        t0, k0, last = self._within.setdefault(what, (now, done, now))
        if done <= k0 or now - last < WITHIN_PROGRESS_EVERY_S:
            return
        per = (now - t0) / (done - k0)
        end = datetime.now() + timedelta(seconds=per * max(0, total - done))
        log.info("%s: %s %d of %d, %.3g s a %s, expected end %s", what, unit, done, total, per,
                 unit, end.strftime("%H:%M"))
        self._within[what] = (t0, k0, now)

    def on_epoch_end(self, stage: str, epoch: int, total: int, metrics: dict[str, float],
                     run=None) -> None:
        """Log the epoch's metrics (step = epoch) and a progress line, save the state when due,
        then carry out a pending stop (saving first if this epoch was not saved)."""
        self._log([(k, float(v), epoch) for k, v in metrics.items() if _finite(v)],
                  force=epoch == total)
        self._progress(stage, epoch, total)
        now = time.perf_counter()
        since = now - self._last_save.get(stage, now)
        due = (self.stop_signal is not None or self.every_s <= 0 or since >= self.every_s
               or (epoch == total and since >= min(self.every_s, FINAL_SAVE_S)))
        can_save = run is not None and self.checkpointer is not None
        if can_save and due:
            self.save(stage, run, f"{stage}:{epoch}")
            if epoch == total:
                self._complete.add(stage)
        self.point(stage, epoch, "end")
        if self.stop_signal is not None:
            if can_save and not due:
                self.save(stage, run, f"{stage}:{epoch}")
            self._stop_now(f"{stage}:{epoch}")

    def _log(self, rows: list[tuple[str, float, int]], force: bool = False) -> None:
        """Buffer rows; hand them to ``log_metrics`` every FLUSH_EVERY_S (and when forced)."""
        self._buffer.extend(rows)
        now = time.perf_counter()
        if self.log_metrics is None or not self._buffer:
            return
        if force or now - self._flushed >= FLUSH_EVERY_S:
            rows, self._buffer = self._buffer, []
            self._flushed = now
            try:
                self.log_metrics(rows)
            except Exception as e:  # a store hiccup must not end hours of training
                log.warning("live metrics not logged (%s: %s); retrying later",
                            type(e).__name__, e)
                self._buffer = rows + self._buffer

    def flush(self) -> None:
        self._log([], force=True)

    def _progress(self, stage: str, epoch: int, total: int) -> None:
        """"epoch k of E, X s per epoch, expected end HH:MM", at most every PROGRESS_EVERY_S."""
        now = time.perf_counter()
        t0, base, last = self._clock.get(stage, (now, None, 0.0))
        if base is None:  # the first epoch end of this attempt
            # the Siamese stage's initial D0, or the end of an epoch this attempt resumed
            # inside (a "stage:E:where" checkpoint, so it ran part of the epoch only): the
            # clock starts now, the first line comes at the next epoch's end
            if epoch == 0 or self.resumed.get(stage, "").count(":") >= 2:
                self._clock[stage] = (now, epoch, 0.0)
                return
            base = epoch - 1
        done = epoch - base
        if done <= 0 or (epoch != total and last and now - last < PROGRESS_EVERY_S):
            self._clock[stage] = (t0, base, last)
            return
        per = (now - t0) / done
        end = datetime.now() + timedelta(seconds=per * (total - epoch))
        log.info("%s: epoch %d of %d, %.2f s per epoch, expected end %s", stage, epoch, total,
                 per, end.strftime("%H:%M"))
        self._clock[stage] = (t0, base, now)

    # -- stops ------------------------------------------------------------------------------

    def request_stop(self, signum: int, chained: Callable | None = None) -> None:
        """From the signal handler: stop at the next safe point, or now (outside a guarded
        stage, or a second signal)."""
        again = self.stop_signal is not None
        self.stop_signal = signum
        # another library's handler (submitit's requeue) runs after the checkpoint; Python's
        # own SIGINT handler (KeyboardInterrupt) is what Preempted replaces
        foreign = callable(chained) and chained is not signal.default_int_handler
        self._chained = chained if foreign else None
        if again or not self._guarded:
            self._stop_now(None)
        log.warning("%s: stopping at the next safe point (checkpoint, then exit)",
                    _signame(signum))

    def _stop_now(self, where: str | None) -> None:
        signum = self.stop_signal
        if where is not None:  # a safe point (not inside a signal handler)
            try:
                self.flush()
            except Exception as e:  # stopping matters more than the last metrics
                log.warning("could not log the last metrics: %s", e)
        log.warning("stopping%s on %s", f" at {where}" if where else "", _signame(signum))
        chained, self._chained = self._chained, None
        if chained is not None:  # submitit's handler: checkpoint() + requeue + sys.exit
            chained(signum, None)
        raise Preempted(signum, where)


def _finite(v) -> bool:
    import math

    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


def or_default(hooks: CellHooks | None) -> CellHooks:
    """``hooks``, or fresh ones that save nothing and log nothing (library use)."""
    return hooks if hooks is not None else CellHooks()


@contextlib.contextmanager
def stop_on_signals(hooks: CellHooks) -> Iterator[None]:
    """While inside, SIGTERM and SIGINT (and SIGUSR2 when a handler of it is installed, as
    submitit's requeue) ask ``hooks`` to stop (:meth:`CellHooks.request_stop`); the previous
    handlers are restored on exit. Does nothing outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = [signal.SIGTERM, signal.SIGINT]
    if callable(signal.getsignal(signal.SIGUSR2)):
        sigs.append(signal.SIGUSR2)
    prev = {}

    def handler(signum, frame):
        hooks.request_stop(signum, prev.get(signum))

    for s in sigs:
        prev[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in prev.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
