"""A live progress display for the long commands (``trace``, ``reproduce``, ``noise-study``, ...).

One idea: what a person watching a terminal needs to know about a run that takes minutes -- points
done (CBC and open loop), plant evaluations, simulated seconds, wall time, and the time left where it
can be estimated ("unknown" where it cannot) -- drawn by ``rich`` below the log lines, which scroll
above it. When stderr is not a terminal (a pipe, a file, CI, pytest's capture) nothing changes: the
same timestamped lines as :func:`cbc_master.run.stderr_progress`, byte for byte.

Usage (the object is the ``progress`` callback the runs already take)::

    with live_display(None, "trace", quiet=args.quiet, log_file=args.log) as live:
        run_trace(cfg, fmu, out, progress=live.log)

    with live_display(None, "chart", total=len(slices), unit="slices") as live:
        for s in slices:
            ...
            live.log(f"slice {s}: done")
            live.advance()                    # units done / units total -> the time left

Where the numbers come from:

* evaluations and simulated seconds: the ``cost`` account of every
  :class:`~cbc_master.service.EvaluationService` made while the display is open (the one-line hook
  ``service.SERVICE_CREATED``), polled at each refresh (4 a second); :meth:`LiveProgress.watch` adds
  any other ``Cost`` (or object with a ``cost``); :meth:`LiveProgress.update` sets them outright (a
  trace's open-loop sweep keeps its own account, added to the service's at the trace's end: the count
  jumps there);
* points: counted from the log lines the runs write (``CBC point ...``, ``branch start: ...``,
  ``open loop P=...: A1=...``), or set by :meth:`LiveProgress.update`; the open-loop sweep reports its
  points when its chains end, so that count moves in jumps;
* units done / total (levels, slices): :meth:`LiveProgress.advance`, or a ``unit_done`` predicate on the
  log lines; the time left is the mean time per finished unit times the units left, and "unknown"
  before the first one ends or when no total is known (a trace's length depends on where the branch
  goes: its bound, 2 x ``max_points`` CBC points, is shown instead).

Where the lines go (docs/cli.md, "Progress"): to stderr (above the display on a terminal), or with
``log_file`` to that file (appended) and stderr only the warnings; ``quiet``: no display, stderr
only the warnings (:func:`is_warning`). Errors (``error: ...``) are printed by the command, always.
"""
from __future__ import annotations

import re
import sys
import threading
import time
from contextlib import contextmanager
from typing import IO, Callable, Iterator

#: log lines that say something went wrong or was not as asked: kept by ``--quiet`` and ``--log``
WARNING_PATTERNS = (
    r"^journal: ",                 # damaged or foreign journal lines, rebuilt meta lines, legacy lines
    r"^nothing to resume in ",     # a --resume that starts a new run
    r"^trace (failed|stopped)",    # the run's end when it failed or was stopped
    r"the trace failed",           # a noise level whose trace failed
    r"^fold tip: no root",
    r"\bwarning\b",
)
#: a chart's lines name their slice first ("[l=0.075] CBC point ..."): the patterns read what follows it
SLICE_PREFIX = r"(?:\[[^\]]*\] )?"
_WARNING = re.compile("|".join(f"(?:{p.replace('^', '^' + SLICE_PREFIX)})" for p in WARNING_PATTERNS), re.IGNORECASE)

_CBC_POINT = re.compile(rf"^{SLICE_PREFIX}(CBC point |branch start: |fold tracking: \S+=)")
_OPEN_LOOP_POINT = re.compile(rf"^{SLICE_PREFIX}open loop \S+=\S+( \(kick\))?: A1=")


def is_warning(msg: str) -> bool:
    """Whether a log line is a warning (what ``--quiet`` keeps): see :data:`WARNING_PATTERNS`."""
    return bool(_WARNING.search(msg))


def stamp(msg: str, now: float | None = None) -> str:
    """A log line as :func:`cbc_master.run.stderr_progress` writes it: ``[HH:MM:SS] msg``."""
    return f"[{time.strftime('%H:%M:%S', time.localtime(now))}] {msg}"


def stream_is_terminal(stream: IO | None) -> bool:
    """A terminal that can draw the display: a tty whose TERM is not ``dumb``. (Not rich's own test,
    which FORCE_COLOR and friends switch on: a CI log must keep the plain lines.)"""
    import os

    try:
        return bool(stream is not None and stream.isatty()) and os.environ.get("TERM", "") != "dumb"
    except (AttributeError, ValueError, OSError):  # a closed or odd stream
        return False


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class LiveProgress:
    """The display's state and its progress callback. Made by :func:`live_display`; usable on its own
    (``console=None``: no drawing, only the counting and the lines)."""

    def __init__(self, title: str = "", total: int | None = None, unit: str = "units", *,
                 console=None, write: Callable[[str], None] | None = None, warn: Callable[[str], None] | None = None,
                 unit_done: Callable[[str], bool] | None = None, bound: str | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.title = title
        self.total = total
        self.unit = unit
        self.done = 0
        self.cbc_points = 0
        self.open_loop_points = 0
        self.stage = ""
        self.bound = bound
        self._console = console
        self._write = write
        self._warn = warn
        self._unit_done = unit_done
        self._clock = clock
        self._t0 = clock()
        self._costs: list = []
        self._set: dict[str, float] = {}
        self._lock = threading.Lock()

    # -- feeding it -------------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        """The progress callback: the line goes where the lines go (timestamped), and updates the counts."""
        with self._lock:
            if _CBC_POINT.match(msg):
                self.cbc_points += 1
            elif _OPEN_LOOP_POINT.match(msg):
                self.open_loop_points += 1
            if self._unit_done is not None and self._unit_done(msg):
                self.done += 1
            self.stage = msg
        if self._write is not None:  # every line (stderr, or the --log file)
            self._write(msg)
        if self._warn is not None and is_warning(msg):  # the warnings where a person looks (quiet, --log)
            self._warn(msg)

    def update(self, *, points: int | None = None, open_loop: int | None = None, evaluations: int | None = None,
               sim_time: float | None = None, stage: str | None = None, done: int | None = None,
               total: int | None = None) -> None:
        """Set counts outright (any subset). `points`: CBC points; `evaluations` and `sim_time` replace
        what the watched cost accounts say; `done`/`total`: units of this command (levels, slices)."""
        with self._lock:
            if points is not None:
                self.cbc_points = points
            if open_loop is not None:
                self.open_loop_points = open_loop
            if evaluations is not None:
                self._set["evaluations"] = evaluations
            if sim_time is not None:
                self._set["sim_time"] = sim_time
            if stage is not None:
                self.stage = stage
            if done is not None:
                self.done = done
            if total is not None:
                self.total = total

    def advance(self, n: int = 1) -> None:
        """`n` more units done (a level, a slice)."""
        with self._lock:
            self.done += n

    def watch(self, source) -> None:
        """Poll a ``Cost`` (evaluations, sim_time), or an object with a ``cost`` such as an
        EvaluationService, at every refresh; the display shows the sum of all it watches."""
        with self._lock:
            self._costs.append(source)

    # -- reading it -------------------------------------------------------------------------------
    def cost(self) -> tuple[int, float, int]:
        """(evaluations, simulated seconds, of them from the journal) now."""
        n, sim, replayed = 0, 0.0, 0
        for src in list(self._costs):
            c = getattr(src, "cost", src)
            try:
                n += int(c.evaluations)
                sim += float(c.sim_time)
                replayed += int(getattr(c, "replayed", 0))
            except (AttributeError, TypeError, ValueError, ZeroDivisionError):
                continue
        return int(self._set.get("evaluations", n)), float(self._set.get("sim_time", sim)), replayed

    def elapsed(self) -> float:
        return self._clock() - self._t0

    def time_left(self) -> float | None:
        """Seconds left, from the mean time of the finished units; None when it cannot be estimated."""
        if not self.total or self.done <= 0:
            return None
        return self.elapsed() / self.done * max(0, self.total - self.done)

    def estimate(self) -> str:
        """The time left as the display says it."""
        left = self.time_left()
        if left is not None:
            return f"about {_clock(left)} (from {self.done} of {self.total} {self.unit})"
        if self.total:
            return f"unknown until the first of {self.total} {self.unit} is done"
        return "unknown" + (f" ({self.bound})" if self.bound else "")

    def snapshot(self) -> dict:
        """Everything the display shows, as numbers (for tests and other front ends)."""
        n, sim, replayed = self.cost()
        return {"title": self.title, "cbc_points": self.cbc_points, "open_loop_points": self.open_loop_points,
                "evaluations": n, "replayed": replayed, "sim_time": sim, "wall_time": self.elapsed(),
                "done": self.done, "total": self.total, "unit": self.unit, "time_left": self.time_left(),
                "stage": self.stage}

    def __rich__(self):
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        s = self.snapshot()
        grid = Table.grid(padding=(0, 1))
        grid.add_column(style="bold cyan", no_wrap=True, min_width=max(11, len(self.unit), len(self.title)))
        grid.add_column(overflow="ellipsis", no_wrap=True)
        grid.add_row(self.title or "run", Text(s["stage"], overflow="ellipsis", no_wrap=True))
        grid.add_row("points", f"CBC {s['cbc_points']}  open loop {s['open_loop_points']}")
        journal = f" ({s['replayed']} answered from the journal)" if s["replayed"] else ""
        grid.add_row("evaluations", f"{s['evaluations']}{journal}  simulated {s['sim_time']:,.0f} s  "
                                    f"wall {_clock(s['wall_time'])}")
        if self.total:
            bar = Table.grid(padding=(0, 1))
            bar.add_row(ProgressBar(total=self.total, completed=min(self.done, self.total), width=30),
                        f"{self.done}/{self.total} {self.unit}")
            grid.add_row(self.unit, bar)
        grid.add_row("left", self.estimate())
        return grid


@contextmanager
def live_display(enabled: bool | None, title: str, total: int | None = None, unit: str = "units", *,
                 quiet: bool = False, log_file: str | None = None, console=None, stream: IO | None = None,
                 unit_done: Callable[[str], bool] | None = None, bound: str | None = None,
                 watch_services: bool = True, refresh_per_second: float = 4) -> Iterator[LiveProgress]:
    """Open the display for one command; yields a :class:`LiveProgress` whose ``log`` is the progress
    callback.

    `enabled`: draw the live display (None: when `stream` -- default the current ``sys.stderr`` -- is a
    terminal and not `quiet`). `total`/`unit`: units this command has (levels, slices) for the time
    left; `unit_done`: a predicate on log lines that marks one done (or call ``advance``); `bound`: what
    is said beside "unknown" when no total is known. `log_file`: every line goes there (appended)
    instead of to stderr, which keeps only the warnings. `quiet`: no display, stderr only the
    warnings. `console`: a ``rich.console.Console`` to draw on (tests: ``force_terminal=True`` on a
    StringIO). `watch_services`: count the cost accounts of the evaluation services made meanwhile.
    Without the display the lines are exactly those of ``run.stderr_progress``."""
    out = sys.stderr if stream is None else stream
    if enabled is None:
        enabled = not quiet and (console is not None or stream_is_terminal(out))
    enabled = enabled and not quiet
    fh = open(log_file, "a", encoding="utf-8") if log_file else None
    live = None
    if enabled and console is None:
        from rich.console import Console

        console = Console(file=out, force_terminal=True, highlight=False)

    def to_file(msg: str) -> None:
        fh.write(stamp(msg) + "\n")
        fh.flush()

    def to_console(msg: str) -> None:
        console.print(stamp(msg), markup=False, highlight=False, soft_wrap=True, emoji=False)

    def to_stream(msg: str) -> None:  # run.stderr_progress itself (sys.stderr of the moment), or on `stream`
        if stream is None:
            from .run import stderr_progress

            stderr_progress(msg)
        else:
            print(stamp(msg), file=stream, flush=True)

    plain = to_console if enabled else to_stream
    if fh is not None:
        write, warn = to_file, plain
    elif quiet:
        write, warn = None, plain
    else:
        write, warn = plain, None
    display = LiveProgress(title, total, unit, console=console if enabled else None, write=write, warn=warn,
                           unit_done=unit_done, bound=bound)
    hooks = None
    if watch_services:
        from . import service

        hooks = service.SERVICE_CREATED
        hooks.append(display.watch)
    try:
        if enabled:
            from rich.live import Live

            live = Live(display, console=console, refresh_per_second=refresh_per_second, transient=False,
                        # stdout's lines above the display only when stdout is that terminal too (a
                        # redirected stdout keeps its own lines)
                        redirect_stdout=stream_is_terminal(sys.stdout), redirect_stderr=True)
            live.start()
        yield display
    finally:
        if live is not None:
            try:
                live.stop()
            except Exception:
                pass
        if hooks is not None and display.watch in hooks:
            hooks.remove(display.watch)
        if fh is not None:
            fh.close()


__all__ = ["LiveProgress", "live_display", "is_warning", "stamp", "stream_is_terminal", "WARNING_PATTERNS"]
