"""``cbc-master noise-study``: the branch traced on an emulated noisy rig at several noise levels.

Why: CBC exists for experiments, and the seed's own rig is where it met its limit (Sect. 4.2: the
treadmill's noise hid the unstable cycles at low amplitude). This study traces the same branch as
``reproduce`` on the rig emulator (rig_emulator.py) at each level of the rig file's ``[noise_study]``,
and states per level how low the unstable branch was traced, how far its points are from the
clean branch (``reproduce``'s, in ``results/run``) and whether that distance is inside each point's
own stated uncertainty; and, beside it, the seed's open-loop separatrix experiment on the same rig.

Data flow: rig file -> one noisy RigConfig per level -> run_trace (journaled, resumable, like any
trace) -> comparison with the clean branch -> noise_study.png, noise_study.md, noise_study.json.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .journal import Journal
from .records import PointRecord, read_branch, write_atomic
from .rig import RigConfig, RigError
from .rig_file import FMUProblems, UsageProblems
from .rig_file import parse_rig
from .run import TraceFailed, run_trace, stderr_progress
from .service import EvaluationService
from .study_common import ensure_fmu, interp, separatrices, unstable_side, update_report


@dataclass
class PointError:
    """One noisy CBC point against the clean branch."""

    parameter: float
    A1: float
    distance: float        # relative distance to the clean branch: min of hypot(dA1 / A1, dparameter / parameter)
    error_at_parameter: float  # |A1 - A1_clean| / A1_clean at the same parameter (nearest piece); nan: not covered
    inside: bool           # the clean branch passes through the point's box of 2 stated standard errors (A1 widened
                           # by twice the clean branch's own interpolation error)
    stability: str


def _pieces(reference: list[PointRecord]) -> list[np.ndarray]:
    """The clean branch as polylines (rows: parameter, A1): the CBC branch in trace order, the open-loop
    stable branch in parameter order."""
    cbc = sorted((p for p in reference if p.branch == "cbc"), key=lambda p: p.seq)
    ol = sorted((p for p in reference if p.branch == "stable-openloop"), key=lambda p: p.parameter)
    return [np.array([(p.parameter, p.A1) for p in part]) for part in (cbc, ol) if len(part) >= 2]


def _dense(line: np.ndarray, n: int = 400) -> np.ndarray:
    """Points along the polyline, n per segment (the distance below is to within 1/n of a segment)."""
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    segs = [line[i] + t * (line[i + 1] - line[i]) for i in range(len(line) - 1)]
    return np.vstack(segs + [line[-1:]])


def _interpolation_error(line: np.ndarray, i: int) -> float:
    """The reference's own uncertainty on segment i: the largest difference between the segment and
    the parabola through it and the next point (the previous one at the end), in A1."""
    j = i + 2 if i + 2 < len(line) else i - 1
    xs = [line[i][0], line[i + 1][0], line[j][0]] if j >= 0 else []
    if len(set(xs)) < 3:
        return 0.0
    c = np.polyfit(xs, [line[i][1], line[i + 1][1], line[j][1]], 2)
    t = np.linspace(0.0, 1.0, 21)
    seg = line[i] + t[:, None] * (line[i + 1] - line[i])
    return float(np.max(np.abs(np.polyval(c, seg[:, 0]) - seg[:, 1])))


def _through_box(line: np.ndarray, errors: list[float], p: float, A: float, hp: float, hA: float) -> bool:
    """Does the polyline pass through the box |parameter - p| <= hp, |A1 - A| <= hA + twice its own
    interpolation error (`errors`, per segment)? Exact per segment: A1 is linear along it."""
    for i in range(len(line) - 1):
        (p0, a0), (p1, a1) = line[i], line[i + 1]
        h = hA + 2.0 * errors[i]
        if p0 == p1:
            if abs(p0 - p) <= hp and min(a0, a1) - h <= A <= max(a0, a1) + h:
                return True
            continue
        t0, t1 = sorted(((p - hp - p0) / (p1 - p0), (p + hp - p0) / (p1 - p0)))
        t0, t1 = max(t0, 0.0), min(t1, 1.0)
        if t0 > t1:
            continue
        e0, e1 = a0 + t0 * (a1 - a0) - A, a0 + t1 * (a1 - a0) - A
        if e0 * e1 <= 0 or min(abs(e0), abs(e1)) <= h:
            return True
    return False


def branch_errors(points: list[PointRecord], reference: list[PointRecord]) -> list[PointError]:
    """Each noisy CBC point against the clean branch: its relative distance to it, its A1 error at the same
    parameter, and whether the clean branch passes through the point's box of twice its stated standard
    errors in parameter and A1 (widened by the clean branch's interpolation error)."""
    pieces = _pieces(reference)
    dense = [_dense(line) for line in pieces]
    errors = [[_interpolation_error(line, i) for i in range(len(line) - 1)] for line in pieces]
    out = []
    for q in sorted((p for p in points if p.branch == "cbc"), key=lambda p: p.seq):
        sA = q.A1_err if math.isfinite(q.A1_err) else 0.0
        sp = q.parameter_err if math.isfinite(q.parameter_err) else 0.0
        dist = min(float(np.min(np.hypot((D[:, 1] - q.A1) / q.A1, (D[:, 0] - q.parameter) / q.parameter)))
                   for D in dense) if dense else math.inf
        inside = any(_through_box(line, e, q.parameter, q.A1, 2 * sp, 2 * sA) for line, e in zip(pieces, errors))
        at_p = math.inf
        for line in pieces:
            a, b = line[:-1], line[1:]
            spans = ((a[:, 0] - q.parameter) * (b[:, 0] - q.parameter) <= 0) & (a[:, 0] != b[:, 0])
            if spans.any():
                a, b = a[spans], b[spans]
                A = a[:, 1] + (b[:, 1] - a[:, 1]) * (q.parameter - a[:, 0]) / (b[:, 0] - a[:, 0])
                at_p = min(at_p, float(np.min(np.abs(q.A1 - A) / np.abs(A))))
        out.append(PointError(q.parameter, q.A1, dist, at_p if math.isfinite(at_p) else math.nan, inside,
                              q.stability))
    return out


def noisy_config(cfg: RigConfig, level: float, disturbance_rms: float | None) -> RigConfig:
    """The rig at a noise level: the study's emulator with its noise RMS values (and the measure's
    rate hysteresis) times `level`, its measure and continuation overrides, and no study sections."""
    ns = cfg.file.noise_study
    doc = cfg.file.model_dump(mode="python")
    emu = ns.emulator.model_dump(mode="python")
    if disturbance_rms is not None:
        emu["disturbance_rms"] = disturbance_rms
    for key in ("angle_noise", "rate_noise", "disturbance_rms", "parameter_ripple"):
        emu[key] = float(emu[key]) * level
    doc["emulator"] = emu
    doc["measure"].update(ns.measure)
    if "rate_hysteresis" in ns.measure:
        doc["measure"]["rate_hysteresis"] = float(ns.measure["rate_hysteresis"]) * level
    doc["continuation"].update(ns.continuation)
    doc["study"] = None
    doc["noise_study"] = None
    out = RigConfig(parse_rig(doc, f"{cfg.source} [noise_study] level {level:g}"), cfg.source)
    out.fmu = cfg.fmu
    return out


def _plant_rms_at(reference: list[PointRecord], parameter: float) -> float:
    """Plant torque RMS of the clean unstable orbit at `parameter` (the CBC branch between Hopf end and fold)."""
    return interp(unstable_side(reference), parameter, "plant_rms")


def _level_name(level: float) -> str:
    return f"level-{level:g}"


def noise_study(rig_path: str | Path, out: str | Path = "results", reference: str | Path | None = None,
                levels: list[float] | None = None, quick: bool = False, workers: int = 2, resume: bool = False,
                overwrite: bool = False, progress: Callable[[str], None] = stderr_progress) -> dict:
    """Trace the branch at each noise level into ``out/noise/level-X/`` and compare with the clean branch
    (``reference``: a branch.json, default ``out/run/branch.json`` from ``reproduce``)."""
    t0 = time.perf_counter()
    cfg = RigConfig.from_toml(rig_path)
    ns = cfg.file.noise_study
    if ns is None:
        raise RigError([f"{rig_path}: no [noise_study] section (noise-study needs one)"])
    if resume and overwrite:
        raise UsageProblems(["--resume and --overwrite exclude each other"])
    levels = list(levels or (ns.quick_levels if quick else ns.levels))
    bad = [x for x in levels if not (math.isfinite(x) and 0 < x <= 100)]
    if bad:
        raise UsageProblems([f"--levels {bad}: each level must be a number in (0, 100]"])
    out = Path(out)
    ref_path = Path(reference) if reference else out / "run" / "branch.json"
    if not ref_path.is_file():
        raise UsageProblems([f"reference branch {ref_path}: not found (run `cbc-master reproduce` first, or pass "
                        "--reference BRANCH.json)"])
    _, ref_points = read_branch(ref_path)
    fmu = ensure_fmu(cfg, progress) if cfg.study is not None else Path(cfg.fmu or "")
    if not fmu.is_file():
        raise FMUProblems([f"FMU {fmu}: not found (set [fmu] path in the rig file)"])
    c = cfg.continuation
    d_rms = None
    plant = _plant_rms_at(ref_points, c.start)
    if ns.disturbance_relative is not None:
        if not math.isfinite(plant):
            raise RigError([f"[noise_study] disturbance_relative: the reference has no unstable orbit at "
                            f"{cfg.parameter}={c.start} to take the plant torque's RMS from"])
        d_rms = ns.disturbance_relative * plant
    configs = [noisy_config(cfg, level, d_rms) for level in levels]  # every level validated before any work
    results = []
    failed: dict[float, str] = {}
    for level, noisy in zip(levels, configs):
        where = out / "noise" / _level_name(level)
        progress(f"noise level {level:g}: {noisy.file.emulator.model_dump()}")
        try:
            run_trace(noisy, fmu, where, resume=resume, overwrite=overwrite, workers=workers, progress=progress)
        except TraceFailed as e:  # a level whose noise hides the branch is a row of the table, not the study's end
            failed[level] = str(e)
            progress(f"noise level {level:g}: the trace failed ({e}); its row says so, the next level runs")
        meta, pts = read_branch(where / "branch.json")  # what was finished, also of a failed trace
        errs = branch_errors(pts, ref_points)
        sep = []
        if level not in failed and ns.separatrix and cfg.study is not None and cfg.study.separatrix_parameters:
            sep = _separatrix(noisy, fmu, cfg, pts, where, resume, overwrite, workers)
        results.append(_summary(level, noisy, meta, pts, errs, plant, sep))
        r = results[-1]
        progress(f"noise level {level:g}: {r['points']} CBC points, lowest unstable A1 {r['lowest_unstable_A1']:.4g}, "
                 f"largest distance from the clean branch {100 * r['max_distance']:.3g} %, inside own uncertainty {100 * r['inside_fraction']:.0f} %")
    doc = {"rig": str(rig_path), "reference": str(ref_path), "plant_rms_at_start": plant, "levels": results,
           "wall_time": time.perf_counter() - t0}
    write_atomic(out / "noise_study.json", json.dumps(doc, indent=1, default=float, allow_nan=True))
    _figure(out / "noise_study.png", cfg, ref_points, [(r["level"], out / "noise" / _level_name(r["level"]))
                                                       for r in results])
    table = _markdown(cfg, doc, rig_path, quick)
    write_atomic(out / "noise_study.md", table)
    update_report(out)  # an existing report.md takes the table in as its noise-study section
    progress(f"wrote {out / 'noise_study.png'}, {out / 'noise_study.md'}, {out / 'noise_study.json'}")
    if failed:
        raise TraceFailed("noise study: the trace failed at " + "; ".join(f"level {k:g} ({v})" for k, v in failed.items())
                          + f"; the other levels are complete, every row is in {out / 'noise_study.md'}")
    return doc


def _separatrix(noisy: RigConfig, fmu, cfg: RigConfig, pts, where: Path, resume, overwrite, workers) -> list[dict]:
    """The seed's open-loop experiment on the noisy rig: bisect the initial rate between decay and
    reaching the stable cycle (each run sees its own noise)."""
    st = cfg.study
    stable = [p for p in pts if p.branch == "stable-openloop"]
    cases = [(V, interp(stable, V, "A1")) for V in st.separatrix_parameters]  # as reproduce does
    cases = [(V, A_s) for V, A_s in cases if math.isfinite(A_s)]
    journal = Journal(where / "separatrix-journal.jsonl", "resume" if resume else ("overwrite" if overwrite else "new"))
    service = EvaluationService(noisy, fmu, journal, workers=workers)
    try:
        lo, hi = st.separatrix_range
        return separatrices(service, cases, st.separatrix_start, lo, hi, st.separatrix_time, st.separatrix_bisections)
    finally:
        service.close()
        journal.close()


def _summary(level: float, noisy: RigConfig, meta: dict, pts: list[PointRecord], errs: list[PointError],
             plant: float, sep: list[dict]) -> dict:
    cbc = [p for p in pts if p.branch == "cbc"]
    covered = [e for e in errs if math.isfinite(e.error_at_parameter)]
    lowest = min(unstable_side(pts), key=lambda p: p.A1, default=None)
    emu = noisy.file.emulator
    labels = {k: sum(p.stability == k for p in cbc) for k in ("unstable", "stable", "undetermined")}
    return {
        "level": level, "status": meta.get("status", "ok"), "error": meta.get("error"),
        "emulator": emu.model_dump(mode="json"),
        "disturbance_fraction_of_plant_rms": emu.disturbance_rms / plant if plant and math.isfinite(plant) else None,
        "points": len(cbc), "covered": len(covered),
        "lowest_unstable_A1": lowest.A1 if lowest else math.nan,
        "lowest_unstable_parameter": lowest.parameter if lowest else math.nan,
        "max_distance": max((e.distance for e in covered), default=math.nan),
        "median_distance": float(np.median([e.distance for e in covered])) if covered else math.nan,
        "max_error_at_parameter": max((e.error_at_parameter for e in covered), default=math.nan),
        "inside_fraction": sum(e.inside for e in covered) / len(covered) if covered else math.nan,
        "evaluations_per_point": sum(p.evaluations for p in cbc) / len(cbc) if cbc else math.nan,
        "sim_time_per_point": sum(p.sim_time for p in cbc) / len(cbc) if cbc else math.nan,
        "labels": labels, "stop_reasons": meta.get("stop_reasons", {}),
        "errors": [asdict(e) for e in errs], "separatrix": sep,
    }


def _figure(path: Path, cfg: RigConfig, reference: list[PointRecord], runs: list[tuple[float, Path]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = cfg.study
    scale, unit = (st.angle_scale, st.angle_unit) if st else (1.0, "")
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.8))
    for line in _pieces(reference):
        ax.plot([p for p, _ in line], [scale * a for _, a in line], "-", color="0.55", lw=1.2)
    ax.plot([], [], "-", color="0.55", label="clean rig (reproduce)")
    colours = plt.cm.viridis(np.linspace(0.1, 0.85, max(len(runs), 1)))
    for (level, where), col in zip(runs, colours):
        _, pts = read_branch(where / "branch.json")
        cbc = sorted((p for p in pts if p.branch == "cbc"), key=lambda p: p.seq)
        ax.errorbar([p.parameter for p in cbc], [scale * p.A1 for p in cbc],
                    yerr=[2 * scale * (p.A1_err if math.isfinite(p.A1_err) else 0.0) for p in cbc],
                    xerr=[2 * (p.parameter_err if math.isfinite(p.parameter_err) else 0.0) for p in cbc],
                    fmt="s", ms=3.5, mfc="none", color=col, lw=0.8, label=f"noise level {level:g} (CBC, 2 s.e.)")
        errs = [e for e in branch_errors(pts, reference) if math.isfinite(e.error_at_parameter)]
        bx.semilogy([scale * e.A1 for e in errs], [100 * max(e.distance, 1e-5) for e in errs], "s", mfc="none",
                    color=col, ms=4, label=f"level {level:g}: distance from the clean branch")
        bx.semilogy([scale * e.A1 for e in errs], [100 * max(e.error_at_parameter, 1e-5) for e in errs], "x",
                    color=col, ms=4, label=f"level {level:g}: A1 error at the same {cfg.parameter}")
    bx.axhline(3.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel(cfg.parameter)
    ax.set_ylabel(f"A1 [{unit}]" if unit else "A1")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("unstable branch on the emulated noisy rig", fontsize=10)
    bx.set_xlabel(f"A1 [{unit}]" if unit else "A1")
    bx.set_ylabel("relative error [%]")
    bx.set_title("against the clean branch; 3 % dashed", fontsize=10)
    bx.grid(alpha=0.3, which="both")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _markdown(cfg: RigConfig, doc: dict, rig_path, quick: bool) -> str:
    st = cfg.study
    scale, unit = (st.angle_scale, st.angle_unit) if st else (1.0, "")
    f = lambda x, d=3: "n/a" if x is None or not math.isfinite(x) else f"{x:.{d}g}"  # noqa: E731
    P = cfg.parameter
    lines = ["## Noise study (`noise_study.png`)", "",
             f"Produced by `cbc-master noise-study --rig {rig_path}{' --quick' if quick else ''}`: the branch traced "
             f"on the emulated rig at each noise level, against the clean branch `{doc['reference']}`. Plant torque "
             f"RMS of the clean unstable orbit at {P} = {cfg.continuation.start}: {f(doc['plant_rms_at_start'], 4)}.",
             "", "| level | angle noise | encoder counts | disturbance RMS (of plant torque) | latency | CBC points "
             "(compared) | lowest unstable A1 | distance from clean branch, largest / median | largest A1 error at "
             "the same parameter | inside own 2 s.e. | labels "
             "unstable / stable / undetermined | evaluations, simulated s per point |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["levels"]:
        e = r["emulator"]
        frac = r["disturbance_fraction_of_plant_rms"]
        lab = r["labels"]
        failed = " (trace failed)" if r.get("status", "ok") != "ok" else ""
        lines.append(
            f"| {f(r['level'])}{failed} | {f(scale * e['angle_noise'])} {unit} | {e['counts_per_revolution']} | "
            f"{f(e['disturbance_rms'])} ({'n/a' if frac is None else f(100 * frac, 2) + ' %'}) | {e['latency']} steps | "
            f"{r['points']} ({r['covered']}) | {f(scale * r['lowest_unstable_A1'])} {unit} at {P} = "
            f"{f(r['lowest_unstable_parameter'], 5)} | {f(100 * r['max_distance'])} / {f(100 * r['median_distance'])} % | "
            f"{f(100 * r['max_error_at_parameter'])} % | "
            f"{f(100 * r['inside_fraction'], 3)} % | {lab['unstable']} / {lab['stable']} / {lab['undetermined']} | "
            f"{f(r['evaluations_per_point'])}, {f(r['sim_time_per_point'])} |")
    lines += [f"\nLevel {f(r['level'])}: the trace failed ({r['error']}); its row has what was finished."
              for r in doc["levels"] if r.get("status", "ok") != "ok"]
    seps = [(r["level"], s) for r in doc["levels"] for s in r["separatrix"]]
    if seps:
        lines += ["", "Open-loop separatrix experiment on the same noisy rig (the seed's Sect. 4.2): the initial "
                      f"`{st.separatrix_start}` bisected between a run that decays and one that reaches the stable "
                      "cycle; each run meets its own noise, so the bracket says where the noise lets the bisection "
                      "end, not where the separatrix is.", "",
                  f"| level | {P} | bracket of the critical initial value |", "|---|---|---|"]
        lines += [f"| {f(level)} | {s['parameter']} | [{f(s['lo'], 4)}, {f(s['hi'], 4)}]"
                  f"{'' if s['bracketed'] else ' (not bracketed)'} |" for level, s in seps]
    lines += ["", "Distance: the smallest hypot(dA1 / A1, d parameter / parameter) to the clean branch (its CBC "
                  "points and open-loop stable points, as polylines). A1 error at the same parameter: |A1 - A1_clean| "
                  "/ A1_clean, the nearest piece where the branch folds; near the Hopf end the branch is so shallow "
                  "that a small shift in the parameter is a large one in A1. Inside: the clean branch passes "
                  "through the point's box of twice its stated standard errors (parameter; A1 combined with the "
                  "clean branch's own interpolation error). Points beyond the clean branch's parameter range are "
                  "not compared.", ""]
    return "\n".join(lines)
