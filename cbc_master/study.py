"""The whole study of a rig's plant in one command: build, linear boundary, branches, separatrix
cross-check, orbit figures, report (``cbc-master reproduce``).

Why configuration: the master still knows nothing about the plant. The rig file's [study] section
names the command that builds the FMU, the command that prints the linear critical parameter
(JSON with the keys ``V_cr`` and ``omega``), the start value bisected in the separatrix test,
the outputs that bound the sliding regions, and the seed's statements the report compares with.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from .correctors import make_corrector
from .evaluation import EvalRequest
from .journal import Journal
from .plots import draw_branch, orbit_figure, pyplot
from .records import PointRecord, read_branch, write_branch
from .rig import RigConfig, RigError
from .rig_file import FMUProblems, UsageProblems
from .rig_file import expand_placeholders
from .run import run_trace, stderr_progress
from .service import EvaluationService, start_workers


def _resolve(cfg: RigConfig, arg: str) -> str:
    """A command argument or input path of the rig file: placeholders expanded (docs/rig-file.md "Paths"),
    then a path-like argument made absolute relative to the rig file's folder."""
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
    """Build the FMU with the study's build command when it is missing or older than its sources."""
    st = cfg.study
    fmu = Path(cfg.fmu)
    inputs = [Path(_resolve(cfg, s)) for s in st.build_inputs]
    newest = max((f.stat().st_mtime for p in inputs
                  for f in ([p] if p.is_file() else (g for g in p.rglob("*") if g.suffix in SOURCE_SUFFIXES
                                                     and "__pycache__" not in g.parts))),
                 default=0.0)
    if fmu.exists() and fmu.stat().st_mtime >= newest:
        return fmu
    cmd = [_resolve(cfg, a) for a in st.build_command]
    if not cmd:
        raise FMUProblems([f"FMU {fmu} missing and the rig file's [study] has no build_command"])
    progress(f"building the FMU: {' '.join(cmd)}")
    subprocess.run(cmd, check=True, cwd=Path(cfg.source).parent, stdout=subprocess.DEVNULL)
    return fmu


class LinearBoundary:
    """The rig's critical-parameter command, started at once and read when needed: it runs in its
    own process beside the trace (only the report and figures use it)."""

    def __init__(self, cfg: RigConfig):
        self.cmd = [_resolve(cfg, a) for a in cfg.study.critical_command]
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
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.communicate()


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


def extrapolate_to_zero_amplitude(A: list[float], V: list[float]) -> tuple[float, float]:
    """Parameter at zero amplitude from the lowest branch points: (sqrt model, quadratic in A).

    Why sqrt(A): at small amplitude the rear sliding region grows like sqrt(A), so the nonlinear
    part of the tyre force is of order A^(3/2), and the amplitude equation lambda(V) A ~ c A^(3/2)
    gives A ~ (V_cr - V)^2, i.e. V = V_cr + c1 sqrt(A) + c2 A. The quadratic is shown for contrast.
    """
    if len(A) < 3:
        return math.nan, math.nan
    a, v = np.asarray(A), np.asarray(V)
    sqrt_model = np.linalg.lstsq(np.column_stack([np.ones_like(a), np.sqrt(a), a]), v, rcond=None)[0][0]
    return float(sqrt_model), float(np.polyval(np.polyfit(a, v, 2), 0.0))


def branch_order(points: list[PointRecord]) -> list[PointRecord]:
    """CBC points in order along the traced branch, from the Hopf end."""
    return sorted((p for p in points if p.branch == "cbc"), key=lambda p: p.seq)


def _unstable_side(points: list[PointRecord]) -> list[PointRecord]:
    """CBC points between the Hopf end and the fold (smallest parameter along the branch)."""
    cbc = branch_order(points)
    if not cbc:
        return []
    return cbc[: int(np.argmin([p.parameter for p in cbc])) + 1]


def _interp(points: list[PointRecord], parameter: float, attr: str) -> float:
    pts = sorted(points, key=lambda p: p.parameter)
    xs = [p.parameter for p in pts]
    if not xs or not xs[0] <= parameter <= xs[-1]:
        return math.nan
    return float(np.interp(parameter, xs, [getattr(p, attr) for p in pts]))


def reproduce(rig_path: str | Path, out: str | Path, quick: bool = False, resume: bool = False, workers: int = 2,
              overwrite: bool = False,
              progress: Callable[[str], None] = stderr_progress) -> dict:
    t_start = time.perf_counter()
    cfg = RigConfig.from_toml(rig_path)
    if cfg.study is None:
        raise RigError([f"{rig_path}: no [study] section (reproduce needs one)"])
    if quick:
        cfg = cfg.with_quick()
    st = cfg.study
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if resume and overwrite:
        raise UsageProblems(["--resume and --overwrite exclude each other"])
    fmu = ensure_fmu(cfg, progress)
    start_workers(cfg, fmu, workers)
    threading.Thread(target=pyplot, name="import-pyplot", daemon=True).start()  # needed only for the figures
    boundary = LinearBoundary(cfg)
    try:
        work = out / "run"
        meta = run_trace(cfg, fmu, work, resume=resume, overwrite=overwrite, workers=workers, progress=progress)
        lin = boundary.result()
    finally:
        boundary.close()
    progress(f"linear boundary: {cfg.parameter}_cr = {lin['V_cr']:.6g}, omega = {lin['omega']:.5g} rad/s")
    _, points = read_branch(work / "branch.json")

    # ---- separatrix cross-check and orbits, on the local rig --------------------------------------
    journal = Journal(out / "study-journal.jsonl", "resume" if resume else ("overwrite" if overwrite else "new"))
    service = EvaluationService(cfg, fmu, journal, workers=workers)
    stable = [p for p in points if p.branch == "stable-openloop"]
    unstable = _unstable_side(points)
    cases = [(V, _interp(stable, V, "A1")) for V in st.separatrix_parameters]
    cases = [(V, A_s) for V, A_s in cases if math.isfinite(A_s)]
    K = make_corrector(cfg.continuation.corrector, cfg.continuation).harmonics  # hold as the trace did
    wanted = []
    for label, V, kind in st.orbits:
        if kind == "stable":
            req = EvalRequest(float(V), 0.0, 0.0, 1.0, control=False, kick=True, keep_series=True,
                              gate=(8, 2e-3, 5e-3, 60.0))
            caption = f"stable, open loop, {cfg.parameter}={V}"
        else:
            near = min(unstable, key=lambda p: abs(p.parameter - V), default=None)
            if near is None:
                continue
            req = EvalRequest(near.parameter, near.A1_target, near.A0, near.omega, keep_series=True, harmonics=K)
            caption = f"unstable, CBC, {cfg.parameter}={near.parameter:.4g}"
        wanted.append((label, caption, req))
    scale, unit = st.angle_scale, st.angle_unit
    regions = st.map.model_dump() if st.map else None

    def orbit_runs() -> list:
        """The orbit runs and their figure (orbits.png): [(label, series, caption, result)]."""
        orbits = [(label, r.series, caption, r)
                  for (label, caption, _), r in zip(wanted, service.evaluate([w[2] for w in wanted])) if r.series]
        if orbits:
            orbit_figure([(lab, s, cap, 2 * math.pi / r.omega) for lab, s, cap, r in orbits], out / "orbits.png",
                         scale, unit, regions)
        return orbits

    # with workers, the orbit runs go beside the separatrix's first round and their figure is drawn
    # (in a thread) while the later rounds run; serially, one after the other on the local instance
    beside = ThreadPoolExecutor(1, thread_name_prefix="orbits") if service.pool_workers > 1 else None
    if beside is not None:
        service.prefetch([w[2] for w in wanted])
        drawn = beside.submit(orbit_runs)
    lo, hi = st.separatrix_range
    try:
        sep = separatrices(service, cases, st.separatrix_start, lo, hi, st.separatrix_time,
                           st.separatrix_bisections, unstable={V: _interp(unstable, V, "A1") for V, _ in cases})
        orbits = drawn.result() if beside is not None else orbit_runs()
    finally:
        if beside is not None:
            beside.shutdown(wait=True)
    for r in sep:
        V = r["parameter"]
        r["cbc_A1"] = _interp(unstable, V, "A1")
        r["cbc_rate_amplitude"] = _interp(unstable, V, "A1") * _interp(unstable, V, "omega")
        progress(f"separatrix at {cfg.parameter}={V}: initial {st.separatrix_start} in "
                 f"[{r['lo']:.4g}, {r['hi']:.4g}], CBC orbit rate amplitude {r['cbc_rate_amplitude']:.4g}")
    service.close()
    journal.close()

    # ---- figures ------------------------------------------------------------------------------------
    fold_ol = meta["fold_bracket_open_loop"][0][0] if meta["fold_bracket_open_loop"] else math.nan
    fold_cbc = min((p.parameter for p in unstable), default=math.nan)
    marks = {f"{cfg.parameter}_cr (linear)": lin["V_cr"], "fold (open loop)": fold_ol}
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    draw_branch(axes[0], points, f"{cfg.parameter}", scale, unit, marks=marks)
    draw_branch(axes[1], points, f"{cfg.parameter}", scale, unit, marks=marks, rate_axis=True)
    axes[0].set_title("angle amplitude (the seed's Fig. 5)", fontsize=10)
    axes[1].set_title("rate amplitude (the axis of the seed's Fig. 6)", fontsize=10)
    for r in sep:
        if r["bracketed"]:
            axes[1].errorbar([r["parameter"]], [scale * 0.5 * (r["lo"] + r["hi"])],
                             yerr=[[scale * 0.5 * (r["hi"] - r["lo"])]], fmt="kx", capsize=3,
                             label="separatrix (initial rate)" if r is sep[0] else None)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "bifurcation.png", dpi=130)
    plt.close(fig)
    write_branch(points, out, "bifurcation", {**meta, "linear": lin, "separatrix": sep})

    # ---- numbers for the report ---------------------------------------------------------------------
    cbc = [p for p in points if p.branch == "cbc"]
    fold_pt = min(unstable, key=lambda p: p.parameter) if unstable else None
    lowest = min(unstable, key=lambda p: p.A1) if unstable else None
    low = sorted(unstable, key=lambda p: p.A1)[:4]
    V0, V0_poly = extrapolate_to_zero_amplitude([p.A1 for p in low], [p.parameter for p in low])
    full_key = regions["full"] if regions else None
    first_full = None
    if full_key:
        # along the branch from the Hopf point: the unstable side up to the fold, then beyond it
        with_full = [p for p in branch_order(points) if p.records.get(full_key, 0) > 0]
        first_full = with_full[0] if with_full else None
    numbers = {
        "V_cr": lin["V_cr"], "omega_cr": lin["omega"], "fold_open_loop_bracket": meta["fold_bracket_open_loop"],
        "fold_cbc": fold_cbc, "fold_A1": fold_pt.A1 if fold_pt else math.nan,
        "lowest_unstable_A1": lowest.A1 if lowest else math.nan,
        "lowest_unstable_parameter": lowest.parameter if lowest else math.nan,
        "extrapolated_zero_amplitude": V0, "extrapolated_zero_amplitude_polynomial": V0_poly,
        "separatrix": sep,
        "first_full_sliding": None if first_full is None else {"parameter": first_full.parameter,
                                                                "A1": first_full.A1},
        "points_cbc": len(cbc), "points_open_loop": len(points) - len(cbc),
        "evals_per_point": float(np.mean([p.evaluations for p in cbc])) if cbc else math.nan,
        "sim_per_point": float(np.mean([p.sim_time for p in cbc])) if cbc else math.nan,
        "wall_per_point": float(np.mean([p.wall_time for p in cbc])) if cbc else math.nan,
        "orbits": [{"label": lab, "caption": cap, "omega": r.omega, "A1": r.A1,
                    "full_sliding": r.records.get(full_key) if full_key else None} for lab, _, cap, r in orbits],
        "wall_time": time.perf_counter() - t_start, "quick": quick, "corrector": meta["corrector"],
    }
    (out / "numbers.json").write_text(json.dumps(numbers, indent=1, default=float, allow_nan=True))
    report = _report(cfg, numbers, points, scale, unit, rig_path, quick, _git_commit(out))
    if (out / "noise_study.md").is_file():  # the noise study's table (cbc-master noise-study) stays in the report
        from .noise_study import with_noise_section

        report = with_noise_section(report, (out / "noise_study.md").read_text())
    (out / "report.md").write_text(report)
    progress(f"study written to {out} in {numbers['wall_time']:.0f} s")
    return numbers


def _git_commit(out: Path) -> str:
    """HEAD, flagged when tracked files other than the output folder differ from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                f":(exclude){out.resolve()}"], capture_output=True, text=True).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


def _report(cfg: RigConfig, n: dict, points: list[PointRecord], scale: float, unit: str, rig_path, quick,
            commit: str) -> str:
    seed = cfg.study.seed
    P = cfg.parameter
    f = lambda x, d=4: "n/a" if x is None or not math.isfinite(x) else f"{x:.{d}g}"  # noqa: E731
    lines = [f"# {cfg.study.title}", "",
             f"Produced by `cbc-master reproduce --rig {rig_path}{' --quick' if quick else ''}` at commit "
             f"`{commit}`, corrector `{n['corrector']}`, wall time {n['wall_time']:.0f} s.", "",
             "| quantity | this run | the seed |", "|---|---|---|"]
    fo = n["fold_open_loop_bracket"]
    fold_ol = fo[0] if fo else [math.nan, math.nan]
    rows = [
        ("linear critical speed", f"{P}_cr = {f(n['V_cr'], 6)}, f = {f(n['omega_cr'] / 2 / math.pi)} Hz",
         seed.get("critical_speed", "")),
        ("fold, open loop (cycle alive / gone)", f"{f(fold_ol[0], 5)} / {f(fold_ol[1], 5)}", seed.get("fold", "")),
        ("fold, CBC branch (smallest parameter)",
         f"{P} = {f(n['fold_cbc'], 5)}, A1 = {f(scale * n['fold_A1'])} {unit}; differs from the open-loop "
         f"fold by {f(100 * (n['fold_cbc'] / fold_ol[0] - 1), 2)} %", seed.get("fold", "")),
        ("bistable range", f"{f(fold_ol[0], 4)} < {P} < {f(n['V_cr'], 4)}", seed.get("bistable", "")),
        ("full sliding first appears (first CBC point along the branch from the Hopf point with full sliding)",
         "none" if not n["first_full_sliding"] else
         f"{P} = {f(n['first_full_sliding']['parameter'], 5)}, A1 = {f(scale * n['first_full_sliding']['A1'])} "
         f"{unit} (fold A1 = {f(scale * n['fold_A1'])} {unit})", seed.get("full_sliding", "")),
        ("lowest unstable amplitude reached",
         f"A1 = {f(scale * n['lowest_unstable_A1'])} {unit} at {P} = {f(n['lowest_unstable_parameter'], 5)} "
         f"({f(100 * n['lowest_unstable_A1'] / n['fold_A1'], 3)} % of the fold amplitude)",
         seed.get("near_hopf", "")),
        ("unstable branch extrapolated to zero amplitude (V = V0 + c1 sqrt(A1) + c2 A1 through the 4 lowest "
         "points; a quadratic in A1 for contrast)",
         f"{P}0 = {f(n['extrapolated_zero_amplitude'], 5)} ({f(100 * (n['extrapolated_zero_amplitude'] / n['V_cr'] - 1), 2)}"
         f" % from {P}_cr); quadratic: {f(n['extrapolated_zero_amplitude_polynomial'], 5)}", "the branch emerges at a "
         "shallow angle (Sect. 5)"),
        ("cost per CBC point", f"{f(n['evals_per_point'], 3)} evaluations, {f(n['sim_per_point'], 3)} s simulated, "
                               f"{f(n['wall_per_point'], 3)} s wall", seed.get("cost", "")),
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    lines += ["", "## Orbits (orbits.png)", "", "| orbit | where | A1 | frequency | time in full sliding |",
              "|---|---|---|---|---|"]
    for o in n["orbits"]:
        fs = o.get("full_sliding")
        lines.append(f"| {o['label']} | {o['caption']} | {f(scale * o['A1'])} {unit} | {f(o['omega'] / 2 / math.pi)} Hz "
                     f"| {'n/a' if fs is None else f'{100 * fs:.1f} %'} |")
    lines += ["", "## Separatrix cross-check (the seed's Sect. 4.2)", "",
              f"Open-loop runs from the initial value `{cfg.study.separatrix_start}` (all else at rest), "
              "bisected between a run that decays and one that reaches the stable cycle; compared with the rate "
              "amplitude omega*A1 of the CBC orbit at the same parameter.", "",
              f"| {P} | critical initial rate | CBC orbit rate amplitude | ratio |", "|---|---|---|---|"]
    for r in n["separatrix"]:
        mid = 0.5 * (r["lo"] + r["hi"])
        lines.append(f"| {r['parameter']} | {f(mid)} ± {f(0.5 * (r['hi'] - r['lo']), 2)} | "
                     f"{f(r['cbc_rate_amplitude'])} | {f(mid / r['cbc_rate_amplitude'], 3)} |")
    lines += ["", "Files: `bifurcation.csv`, `bifurcation.json` (every point with the master's per-point record), "
              "`bifurcation.png`, `orbits.png`, `numbers.json`, `run/` (the trace's journal and branch files)."]
    notes = cfg.study.notes
    if notes:
        lines += ["", "## Notes", ""] + [f"- {x}" for x in notes]
    return "\n".join(lines) + "\n"
