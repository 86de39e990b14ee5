"""A whole trace as one named, resumable run: open-loop sweep, branch start, CBC both ways, files.

Why its own module: the CLI only parses arguments; this is the sequence a user runs, and it can
be called from Python with the same effect (tests do).
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from .continuation import branch_entry, kicked_orbit, open_loop_sweep, trace
from .correctors import Corrector
from .journal import Journal, JournalError, JournalNotWritable, canonical
from .plots import bifurcation_plot
from .records import PointRecord, write_run_branch
from .fmu import RECEIVED, HungUp, PlantFMU, Terminated, hold_signals, stop_exception
from .rig import RigConfig, trial_run
from .rig_file import UsageProblems
from .service import Cost, EvaluationService, start_workers


class TraceFailed(RuntimeError):
    """The trace found nothing to report (no stable cycle from the kick, ...): never a success.
    ``fix``: what to change, when the diagnosis knows it (it is also the message's last parenthesis)."""

    def __init__(self, message: str, fix: str | None = None):
        super().__init__(message)
        self.fix = fix if fix is not None else _trailing_fix(message)

    def __reduce__(self):
        return (type(self), (str(self), self.fix))


#: the words after which a diagnosis puts what to change, in parentheses (continuation's messages)
_FIX_AFTER = ("nothing to continue from (", "says nothing about an unstable orbit (")


def _trailing_fix(message: str) -> str | None:
    """What to change, from a diagnosis that ends ``... nothing to continue from (<fix>)`` (its first
    line; the FMU's log lines may follow), or None."""
    first = message.splitlines()[0] if message else ""
    for marker in _FIX_AFTER:
        i = first.rfind(marker)
        if i >= 0:
            inner = first[i + len(marker):]
            depth, end = 1, None
            for j, ch in enumerate(inner):
                depth += ch == "("
                depth -= ch == ")"
                if depth == 0:
                    end = j
                    break
            if end is not None:
                return inner[:end]
    return None


#: how a run that was stopped is named (branch.json's error, the command line's ``error:`` line)
STOPPED = {"SIGINT": "Interrupted: stopped by Ctrl-C (SIGINT)",
           "SIGTERM": "Terminated: stopped by SIGTERM (what timeout, a batch scheduler or docker stop sends)",
           "SIGHUP": "HungUp: stopped by SIGHUP (its terminal or ssh session was closed; nohup, screen or tmux keep "
                     "a run going)"}
WORKER_DIED = ("WorkerDied: a worker process ended abruptly while the run waited for it (killed by a signal, or "
               "by the out-of-memory killer)")
#: the signals of a process that crashed (as against one killed): a plant FMU's own fault
CRASH_SIGNALS = ("SIGSEGV", "SIGABRT", "SIGBUS", "SIGFPE", "SIGILL")


def worker_died(signals: list[str]) -> tuple[str, str]:
    """(error, what to change) for a pool whose worker died, from the signals its workers died of."""
    crashed = [s for s in signals if s in CRASH_SIGNALS]
    if crashed:
        return (f"WorkerDied: a worker process crashed ({crashed[0]}) while it ran the plant FMU: the FMU crashed "
                "its process",
                "a --resume meets the same crash at the same evaluation: check the FMU (cbc-master check), fix it, "
                "or move the [sweep]/[continuation] window away from where it crashes")
    if "SIGKILL" in signals:
        return ("WorkerDied: a worker process was killed (SIGKILL: by hand, or by the out-of-memory killer) while "
                "the run waited for it",
                "continue the run with --resume (finished evaluations are in the journal); with fewer --workers "
                "if memory ran out")
    return (WORKER_DIED + (f" ({', '.join(signals)})" if signals else ""),
            "continue the run with --resume (finished evaluations are in the journal); with fewer --workers if "
            "memory ran out")


def stop_signal(e: BaseException) -> str | None:
    """The stop signal that ended a run ("SIGINT", "SIGTERM", "SIGHUP"), or None: from the exception, or, for a
    pool whose workers died, from a signal this process received (a signal sent to the process group,
    as `timeout` and Ctrl-C do, ends the workers too, and their pool may report first)."""
    from concurrent.futures.process import BrokenProcessPool

    if isinstance(e, HungUp):
        return "SIGHUP"
    if isinstance(e, Terminated):
        return "SIGTERM"
    if isinstance(e, KeyboardInterrupt):
        return "SIGINT"
    if isinstance(e, BrokenProcessPool) and RECEIVED:
        return RECEIVED[0]
    return None


def named_error(e: BaseException) -> str:
    """A run's failure under its name: Interrupted, Terminated, WorkerDied, or the exception's class."""
    from concurrent.futures.process import BrokenProcessPool

    stop = stop_signal(e)
    if stop is not None:
        return STOPPED[stop]
    if isinstance(e, BrokenProcessPool):
        from .service import dead_worker_signals

        if not hasattr(e, "worker_signals"):  # read now: the pool is shut down before the command reports
            e.worker_signals = dead_worker_signals()
        return worker_died(e.worker_signals)[0]
    return f"{type(e).__name__}: {e}"


def stderr_progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_sweep(service: EvaluationService, journal: Journal, progress: Callable[[str], None],
              capacity: Callable[[], int] | None = None):
    """Open-loop sweep, taken from the journal (with its cost) when a finished one is there.

    Returns (points, lost brackets, failure, cost); the cost is the sweep's own account, not yet
    added to the service's (the sweep may run in a thread beside the trace, whose points measure
    their costs as differences of the service's account). `capacity`: see ``run_chains``."""
    done = journal.find("sweep")
    if done is not None and isinstance(done.get("points"), list):
        progress("open-loop sweep: taken from the journal")
        cost = done.get("cost", {})
        return ([PointRecord(**p) for p in done["points"]], [tuple(x) for x in done["lost"]], done.get("failure"),
                Cost(int(cost.get("evaluations", 0)), float(cost.get("sim_time", 0.0)),
                     restarts=int(cost.get("restarts", 0))))
    ol = service.cfg.openloop
    dc = Cost()
    sw = open_loop_sweep(service, ol.start, ol.step, ol.down_to, ol.up_to, ol.alive, ol.bisect, progress=progress,
                         kicks=tuple(ol.kicks), cost=dc, capacity=capacity)
    journal.append({"kind": "sweep", "points": [asdict(p) for p in sw.points], "lost": sw.lost_between,
                    "cost": {"evaluations": dc.evaluations, "sim_time": dc.sim_time, "restarts": dc.restarts},
                    "failure": sw.failure})
    return sw.points, sw.lost_between, sw.failure, dc


class _SweepBeside:
    """The open-loop sweep in a thread beside the trace, on a local pool of two or more workers.

    Why: the trace needs only the stable orbit at its start (its own kick), not the sweep; run one
    after the other, each leaves workers idle (the sweep's chains are few and long, the trace's
    batches small). While the trace runs, the sweep keeps one worker free for it; after, it takes
    all. Serial (or on Dask) the sweep simply runs first. The points are the same either way."""

    def __init__(self, service: EvaluationService, journal: Journal, progress: Callable[[str], None]):
        self._service = service
        self._tracing = threading.Event()
        self._thread: ThreadPoolExecutor | None = None
        self._future = None
        self._result = None
        if service.pool_workers > 1:
            self._tracing.set()
            self._thread = ThreadPoolExecutor(1, thread_name_prefix="open-loop-sweep")
            self._future = self._thread.submit(run_sweep, service, journal, progress, self._capacity)
        else:
            self._result = run_sweep(service, journal, progress)

    def _capacity(self) -> int:
        n = self._service.pool_workers
        return n - 1 if self._tracing.is_set() else n

    @property
    def finished(self):
        """(points, lost, failure, cost) once done; None while it still runs in its thread."""
        return self._result

    def result(self):
        """Wait for the sweep: (points, lost, failure, cost)."""
        self._tracing.clear()
        if self._result is None:
            self._result = self._future.result()
        return self._result

    def close(self) -> None:
        """Let the sweep's thread end (it must, before its service closes)."""
        self._tracing.clear()
        if self._thread is not None:
            self._thread.shutdown(wait=True)


def _plot_atomic(points: list[PointRecord], path: Path, *args, **kw) -> Path:
    """The bifurcation plot, written via a temporary file and a rename: a run stopped while it draws
    leaves no half-written plot (which a resume would take for a finished one)."""
    import os

    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        bifurcation_plot(points, tmp, *args, **kw)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def fmu_fingerprint(fmu: str | Path) -> dict:
    """What identifies a plant FMU: its GUID and the hash of the file."""
    from fmpy import read_model_description

    data = Path(fmu).read_bytes()
    return {"guid": read_model_description(str(fmu)).guid, "sha256": hashlib.sha256(data).hexdigest()}


def _flat(d: object, prefix: str = "") -> dict[str, object]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, object] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _branch_is_current(out: Path, points: list[PointRecord], done: dict) -> bool:
    """The finished branch files in `out` hold these points (all but their wall times, which a replay
    measures anew) with the same settings: a run that appended nothing to its journal leaves them as
    they are (so a resume of a finished run changes nothing, and succeeds on a read-only folder)."""
    files = [out / "branch.json", out / "branch.csv", out / "bifurcation.png"]
    if not all(f.is_file() for f in files) or any(out.glob("branch.failed.*")):
        return False
    try:
        doc = json.loads(files[0].read_text(encoding="utf-8"))
        old_meta, old_points = doc["meta"], doc["points"]
    except (OSError, ValueError, KeyError, TypeError):
        return False

    def text(ps: list) -> bytes:  # (canonical JSON: NaN equals NaN)
        return canonical([{k: v for k, v in p.items() if k != "wall_time"} for p in ps])

    def same(old: object, new: object) -> bool:
        return canonical(old) == canonical(json.loads(json.dumps(new, allow_nan=True)))

    new_points = json.loads(json.dumps([asdict(p) for p in points], allow_nan=True))
    return (isinstance(old_meta, dict) and old_meta.get("status") == "ok"
            and all(same(old_meta.get(k), done[k]) for k in ("parameter", "corrector", "rig_settings"))
            and isinstance(old_points, list) and all(isinstance(p, dict) for p in old_points)
            and text(old_points) == text(new_points))


def _check_resume(first: dict, expected: dict, out: Path, settings: dict) -> None:
    """Refuse to resume a journal made with another rig, FMU or corrector, naming the difference."""
    names = {"rig": "rig settings (by content)", "fmu": "plant FMU (GUID and file hash)", "corrector": "corrector"}
    diff = []
    for k, v in expected.items():
        if first.get(k) == v:
            continue
        if k == "rig" and isinstance(first.get("rig_settings"), dict):
            old, new = _flat(first["rig_settings"]), _flat(settings)
            keys = sorted(set(old) | set(new), key=str)
            diff += [f"rig setting {key}: journal {old.get(key)!r}, now {new.get(key)!r}"
                     for key in keys if old.get(key) != new.get(key)]
        else:
            diff.append(f"{names[k]}: journal {first.get(k)!r}, now {v!r}")
    if diff:
        raise UsageProblems([f"--resume into {out}: the journal was made with other settings; "
                        "resume with the same ones, or start anew with --overwrite", *diff])


def run_trace(cfg: RigConfig, fmu: str | Path, out: str | Path, resume: bool = False, workers: int = 1,
              scheduler: str | None = None, corrector: Corrector | None = None,
              progress: Callable[[str], None] = stderr_progress, max_points: int | None = None,
              overwrite: bool = False) -> dict:
    """Trace the stable and unstable branches of the rig's plant; write branch.csv/json and a plot.

    A folder that holds a journal is continued only with ``resume`` (same rig, FMU and corrector) and
    discarded only with ``overwrite``; anything else is refused before work starts."""
    out = Path(out)
    if resume and overwrite:
        raise UsageProblems(["--resume and --overwrite exclude each other"])
    if out.exists() and not out.is_dir():
        raise UsageProblems([f"--out {out}: is a file, expected a folder"])
    out.mkdir(parents=True, exist_ok=True)
    if corrector is None:
        from .correctors import make_corrector

        corrector = make_corrector(cfg.continuation.corrector, cfg.continuation)
    expected = {"rig": cfg.fingerprint(), "fmu": fmu_fingerprint(fmu), "corrector": corrector.name}
    # every journal line carries these short fingerprints: a damaged meta line is rebuilt when they match
    stamp = {"rig": expected["rig"][:16], "fmu": expected["fmu"]["sha256"][:16], "corrector": corrector.name}
    # everything that can refuse the run is checked before the folder is touched (an --overwrite
    # discards the earlier run's files only once this run really starts): the rig against the FMU, the
    # workers or scheduler, the FMU brought up once as the sweep's kick will be (check does the same: a
    # refusal -- GUID, binary, start values, initialisation -- stops here with the FMU's own words, once;
    # its own instance: the service's may hold the anchor states of an earlier run in this process)
    if scheduler is None:
        start_workers(cfg, fmu, workers)  # their start-up overlaps this process's own FMU instance's
    service = EvaluationService(cfg, fmu, None, workers=workers, scheduler=scheduler)
    try:
        trial_run(cfg, PlantFMU(service.rig.fmu.path, unzip_dir=service.unzip_dir, instance_name="trial"))
        journal = Journal(out / "journal.jsonl", "resume" if resume else ("overwrite" if overwrite else "new"), stamp)
    except BaseException:
        service.close()
        raise
    service.journal = journal
    if resume and not journal.existed:  # legitimate (a run that never started), but not silent
        progress(f"nothing to resume in {out}: starting a new run")
    try:
        for line in journal.notes + journal.problems:
            progress(f"journal: {line}")
        settings = cfg.file.model_dump(mode="json")
        meta_line = {"kind": "meta", **expected, "fmu_path": str(fmu), "rig_settings": settings}
        first = journal.find("meta")
        if first is not None and not journal.holds_work and any(first.get(k) != v for k, v in expected.items()):
            journal.restart()  # the meta line of a run with other settings that finished nothing: nothing to keep
            first = None
            progress("journal: held only the meta line of a run with other settings that finished no work; "
                     "started anew")
        if first is None and journal.holds_work:  # the meta line is damaged or lost: check the entries' own
            unstamped, others = journal.stamps_of_work()
            if unstamped:
                raise JournalError(f"--resume into {out}: the journal has no intact meta line and {unstamped} of its "
                                   "entries carry no fingerprint (format 1, written before checksums), so what it "
                                   "holds cannot be checked against this rig file and FMU: start anew with "
                                   "--overwrite, or resume with the master version that wrote it")
            if others:
                names = {"rig": "rig settings (fingerprint)", "fmu": "plant FMU (file hash)", "corrector": "corrector"}
                raise UsageProblems([f"--resume into {out}: the journal's meta line is damaged and its intact entries "
                                "were made with other settings; resume with the ones they were made with, or start "
                                "anew with --overwrite",
                                *(f"{names.get(k, k)}: entries {o.get(k) if isinstance(o, dict) else o!r}, now {v!r}"
                                  for o in others for k, v in stamp.items()
                                  if not isinstance(o, dict) or o.get(k) != v)])
            journal.append(meta_line)
            n = sum(e["kind"] != "meta" for e in journal.entries)
            progress(f"journal: no intact meta line; rebuilt from the rig file and FMU, which match the "
                     f"fingerprints of its {n} intact entries")
        elif first is None:
            stray = sorted(p.name for p in out.glob("branch.*"))
            if overwrite:  # (branch.failed.* among them) and the plot of the branch whose data goes now
                for name in stray + ["bifurcation.png"]:
                    (out / name).unlink(missing_ok=True)
            elif stray and not journal.existed and journal.path.exists():  # there, with nothing in it
                raise JournalError(f"{out} holds the branch files of an earlier run ({', '.join(stray)}) and an empty "
                                   f"journal ({journal.path.name}: no meta line, nothing to resume): pass --overwrite "
                                   "to start anew (it replaces them), or use another --out folder")
            elif stray and not journal.existed:
                raise JournalError(f"{out} holds the branch files of an earlier run ({', '.join(stray)}) but no "
                                   "journal: pass --overwrite to replace them, or use another --out folder")
            journal.append(meta_line)
        else:
            _check_resume(first, expected, out, settings)
            known = len(journal.problems)
            journal.drop_foreign()
            for line in journal.problems[known:]:  # lines stamped by another run: reported like any damage
                progress(f"journal: {line}")
    except BaseException:
        journal.abandon()  # a journal this run made that holds only its meta line would block the rerun
        service.close()
        raise
    c = cfg.continuation
    t0 = time.perf_counter()
    path = ("tunable: set between steps of one instance" if service.rig.tunable else
            "fixed: a new FMU instance at each parameter value, started near the orbit")
    progress(f"parameter {cfg.parameter} is {path}")
    points: list[PointRecord] = []
    lost: list = []
    reasons: dict[str, str] = {}

    def meta(status: str, error: str | None = None) -> dict:
        return {"status": status, "error": error, "parameter": cfg.parameter, "rig": cfg.source, "fmu": str(fmu),
                "corrector": corrector.name, "fold_bracket_open_loop": lost, "stop_reasons": reasons,
                "parameter_path": path, "restarts": service.cost.restarts,
                "evaluations": service.cost.evaluations, "sim_time": service.cost.sim_time,
                "replayed": service.cost.replayed, "journal_problems": journal.problems,
                "wall_time": time.perf_counter() - t0,
                # every setting the branch was made with (the emulated rig's among them), by content
                "rig_settings": cfg.file.model_dump(mode="json")}

    def no_stable_orbit(failure: str | None) -> TraceFailed:
        if failure and "nothing to continue from" in failure:  # it names its cause and what to change
            return TraceFailed(failure)
        return TraceFailed(f"{failure or 'the open-loop sweep found no stable orbit'}: nothing to continue from "
                           "(make the [kick] larger, or move [openloop] start)")

    sweep = None
    new_points: list[PointRecord] = []
    branch_written = False  # the finished branch is in branch.csv/json (status ok): nothing may demote it
    try:
        sweep = _SweepBeside(service, journal, progress)
        if sweep.finished is not None and not sweep.finished[0]:  # serial: fail before the trace, as it is known
            raise no_stable_orbit(sweep.finished[2])
        start, why_not = kicked_orbit(service, c.start)
        if start is None:
            reasons["start"] = f"no stable orbit at {cfg.parameter}={c.start} to start from: {why_not}"
        else:
            p0, why_not = branch_entry(service, start, c.walk_step or 2 * c.A1_step, c.dA, c.anchor_time, corrector,
                                        progress=progress)
            if p0 is None:
                reasons["start"] = why_not
            else:
                new_points.append(p0)
                progress(f"branch start: {cfg.parameter}={p0.parameter:.5g} A1={p0.A1:.5g} ({p0.stability})")
                n = max_points or c.max_points
                A1_max = c.A1_max
                if A1_max is None:  # the default bound comes from the sweep: wait for it (deterministic)
                    A1_max = 1.1 * max((p.A1 for p in sweep.result()[0]), default=math.inf)
                for direction, name in ((-1, "down"), (+1, "up")):
                    ol = cfg.openloop
                    new, why = trace(service, [p0], direction, c.A1_step, c.A1_min, A1_max, c.dV,
                                     c.anchor_time, corrector, max_points=n, progress=progress,
                                     arclength=c.arclength, parameter_window=(ol.down_to, ol.up_to),
                                     points_after_fold=10**9 if c.points_after_fold is None else c.points_after_fold)
                    for i, p in enumerate(new, start=1):
                        p.seq = direction * i
                    new_points += new
                    reasons[name] = why
                    progress(f"trace {name}: {why}")
        stable, lost, failure, sweep_cost = sweep.result()
        service.cost.add_work(sweep_cost)
        if not stable:
            raise no_stable_orbit(failure)
        points = list(stable) + new_points
        if "start" in reasons:
            first, *log = reasons["start"].splitlines() or [""]  # the cause, then an FMU's log lines, if any
            raise TraceFailed(f"the unstable branch could not be entered: {first} "
                              f"(the stable branch is in {out / 'branch.json'})" + "".join(f"\n{x}" for x in log),
                              fix=_trailing_fix(first))
        if len(new_points) == 1:  # one point is not a branch: a partial result is never a success
            p0 = new_points[0]
            raise TraceFailed(f"the unstable branch did not continue from its start "
                              f"({cfg.parameter}={p0.parameter:.5g}, A1={p0.A1:.5g}): down: {reasons.get('down')}; up: {reasons.get('up')} "
                              f"(what was traced is in {out / 'branch.json'})")
        done = meta("ok")
        if not service.rig.tunable:
            progress(f"fixed parameter: {service.cost.restarts} new FMU instances")
        if not journal.appended and _branch_is_current(out, points, done):  # all replayed: nothing to write
            progress(f"nothing new: {out / 'branch.csv'}, {out / 'branch.json'} and {out / 'bifurcation.png'} "
                     "already hold this branch; left as they are")
            return done
        with hold_signals():  # "ok": replaces any earlier branch files (whole: a stop signal waits for it)
            write_run_branch(points, out, done)
            branch_written = True
        plot = cfg.continuation.plot
        _plot_atomic(points, out / "bifurcation.png", cfg.parameter, plot.scale, plot.unit,
                     marks={"fold (open loop)": lost[0][0] if lost else math.nan})
        progress(f"wrote {out / 'branch.csv'}, {out / 'branch.json'}, {out / 'bifurcation.png'}")
        return done
    except BaseException as e:  # Ctrl-C and SIGTERM too: what was finished is written, the run is marked failed
        with hold_signals(raise_held=False):  # (a signal now is reported with the failure, not instead of it)
            stop = stop_signal(e)
            if stop is not None:  # the pool's workers are ended now, not after their running chains
                from .service import _POOLS

                for pool in list(_POOLS.values()):
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.terminate()
            error = named_error(e)
            if isinstance(e, JournalNotWritable):  # stopped at its first append: nothing new to keep, nothing written
                progress(f"trace stopped: {out / 'journal.jsonl'} cannot be appended to; no file was changed")
                raise
            if branch_written:  # the branch is finished and written: what failed is what follows it (the plot)
                e.finished = out / "branch.json"
                e.unfinished = "bifurcation.png"
                progress(f"trace stopped after the branch was finished: {out / 'branch.json'} (status ok) and "
                         f"{out / 'branch.csv'} hold it; {out / 'bifurcation.png'} was not made (a --resume makes "
                         "it from the journal, recomputing nothing)")
                raise
            if not points:  # failed before the branch was put together: keep what was finished of both parts
                try:
                    points = (list(sweep.result()[0]) if sweep is not None and stop is None else []) + new_points
                except Exception:  # the sweep itself failed
                    points = new_points
            try:
                written, kept = write_run_branch(points, out, meta("failed", error))  # never shrinks a fuller branch
                where = f"what was finished is in {written} and the journal" + (f" ({kept})" if kept else "")
            except OSError as w:  # a full disk, a read-only folder: the journal keeps what was finished
                where = (f"{out / 'branch.json'} could not be written ({w.strerror or w}); "
                         "what was finished is in the journal")
            progress(f"trace failed; {where}")  # (its cause is printed once, by the caller, under its name)
        if stop is not None and not isinstance(e, KeyboardInterrupt):  # a pool ended by the signal: name the signal
            raise stop_exception(stop)(error) from e
        raise
    finally:
        if sweep is not None:
            sweep.close()
        service.close()
        try:
            journal.close()
        except OSError:  # its last flush on a full disk: the error that stopped the run is the one to report
            release = getattr(journal, "_release", None)
            if release is not None:
                try:
                    release()
                except Exception:
                    pass
