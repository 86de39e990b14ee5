"""The stability chart in two parameters (``cbc-master chart``): slice by slice along a second parameter,
the Hopf point of the rest state, the fold of cycles and the unstable branch between them.

Why slices and tracking: a slice is the seed's question at one value of a design parameter (a caster
length, a load). The first slice (``[chart] start_value``) is traced in full, as ``trace`` does; every
other slice starts from the slices before it: its Hopf point is searched around the value extrapolated
from them, its fold is *tracked* (a few CBC points on the unstable side just below the predicted fold
amplitude, then a short pseudo-arclength trace through the fold, stopped one point past it) instead of
entering the branch again from an open-loop sweep; its unstable branch (the robustness map: the size of
the disturbance that throws the straight motion into the cycle) is traced from the fold down only where
``[chart] robustness`` asks for it.

Everything is measured, plant-agnostic: the Hopf point is where the growth rate of a small held-then-
released oscillation changes sign (a regula falsi on that rate), not the plant's own linear analysis,
which the chart only prints beside it (``[chart] critical_command``) as the independent check.

Parallel work and resumption: the slices above and below the first one form two chains, each slice
depending only on the slices before it in its chain; the chains run at once on the evaluation pool (or
a Dask cluster), and every evaluation is journaled per slice, so a killed chart resumes slice by slice
and point by point, and the chart is the same however it ran.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from threading import Thread
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .continuation import solve_point, trace
from .correctors import Corrector, Problem, make_corrector
from .evaluation import Anchor, EvalRequest
from .journal import Journal
from .records import PointRecord, growth_rate, read_branch, write_atomic, write_branch
from .rig import RigConfig, RigError
from .rig_file import UsageProblems, expand_placeholders, parse_rig
from .run import TraceFailed, fmu_fingerprint, run_trace, stderr_progress
from .service import Cost, EvaluationService, start_workers
from .study_common import branch_order, ensure_fmu, fit_hopf_end, update_report

Progress = Callable[[str], None]


class ChartFailed(TraceFailed):
    """Some slices of the chart could not be made: the chart is written (status ``partial``) with the
    reason of each failed slice, and the command fails (a partial chart is never a success)."""


# ---- the Hopf point from measurements ----------------------------------------------------------------
@dataclass
class HopfPoint:
    """Where small released oscillations neither grow nor decay: the Hopf point of the rest state."""

    parameter: float
    omega: float
    bracket: tuple[float, float]           # parameters of the last rates of opposite sign
    rates: list[tuple[float, float]]       # (parameter, growth rate [1/s]) of every release, in order
    evaluations: int
    sim_time: float


def release_rate(service: EvaluationService, parameter: float, amplitude: float, omega: float,
                 periods: float) -> tuple[float, float]:
    """(growth rate of a small oscillation [1/s], its frequency): held at `amplitude` by the control,
    then released for `periods` periods; the rate is fitted to the released periods after the first
    quarter (which still carry the switch-off transient of the other modes)."""
    r = service.evaluate([EvalRequest(parameter, amplitude, 0.0, omega, release=periods)])[0]
    skip = max(1, len(r.release_amplitudes) // 4)
    return growth_rate(r, skip=skip), (r.omega if math.isfinite(r.omega) and r.omega > 0 else omega)


def _sign_change(rates: list[tuple[float, float]], guess: float):
    """The neighbouring pair of measured (parameter, rate) whose rates differ in sign nearest `guess`, or None."""
    pts = sorted((p, g) for p, g in rates if math.isfinite(g))
    pairs = [(x, y) for x, y in zip(pts, pts[1:]) if x[1] * y[1] <= 0 and x[0] < y[0]]
    return min(pairs, key=lambda xy: abs(0.5 * (xy[0][0] + xy[1][0]) - guess), default=None)


def hopf_point(service: EvaluationService, guess: float, omega: float, amplitude: float, periods: float,
               width: float, tolerance: float, progress: Progress = lambda m: None) -> tuple[HopfPoint | None, str]:
    """The parameter where the growth rate of small released oscillations changes sign, by regula falsi
    (Illinois) from a bracket around `guess` (half-width `width` x |guess|, widened towards the root the
    two rates extrapolate to until their signs differ), until the bracket is `tolerance` x |parameter|
    wide. Why this measure: below and above a Hopf point the rest state's leading pair of eigenvalues
    has a real part of either sign; a held oscillation small enough for the linear regime, released,
    grows or decays at that rate. Returns (point, "") or (None, why)."""
    lo_r, hi_r = service.cfg.parameter_range
    c0 = service.cost.copy()
    rates: list[tuple[float, float]] = []

    def rate(p: float) -> float:
        nonlocal omega
        g, omega = release_rate(service, p, amplitude, omega, periods)
        rates.append((p, g))
        return g

    h = width * max(abs(guess), 1e-12)
    a, b = max(lo_r, guess - h), min(hi_r, guess + h)
    fa, fb = rate(a), rate(b)
    for _ in range(8):  # widen towards the root the two rates extrapolate to until their signs differ
        if not (math.isfinite(fa) and math.isfinite(fb)):
            return None, (f"no growth rate measured near {service.cfg.parameter}={guess:.5g}: a release gave fewer "
                          "than three periods (the oscillation did not persist): lower [chart] hopf_amplitude into "
                          "the linear regime, or raise hopf_periods")
        change = _sign_change(rates, guess)
        if change is not None:  # (between any two parameters measured so far, the one nearest the guess)
            (a, fa), (b, fb) = change
            break
        root = a - fa * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
        h *= 2.0
        centre = float(np.clip(root, lo_r, hi_r))
        na, nb = max(lo_r, centre - h), min(hi_r, centre + h)
        if (na, nb) == (a, b):
            break
        a, b = na, nb
        fa, fb = rate(a), rate(b)
        progress(f"Hopf search: growth rates {fa:+.3g} / {fb:+.3g} 1/s at {service.cfg.parameter}={a:.5g} / {b:.5g}")
    change = _sign_change(rates, guess)
    if change is None:
        lo_m, hi_m = min(p for p, _ in rates), max(p for p, _ in rates)
        return None, (f"the growth rate of small oscillations kept its sign over {service.cfg.parameter} in "
                      f"[{lo_m:.5g}, {hi_m:.5g}] ({len(rates)} releases): no Hopf point found there")
    (a, fa), (b, fb) = change
    x, side = 0.5 * (a + b), 0
    scale = max(abs(a), abs(b), 1e-3 * (hi_r - lo_r))  # (a Hopf point at zero: relative to the range)
    for _ in range(40):  # Illinois: the end kept twice in a row has its rate halved (no stalling end)
        if fa == fb or abs(b - a) <= tolerance * scale:
            break
        x = (a * fb - b * fa) / (fb - fa)
        fx = rate(x)
        if not math.isfinite(fx):
            return None, f"no growth rate measured at {service.cfg.parameter}={x:.6g}"
        if fx == 0:
            break
        if fx * fb > 0:
            b, fb = x, fx
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            a, fa = x, fx
            if side == +1:
                fb *= 0.5
            side = +1
    dc = service.cost - c0
    lo, hi = sorted((a, b))
    return HopfPoint(float(x), float(omega), (float(lo), float(hi)), rates, dc.evaluations, dc.sim_time), ""


# ---- the fold from CBC points -------------------------------------------------------------------------
@dataclass
class Fold:
    """The fold of cycles of a slice: the smallest parameter along the traced branch, refined by the
    parabola through it and its two neighbours along the branch where that parabola turns between them."""

    parameter: float
    A1: float
    A0: float
    omega: float
    method: str


#: a CBC point whose held orbit is further than this fraction of A1 from its target did not converge (a
#: mesh fallback, an invasive hold): it neither places nor turns a fold
CONVERGED = 0.02


def converged(p: PointRecord) -> bool:
    """Is the point a solution of the zero problem (its held orbit at its target)?"""
    return abs(p.A1_target - p.A1) <= CONVERGED * abs(p.A1) if math.isfinite(p.A1_target) else True


def fold_of(ordered: list[PointRecord]) -> Fold | None:
    """The fold of the converged CBC points `ordered` along the branch: the lowest, with converged points on
    both sides of it (None where there is none: the branch did not turn there). Why the parabola only
    between the neighbours: a smooth fold is a parabola in A1, which three points place better than the
    lowest of them; a corner (the tyre's full-sliding onset) is not, and there the lowest point stands."""
    pts = [p for p in ordered if math.isfinite(p.parameter) and math.isfinite(p.A1) and converged(p)]
    if not pts:
        return None
    i = int(np.argmin([p.parameter for p in pts]))
    tip = pts[i]
    if not 0 < i < len(pts) - 1:  # the turn is not seen by converged points on both sides: no fold here
        return None
    if 0 < i < len(pts) - 1:
        a, c = pts[i - 1], pts[i + 1]
        A = np.array([a.A1, tip.A1, c.A1])
        V = np.array([a.parameter, tip.parameter, c.parameter])
        if len(set(A.tolist())) == 3:
            c2, c1, c0 = np.polyfit(A - tip.A1, V, 2)
            if c2 > 0:
                s = -c1 / (2 * c2)
                if min(A - tip.A1) <= s <= max(A - tip.A1):
                    return Fold(float(c0 - c1 * c1 / (4 * c2)), float(tip.A1 + s), tip.A0, tip.omega,
                                "parabola through the lowest CBC point and its two neighbours along the branch")
    return Fold(tip.parameter, tip.A1, tip.A0, tip.omega, "the lowest CBC point along the branch")


def confirmed_fold(service: EvaluationService, ordered: list[PointRecord], fold: Fold, corrector: Corrector,
                   progress: Progress) -> tuple[Fold, PointRecord | None]:
    """The fold no lower than a measured point: where the parabola's vertex lies below the lowest CBC
    point, one more point is placed at the vertex's amplitude, and the fold is the lowest of the measured
    points. Why: at a corner (the tyre's onset of full sliding) the parabola through points on both sides
    of it dips below the branch; a smooth fold's vertex is met by the new point itself."""
    pts = [p for p in ordered if math.isfinite(p.parameter)]
    low = min(pts, key=lambda p: p.parameter)
    if fold.parameter >= low.parameter:
        return fold, None
    c = service.cfg.continuation
    K = corrector.harmonics
    anchor = Anchor(low.parameter, fold.A1, low.A0, low.omega, c.anchor_time, K)
    width = max(abs(low.parameter - fold.parameter), 1e-3 * abs(low.parameter) + 1e-9)
    prob = Problem("parameter", low.parameter, fold.A1, 2 * width, low.A0, low.omega, anchor,
                   service.cfg.parameter_range, K, offset=width, release=c.certificate_periods)
    pt = solve_point(service, prob, corrector, pts, "fold vertex, ")
    best = low if pt is None or pt.parameter >= low.parameter else pt
    progress(f"fold vertex check: {service.cfg.parameter}=" + ("no root" if pt is None else f"{pt.parameter:.6g}")
             + f" at A1_target={fold.A1:.4g} (parabola {fold.parameter:.6g}, lowest point {low.parameter:.6g})")
    return Fold(best.parameter, best.A1, best.A0, best.omega,
                "the lowest CBC point, one of them placed at the amplitude of the parabola's vertex"), pt


def unstable_part(ordered: list[PointRecord], fold: Fold) -> list[PointRecord]:
    """The CBC points of `ordered` (along the branch) on the small-amplitude side of the fold: below its
    amplitude and not past the turn, by decreasing amplitude."""
    i = int(np.argmin([p.parameter for p in ordered]))
    before, after = ordered[: i + 1], ordered[i:]
    side = before if np.mean([p.A1 for p in before]) <= np.mean([p.A1 for p in after]) else after
    return sorted((p for p in side if p.A1 <= fold.A1 + 1e-15), key=lambda p: -p.A1)


# ---- one slice --------------------------------------------------------------------------------------
@dataclass
class Prediction:
    """What the slices before a slice say about it: its Hopf point and fold, and the shape of the branch
    below the fold: (parameter - fold) / (Hopf - fold) over amplitude / fold amplitude, by increasing
    amplitude (0 at the fold, 1 at the Hopf point, whatever the sign and scale of the parameter)."""

    hopf: float
    hopf_omega: float
    fold: Fold
    profile: tuple[tuple[float, ...], tuple[float, ...]]
    slices: int = 2               # how many slices it was extrapolated from (1: constant, a rough guess)

    def amplitude_at(self, y: float) -> float:
        """The amplitude where the predicted branch is the fraction y of the way from the fold to the Hopf point."""
        xs, ys = self.profile
        return float(np.interp(y, ys[::-1], xs[::-1])) * self.fold.A1

    def parameter_at(self, A1: float) -> float:
        """The parameter the predicted branch has at amplitude A1 below the fold."""
        y = float(np.interp(A1 / self.fold.A1, *self.profile))
        return self.fold.parameter + y * (self.hopf - self.fold.parameter)

    def moved_to(self, hopf: float, omega: float) -> "Prediction":
        """The prediction with the Hopf point measured at last: the fold keeps its predicted distance from it."""
        f = self.fold
        fold = Fold(hopf - (self.hopf - f.parameter), f.A1, f.A0, f.omega * omega / self.hopf_omega, f.method)
        return Prediction(hopf, omega, fold, self.profile, self.slices)


@dataclass
class SliceResult:
    value: float
    start: bool
    hopf: dict | None = None
    fold: dict | None = None
    branch: list[dict] = field(default_factory=list)   # the unstable branch below the fold, by decreasing A1
    fold_points: list[dict] = field(default_factory=list)  # the CBC points that placed the fold
    linear: dict | None = None
    cost: dict = field(default_factory=dict)           # per stage: evaluations, sim_time, wall_time
    error: str | None = None
    # the points below the fold known with the fold (the next slices' branch shape; not the branch traced down
    # after it, so that those slices need not wait for it); not in chart.json
    shape: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.error is None and self.hopf is not None and self.fold is not None


def _point_row(p: PointRecord) -> dict:
    return {"parameter": p.parameter, "A1": p.A1, "A0": p.A0, "omega": p.omega, "A1_target": p.A1_target,
            "stability": p.stability, "evaluations": p.evaluations, "sim_time": p.sim_time}


def _stage(dc: Cost, wall: float) -> dict:
    return {"evaluations": dc.evaluations, "sim_time": dc.sim_time, "wall_time": wall}


def slice_config(cfg: RigConfig, name: str, value: float) -> RigConfig:
    """The rig at one slice: the second parameter a start value of every cold start, no study sections
    (a slice's journal then depends on what its evaluations depend on, not on the chart's own settings)."""
    doc = cfg.file.model_dump(mode="python")
    doc["start"] = {**doc["start"], name: float(value)}
    for key in ("study", "noise_study", "chart"):
        doc[key] = None
    out = RigConfig(parse_rig(doc, f"{cfg.source} [chart] {name}={value:g}"), cfg.source)
    out.fmu = cfg.fmu
    return out


def _slice_name(name: str, value: float) -> str:
    return f"{name}={value:.10g}"


def _extrapolate(xs: list[float], ys: list[float], x: float) -> float:
    """Linear extrapolation from the last two (x, y), or the last y alone."""
    if len(xs) >= 2 and xs[-1] != xs[-2]:
        return ys[-1] + (ys[-1] - ys[-2]) * (x - xs[-1]) / (xs[-1] - xs[-2])
    return ys[-1]


def _shape(s: SliceResult, points: list[dict]) -> set[tuple[float, float]]:
    """Points of a slice below its fold, normalised as Prediction.profile is."""
    Vf, Af, Vh = s.fold["parameter"], s.fold["A1"], s.hopf["parameter"]
    return {(b["A1"] / Af, (b["parameter"] - Vf) / (Vh - Vf)) for b in points
            if b["A1"] < Af and math.isfinite(b["parameter"]) and Vh != Vf}


def predict(done: list[SliceResult], value: float) -> Prediction | None:
    """The next slice from the slices before it along its chain (the first slice first, nearest last), each
    quantity linearly extrapolated from the nearest two: the Hopf point and its frequency, the fold's
    distance from the Hopf point, its amplitude, mean and frequency; the branch shape of the nearest slice
    near its fold (its ``shape`` and fold points), of the first slice further down."""
    good = [s for s in done if s.ok][-2:]
    if not good:
        return None
    q = [s.value for s in good]
    ex = lambda ys: _extrapolate(q, ys, value)  # noqa: E731
    hopf = ex([s.hopf["parameter"] for s in good])
    w_h = ex([s.hopf["omega"] for s in good])
    width = ex([s.hopf["parameter"] - s.fold["parameter"] for s in good])
    fold = Fold(hopf - width, ex([s.fold["A1"] for s in good]), ex([s.fold["A0"] for s in good]),
                w_h * ex([s.fold["omega"] / s.hopf["omega"] for s in good]), "predicted")
    prof = _shape(good[-1], good[-1].shape + good[-1].fold_points)
    low = min((x for x, _ in prof), default=1.0)  # below the nearest slice's points: the first slice's shape
    prof |= {(x, y) for x, y in _shape(done[0], done[0].shape) if x < low} if done[0].ok else set()
    prof |= {(0.0, 1.0), (1.0, 0.0)}
    xs, ys = zip(*sorted(prof))
    return Prediction(hopf, w_h, fold, (xs, ys), len(good))


def track_fold(service: EvaluationService, pred: Prediction, offsets: list[float], max_points: int,
               corrector: Corrector, progress: Progress) -> tuple[list[PointRecord], str]:
    """A slice's fold from its prediction: CBC points at fixed target amplitudes below the predicted fold
    amplitude (by `offsets`, furthest first; the parameter where the predicted branch has them), then a
    pseudo-arclength trace from them up through the fold, ended at the first point past it. The first
    point solves for the amplitude at the predicted parameter (its held orbits share the parameter, so its
    stability certificate needs no branch slope); the next ones for the parameter at their amplitude.

    Why the points must be certified not stable: at a fixed amplitude near a fold the stable branch has an
    orbit too (at the tyre's corner both branches leave the fold on the same side); a point the certificate
    calls stable lies past the fold, so the fold lies lower in amplitude, and the target moves down
    (halfway to the highest point found on the unstable side, or a step further down). Returns the points
    along the branch and "" or why the fold was not passed."""
    cfg = service.cfg
    c = cfg.continuation
    K = corrector.harmonics
    lo, hi = cfg.parameter_range
    f = pred.fold
    points: list[PointRecord] = []
    targets = [f.A1 * (1.0 - off) for off in sorted(offsets, reverse=True)]
    step = 0.5 * f.A1 * max(offsets)
    misses = 0
    while targets:
        A_t = targets.pop(0)
        V_t = pred.parameter_at(A_t)
        if points:  # from the point before it, as the predicted branch moves between the two amplitudes
            V_t += points[-1].parameter - pred.parameter_at(points[-1].A1_target)
        V_t = float(np.clip(V_t, lo, hi))
        anchor = Anchor(V_t, A_t, f.A0, f.omega, c.anchor_time, K)
        if points:  # the parameter at the target amplitude, the branch's slope from the point(s) before
            prob = Problem("parameter", V_t, A_t, c.dV, f.A0, f.omega, anchor, (lo, hi), K,
                           release=c.certificate_periods)
        else:  # the first: the amplitude at the parameter, so that its held orbits share it and certify it
            prob = Problem("amplitude", V_t, A_t, c.A1_step, f.A0, f.omega, anchor, (c.A1_min, 2.0 * f.A1), K,
                           offset=max(c.certificate_delta * A_t, c.certificate_delta_min),
                           release=c.certificate_periods)
        pt = solve_point(service, prob, corrector, points, "fold tracking, ")
        if pt is not None and abs(pt.A1 - A_t) > 0.15 * A_t:
            # an orbit far from the target: where the branch is flat in amplitude the parameter hardly tells
            # the orbits apart, and this one may be either: start from the middle instead
            return points + [pt], (f"the first point's orbit (A1={pt.A1:.4g}) lies far from its target "
                                   f"A1_target={A_t:.4g}")
        if pt is None or pt.stability == "stable":
            misses += 1
            if misses > 2:
                break
            seen = "no orbit" if pt is None else f"a stable orbit ({cfg.parameter}={pt.parameter:.5g})"
            progress(f"fold tracking: {seen} at A1_target={A_t:.4g}: the fold lies lower")
            below = [p.A1_target for p in points if p.A1_target < A_t]
            targets = [0.5 * (A_t + max(below)) if below else A_t - step] + [t for t in targets if t < A_t]
            continue
        progress(f"fold tracking: {cfg.parameter}={pt.parameter:.5g} A1={pt.A1:.5g} ({pt.evaluations} evaluations)")
        points.append(pt)
        points.sort(key=lambda p: p.A1_target)
        if not targets and len(points) < 2:
            targets.append(points[0].A1_target - step)
    if len(points) < 2:
        return points, (f"fewer than two CBC points on the unstable side near the predicted fold "
                        f"({cfg.parameter}={f.parameter:.5g}, A1={f.A1:.4g}) to trace through it from")
    if not all(p.stability == "unstable" for p in points):  # (undetermined: the side is not certain)
        return points, "a point next to the predicted fold was not certified unstable"
    return _through_fold(service, points, pred, max_points, corrector, progress)


def track_fold_from_middle(service: EvaluationService, pred: Prediction, max_points: int, corrector: Corrector,
                           progress: Progress) -> tuple[list[PointRecord], str]:
    """A slice's fold when its prediction is rough (one slice before it, or no orbit near the predicted
    fold): one CBC point halfway between the predicted fold and the Hopf point measured (an unstable orbit
    is there unless the prediction is off by half the bistable range), the amplitude solved at that
    parameter; then the trace from it up through the fold. Costs more points than starting next to the
    fold, none wasted where the branch below is traced too (the robustness map starts from them)."""
    cfg = service.cfg
    c = cfg.continuation
    K = corrector.harmonics
    lo, hi = cfg.parameter_range
    f = pred.fold
    V_t = float(np.clip(0.5 * (f.parameter + pred.hopf), lo, hi))
    A_t = pred.amplitude_at(0.5)
    anchor = Anchor(V_t, A_t, f.A0, f.omega, c.anchor_time, K)
    prob = Problem("amplitude", V_t, A_t, c.A1_step, f.A0, f.omega, anchor, (c.A1_min, 2.0 * f.A1), K,
                   offset=max(c.certificate_delta * A_t, c.certificate_delta_min), release=c.certificate_periods)
    pt = solve_point(service, prob, corrector, [], "fold tracking, ")
    if pt is None:
        return [], f"no unstable orbit at {cfg.parameter}={V_t:.5g}, halfway between the predicted fold and the Hopf point"
    progress(f"fold tracking: {cfg.parameter}={pt.parameter:.5g} A1={pt.A1:.5g} ({pt.evaluations} evaluations), "
             "halfway to the Hopf point")
    return _through_fold(service, [pt], pred, max_points, corrector, progress)


def _through_fold(service: EvaluationService, points: list[PointRecord], pred: Prediction, max_points: int,
                  corrector: Corrector, progress: Progress) -> tuple[list[PointRecord], str]:
    """The short pseudo-arclength trace from `points` (increasing amplitude) up through the fold."""
    c = service.cfg.continuation
    lo, hi = service.cfg.parameter_range
    A1_max = max(c.A1_max or 0.0, 1.5 * pred.fold.A1)
    new, why = trace(service, points, +1, c.A1_step, c.A1_min, A1_max, c.dV, c.anchor_time, corrector,
                     max_points=max_points, progress=progress, arclength=c.arclength, parameter_window=(lo, hi),
                     points_after_fold=0)
    points += new
    return points, ("" if why.startswith("0 points past the fold") else f"the short trace did not pass a fold: {why}")


def trace_down(service: EvaluationService, below_fold: list[PointRecord], corrector: Corrector,
               progress: Progress) -> tuple[list[PointRecord], str]:
    """The unstable branch from the points below the fold (decreasing amplitude) down to A1_min."""
    cfg = service.cfg
    c = cfg.continuation
    lo, hi = cfg.parameter_range
    new, why = trace(service, below_fold, -1, c.A1_step, c.A1_min, math.inf, c.dV, c.anchor_time, corrector,
                     max_points=c.max_points, progress=progress, arclength=c.arclength, parameter_window=(lo, hi))
    return new, why


@dataclass
class ChartRun:
    """What every slice of one chart run shares (the command's options and the chart's settings)."""

    cfg: RigConfig
    fmu: str
    folder: Path
    mode: str                  # the journals' mode: "new", "resume" or "overwrite"
    workers: int
    scheduler: str | None
    corrector_name: str
    progress: Progress

    @property
    def settings(self):
        return self.cfg.file.chart

    def corrector(self) -> Corrector:
        return make_corrector(self.corrector_name, self.cfg.continuation)


def _service(run: ChartRun, scfg: RigConfig, where: Path) -> tuple[EvaluationService, Journal]:
    stamp = {"rig": scfg.fingerprint()[:16], "fmu": fmu_fingerprint(run.fmu)["sha256"][:16],
             "corrector": run.corrector_name}
    journal = Journal(where / "journal.jsonl", run.mode, stamp)
    journal.drop_foreign()
    for line in journal.problems:
        run.progress(f"journal: {line}")
    try:
        service = EvaluationService(scfg, run.fmu, journal, workers=run.workers, scheduler=run.scheduler)
    except BaseException:
        journal.close()
        raise
    return service, journal


def _hopf_stage(run: ChartRun, service: EvaluationService, res: SliceResult, guess: float, omega: float,
                say: Progress) -> None:
    ch = run.settings
    t0 = time.perf_counter()
    c0 = service.cost.copy()
    hopf, why = hopf_point(service, guess, omega, ch.hopf_amplitude, ch.hopf_periods, ch.hopf_width,
                           ch.hopf_tolerance, say)
    res.cost["hopf"] = _stage(service.cost - c0, time.perf_counter() - t0)
    if hopf is None:
        res.error = f"Hopf point: {why}"
        return
    res.hopf = {"parameter": hopf.parameter, "omega": hopf.omega, "bracket": list(hopf.bracket),
                "rates": [list(r) for r in hopf.rates]}
    say(f"Hopf point {run.cfg.parameter}={hopf.parameter:.6g} (omega {hopf.omega:.4g} rad/s; "
        f"{hopf.evaluations} evaluations, {hopf.sim_time:.0f} s simulated)")


@dataclass
class OpenSlice:
    """A slice whose Hopf point and fold are known (all that the next slices of its chain need), its service
    and journal still open for the branch below the fold (the robustness map), which :func:`finish_slice`
    traces beside the next slices: so a chain waits for folds, not for branches."""

    result: SliceResult
    say: Progress
    service: EvaluationService | None = None
    journal: Journal | None = None
    below: list[PointRecord] = field(default_factory=list)  # the branch's points so far, by decreasing A1
    extend: bool = False                                    # trace it down to A1_min
    branch_file: tuple[Path, list[PointRecord]] | None = None  # (folder, points) of the slice's branch.json

    def close(self) -> None:
        if self.service is not None:
            self.service.close()
            self.journal.close()
            self.service = self.journal = None


def start_slice(run: ChartRun, value: float) -> OpenSlice:
    """The first slice: the whole trace of the rig file's settings there (as ``trace``), its fold from the
    branch, then its Hopf point searched around the branch's own approach to zero amplitude."""
    name = run.settings.parameter
    where = run.folder / _slice_name(name, value)
    say = lambda m: run.progress(f"[{name}={value:g}] {m}")  # noqa: E731
    scfg = slice_config(run.cfg, name, value)
    res = SliceResult(value, True)
    out = OpenSlice(res, say)
    t0 = time.perf_counter()
    try:
        meta = run_trace(scfg, run.fmu, where / "trace", resume=run.mode == "resume",
                         overwrite=run.mode == "overwrite", workers=run.workers, scheduler=run.scheduler,
                         corrector=run.corrector(), progress=say)
    except TraceFailed as e:
        res.error = f"trace: {e}"
        return out
    res.cost["trace"] = {"evaluations": meta["evaluations"], "sim_time": meta["sim_time"],
                         "wall_time": time.perf_counter() - t0}
    _, points = read_branch(where / "trace" / "branch.json")
    ordered = branch_order(points)
    fold = fold_of(ordered)
    if fold is None:
        res.error = "trace: the branch did not turn among its converged CBC points"
        return out
    below = unstable_part(ordered, fold)
    res.branch = res.shape = [_point_row(p) for p in below]
    low = sorted(below, key=lambda p: p.A1)
    guess = fit_hopf_end([p.A1 for p in low], [p.parameter for p in low]).parameter
    if not math.isfinite(guess):
        guess = low[0].parameter if low else fold.parameter
    out.service, out.journal = _service(run, scfg, where)
    # the Hopf search on a service (an account) of its own on the same journal: with workers it runs beside the
    # fold's confirmation (the chains wait for both), and its costs are its own however it ran
    hopf_service = EvaluationService(scfg, run.fmu, out.journal, workers=run.workers, scheduler=run.scheduler)
    hopf = SliceResult(value, True)
    omega = low[0].omega if low else fold.omega
    try:
        with ThreadPoolExecutor(1, thread_name_prefix="chart-hopf") as beside:
            searching = (beside.submit(_hopf_stage, run, hopf_service, hopf, guess, omega, say)
                         if run.workers > 1 or run.scheduler else None)
            t0, c0 = time.perf_counter(), out.service.cost.copy()
            fold, extra = confirmed_fold(out.service, ordered, fold, run.corrector(), say)
            res.fold = asdict(fold)
            if extra is not None:
                res.cost["fold"] = _stage(out.service.cost - c0, time.perf_counter() - t0)
                res.fold_points = [_point_row(extra)]
            say(f"fold {run.cfg.parameter}={fold.parameter:.6g} A1={fold.A1:.5g} ({fold.method})")
            if searching is None:
                _hopf_stage(run, hopf_service, hopf, guess, omega, say)
            else:
                searching.result()
        res.cost["hopf"], res.hopf, res.error = hopf.cost["hopf"], hopf.hopf, hopf.error
    except BaseException:
        out.close()
        raise
    finally:
        hopf_service.close()
    down = meta.get("stop_reasons", {}).get("down", "")
    # the trace's descent ended at its [openloop] window: the map needs the branch down to A1_min
    out.below = below
    out.extend = res.ok and run.settings.robustness and len(below) >= 2 and " left [" in down
    return out


def tracked_slice(run: ChartRun, value: float, before: list[SliceResult]) -> OpenSlice:
    """A slice from the slices before it: Hopf point and tracked fold (the branch below it: finish_slice)."""
    name = run.settings.parameter
    where = run.folder / _slice_name(name, value)
    say = lambda m: run.progress(f"[{name}={value:g}] {m}")  # noqa: E731
    res = SliceResult(value, False)
    out = OpenSlice(res, say)
    pred = predict(before, value)
    if pred is None:
        res.error = "not attempted: no slice before it along its chain has a Hopf point and a fold"
        return out
    scfg = slice_config(run.cfg, name, value)
    service, journal = out.service, out.journal = _service(run, scfg, where)
    corrector = run.corrector()
    try:
        _hopf_stage(run, service, res, pred.hopf, pred.hopf_omega, say)
        if res.hopf is None:
            out.close()
            return out
        pred = pred.moved_to(res.hopf["parameter"], res.hopf["omega"])  # from the Hopf point measured now
        say(f"predicted fold {run.cfg.parameter}={pred.fold.parameter:.5g} A1={pred.fold.A1:.5g}")
        t0, c0 = time.perf_counter(), service.cost.copy()
        max_points = run.settings.fold_points
        if pred.slices >= 2:
            points, why = track_fold(service, pred, run.settings.fold_offsets, max_points, corrector, say)
        else:
            points, why = [], "predicted from one slice"
        if why:  # a rough prediction: from the middle of the bistable range instead
            say(f"fold tracking from the middle of the bistable range ({why})")
            points, why = track_fold_from_middle(service, pred, scfg.continuation.max_points, corrector, say)
        res.cost["fold"] = _stage(service.cost - c0, time.perf_counter() - t0)
        res.fold_points = [_point_row(p) for p in points]
        fold = fold_of(points) if not why else None
        if fold is None:
            res.error = f"fold: {why or 'the branch did not turn among its converged CBC points'}"
            out.close()
            return out
        fold, extra = confirmed_fold(service, points, fold, corrector, say)
        res.cost["fold"] = _stage(service.cost - c0, time.perf_counter() - t0)
        if extra is not None:
            res.fold_points.append(_point_row(extra))
        res.fold = asdict(fold)
        say(f"fold {run.cfg.parameter}={fold.parameter:.6g} A1={fold.A1:.5g} ({fold.method}; "
            f"{res.cost['fold']['evaluations']} evaluations)")
    except BaseException:
        out.close()
        raise
    out.below = unstable_part(points, fold)  # (of the fold tracking's own points: in `points` already)
    res.branch = [_point_row(p) for p in out.below]
    out.extend = run.settings.robustness and len(out.below) >= 2
    out.branch_file = (where, points)
    return out


def finish_slice(run: ChartRun, s: OpenSlice) -> SliceResult:
    """The branch of an open slice traced down from its fold (where the chart asks for it), its branch.json
    written, its journal closed, and the log line that ends the slice."""
    res = s.result
    try:
        new: list[PointRecord] = []
        if s.service is not None and s.extend:
            t0, c0 = time.perf_counter(), s.service.cost.copy()
            s.service.background = True  # (beside the chains: on the workers they leave idle)
            new, why = trace_down(s.service, s.below, run.corrector(), s.say)
            res.cost["branch"] = _stage(s.service.cost - c0, time.perf_counter() - t0)
            s.say(f"branch down: {why}")
            res.branch = [_point_row(p) for p in s.below + new]
        if s.branch_file is not None:
            where, points = s.branch_file
            write_branch(points + new, where, "branch", {"slice": {run.settings.parameter: res.value},
                                                         "hopf": res.hopf, "fold": res.fold})
    finally:
        s.close()
    slice_finished(run, res)
    return res


def slice_finished(run: ChartRun, res: SliceResult) -> None:
    """The log line that ends a slice (the live display counts slices by it)."""
    name, P = run.settings.parameter, run.cfg.parameter
    what = (f"Hopf {P}={res.hopf['parameter']:.6g}, fold {P}={res.fold['parameter']:.6g} A1={res.fold['A1']:.4g}, "
            f"{len(res.branch)} branch points" if res.ok else f"failed: {res.error}")
    run.progress(f"slice {name}={res.value:g} finished: {what}")


def run_chain(run: ChartRun, first: SliceResult, values: list[float],
              then: Callable[[OpenSlice], None]) -> None:
    """Slices one after the other away from the first one, each predicted from the ones before it; each
    slice handed to `then` (which finishes it, now or beside the next slices) once its fold is known."""
    done = [first]
    for v in values:
        s = tracked_slice(run, v, done)
        if s.result.ok:
            done.append(s.result)
        then(s)


# ---- the independent linear check ----------------------------------------------------------------------
def _run_low_priority(args: list[str], cwd: Path) -> object:
    """A command at the lowest CPU priority: its JSON output, or why there is none (a string)."""
    try:
        p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    except OSError as e:  # no such program, not executable
        return f"{args[0]}: {e.strerror or e}"
    try:  # (not preexec_fn: it is unsafe beside the chart's threads)
        os.setpriority(os.PRIO_PROCESS, p.pid, 19)
    except (AttributeError, OSError):  # no such call here (Windows), or the child has already ended
        pass
    so, se = p.communicate()
    if p.returncode != 0:
        return f"exit {p.returncode}: {se.strip()[-300:]}"
    try:
        return json.loads(so)
    except json.JSONDecodeError as e:
        return f"not JSON ({e})"


def linear_checks(cfg: RigConfig, values: list[float]) -> dict[float, dict | str]:
    """The rig's `[chart] critical_command`: with `{values}` once for all slices (the values joined by commas;
    it prints a JSON list, one object per value, in order), else once per slice with `{value}` replaced;
    one run after the other at the lowest CPU priority (the chart's evaluations go first; the checks use
    the moments they leave a core idle): value -> its JSON, or why it failed. Empty without a command."""
    cmd = cfg.file.chart.critical_command
    if not cmd:
        return {}
    base = Path(cfg.source).parent
    if any("{values}" in a for a in cmd):
        joined = ",".join(repr(float(v)) for v in values)
        got = _run_low_priority([expand_placeholders(a.replace("{values}", joined), base) for a in cmd], base)
        if isinstance(got, list) and len(got) == len(values) and all(isinstance(d, dict) for d in got):
            return dict(zip(values, got))
        why = got if isinstance(got, str) else f"expected a JSON list of {len(values)} objects (one per value)"
        return {v: why for v in values}
    return {v: _run_low_priority([expand_placeholders(a.replace("{value}", repr(float(v))), base) for a in cmd], base)
            for v in values}


# ---- the chart ---------------------------------------------------------------------------------------
def chart(rig_path: str | Path, out: str | Path = "results", quick: bool = False, resume: bool = False,
          overwrite: bool = False, workers: int = 2, scheduler: str | None = None, fmu: str | Path | None = None,
          progress: Progress = stderr_progress) -> dict:
    """Make the chart of the rig file's ``[chart]`` section into ``out`` (chart.json, chart.csv, chart.png,
    chart.md; the slices' journals and branches in ``out/chart/``), with the rig file's FMU or `fmu`. Raises
    ChartFailed (after writing the chart, status ``partial``) when a slice failed."""
    t_start = time.perf_counter()
    cfg = RigConfig.from_toml(rig_path)
    ch = cfg.file.chart
    if ch is None:
        raise RigError([f"{rig_path}: no [chart] section (chart needs one)"])
    if resume and overwrite:
        raise UsageProblems(["--resume and --overwrite exclude each other"])
    values = list(ch.quick_values or ch.values) if quick else list(ch.values)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageProblems([f"--out {out}: is a file, expected a folder"])
    out.mkdir(parents=True, exist_ok=True)
    if fmu is not None:  # another build of the plant (--fmu): as given, never rebuilt
        fmu = str(Path(fmu).resolve())
        cfg.fmu = fmu
    elif cfg.study is not None:
        fmu = str(ensure_fmu(cfg, progress))
    elif cfg.fmu:
        fmu = cfg.fmu
    else:
        raise RigError([f"{rig_path}: no [fmu] path (give it there, or --fmu)"])
    if not Path(fmu).is_file():
        from .rig_file import FMUProblems

        raise FMUProblems([f"FMU {fmu}: " + ("is a folder, expected an .fmu file" if Path(fmu).is_dir() else "not found")])
    # the slices' rig settings are checked against the FMU before any work (a second parameter the FMU
    # does not have, or cannot take as a start value, is refused by name here)
    from .fmu import PlantFMU
    from .rig import check_rig

    desc = PlantFMU(fmu, instance_name="chart-check")
    try:
        var = desc.variables.get(ch.parameter)
        problems = []
        if var is not None and var.causality not in ("parameter", "structuralParameter"):
            problems.append(f"[chart] parameter={ch.parameter!r}: causality is '{var.causality}', expected parameter "
                            "(the second parameter is a parameter of the plant, set before initialisation)")
        for v in values:  # every slice's start values against the FMU (its declared range among them)
            problems += [f"[chart] values: {ch.parameter}={v:g}: {p}"
                         for p in check_rig(slice_config(cfg, ch.parameter, v), desc)]
    finally:
        desc.close()
    if problems:
        raise RigError(list(dict.fromkeys(problems)))
    mode = "resume" if resume else ("overwrite" if overwrite else "new")
    corrector = cfg.continuation.corrector
    run = ChartRun(cfg, fmu, out / "chart", mode, workers, scheduler, corrector, progress)
    if scheduler is None:
        start_workers(slice_config(cfg, ch.parameter, ch.start_value), fmu, workers)
    linear: dict = {}
    lin_thread = Thread(target=lambda: linear.update(linear_checks(cfg, values)), daemon=True)
    lin_thread.start()
    progress(f"chart: {len(values)} slices of {ch.parameter} in [{values[0]:g}, {values[-1]:g}], first at "
             f"{ch.start_value:g}")
    first = start_slice(run, ch.start_value)
    below = sorted((v for v in values if v < ch.start_value), reverse=True)
    above = sorted(v for v in values if v > ch.start_value)
    if workers > 1 or scheduler:
        # the two chains at once; each slice's branch below its fold beside them, as background work that
        # takes only workers the chains leave idle (the folds are what the next slices wait for)
        with ThreadPoolExecutor(len(values), thread_name_prefix="chart-branch") as branches, \
                ThreadPoolExecutor(2, thread_name_prefix="chart-chain") as pool:
            finishing = [branches.submit(finish_slice, run, first)]
            then = lambda s: finishing.append(branches.submit(finish_slice, run, s))  # noqa: E731
            for f in [pool.submit(run_chain, run, first.result, vs, then) for vs in (below, above)]:
                f.result()
            results = [f.result() for f in finishing]
    else:
        results = [finish_slice(run, first)]
        for vs in (below, above):
            run_chain(run, first.result, vs, lambda s: results.append(finish_slice(run, s)))
    results.sort(key=lambda s: s.value)
    lin_thread.join()
    for s in results:
        lv = linear.get(s.value)
        s.linear = lv if isinstance(lv, dict) else ({"error": lv} if lv else None)
        if isinstance(lv, str) or (isinstance(lv, dict) and "V_cr" not in lv):
            progress(f"warning: [chart] critical_command at {ch.parameter}={s.value:g} gave no V_cr "
                     f"(the independent check is missing): {lv if isinstance(lv, str) else sorted(lv)}")
    doc = chart_document(cfg, results, quick, time.perf_counter() - t_start)
    write_chart(out, cfg, doc)
    progress(f"chart written to {out / 'chart.json'} ({doc['status']}) in {doc['wall_time']:.0f} s")
    if doc["status"] != "ok":
        failed = [f"{ch.parameter}={s['value']:g}: {s['error']}" for s in doc["slices"] if s["error"]]
        raise ChartFailed(f"{len(failed)} of {len(results)} slices failed (the chart is written, status partial): "
                          + "; ".join(failed))
    return doc


def chart_document(cfg: RigConfig, results: list[SliceResult], quick: bool, wall: float) -> dict:
    ch = cfg.file.chart
    slices = [asdict(s) for s in results]
    for s in slices:
        del s["shape"]
        lin, hopf = s["linear"], s["hopf"]
        if lin and "V_cr" in lin and hopf:
            s["hopf_minus_linear"] = hopf["parameter"] - lin["V_cr"]
            if lin["V_cr"] != 0:
                s["hopf_vs_linear"] = hopf["parameter"] / lin["V_cr"] - 1.0
    cost = {}
    for stage in ("trace", "hopf", "fold", "branch"):
        c = [s["cost"][stage] for s in slices if stage in s["cost"]]
        if c:
            cost[stage] = {"slices": len(c), **{k: float(np.mean([x[k] for x in c])) for k in c[0]}}
    return {"status": "ok" if all(s.ok for s in results) else "partial", "parameter": cfg.parameter,
            "second_parameter": ch.parameter, "start_value": ch.start_value, "quick": quick,
            "corrector": cfg.continuation.corrector, "settings": ch.model_dump(mode="json"),
            "cost_per_slice": cost, "wall_time": wall, "slices": slices}


CSV_COLUMNS = ("value", "start", "hopf_parameter", "hopf_omega", "linear_parameter", "hopf_vs_linear", "fold_parameter",
               "fold_A1", "branch_points", "lowest_A1", "evaluations", "sim_time", "error")


def _csv(doc: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    nan = math.nan
    for s in doc["slices"]:
        h, f, lin = s["hopf"] or {}, s["fold"] or {}, s["linear"] or {}
        w.writerow([s["value"], s["start"], h.get("parameter", nan), h.get("omega", nan), lin.get("V_cr", nan),
                    s.get("hopf_vs_linear", nan), f.get("parameter", nan), f.get("A1", nan), len(s["branch"]),
                    min((b["A1"] for b in s["branch"]), default=nan),
                    sum(c["evaluations"] for c in s["cost"].values()), sum(c["sim_time"] for c in s["cost"].values()),
                    s["error"] or ""])
    return buf.getvalue()


def amplitude_grid(doc: dict, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The unstable cycle's amplitude over the bistable region: per slice with a branch, A1 at n
    parameters from its fold (position 0) to its Hopf point (position 1, amplitude 0), interpolated along
    its branch: (parameter, second parameter, A1) arrays of shape (slices, n), or None."""
    rows = []
    for s in doc["slices"]:
        h, f, b = s["hopf"], s["fold"], s["branch"]
        if not (h and f and len(b) >= 2 and (s["start"] or "branch" in s["cost"])):  # a traced branch only
            continue
        pts = sorted([(f["parameter"], f["A1"])] + [(x["parameter"], x["A1"]) for x in b] + [(h["parameter"], 0.0)])
        V = np.linspace(f["parameter"], h["parameter"], n)
        rows.append((V, np.full(n, s["value"]), np.interp(V, [p for p, _ in pts], [a for _, a in pts])))
    if len(rows) < 2:
        return None
    return tuple(np.array([r[i] for r in rows]) for i in range(3))  # type: ignore[return-value]


def chart_figure(doc: dict, path: Path, scale: float, unit: str) -> None:
    from .plots import pyplot

    plt = pyplot()
    P, Q = doc["parameter"], doc["second_parameter"]
    sl = doc["slices"]
    fig, ax = plt.subplots(figsize=(8.5, 6))
    hq = [(s["value"], s["hopf"]["parameter"]) for s in sl if s["hopf"]]
    fq = [(s["value"], s["fold"]["parameter"]) for s in sl if s["fold"]]
    both = [(s["value"], s["fold"]["parameter"], s["hopf"]["parameter"]) for s in sl if s["fold"] and s["hopf"]]
    if both:
        q, lo, hi = map(np.array, zip(*both))
        ax.fill_betweenx(q, lo, hi, color="0.88", label="bistable (stable rest state and stable cycle)")
    grid = amplitude_grid(doc)
    if grid is not None:
        V, Qg, A = grid
        cs = ax.contourf(V, Qg, scale * A, levels=12, cmap="viridis", alpha=0.85)
        fig.colorbar(cs, ax=ax, label="unstable cycle amplitude A1" + (f" [{unit}]" if unit else "")
                     + " (the tolerable disturbance)")
        ax.contour(V, Qg, scale * A, levels=cs.levels, colors="k", linewidths=0.3)
    if hq:
        ax.plot([v for _, v in hq], [q for q, _ in hq], "r-o", ms=5, mfc="none", label="Hopf point (CBC: small releases)")
    if fq:
        ax.plot([v for _, v in fq], [q for q, _ in fq], "b-s", ms=4, label="fold of cycles (CBC)")
    lin = [(s["value"], s["linear"]["V_cr"]) for s in sl if s["linear"] and "V_cr" in s["linear"]]
    if lin:
        ax.plot([v for _, v in lin], [q for q, _ in lin], "k+", ms=9, label="linear critical value (plant's own)")
    if both:  # what each region of the plane is
        ax.text(0.02, 0.5, "rest state stable,\nno cycle", transform=ax.transAxes, fontsize=8, va="center")
        ax.text(0.99, 0.5, "rest state\nunstable", transform=ax.transAxes, fontsize=8, va="center", ha="right")
    st = [s for s in sl if s["start"] and s["fold"]]
    for s in st:
        ax.axhline(s["value"], color="0.5", ls=":", lw=0.8)
    for i, s in enumerate(x for x in sl if x["error"]):
        ax.axhline(s["value"], color="r", ls="--", lw=0.8, label="slice failed (chart.json says why)" if i == 0 else None)
    xs = [v for _, v in hq + fq]
    if xs:  # room beyond the Hopf curve, where the rest state is unstable
        lo, hi = min(xs), max(xs)
        ax.set_xlim(lo - 0.05 * (hi - lo), hi + 0.12 * (hi - lo))
    ax.set_xlabel(P)
    ax.set_ylabel(Q)
    ax.set_title(f"stability chart in ({P}, {Q}) by control-based continuation", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    tmp.replace(path)


def chart_markdown(doc: dict, scale: float, unit: str) -> str:
    P, Q = doc["parameter"], doc["second_parameter"]
    f = lambda x, d=5: "n/a" if x is None or not math.isfinite(x) else f"{x:.{d}g}"  # noqa: E731
    lines = ["## Stability chart (`cbc-master chart`)", "",
             f"Slices of `{Q}`; in each, the Hopf point of the rest state (where small released oscillations neither "
             f"grow nor decay), the fold of cycles (tracked from the slices before it; the slice {Q} = "
             f"{doc['start_value']:g} traced in full) and the unstable branch below the fold. Status: "
             f"**{doc['status']}**, wall time {doc['wall_time']:.0f} s. Figure: `chart.png`; data: `chart.json`, "
             "`chart.csv`.", "",
             f"| {Q} | Hopf {P} | linear {P}_cr | Hopf vs linear | fold {P} | fold A1 | lowest A1 of the branch | "
             "evaluations | simulated s | note |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in doc["slices"]:
        h, fo, lin = s["hopf"] or {}, s["fold"] or {}, s["linear"] or {}
        ev = sum(c["evaluations"] for c in s["cost"].values())
        sim = sum(c["sim_time"] for c in s["cost"].values())
        low = min((b["A1"] for b in s["branch"]), default=math.nan)
        rel = s.get("hopf_vs_linear")
        if rel is None and s.get("hopf_minus_linear") is not None:  # (a linear value of zero)
            rel_text = f"{s['hopf_minus_linear']:+.3g}"
        else:
            rel_text = "n/a" if rel is None else f"{100 * rel:+.3f} %"
        lines.append(f"| {s['value']:g}{' (full trace)' if s['start'] else ''} | {f(h.get('parameter'), 6)} | "
                     f"{f(lin.get('V_cr'), 6)} | {rel_text} | "
                     f"{f(fo.get('parameter'), 6)} | {f(scale * fo['A1'], 4) if fo else 'n/a'} {unit} | "
                     f"{f(scale * low, 3)} {unit} | {ev} | {sim:.0f} | "
                     + (f"failed: {s['error']}".replace("|", "/") if s["error"] else "") + " |")
    c = doc["cost_per_slice"]
    lines += ["", "Cost per slice (mean): " + "; ".join(
        f"{k} {v['evaluations']:.1f} evaluations, {v['sim_time']:.0f} s simulated ({v['slices']} slices)"
        for k, v in c.items()) + "."]
    return "\n".join(lines) + "\n"


def write_chart(out: Path, cfg: RigConfig, doc: dict) -> None:
    """chart.json, chart.csv, chart.md and chart.png into `out`; the chart section of an existing
    report.md (reproduce's) replaced by the new one."""
    st = cfg.study
    scale, unit = (st.angle_scale, st.angle_unit) if st else (cfg.continuation.plot.scale, cfg.continuation.plot.unit)
    write_atomic(out / "chart.json", json.dumps(doc, indent=1, default=float, allow_nan=True))
    write_atomic(out / "chart.csv", _csv(doc))
    md = chart_markdown(doc, scale, unit)
    write_atomic(out / "chart.md", md)
    chart_figure(doc, out / "chart.png", scale, unit)
    update_report(out)  # the chart section of an existing report.md (reproduce's) replaced by this one
