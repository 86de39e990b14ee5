"""What every study shares: the helpers of ``reproduce`` (study.py), ``noise-study`` (noise_study.py)
and the stability chart (chart.py).

Why one module: the studies are one family. Each reads the same rig file [study] section (commands and
paths relative to the rig file), builds the same FMU, reads the same branch records and writes its own
section into the same ``report.md``. Keeping these helpers here lets every study import them without
importing another study (no study depends on another one's private names).

Report sections: a study other than ``reproduce`` writes its markdown section (starting with a ``## ``
heading) to a file of the output folder (``noise_study.md``, ``chart.md``) and puts it into an existing
``report.md`` between its markers (:func:`update_report`); ``reproduce``, which writes ``report.md``
afresh, keeps every section whose file is in the folder (:func:`with_sections`), in the order of
:data:`SECTIONS`.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import minimize_scalar

from .evaluation import EvalRequest
from .records import PointRecord, write_atomic
from .rig import RigConfig
from .rig_file import FMUProblems, expand_placeholders
from .service import EvaluationService

__all__ = ["SOURCE_SUFFIXES", "SECTIONS", "LinearBoundary", "ReportSection", "branch_order", "ensure_fmu",
           "HopfEnd", "fit_hopf_end", "git_commit", "interp", "replace_section", "resolve_argument", "separatrices", "unstable_side",
           "update_report", "with_sections"]


# ---- the rig file's [study] commands and the FMU ------------------------------------------------------
def resolve_argument(cfg: RigConfig, arg: str) -> str:
    """A command argument or input path of the rig file: placeholders expanded (docs/rig-file.md "Paths"),
    then a path-like argument made absolute relative to the rig file's folder.

    Why: the rig file's commands must run the same from any working directory (the rig file may be
    installed in a package, the study started anywhere)."""
    base = Path(cfg.source).parent
    if arg == "{python}":
        return sys.executable
    arg = expand_placeholders(arg, base)
    if Path(arg).is_absolute():
        return arg  # (not resolved: {python} may be a venv's symlink)
    p = base / arg
    return str(p.resolve()) if (arg.startswith(".") or "/" in arg) and not arg.startswith("-") else arg


#: the files of a folder in build_inputs that count as sources
SOURCE_SUFFIXES = (".py", ".c", ".h")


def ensure_fmu(cfg: RigConfig, progress: Callable[[str], None]) -> Path:
    """Build the FMU with the study's build command when it is missing or older than its sources.

    Why: a study's numbers must come from the plant as its sources are now, never from a stale FMU."""
    st = cfg.study
    fmu = Path(cfg.fmu)
    inputs = [Path(resolve_argument(cfg, s)) for s in st.build_inputs]
    newest = max((f.stat().st_mtime for p in inputs
                  for f in ([p] if p.is_file() else (g for g in p.rglob("*") if g.suffix in SOURCE_SUFFIXES
                                                     and "__pycache__" not in g.parts))),
                 default=0.0)
    if fmu.exists() and fmu.stat().st_mtime >= newest:
        return fmu
    cmd = [resolve_argument(cfg, a) for a in st.build_command]
    if not cmd:
        raise FMUProblems([f"FMU {fmu} missing and the rig file's [study] has no build_command"])
    progress(f"building the FMU: {' '.join(cmd)}")
    subprocess.run(cmd, check=True, cwd=Path(cfg.source).parent, stdout=subprocess.DEVNULL)
    return fmu


class LinearBoundary:
    """The rig's critical-parameter command, started at once and read when needed: it runs in its
    own process beside the trace (only the report and figures use it)."""

    def __init__(self, cfg: RigConfig):
        self.cmd = [resolve_argument(cfg, a) for a in cfg.study.critical_command]
        self._proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._value: dict | None = None

    def result(self) -> dict:
        """The command's JSON; a failing command raises CalledProcessError (as subprocess.run(check=True))."""
        if self._value is None:
            out, err = self._proc.communicate()
            if self._proc.returncode:
                raise subprocess.CalledProcessError(self._proc.returncode, self.cmd, out, err)
            self._value = json.loads(out)
        return self._value

    def close(self) -> None:
        """End the command if it still runs (a study that failed before it needed the result)."""
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.communicate()


def git_commit(out: Path) -> str:
    """HEAD, flagged when tracked files other than the output folder differ from it.

    Why: a report names the code that produced it; the output folder itself is excluded, so a
    committed results/ being rewritten does not flag the run."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                f":(exclude){out.resolve()}"], capture_output=True, text=True).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


# ---- reading a traced branch ------------------------------------------------------------------------
def branch_order(points: list[PointRecord]) -> list[PointRecord]:
    """CBC points in order along the traced branch, from the Hopf end."""
    return sorted((p for p in points if p.branch == "cbc"), key=lambda p: p.seq)


def unstable_side(points: list[PointRecord]) -> list[PointRecord]:
    """CBC points between the Hopf end and the fold (smallest parameter along the branch).

    Why: on that side the branch is a function of the parameter, so it can be interpolated (:func:`interp`)."""
    cbc = branch_order(points)
    if not cbc:
        return []
    return cbc[: int(np.argmin([p.parameter for p in cbc])) + 1]


def interp(points: list[PointRecord], parameter: float, attr: str) -> float:
    """The attribute `attr` of `points` linearly interpolated at `parameter`; nan outside their range.

    Why nan, not an extrapolation: a study compares with the branch only where it was traced."""
    pts = sorted(points, key=lambda p: p.parameter)
    xs = [p.parameter for p in pts]
    if not xs or not xs[0] <= parameter <= xs[-1]:
        return math.nan
    return float(np.interp(parameter, xs, [getattr(p, attr) for p in pts]))


#: normal forms of the branch's approach to a Hopf point, V - V_H ~ A1^p: a smooth Hopf point (p = 2), a
#: nonlinearity of order |A| A (p = 1), and the tyre's rear sliding region growing like sqrt(A1), a tyre
#: force nonlinear at order A^(3/2), so lambda(V) A ~ c A^(3/2) gives A ~ (V_cr - V)^2 (p = 1/2)
HOPF_FORMS = (0.5, 1.0, 2.0)


@dataclass
class HopfEnd:
    """The unstable branch's end at zero amplitude, V = V0 + c1 A1^p + c2 A1^(2p) through the lowest points, p
    the normal form nearest to the exponent the points themselves show (`measured_exponent`, from
    V = V0 + c A1^q with q free)."""

    parameter: float
    exponent: float
    measured_exponent: float
    points: int
    by_form: dict[float, float]   # V0 of each normal form, for contrast

    def describe(self, name: str) -> str:
        return (f"{name} - {name}0 ~ A1^{self.exponent:g} (fitted exponent {self.measured_exponent:.3f}, the nearest "
                f"normal form of {', '.join(f'{p:g}' for p in HOPF_FORMS)}), "
                f"{name} = {name}0 + c1 A1^{self.exponent:g} + c2 A1^{2 * self.exponent:g} through the {self.points} "
                "lowest points")


NO_HOPF_END = HopfEnd(math.nan, math.nan, math.nan, 0, {})


def _form_fit(a: np.ndarray, v: np.ndarray, p: float, terms: int) -> tuple[float, float]:
    """(V0, residual sum of squares) of V = V0 + sum_k c_k A^(k p), k = 1..terms, least squares."""
    X = np.column_stack([np.ones_like(a)] + [a ** (k * p) for k in range(1, terms + 1)])
    c = np.linalg.lstsq(X, v, rcond=None)[0]
    r = v - X @ c
    return float(c[0]), float(r @ r)


def fit_hopf_end(A: list[float], V: list[float], n: int = 5) -> HopfEnd:
    """The branch's Hopf end from its `n` lowest points (A1 > 0): the exponent measured, the normal form
    chosen by it, its two-term expansion's V0. Why measured: the order of the branch's approach depends on
    the plant (the tyre's is not the smooth Hopf point's A1^2), and a form that does not fit it extrapolates
    wrongly (the quadratic in A1 gave 1.825 m/s on the tyre, -2.5 %). Fewer than 4 points: nan."""
    pts = sorted((a, v) for a, v in zip(A, V) if a > 0 and math.isfinite(a) and math.isfinite(v))[:n]
    if len(pts) < 4:
        return NO_HOPF_END
    a, v = np.array([x for x, _ in pts]), np.array([y for _, y in pts])
    # the exponent q of V = V0 + c A^q: a scan for the best neighbourhood, then a bounded minimisation in it
    rss = lambda q: _form_fit(a, v, q, 1)[1]  # noqa: E731
    qs = np.linspace(0.2, 3.0, 57)
    i = int(np.argmin([rss(q) for q in qs]))
    q = float(minimize_scalar(rss, bounds=(qs[max(i - 1, 0)], qs[min(i + 1, len(qs) - 1)]), method="bounded",
                              options={"xatol": 1e-9}).x)
    p = min(HOPF_FORMS, key=lambda f: abs(math.log(q / f)))
    by_form = {f: _form_fit(a, v, f, 2)[0] for f in HOPF_FORMS}
    return HopfEnd(by_form[p], p, q, len(pts), by_form)


# ---- the open-loop separatrix experiment ------------------------------------------------------------
def separatrices(service: EvaluationService, cases: list[tuple[float, float]], start_name: str, lo: float,
                 hi: float, duration: float, bisections: int, unstable: dict[float, float] | None = None) -> list[dict]:
    """At each (parameter, stable A1) of `cases`, bisect the initial value `start_name` between a run
    that decays and one that reaches the stable cycle (the seed's experiment, Sect. 4.2).

    Every run is a cold start from its start values, so the bisections of all cases advance
    together, one batch per round (parallel with workers; journaled, so a resumed study replays).
    With the unstable cycle's A1 at a parameter (`unstable`, from the CBC branch) a run there ends
    as soon as two periods lie well inside it (below half its A1) or well outside it (three quarters of
    the way to the stable one): the outcome is then decided, the rest of the run only confirms it."""
    gate = (4, 1e-9, 1e-9, duration)  # never 'settled': run the full duration, judge the end
    unstable = unstable or {}

    def band(p: float, A_s: float) -> tuple[float, float] | None:
        A_u = unstable.get(p, math.nan)
        if not (math.isfinite(A_u) and 0 < A_u < A_s):
            return None
        return (0.5 * A_u, A_u + 0.75 * (A_s - A_u))

    def grows(pairs: list[tuple[float, float, float]]) -> list[bool]:
        reqs = [EvalRequest(p, 0.0, 0.0, 1.0, control=False, gate=gate, start_values=((start_name, w),),
                            decided_outside=band(p, A_s))
                for p, A_s, w in pairs]
        return [r.periods > 0 and r.A1 > 0.5 * A_s for (_, A_s, _), r in zip(pairs, service.evaluate(reqs))]

    ends = grows([(p, A_s, w) for p, A_s in cases for w in (lo, hi)])
    state = [{"parameter": p, "lo": lo, "hi": hi, "bracketed": not g_lo and g_hi}
             for (p, _), g_lo, g_hi in zip(cases, ends[0::2], ends[1::2])]
    live = [(st, A_s) for st, (_, A_s) in zip(state, cases) if st["bracketed"]]
    for _ in range(bisections):
        mids = [0.5 * (st["lo"] + st["hi"]) for st, _ in live]
        for (st, _), mid, g in zip(live, mids, grows([(st["parameter"], A_s, m) for (st, A_s), m in zip(live, mids)])):
            st["hi" if g else "lo"] = mid
    return state


# ---- the report's study sections --------------------------------------------------------------------
@dataclass(frozen=True)
class ReportSection:
    """A study's section of report.md: the file of the output folder that holds it, and its markers.

    Why markers: a study run again replaces its own section and leaves the rest of the report alone."""

    name: str       # the key in the markers, e.g. "noise-study"
    file: str       # the section's markdown in the output folder, e.g. "noise_study.md"
    command: str    # what writes it, named in the start marker

    @property
    def start(self) -> str:
        return f"<!-- {self.name}: written by {self.command} -->"

    @property
    def end(self) -> str:
        return f"<!-- /{self.name} -->"


#: the study sections report.md keeps, in their order in the report
SECTIONS = (ReportSection("noise-study", "noise_study.md", "cbc-master noise-study"),
            ReportSection("chart", "chart.md", "cbc-master chart"))


def _section(name: str) -> ReportSection:
    for s in SECTIONS:
        if s.name == name:
            return s
    raise KeyError(f"no report section {name!r} (known: {', '.join(s.name for s in SECTIONS)})")


def _block(section: ReportSection, body: str) -> str:
    if body and not body.endswith("\n"):
        body += "\n"
    return f"{section.start}\n{body}{section.end}\n"


def _take(report: str, section: ReportSection) -> tuple[str, str | None]:
    """The report without the section, and the section's body (None: the report has none)."""
    if section.start in report and section.end in report:
        head, rest = report.split(section.start, 1)
        body, tail = rest.split(section.end, 1)
        tail = tail.lstrip("\n")
        return head.rstrip("\n") + "\n" + ("\n" + tail if tail else ""), body.removeprefix("\n")
    return report, None


def replace_section(report: str, name: str, body: str) -> str:
    """The report with the section `name` (of :data:`SECTIONS`, e.g. "noise-study" or "chart") replaced
    where it stands, or appended at the end when the report has none.

    `body` is the section's markdown (starting with its ``## `` heading)."""
    section = _section(name)
    block = _block(section, body)
    if section.start in report and section.end in report:
        head, rest = report.split(section.start, 1)
        tail = rest.split(section.end, 1)[1].lstrip("\n")
        return head + block + ("\n" + tail if tail else "")
    return report.rstrip("\n") + "\n\n" + block


def with_sections(report: str, out: Path) -> str:
    """The report with the study sections kept in the output folder `out` (``noise_study.md``, then
    ``chart.md``; see :data:`SECTIONS`) at its end, in that order, each between its markers.

    Why: ``reproduce`` rewrites report.md from its own numbers; the other studies' results, still in
    the folder, stay in it. A section the report has but whose file is not in `out` is kept (moved
    into its place in the order)."""
    out = Path(out)
    bodies = []
    for s in SECTIONS:
        report, body = _take(report, s)
        if (out / s.file).is_file():
            body = (out / s.file).read_text()
        if body is not None:
            bodies.append((s, body))
    for s, body in bodies:
        report = report.rstrip("\n") + "\n\n" + _block(s, body)
    return report


def update_report(out: Path) -> bool:
    """Rewrite ``out/report.md``, when it exists, with the sections kept in `out` (:func:`with_sections`).

    Why: a study run after ``reproduce`` (noise-study, chart) writes its section file, then calls this;
    False when there is no report.md yet (``reproduce`` takes the section in when it writes one)."""
    path = Path(out) / "report.md"
    if not path.is_file():
        return False
    write_atomic(path, with_sections(path.read_text(), out))
    return True
