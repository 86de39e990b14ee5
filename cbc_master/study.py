"""The whole study of a rig's plant in one command: build, linear boundary, branches, separatrix
cross-check, orbit figures, report (``cbc-master reproduce``).

Why configuration: the master still knows nothing about the plant. The rig file's [study] section
names the command that builds the FMU, the command that prints the linear critical parameter
(JSON with the keys ``V_cr`` and ``omega``), the start value bisected in the separatrix test,
the outputs that bound the sliding regions, and the seed's statements the report compares with.

The helpers it shares with the other studies (noise_study.py, chart.py) are in study_common.py; the
report keeps their sections (study_common.with_sections).
"""
from __future__ import annotations

import json
import math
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
from .rig_file import UsageProblems
from .run import run_trace, stderr_progress
from .service import EvaluationService, start_workers
from .study_common import (LinearBoundary, branch_order, ensure_fmu, fit_hopf_end, git_commit,
                           interp, separatrices, unstable_side, with_sections)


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
    unstable = unstable_side(points)
    cases = [(V, interp(stable, V, "A1")) for V in st.separatrix_parameters]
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
                           st.separatrix_bisections, unstable={V: interp(unstable, V, "A1") for V, _ in cases})
        orbits = drawn.result() if beside is not None else orbit_runs()
    finally:
        if beside is not None:
            beside.shutdown(wait=True)
    for r in sep:
        V = r["parameter"]
        r["cbc_A1"] = interp(unstable, V, "A1")
        r["cbc_rate_amplitude"] = interp(unstable, V, "A1") * interp(unstable, V, "omega")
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
    hopf_end = fit_hopf_end([p.A1 for p in unstable], [p.parameter for p in unstable])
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
        "extrapolated_zero_amplitude": hopf_end.parameter, "hopf_end_exponent": hopf_end.exponent,
        "hopf_end_measured_exponent": hopf_end.measured_exponent, "hopf_end_points": hopf_end.points,
        "hopf_end_by_form": {f"{k:g}": v for k, v in hopf_end.by_form.items()},
        "hopf_end_form": hopf_end.describe(cfg.parameter) if hopf_end.points else "",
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
    report = _report(cfg, numbers, points, scale, unit, rig_path, quick, git_commit(out))
    report = with_sections(report, out)  # the other studies' sections kept in out (noise_study.md, chart.md)
    (out / "report.md").write_text(report)
    progress(f"study written to {out} in {numbers['wall_time']:.0f} s")
    return numbers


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
        (f"unstable branch extrapolated to zero amplitude ({n['hopf_end_form'] or 'too few points'}; the other "
         "forms for contrast)",
         f"{P}0 = {f(n['extrapolated_zero_amplitude'], 5)} ({f(100 * (n['extrapolated_zero_amplitude'] / n['V_cr'] - 1), 3)}"
         f" % from {P}_cr); " + ", ".join(f"A1^{k}: {f(v, 5)}" for k, v in n["hopf_end_by_form"].items()),
         "the branch emerges at a shallow angle (Sect. 5)"),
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
