"""Command line: ``cbc-master trace``, ``reproduce``, ``noise-study`` and ``check``."""
from __future__ import annotations

import argparse
import os
import sys
import zipfile
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from .fmu import PlantFMU, UnusableFMUError, check_usable, extract_cached
from .rig import RigConfig, RigError, check_rig, trial_run
from .rig_file import CORRECTOR_HELP, DEFAULT_CORRECTOR, FMUProblems, UsageProblems
from .fmu import FMUStepError
from .journal import JournalError
from .run import STOPPED, TraceFailed, stop_signal, worker_died
from .service import ServiceSetupError


def default_rig() -> str:
    """The default rig file of ``reproduce``: the tyre rig file installed with the package ``shimmy_fmu``
    (in a checkout: fmu_src/tyre_caster.rig.toml), relative to the current folder when it is below it.
    Found without importing anything; the old relative path when shimmy_fmu is not installed."""
    import importlib.util
    import os

    fallback = "fmu_src/tyre_caster.rig.toml"
    try:
        spec = importlib.util.find_spec("shimmy_fmu")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        return fallback
    rig = (Path(list(spec.submodule_search_locations)[0]) / "tyre_caster.rig.toml").resolve()
    cwd = Path.cwd().resolve()
    return os.path.relpath(rig, cwd) if cwd in rig.parents else str(rig)


def _fmu_path(args, cfg: RigConfig) -> str:
    path = args.fmu or cfg.fmu
    if not path:
        raise FMUProblems(["no FMU given: pass --fmu or set [fmu] path in the rig file"])
    p = Path(path)
    if not p.is_file():
        raise FMUProblems([f"FMU {p}: " + ("is a folder, expected an .fmu file" if p.is_dir() else "not found")])
    if not zipfile.is_zipfile(p):
        raise FMUProblems([f"FMU {p}: not a zip archive (an FMU is one)"])
    with zipfile.ZipFile(p) as z:
        if "modelDescription.xml" not in z.namelist():
            raise FMUProblems([f"FMU {p}: has no modelDescription.xml"])
    check_usable(p)  # FMI 2.0 co-simulation with a binary for here, or UnusableFMUError before any work
    extract_cached(p)  # an unwritable FMU cache folder is named here, before a journal is made
    return path


def _workers(text: str) -> int:
    """--workers: an integer >= 1 (1: serial). Why a type: 0 or -3 used to run serially without a word."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1 or str(n) != text.strip():
        raise argparse.ArgumentTypeError(f"must be an integer >= 1 (1: serial), got {text!r}")
    return n


class UsageError(ValueError):
    """An option the command cannot work with (exit 2, like argparse's own errors)."""


def _check_out(out: str, may_only_read: bool = False) -> None:
    """--out must be a folder that exists or can be made, and be writable: refused before any work,
    not after the sweep (was: a traceback from mkdir). Tried, not inferred from permission bits
    (root, read-only file systems, /proc): a probe folder is made and removed where it would go.
    `may_only_read` (``trace --resume`` into an existing folder): not probed, as a resume of a finished
    run writes nothing and succeeds on a read-only folder; a write it does need is refused by name
    (NotWritable, exit 3) before any file is changed."""
    import tempfile

    p = Path(out)
    if p.exists() and not p.is_dir():
        raise UsageError(f"--out {p}: is a file, expected a folder")
    if may_only_read and p.is_dir():
        return
    base = p
    while not base.exists():  # the nearest existing ancestor is where the folders would be made
        base = base.parent
    if not base.is_dir():
        raise UsageError(f"--out {p}: cannot be made, {base} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".cbc-master-probe-", dir=base))
    except OSError as e:  # a file that cannot be written: NotWritable (NoSpace), exit 3, as during a run
        raise OutNotWritable(e.errno, f"--out {p}: cannot write in {base} ({e.strerror})", str(base)) from None


class OutNotWritable(OSError):
    """The --out folder (or where it would be made) cannot be written: found before any work."""


def _check(args) -> int:
    cfg = RigConfig.from_toml(args.rig)
    fmu = _fmu_path(args, cfg)
    plant = PlantFMU(fmu)
    problems = check_rig(cfg, plant)
    if problems:
        raise RigError(problems)
    trial_run(cfg, plant)  # instantiate, start values, initialise, one step, snapshot, terminate: or FMURefused
    snap = " a state snapshot," if plant.capabilities.can_get_set_state else ""
    print(f"{args.rig}: fits {fmu} (a trial instance at {cfg.parameter}={cfg.openloop.start:g} with the [start] and "
          f"[kick] start values: initialised, one step of dt = {cfg.dt:g} s,{snap} terminated)")
    return 0


def _trace(args) -> int:
    from .run import run_trace

    from .correctors import make_corrector

    cfg = RigConfig.from_toml(args.rig)
    corrector = make_corrector(args.corrector, cfg.continuation) if args.corrector else None
    fmu = _fmu_path(args, cfg)
    n = cfg.continuation.max_points
    with _display(args, "trace", bound=f"at most {2 * n} CBC points: {n} each way") as live:
        meta = run_trace(cfg, fmu, args.out, resume=args.resume, overwrite=args.overwrite,
                         workers=args.workers,
                         scheduler=args.scheduler, corrector=corrector, progress=live.log)
    print(f"{meta['evaluations']} plant evaluations, {meta['sim_time']:.0f} s simulated, "
          f"{meta['wall_time']:.0f} s wall; results in {args.out}")
    return 0


def _reproduce(args) -> int:
    from .study import reproduce

    with _display(args, "reproduce", bound="a study's stages: trace, separatrices, cross-checks, report") as live:
        n = reproduce(args.rig, args.out, quick=args.quick, resume=args.resume, overwrite=args.overwrite,
                      workers=args.workers, progress=live.log)
    print(f"study done in {n['wall_time']:.0f} s; report: {args.out}/report.md")
    return 0


def _noise_study(args) -> int:
    from .noise_study import noise_study

    with _display(args, "noise-study", total=_noise_levels(args), unit="levels", unit_done=_level_done) as live:
        doc = noise_study(args.rig, args.out, reference=args.reference, levels=args.levels, quick=args.quick,
                          workers=args.workers, resume=args.resume, overwrite=args.overwrite, progress=live.log)
    print(f"noise study done in {doc['wall_time']:.0f} s; table: {args.out}/noise_study.md")
    return 0


def _chart(args) -> int:
    from .chart import chart

    with _display(args, "chart", total=_chart_slices(args), unit="slices", unit_done=_slice_done) as live:
        doc = chart(args.rig, args.out, quick=args.quick, resume=args.resume, overwrite=args.overwrite,
                    workers=args.workers, scheduler=args.scheduler, fmu=args.fmu, progress=live.log)
    print(f"chart done in {doc['wall_time']:.0f} s: {len(doc['slices'])} slices; {args.out}/chart.png, "
          f"{args.out}/chart.json")
    return 0


def _chart_slices(args) -> int | None:
    """How many slices chart will make (for the time left), or None when the rig file does not say."""
    try:
        ch = RigConfig.from_toml(args.rig).file.chart
    except Exception:
        return None
    return None if ch is None else len(ch.quick_values or ch.values) if args.quick else len(ch.values)


def _slice_done(msg: str) -> bool:
    """A chart log line that ends a slice (cbc_master.chart.slice_finished)."""
    return msg.startswith("slice ") and " finished" in msg


def _display(args, title: str, **kw):
    """The live progress display of a long command (cbc_master.live_progress; docs/cli.md, "Progress"):
    drawn when stderr is a terminal, else today's timestamped lines; --quiet and --log as documented."""
    from .live_progress import live_display

    if args.log and (Path(args.log).is_dir() or not Path(args.log).parent.is_dir()):
        raise UsageError(f"--log {args.log}: " + ("is a folder, expected a file" if Path(args.log).is_dir() else
                                                  f"its folder {Path(args.log).parent} does not exist"))
    return live_display(None, title, quiet=args.quiet, log_file=args.log, **kw)


def _noise_levels(args) -> int | None:
    """How many levels noise-study will run (for the time left), or None when the rig file does not say
    (its own errors are reported by the study, as before)."""
    if args.levels:
        return len(args.levels)
    try:
        ns = RigConfig.from_toml(args.rig).file.noise_study
    except Exception:
        return None
    return None if ns is None else len(ns.quick_levels if args.quick else ns.levels)


def _level_done(msg: str) -> bool:
    """A noise-study log line that ends a level (its summary, or its failed trace)."""
    import re

    return bool(re.match(r"noise level \S+: (\d+ CBC points|the trace failed)", msg))


def _progress_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true",
                   help="no live display and no progress lines: only warnings and errors on stderr")
    p.add_argument("--log", metavar="FILE",
                   help="append the timestamped progress lines to FILE (stderr then keeps only warnings, and the "
                        "live display on a terminal)")


PACKAGED_RIG = "the tyre rig file packaged with shimmy_fmu"


def build_parser(rig_default: str | None = None) -> argparse.ArgumentParser:
    """The command line, one sub-parser per command. `rig_default`: the default --rig of reproduce and
    noise-study (default: :func:`default_rig`, which depends on the current folder)."""
    rig_default = default_rig() if rig_default is None else rig_default
    ap = argparse.ArgumentParser(prog="cbc-master",
                                 description="Control-based continuation of periodic orbits of a plant FMU")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("trace", help="trace stable (open loop) and unstable (CBC) branches")
    t.add_argument("--fmu", help="plant FMU (default: [fmu] path of the rig file)")
    t.add_argument("--rig", required=True, help="rig file (TOML)")
    t.add_argument("--out", required=True, help="output folder")
    t.add_argument("--resume", action="store_true", help="continue a killed run from its journal")
    t.add_argument("--overwrite", action="store_true", help="discard the journal and branch files in --out")
    t.add_argument("--workers", type=_workers, default=1, help="worker processes (batches of evaluations, the sweep beside the trace)")
    t.add_argument("--scheduler", help="Dask distributed scheduler address (instead of local workers)")
    t.add_argument("--corrector", choices=list(CORRECTOR_HELP), metavar="NAME",
                   help=f"overrides the rig file's [continuation] corrector (default there: {DEFAULT_CORRECTOR}). "
                        + "; ".join(f"{k}: {v}" for k, v in CORRECTOR_HELP.items()))
    _progress_options(t)
    r = sub.add_parser("reproduce", help="the whole study of the rig's [study] section (the paper's results)")
    r.add_argument("--rig", default=rig_default,
                   help="rig file with a [study] section (default: the tyre rig file packaged with shimmy_fmu)")
    r.add_argument("--out", default="results", help="output folder (default: results)")
    r.add_argument("--quick", action="store_true", help="coarse version for CI (the rig's [study.quick])")
    r.add_argument("--resume", action="store_true", help="continue an interrupted study")
    r.add_argument("--overwrite", action="store_true", help="discard the study in --out and run it anew")
    r.add_argument("--workers", type=_workers, default=2, help="worker processes (the sweep, the trace and the "
                   "cross-checks share them)")
    _progress_options(r)
    n = sub.add_parser("noise-study", help="trace the branch on an emulated noisy rig at the levels of the rig's "
                                           "[noise_study] and compare with the clean branch")
    n.add_argument("--rig", default=rig_default, help="rig file with a [noise_study] section (default: the tyre's)")
    n.add_argument("--out", default="results", help="output folder (default: results; traces in OUT/noise/)")
    n.add_argument("--reference", help="clean branch.json to compare with (default: OUT/run/branch.json of reproduce)")
    n.add_argument("--levels", type=float, nargs="+", help="noise levels (default: the rig file's)")
    n.add_argument("--quick", action="store_true", help="the rig file's quick_levels")
    n.add_argument("--resume", action="store_true", help="continue an interrupted study")
    n.add_argument("--overwrite", action="store_true", help="discard earlier noisy traces in OUT/noise/")
    n.add_argument("--workers", type=_workers, default=2, help="worker processes of each level's trace")
    _progress_options(n)
    h = sub.add_parser("chart", help="the stability chart over a second parameter, slice by slice: Hopf and fold "
                                     "curves and the unstable cycle's amplitude (the rig's [chart])")
    h.add_argument("--fmu", help="plant FMU (default: [fmu] path of the rig file, built by its [study] when missing)")
    h.add_argument("--rig", default=rig_default, help="rig file with a [chart] section (default: the tyre's)")
    h.add_argument("--out", default="results", help="output folder (default: results; slices in OUT/chart/)")
    h.add_argument("--quick", action="store_true", help="the rig file's [chart] quick_values")
    h.add_argument("--resume", action="store_true", help="continue an interrupted chart, slice by slice")
    h.add_argument("--overwrite", action="store_true", help="discard the slices in OUT/chart/ and run anew")
    h.add_argument("--workers", type=_workers, default=2, help="worker processes (two chains of slices share them)")
    h.add_argument("--scheduler", help="Dask distributed scheduler address (instead of local workers)")
    _progress_options(h)
    c = sub.add_parser("check", help="check a rig file against an FMU and exit")
    c.add_argument("--fmu", help="plant FMU (default: [fmu] path of the rig file)")
    c.add_argument("--rig", required=True, help="rig file (TOML)")
    return ap


def reference_markdown() -> str:
    """The command reference of docs/cli.md, generated from the parser (a test keeps them equal)."""
    ap = build_parser(rig_default=PACKAGED_RIG)
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    out = ["<!-- generated by cbc_master.cli.reference_markdown(); edit the parser, not this table -->"]
    for name, parser in sub.choices.items():
        out += ["", f"### `cbc-master {name}`", "", f"{helps[name]}.", "", "| option | default | what |",
                "|---|---|---|"]
        for a in parser._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            flag = a.option_strings[0] + ("" if a.nargs == 0 else f" {a.metavar or a.dest.upper()}"
                                          + (" ..." if a.nargs == "+" else ""))
            default = ("required" if a.required else "off" if a.nargs == 0 else
                       "none" if a.default is None else str(a.default))
            what = (a.help or "").replace("|", "\\|")
            if a.choices:
                what += f" (one of: {', '.join(a.choices)})"
            out.append(f"| `{flag}` | {default} | {what} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from .fmu import defer_interrupts

    from .fmu import RECEIVED

    RECEIVED.clear()
    previous = defer_interrupts()  # Ctrl-C (and SIGTERM) inside a Python FMU's code is raised when its call returns
    try:
        return _run(args)
    finally:
        if previous is not None:
            import signal

            for sig, handler in previous.items():
                signal.signal(sig, handler)


def _run(args) -> int:
    """The command, its failures as named errors with their exit codes (docs/cli.md)."""
    try:
        if getattr(args, "out", None) is not None and not args.out.strip():  # (was: the current folder)
            raise UsageProblems([f"--out {args.out!r}: empty; give the output folder (--out . for the current one)"])
        if getattr(args, "out", None) is not None:
            _check_out(args.out, may_only_read=args.cmd == "trace" and args.resume)
        return {"trace": _trace, "check": _check, "reproduce": _reproduce, "noise-study": _noise_study,
                "chart": _chart}[args.cmd](args)
    except (RigError, UnusableFMUError, ServiceSetupError, UsageError) as e:
        return _error(e, 2, getattr(e, "fix", None))
    except (TraceFailed, FMUStepError) as e:
        return _error(e, 3, getattr(e, "fix", None))
    except JournalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 4
    except BrokenProcessPool as e:
        if stop_signal(e) is not None:  # the workers ended by the signal that stops the run (its process group)
            return _stopped(e)
        from .service import dead_worker_signals

        error, fix = worker_died(getattr(e, "worker_signals", None) or dead_worker_signals())
        return _error(error, 3, fix)
    except OutNotWritable as e:
        import errno

        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            return _error(f"NoSpace: {e.strerror}", 3, "free space on that file system, or give another --out")
        return _error(f"NotWritable: {e.strerror}", 3, "make that folder writable, or give another --out")
    except OSError as e:
        return _error(*_os_error(e, getattr(args, "out", None)))
    except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM (Terminated) and SIGHUP (HungUp)
        return _stopped(e)


#: the exit status of a run stopped by a signal (docs/cli.md): 128 + the signal's number, as a shell reports it
STOP_EXIT = {"SIGINT": 130, "SIGTERM": 143, "SIGHUP": 129}


def _stopped(e: BaseException) -> int:
    """A run stopped by SIGINT, SIGTERM or SIGHUP: named, with its exit code and what to do next. The pool's
    workers are shut down here (not left to the interpreter's exit)."""
    from .service import close_pools

    stop = stop_signal(e) or "SIGINT"
    try:
        close_pools()
    except Exception:
        pass
    unfinished = getattr(e, "unfinished", None)
    if unfinished:  # the branch was finished and written: only what follows it is missing
        return _error(f"{STOPPED[stop]} after the branch was finished ({getattr(e, 'finished', 'branch.json')}, "
                      f"status ok); {unfinished} was not made", STOP_EXIT[stop],
                      f"run the same command with --resume: it makes {unfinished} from the journal "
                      "(nothing is recomputed)")
    return _error(STOPPED[stop], STOP_EXIT[stop], "continue the run with --resume (finished evaluations are in "
                  "the journal)")


def _error(message: object, code: int, fix: str | None = None) -> int:
    """A failure as the user sees it: ``error: <cause>`` (an FMU's log lines below it) and, when known,
    ``what to change: <fix>`` (taken out of the cause's line when the message also carries it)."""
    text = str(message)
    if fix and f" ({fix})" in text.split("\n", 1)[0]:
        first, sep, rest = text.partition("\n")
        text = first.replace(f" ({fix})", "", 1) + sep + rest
    print(f"error: {text}", file=sys.stderr)
    if fix:
        print(f"  what to change: {fix}", file=sys.stderr)
    return code


def _os_error(e: OSError, out: str | None = None) -> tuple[str, int, str]:
    """(message, exit code, what to change) of a file the run could not write or read."""
    import errno

    where = f" {e.filename}" if e.filename else (f" in {out}" if out else "")
    cause = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return (f"NoSpace: cannot write{where}: {cause}", 3,
                "free space on that file system (or use another --out), then continue with --resume")
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return (f"NotWritable: cannot write{where}: {cause}", 3,
                "make the folder and its files writable (or use another --out); a finished run can be read "
                "as it is")
    return (f"FileError: {where.strip() or 'a file'}: {cause}", 3, "check the file and the folder, then continue "
            "with --resume")


if __name__ == "__main__":
    sys.exit(main())
