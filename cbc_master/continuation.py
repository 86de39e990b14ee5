"""Branches: the stable branch by open-loop sweeps, the unstable one by CBC (seed Sects. 3.2, 4.1).

Three entry points, as in COCO: ``open_loop_sweep`` (stable orbits, like turning the belt speed
of a rig up and down), ``enter_unstable_branch`` (from a stable orbit at fixed parameter, lower the
target amplitude until the orbit is the unstable one) and ``trace`` (step the target amplitude
and solve for the parameter, with a secant predictor). All of them see the plant only through
the evaluation service.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .correctors import Corrector, Problem, make_corrector
from .rig_file import DEFAULT_CORRECTOR
from .evaluation import Anchor, EvalRequest, EvalResult
from .records import PointRecord, make_point
from .service import Cost, EvaluationService

Progress = Callable[[str], None]


def _quiet(msg: str) -> None:
    pass


@dataclass
class SweepResult:
    points: list[PointRecord]
    lost_between: list[tuple[float, float]] = field(default_factory=list)  # (alive, gone) parameter pairs
    failure: str | None = None  # why there is no stable orbit at all (the kick's own evaluation)


def _stable_point(p: float, res: EvalResult, dc: Cost) -> PointRecord:
    return make_point("stable-openloop", "open-loop run", p, math.nan, res, dc.evaluations, dc.sim_time,
                      dc.wall_time, stability="stable", method="open-loop run settled on it")


def _snapshot(rig, old=None):
    """FMU state of a live cycle (None without snapshot support); frees the one it replaces."""
    if old is not None:
        rig.free(old)
    return rig.snapshot() if rig.supports_snapshots else None


def open_loop_sweep(service: EvaluationService, start: float, step: float, down_to: float, up_to: float,
                    alive: float, bisect: int = 3, progress: Progress = _quiet) -> SweepResult:
    """Stable orbits from a large kick at `start`, then running on while stepping the parameter
    down and up; where the amplitude falls below `alive`, or does not settle (the slow passage
    past a fold), the cycle has disappeared, and the bracket is narrowed by bisection from a
    snapshot of the last live state (when supported). Each direction starts from the orbit at
    `start` (restored from its snapshot, or kicked again without snapshot support)."""
    cfg = service.cfg
    gate = cfg.openloop.gate
    rig = service.rig
    kick = EvalRequest(start, 0.0, 0.0, 1.0, control=False, kick=True, start="continue", gate=gate)
    c0 = service.cost.copy()
    res = service.evaluate([kick])[0]
    points: list[PointRecord] = []
    lost = []
    if not (res.settled and res.A1 > alive):
        why = (f"no stable cycle at {cfg.parameter}={start:.6g} from the kick: A1={res.A1:.3g} "
               f"(alive above {alive:g}), settled={res.settled}" + (f"; {res.error}" if res.error else ""))
        progress(f"open loop: {why}")
        return SweepResult(points, lost, failure=why)
    points.append(_stable_point(start, res, service.cost - c0))
    progress(f"open loop {cfg.parameter}={start:.4g}: A1={res.A1:.5g} peak={res.peak:.5g} omega={res.omega:.4g}")
    at_start = _snapshot(rig)
    for direction, limit in ((-1, down_to), (+1, up_to)):
        if direction > 0:
            if at_start is not None:
                rig.restore(at_start)
            else:
                service.evaluate([kick])
        p = start + direction * step
        last_alive = (start, _snapshot(rig))
        while (p - limit) * direction <= 1e-12:
            c0 = service.cost.copy()
            res = service.evaluate([EvalRequest(p, 0.0, 0.0, 1.0, control=False, start="continue", gate=gate)])[0]
            if not (res.settled and res.A1 > alive):  # a slow drift past a fold is not a cycle
                progress(f"open loop {cfg.parameter}={p:.4g}: cycle gone (A1={res.A1:.3g}, settled={res.settled})")
                lost.append(_bisect(service, last_alive, p, alive, gate, bisect, points, progress))
                break
            points.append(_stable_point(p, res, service.cost - c0))
            progress(f"open loop {cfg.parameter}={p:.4g}: A1={res.A1:.5g} peak={res.peak:.5g} "
                     f"omega={res.omega:.4g} settled={res.settled}")
            last_alive = (p, _snapshot(rig, last_alive[1]))
            p += direction * step
        else:  # reached the limit with the cycle alive: the last snapshot is not needed
            if last_alive[1] is not None:
                rig.free(last_alive[1])
    if at_start is not None:
        rig.free(at_start)
    points.sort(key=lambda q: q.parameter)
    return SweepResult(points, lost)


def _bisect(service, last_alive, p_gone, alive, gate, n, points, progress) -> tuple[float, float]:
    rig = service.rig
    p_ok, state = last_alive
    if state is None:
        return (p_ok, p_gone)
    for _ in range(n):
        mid = 0.5 * (p_ok + p_gone)
        rig.restore(state)
        c0 = service.cost.copy()
        res = service.evaluate([EvalRequest(mid, 0.0, 0.0, 1.0, control=False, start="continue", gate=gate)])[0]
        if res.settled and res.A1 > alive:
            points.append(_stable_point(mid, res, service.cost - c0))
            p_ok, state = mid, _snapshot(rig, state)
        else:
            p_gone = mid
        progress(f"open loop bisection: cycle alive at {p_ok:.5g}, gone at {p_gone:.5g}")
    rig.free(state)
    return (p_ok, p_gone)


@dataclass
class Certificate:
    """The accepted point's own evaluation and releases from just below and just above it."""

    point: EvalResult
    below: EvalResult
    above: EvalResult
    delta: float
    min_rate: float = 0.0


def certify(service: EvaluationService, parameter: float, A1: float, A0: float, omega: float,
            anchor: Anchor | None, release_periods: float, keep_series: bool = False,
            harmonics: int = 0) -> Certificate:
    """Evaluate the accepted point and release the plant from both sides of it (one batch)."""
    c = service.cfg.continuation
    delta = max(c.certificate_delta * A1, c.certificate_delta_min)
    release_periods = c.certificate_periods
    reqs = [EvalRequest(parameter, a, A0, omega, anchor=anchor, release=release_periods, keep_series=k,
                        harmonics=harmonics)
            for a, k in ((A1, keep_series), (max(A1 - delta, 0.0), False), (A1 + delta, False))]
    main, below, above = service.evaluate(reqs)
    return Certificate(main, below, above, delta, c.certificate_min_rate)


def _point(cert: Certificate, corrector: str, parameter: float, A1t: float, dc: Cost, note: str) -> PointRecord:
    return make_point("cbc", corrector, parameter, A1t, cert.point, dc.evaluations, dc.sim_time, dc.wall_time,
                      note=note, below=cert.below, above=cert.above, delta=cert.delta, min_rate=cert.min_rate)


def enter_unstable_branch(service: EvaluationService, stable: PointRecord, walk_step: float, half_width: float,
                          anchor_time: float, corrector: Corrector | None = None, release_periods: float = 6.0,
                          A1_floor: float = 1e-3, progress: Progress = _quiet) -> PointRecord | None:
    """At the stable orbit's parameter, lower the target amplitude until Phi changes sign, then
    solve for the unstable orbit's target amplitude (seed Sect. 4.1)."""
    corrector = corrector or make_corrector(DEFAULT_CORRECTOR)
    p = stable.parameter
    K = corrector.harmonics
    anchor = Anchor(p, stable.A1, stable.A0, stable.omega, anchor_time, K)
    c0 = service.cost.copy()
    A_hi = stable.A1
    A = stable.A1 - walk_step
    bracket = None
    while A > A1_floor:
        r = service.evaluate([EvalRequest(p, A, stable.A0, stable.omega, anchor=anchor, harmonics=K)])[0]
        if r.settled:
            phi = corrector.phi(A, r)
            progress(f"entering unstable branch: A1_target={A:.5g} Phi={phi:+.3g}")
            if phi > 0:
                bracket = (A, A_hi)
                break
            A_hi = A
        A -= walk_step
    if bracket is None:
        return None
    prob = Problem("amplitude", p, 0.5 * sum(bracket), max(half_width, 0.5 * (bracket[1] - bracket[0])),
                   stable.A0, stable.omega, anchor, (A1_floor, stable.A1), K)
    sol = corrector.solve(service, prob)
    if sol is None:
        return None
    cert = certify(service, p, sol.value, stable.A0, stable.omega, anchor, release_periods, harmonics=K)
    return _point(cert, corrector.name, p, sol.value, service.cost - c0, "branch start from the stable orbit")


def _line_problem(a: PointRecord, b: PointRecord, ds: float, sp: float, sA: float, anchor: Anchor,
                  K: int) -> Problem:
    """Pseudo-arclength: predict along the secant of the last two points (in scaled (parameter,
    amplitude) coordinates) and correct on the line through the prediction orthogonal to it."""
    tp, tA = (b.parameter - a.parameter) / sp, (b.A1_target - a.A1_target) / sA
    norm = math.hypot(tp, tA)
    tp, tA = tp / norm, tA / norm
    return Problem("line", b.parameter + ds * tp * sp, b.A1_target + ds * tA * sA, 0.5 * ds, b.A0, b.omega, anchor,
                   (-2.0 * ds, 2.0 * ds), K, direction=(-tA * sp, tp * sA))


def trace(service: EvaluationService, start: list[PointRecord], direction: int, A1_step: float, A1_min: float,
          A1_max: float, half_width: float, anchor_time: float, corrector: Corrector | None = None,
          release_periods: float = 6.0, max_points: int = 60, on_point: Callable[[PointRecord], None] | None = None,
          progress: Progress = _quiet, arclength: bool = True,
          parameter_window: tuple[float, float] | None = None,
          points_after_fold: int = 10**9) -> tuple[list[PointRecord], str]:
    """Continue the branch from the start point(s).

    The first step (or every step with ``arclength=False``, the seed's Sect. 3.2) fixes the target
    amplitude A1 + direction*A1_step and solves for the parameter with a secant predictor. Later
    steps are pseudo-arclength steps in (parameter, amplitude), scaled by (half_width, A1_step),
    which pass folds in either coordinate; a failed step is retried at half length twice, then,
    at a corner, as a step of the parameter back the way it came with the amplitude unknown. The
    trace stops `points_after_fold` points after the parameter has turned.
    Returns the new points and why the trace stopped.
    """
    corrector = corrector or make_corrector(DEFAULT_CORRECTOR)
    K = corrector.harmonics
    pts = list(start)
    new: list[PointRecord] = []
    lo, hi = service.cfg.parameter_range
    win_lo, win_hi = parameter_window or (lo, hi)
    reason = "max_points reached"
    ds = 1.0
    after_fold = 0
    while len(new) < max_points:
        last = pts[-1]
        anchor = Anchor(last.parameter, last.A1_target, last.A0, last.omega, anchor_time, K)
        if arclength and len(pts) >= 2:
            prob = _line_problem(pts[-2], pts[-1], ds, half_width, A1_step, anchor, K)
        else:
            A1t = last.A1_target + direction * A1_step
            if len(pts) >= 2 and pts[-1].A1_target != pts[-2].A1_target:
                a, b = pts[-2], pts[-1]
                centre = b.parameter + (b.parameter - a.parameter) / (b.A1_target - a.A1_target) * (A1t - b.A1_target)
            else:
                centre = last.parameter
            prob = Problem("parameter", float(np.clip(centre, lo, hi)), A1t, half_width, last.A0, last.omega,
                           anchor, (lo, hi), K)
        p_pred, A_pred = prob.at(prob.centre)
        if A_pred < A1_min or A_pred > A1_max:
            reason = f"target amplitude limit reached ({A_pred:.4g})"
            break
        if not win_lo <= p_pred <= win_hi:
            reason = f"{service.cfg.parameter} left [{win_lo:.4g}, {win_hi:.4g}] ({p_pred:.4g})"
            break
        c0 = service.cost.copy()
        sol = corrector.solve(service, prob)
        if sol is None and prob.unknown == "line" and ds > 0.3:
            ds *= 0.5
            progress(f"no root at step length {2 * ds:.3g}; retrying at {ds:.3g}")
            continue
        if sol is None and prob.unknown == "line":
            # a corner (the branch turns in both coordinates at a sharp fold): step the parameter
            # away from the fold (back the way it came, unless it has turned already) and solve
            # for the amplitude there
            back = math.copysign(1.0, pts[-1].parameter - pts[-2].parameter) * (1 if after_fold else -1)
            prob = Problem("amplitude", float(np.clip(last.parameter + back * half_width, lo, hi)), last.A1_target,
                           A1_step, last.A0, last.omega, anchor, (A1_min, A1_max), K)
            progress(f"turning point: solving for the amplitude at {service.cfg.parameter}={prob.parameter:.5g}")
            sol = corrector.solve(service, prob)
        if sol is None:
            reason = f"no root near {service.cfg.parameter}={p_pred:.5g}, A1_target={A_pred:.5g}"
            break
        p_new, A1t = prob.at(sol.value)
        cert = certify(service, p_new, A1t, last.A0, last.omega, anchor, release_periods, harmonics=K)
        dc = service.cost - c0
        pt = _point(cert, corrector.name, p_new, A1t, dc, sol.note)
        progress(f"CBC point {service.cfg.parameter}={pt.parameter:.5g} A1_target={A1t:.5g} A1={pt.A1:.5g} "
                 f"{pt.stability} ({dc.evaluations} evaluations, {dc.sim_time:.0f} s simulated)"
                 + (f"; {sol.note}" if "fallback" in sol.note else ""))
        if len(pts) >= 2 and (pt.parameter - pts[-1].parameter) * (pts[-1].parameter - pts[-2].parameter) < 0:
            progress(f"the parameter turned: fold near {service.cfg.parameter}={pts[-1].parameter:.5g}")
            after_fold = max(after_fold, 1)
        elif after_fold:
            after_fold += 1
        pts.append(pt)
        new.append(pt)
        ds = min(1.0, ds * 1.5)
        if on_point:
            on_point(pt)
        if after_fold > points_after_fold:
            reason = f"{points_after_fold} points past the fold"
            break
    return new, reason


__all__ = ["SweepResult", "Certificate", "open_loop_sweep", "enter_unstable_branch", "trace", "certify"]
