"""Branches: the stable branch by open-loop sweeps, the unstable one by CBC (seed Sects. 3.2, 4.1).

Three entry points, as in COCO: ``open_loop_sweep`` (stable orbits, like turning the belt speed
of a rig up and down), ``enter_unstable_branch`` (from a stable orbit at fixed parameter, lower the
target amplitude until the orbit is the unstable one) and ``trace`` (step the target amplitude
and solve for the parameter, with a secant predictor). All of them see the plant only through
the evaluation service.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .correctors import BracketCorrector, Corrector, Problem, make_corrector
from .rig_file import DEFAULT_CORRECTOR
from .evaluation import Anchor, EvalRequest, EvalResult
from .records import (NO_DEPARTURE, Departure, PointRecord, departure, interpolate_result, make_point, settling,
                      stability_from_departures)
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


@dataclass(frozen=True)
class SweepChain:
    """One chain of the open-loop sweep: a kick at `kick_at`, then running on while the parameter
    steps by `step` in `direction` as far as `until`. A chain depends on nothing before it, so
    chains run at once on separate instances and give the same points wherever they run."""

    kick_at: float
    direction: int
    until: float
    record_kick: bool = True   # the kicked orbit is a point of this chain (not for a second chain from start)


def sweep_chains(start: float, step: float, down_to: float, up_to: float,
                 kicks: tuple[float, ...] = ()) -> list[SweepChain]:
    """Down from `start` and up from `start`, each started again by a kick at every one of `kicks`
    on its side (put on the sweep's grid start + k step), each chain ending a step before the next
    one starts. Why: chains are the sweep's unit of parallel work; shorter ones keep both workers
    busy to the end. The down chains come first (the one from `start` is the sweep's own kick)."""
    grid = {start + round((k - start) / step) * step for k in kicks}
    downs = [start, *sorted((k for k in grid if down_to - 1e-12 <= k < start), reverse=True)]
    ups = [start, *sorted(k for k in grid if start < k <= up_to + 1e-12)]
    chains = [SweepChain(k, -1, downs[i + 1] + 0.5 * step if i + 1 < len(downs) else down_to)
              for i, k in enumerate(downs)]
    for i, k in enumerate(ups):
        until = ups[i + 1] - 0.5 * step if i + 1 < len(ups) else up_to
        chains.append(SweepChain(k, +1, until, record_kick=i > 0))
    return chains


def _kick_request(p: float, gate) -> EvalRequest:
    """The rig's kick at `p`, open loop: a cold start, so the same request (key, emulated noise,
    result) whether it begins a sweep chain or stands alone (the trace's start)."""
    return EvalRequest(p, 0.0, 0.0, 1.0, control=False, kick=True, start="continue", gate=gate)


#: communication steps below which a period is not resolved (aliased; rig.STEPS_PER_PERIOD refuses less)
RESOLVED_STEPS = 10


#: a settled open-loop orbit this many times the gate's amplitude tolerance is a cycle, not the rest state
ORBIT_OVER_TOLERANCE = 10.0
#: the gate's measures, their tolerance keys, and what they are called in a diagnosis
_GATE_MEASURES = (("dA1", "tol", "A1", "tol_amplitude"), ("dA0", "tol", "A0", "tol_amplitude"),
                  ("domega", "tol_omega", "omega (relative)", "tol_omega"))


def _scatter_limited(check: dict) -> list[tuple[str, str, float, float, float]] | None:
    """The gate's failing measures when each failed only by the scatter of its per-period values,
    else None (a measure still drifting, or nothing to judge). A measure fails when the change of its
    two windows' means reaches its tolerance; that change is scatter, not drift, when it lies within 3
    standard errors of the difference of two window means (from the periods' scatter inside the
    windows). Why this separates the two: a drift of d per period over windows of W periods changes the
    means by W d while its scatter inside a window gives a standard error of only about 0.9 d (W = 4;
    less relative to W d for longer windows), so a drift lies beyond 3 standard errors; a settled
    orbit whose per-period measures scatter changes its window means by about one standard error.
    Then waiting longer cannot settle the gate. Returns (measure, tolerance key, change, standard
    error, tolerance) per failing measure."""
    failing = []
    for key, tol_key, name, tol_name in _GATE_MEASURES:
        c, se, tol = check.get(key, math.nan), check.get(key + "_se", math.nan), check.get(tol_key, math.nan)
        if not (math.isfinite(c) and math.isfinite(tol)):
            return None
        if c < tol:
            continue
        if not (math.isfinite(se) and c <= 3.0 * se):
            return None  # drifting: a longer run may settle
        failing.append((name, tol_name, c, se, tol))
    return failing or None


def _sampling_diagnosis(cfg, head: str, res: EvalResult, T: float, scatter) -> tuple[str, str]:
    """The open loop never settled although nothing drifted: its per-period measures scatter more than
    the gate's tolerances (:func:`_scatter_limited`). On a plant without noise the scatter of a periodic
    orbit's per-period measures comes from sampling it at dt (the zero crossings are interpolated
    between samples, the integrals taken over samples; the scatter falls at least as dt^2, on the C
    oscillator as dt^4), so the smaller dt named brings 3 standard errors under the tolerance even at
    dt^2; a noisy rig ([emulator]) scatters whatever dt, and the gate's tol_sigma is its remedy."""
    dt = cfg.dt
    worst = min(tol / (3.0 * se) for _, _, _, se, tol in scatter)
    dt_new = dt * math.sqrt(worst)
    seen = "; ".join(f"{name} changed by {c:.2g} against {tol_name} {tol:.2g}, within 3 standard errors "
                     f"({3 * se:.2g}) of its period-to-period scatter" for name, tol_name, c, se, tol in scatter)
    head += (f"; the gate never settled although nothing drifted after {res.periods} periods of {T:.3g} s: "
             f"between its last two windows {seen}; a period is only {T / dt:.3g} communication steps of "
             f"[step] dt = {dt:g} s")
    relax = "or set [measure] tol_sigma = 3 (the gate then allows for the scatter)"
    if getattr(getattr(cfg, "file", None), "emulator", None) is not None:
        return head + " on a noisy rig ([emulator])", "set [measure] tol_sigma = 3; or make [step] dt smaller"
    return (head + " (the scatter of a coarsely sampled period)",
            f"make [step] dt smaller, at most {float(f'{dt_new:.2g}'):g} s (the sampling scatter falls at least as "
            f"dt^2); {relax}")


def _no_cycle(cfg, p: float, res: EvalResult, alive: float) -> str | None:
    """Why a kicked run found no stable cycle, or None when it did: the cause read from the run's own
    evidence (an FMU refusal, periods not resolved by dt, fewer periods than the gate needs within
    max_time, a motion still drifting, or a kick that came to rest) and what to change, in one line
    that ends "nothing to continue from (what to change)" (run.TraceFailed reads the fix from there;
    an FMU's log lines follow on their own lines)."""
    if res.settled and res.A1 > alive:
        return None
    head = (f"no stable cycle at {cfg.parameter}={p:.6g} from the kick: A1={res.A1:.3g} (alive above {alive:g}), "
            f"settled={res.settled}")
    ol = getattr(cfg, "openloop", None)
    tol_a = getattr(ol, "tol_amplitude", math.nan)
    if res.settled and ORBIT_OVER_TOLERANCE * tol_a < res.A1 <= alive:  # a cycle, but below alive
        return (f"{head}; the open loop settled on a cycle of A1={res.A1:.4g} (omega {res.omega:.4g} rad/s), below "
                f"[openloop] alive = {alive:g}, the amplitude under which a cycle counts as gone: nothing to continue "
                f"from (lower [openloop] alive below {res.A1:.3g}, e.g. to {0.1 * res.A1:.2g}, under the smallest cycle "
                "the sweep should follow; or, if this small cycle is not the one wanted, make the [kick] larger)")
    err, *log = (res.error or "").splitlines() or [""]  # an FMU's refusal: its call, then its log lines
    fix = "make the [kick] larger, or move [openloop] start"
    m = getattr(cfg, "measure", None)
    dt = getattr(cfg, "dt", None)
    if err and not err.startswith(("not settled", "no whole period")):  # an FMU call failed
        head += f"; the FMU refused a call: {err}"
        fix = "the FMU's log below says why; change the setting it names ([start], [kick], [step] dt)"
    elif not res.settled and ol is not None and m is not None and dt:
        need = m.skip + 2 * ol.window
        T = 2 * math.pi / res.omega if res.periods and res.omega > 0 else math.nan
        if res.periods == 0:
            head += f"; no whole period was measured within [openloop] max_time = {ol.max_time:g} s"
            fix = (f"raise [openloop] max_time (the gate needs {need} periods: [measure] skip + 2 x [openloop] "
                   f"window), make the [kick] larger, or check that [signals] rate is the rate of [signals] angle")
        elif T / dt < RESOLVED_STEPS:
            head += (f"; the measured period, {T:.3g} s, is only {T / dt:.3g} communication steps of dt = {dt:g} s "
                     "(not resolved: aliased)")
            fix = f"make [step] dt smaller (at most {T / (2 * RESOLVED_STEPS):.3g} s, 20 steps a period)"
        elif res.A1 <= alive:  # the kick's motion died away: the kick did not reach the cycle
            pass
        elif res.periods < need:
            head += (f"; only {res.periods} whole period{'s' if res.periods != 1 else ''} of {T:.3g} s fit in "
                     f"[openloop] max_time = {ol.max_time:g} s, the gate needs {need} ([measure] skip + 2 x "
                     "[openloop] window)")
            fix = f"raise [openloop] max_time to at least {1.5 * (need + 1) * T:.3g} s"
        elif (scatter := _scatter_limited(res.gate_check)) is not None:
            head, fix = _sampling_diagnosis(cfg, head, res, T, scatter)
        else:
            head += (f"; the motion still changed after {res.periods} periods of {T:.3g} s ([openloop] max_time = "
                     f"{ol.max_time:g} s; tol_amplitude = {ol.tol_amplitude:g}, tol_omega = {ol.tol_omega:g})")
            fix = ("raise [openloop] max_time or the [openloop] tolerances; or the kick lands near the edge of the "
                   "cycle's basin: make the [kick] larger, or move [openloop] start")
    elif err:
        head += f"; {err}"
    return f"{head}: nothing to continue from ({fix})" + "".join(f"\n{x}" for x in log if x.strip())


def kicked_orbit(service: EvaluationService, p: float) -> tuple[PointRecord | None, str | None]:
    """The stable orbit at `p` from the rig's kick, on its own (journaled): the trace starts from it
    while the open-loop sweep, which kicks there too, is still running. (point, None) or (None, why)."""
    ol = service.cfg.openloop
    c0 = service.cost.copy()
    res = service.evaluate([_kick_request(p, ol.gate)])[0]
    why = _no_cycle(service.cfg, p, res, ol.alive)
    return (None, why) if why else (_stable_point(p, res, service.cost - c0), None)


def _run_chain(runner, chain: SweepChain, step: float, alive: float, bisect: int, gate) -> tuple:
    """One chain on one instance: (points, lost brackets, why the kick found no cycle or None, messages)."""
    cfg = runner.cfg
    rig = runner.rig
    msgs: list[str] = []
    c0 = runner.cost.copy()
    res = runner.evaluate([_kick_request(chain.kick_at, gate)])[0]
    why = _no_cycle(cfg, chain.kick_at, res, alive)
    if why:
        return [], [], why, [f"open loop: {why.splitlines()[0]}"]  # (the FMU's log lines, if any, once: at the end)
    points = [_stable_point(chain.kick_at, res, runner.cost - c0)] if chain.record_kick else []
    msgs.append(f"open loop {cfg.parameter}={chain.kick_at:.4g} (kick): A1={res.A1:.5g} peak={res.peak:.5g} "
                f"omega={res.omega:.4g}")
    lost = []
    p = chain.kick_at + chain.direction * step
    last_alive = (chain.kick_at, _snapshot(rig))
    orbit = (res.A1, res.A0, res.omega)  # of the last live cycle
    while (p - chain.until) * chain.direction <= 1e-12:
        c0 = runner.cost.copy()
        res = runner.evaluate([EvalRequest(p, 0.0, 0.0, 1.0, control=False, start="continue", gate=gate)])[0]
        if not (res.settled and res.A1 > alive):  # a slow drift past a fold is not a cycle
            msgs.append(f"open loop {cfg.parameter}={p:.4g}: cycle gone (A1={res.A1:.3g}, settled={res.settled})")
            lost.append(_bisect(runner, last_alive, p, alive, gate, bisect, points, msgs.append, orbit))
            break
        points.append(_stable_point(p, res, runner.cost - c0))
        msgs.append(f"open loop {cfg.parameter}={p:.4g}: A1={res.A1:.5g} peak={res.peak:.5g} "
                    f"omega={res.omega:.4g} settled={res.settled}")
        last_alive = (p, _snapshot(rig, last_alive[1]))
        orbit = (res.A1, res.A0, res.omega)
        p += chain.direction * step
    else:  # reached the end with the cycle alive: the last snapshot is not needed
        if last_alive[1] is not None:
            rig.free(last_alive[1])
    return points, lost, None, msgs


def open_loop_sweep(service: EvaluationService, start: float, step: float, down_to: float, up_to: float,
                    alive: float, bisect: int = 3, progress: Progress = _quiet,
                    kicks: tuple[float, ...] = (), cost: Cost | None = None,
                    capacity: Callable[[], int] | None = None) -> SweepResult:
    """Stable orbits from a large kick at `start`, then running on while stepping the parameter
    down and up (like turning the belt speed of a rig); where the amplitude falls below `alive`, or
    does not settle (the slow passage past a fold), the cycle has disappeared, and the bracket is
    narrowed by bisection from the last live cycle (:func:`_bisect`: its snapshot, or for an FMU
    without snapshots a fresh start on its orbit). The chains of
    :func:`sweep_chains` run at once with workers; the points are the same either way. `cost` and
    `capacity` go to :meth:`EvaluationService.run_chains` (the sweep's own account; how many chains
    may run at once)."""
    gate = service.cfg.openloop.gate
    chains = sweep_chains(start, step, down_to, up_to, kicks)
    done = service.run_chains(_run_chain, [(c, step, alive, bisect, gate) for c in chains], cost=cost,
                              capacity=capacity)
    points: list[PointRecord] = []
    lost: list = []
    for chain, (pts, chain_lost, why, msgs) in zip(chains, done):
        for m in msgs:
            progress(m)
        if why is not None and chain is chains[0]:
            return SweepResult([], [], failure=why)
        points += pts
        lost += chain_lost
    points.sort(key=lambda q: q.parameter)
    return SweepResult(points, lost)


def _bisect(service, last_alive, p_gone, alive, gate, n, points, progress,
            orbit: tuple[float, float, float] | None = None) -> tuple[float, float]:
    """Narrow the bracket (last live parameter, first gone) n times: each midpoint run on open loop
    from the last live cycle's state (a snapshot), or, for an FMU without snapshots, started afresh
    on that cycle's orbit (`orbit` = A1, A0, omega; the rig's [on_orbit_start]), as a lab sets the
    speed and gives the wheel the amplitude it last had. Without either the bracket stays a step wide."""
    rig = service.rig
    p_ok, state = last_alive
    fresh = state is None and orbit is not None and bool(service.cfg.on_orbit_start.angle)
    if state is None and not fresh:
        return (p_ok, p_gone)
    for _ in range(n):
        mid = 0.5 * (p_ok + p_gone)
        c0 = service.cost.copy()
        if fresh:  # a cold start on the orbit: journaled and replayed like any other request
            req = EvalRequest(mid, orbit[0], orbit[1], orbit[2], control=False, gate=gate)
        else:
            rig.restore(state)
            req = EvalRequest(mid, 0.0, 0.0, 1.0, control=False, start="continue", gate=gate)
        res = service.evaluate([req])[0]
        if res.settled and res.A1 > alive:
            points.append(_stable_point(mid, res, service.cost - c0))
            p_ok = mid
            if fresh:
                orbit = (res.A1, res.A0, res.omega)
            else:
                state = _snapshot(rig, state)
        else:
            p_gone = mid
        progress(f"open loop bisection: cycle alive at {p_ok:.5g}, gone at {p_gone:.5g}")
    if state is not None:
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
            anchor: Anchor | None, keep_series: bool = False,
            harmonics: int = 0) -> Certificate:
    """Evaluate the accepted point and release the plant from both sides of it for the rig's
    certificate_periods (one batch)."""
    c = service.cfg.continuation
    delta = certificate_offset(service, A1)
    reqs = [EvalRequest(parameter, a, A0, omega, anchor=anchor, release=c.certificate_periods, keep_series=k,
                        harmonics=harmonics)
            for a, k in ((A1, keep_series), (max(A1 - delta, 0.0), False), (A1 + delta, False))]
    main, below, above = service.evaluate(reqs)
    return Certificate(main, below, above, delta, c.certificate_min_rate)


def _point(cert: Certificate, corrector: str, parameter: float, A1t: float, dc: Cost, note: str) -> PointRecord:
    return make_point("cbc", corrector, parameter, A1t, cert.point, dc.evaluations, dc.sim_time, dc.wall_time,
                      note=note, below=cert.below, above=cert.above, delta=cert.delta, min_rate=cert.min_rate)


def _branch_slope(history: list[PointRecord], p: float, A: float) -> tuple[float, float]:
    """dA1/dparameter of the branch at the new point (p, A) and an estimate of its error, from the
    secant to the last point and, with two earlier points, the tangent of the parabola through all
    three (the difference of the two is the error). Infinite slope and error at a vertical branch."""
    if not history:
        return 0.0, math.inf
    b = history[-1]
    if p == b.parameter:
        return math.inf, math.inf
    secant = (A - b.A1) / (p - b.parameter)
    if len(history) < 2:
        return secant, 0.25 * abs(secant)
    a = history[-2]
    if a.parameter in (b.parameter, p):
        return secant, abs(secant)
    # parabola A(p) through the three points, its derivative at p
    x, y = np.array([a.parameter, b.parameter, p]), np.array([a.A1, b.A1, A])
    c2, c1, _ = np.polyfit(x - p, y, 2)
    return float(c1), abs(float(c1) - secant)


def _noise(service: EvaluationService, r: EvalResult) -> float:
    """Amplitude scatter a release cannot be told apart from: the hold's own, and at least the rig's
    declared period-to-period scatter of open-loop orbits (certificate_noise, a fraction of A1;
    held orbits are steadier than released ones, e.g. the tyre's full-sliding orbits)."""
    spread = r.spread if math.isfinite(r.spread) else 0.0
    return max(spread, service.cfg.continuation.certificate_noise * abs(r.A1))


def _crosses_branch(history: list[PointRecord], p: float, A_from: float, A_to: float) -> bool:
    """Does an earlier part of the traced branch (not the last two segments) pass the parameter p
    at an amplitude strictly between A_from and A_to? Then a release held at A_to is on the far side
    of another orbit."""
    lo, hi = sorted((A_from, A_to))
    for a, b in zip(history[:-3], history[1:-2]):
        if (a.parameter - p) * (b.parameter - p) <= 0 and a.parameter != b.parameter:
            A = a.A1 + (b.A1 - a.A1) * (p - a.parameter) / (b.parameter - a.parameter)
            if lo < A < hi:
                return True
    return False


def _response(service: EvaluationService, prob: Problem, sol, orbit: EvalResult, A1t: float,
              slope: float) -> tuple[str, str]:
    """Last resort for an orbit whose releases all stayed within the noise: how far the held orbit
    followed its target across the bracket, r = d(A1 - branch) / d(target - branch).

    Why it decides: averaged to one amplitude, the held motion obeys dA/dt = f(A) + g (A_target - A)
    with a stabilising gain g > 0, so dA_held/dA_target = g / (g - f'(A)): below 1 where the orbit
    attracts (f' < 0), above 1 where it repels. Decided only when r is 3 standard errors from 1;
    no exponent (g is not known)."""
    (xa, ra), (xb, rb), _ = sol.bracket
    pa, ta = prob.at(xa)
    pb, tb = prob.at(xb)
    p_new = prob.at(sol.value)[0]
    off = lambda p, t, r: (t - A1t - slope * (p - p_new), r.A1 - orbit.A1 - slope * (p - p_new))  # noqa: E731
    (tau_a, d_a), (tau_b, d_b) = off(pa, ta, ra), off(pb, tb, rb)
    if tau_b == tau_a:
        return "undetermined", ""
    r = (d_b - d_a) / (tau_b - tau_a)
    err = math.hypot(_noise(service, ra), _noise(service, rb)) / abs(tau_b - tau_a)
    verdict = "stable" if r + 3 * err < 1 else "unstable" if r - 3 * err > 1 else "undetermined"
    return verdict, f"; held-orbit response dA1/dtarget = {r:.3g} +- {err:.2g} (< 1 attracts, > 1 repels)"


def _decide(below: list, above: list, delta: float, sides_needed: int = 1):
    """Per side the release that decides; of those, one held within 3 x the certificate offset
    `delta` (the linear regime) if any, the one furthest from the orbit among them; then the verdict
    of the two sides, the exponent and its error."""
    def key(d: Departure):
        near = abs(d.d0) <= 3.0 * delta
        return (d.verdict != "within noise", near, abs(d.d0) if near else -abs(d.d0))

    pick = lambda side: max(side, key=key, default=NO_DEPARTURE)  # noqa: E731
    b, a = pick(below), pick(above)
    return (*stability_from_departures(b, a, sides_needed), b, a)


def bracket_point(service: EvaluationService, prob: Problem, sol, history: list[PointRecord], corrector: str,
                  c0: Cost, note: str, stiff_side: int = 0) -> tuple[PointRecord, int | None]:
    """The point of a bracket solution: the orbit interpolated at the root of Phi, and its stability
    from where each release went relative to the branch at the release's own parameter (the branch
    through the new point with the local slope; its uncertainty counts as noise).

    Where that leaves it undetermined (a stiff orbit), it is released again from larger target
    offsets at its own parameter: on the side `stiff_side` (-1, +1) that decided the last stiff
    point, else on both. Returns the point and the side that decided it as a stiff orbit (None if
    it was not one)."""
    (xa, ra), (xb, rb), w = sol.bracket
    p_new, A1t = prob.at(sol.value)
    orbit = interpolate_result(ra, rb, w)
    if math.isfinite(sol.A1):  # fitted over more nodes than the two (RegressionCorrector)
        orbit = replace(orbit, A1=sol.A1)
    slope, slope_err = (0.0, 0.0) if prob.unknown == "amplitude" else _branch_slope(history, p_new, orbit.A1)
    below, above = [], []
    delta = certificate_offset(service, orbit.A1)
    for x, r in sol.released:
        p_i = prob.at(x)[0]
        dp = p_i - p_new
        A_ref = orbit.A1 + (slope * dp if dp else 0.0)
        noise = max(_noise(service, r), abs(dp) * slope_err if dp else 0.0)
        dep = departure(r, A_ref, noise) if math.isfinite(A_ref) and math.isfinite(noise) else NO_DEPARTURE
        if _crosses_branch(history, p_i, A_ref, r.A1):
            # held beyond another part of the branch (near a fold): the release says nothing of this orbit
            dep = replace(dep, verdict="within noise")
        if math.isfinite(dep.d0):
            (below if dep.d0 < 0 else above).append(dep)
    stability, lam, lam_err, b, a = _decide(below, above, delta, service.cfg.continuation.certificate_sides)
    extra = ""
    decided_by = None
    if stability == "undetermined":
        # a stiff orbit (held orbits within the noise of the branch): release from larger offsets at
        # the point's own parameter, where the reference is the point itself
        c = service.cfg.continuation
        big = max(3.0 * certificate_offset(service, orbit.A1), c.certificate_stiff * orbit.A1)
        periods = max(c.certificate_periods, 6.0)
        sides = (stiff_side,) if stiff_side else (-1, +1)
        reqs = [EvalRequest(p_new, max(A1t + sgn * big, 0.0), orbit.A0, orbit.omega, anchor=prob.anchor,
                            harmonics=prob.harmonics, release=periods) for sgn in sides]
        for sgn, r in zip(sides, service.evaluate(reqs)):
            # only a return counts from so far off: a release that leaves may have crossed another orbit.
            # One that came to rest on the orbit says where the orbit is better than the interpolation
            A, noise = r.release_amplitudes, _noise(service, r)
            rested = len(A) >= 3 and abs(A[-1] - A[-2]) <= noise and abs(A[-1] - orbit.A1) <= 0.01 * orbit.A1
            dep = departure(r, A[-1] if rested else orbit.A1, noise)
            if dep.verdict != "towards":
                dep = settling(r, noise)
            if dep.verdict != "towards" or _crosses_branch(history, p_new, orbit.A1, r.A1):
                dep = replace(dep, verdict="within noise")
            # a rate from so far off averages the contraction over a nonlinear stretch (on the averaged
            # plant of tests/amplitude_plant.py 1.5 x the exponent): an estimate, not a measured exponent
            dep = replace(dep, rate_err=math.nan)
            if math.isfinite(dep.d0):
                (below if dep.d0 < 0 else above).append(dep)
            if dep.verdict == "towards" and decided_by is None:
                decided_by = sgn
        stability, lam, lam_err, b, a = _decide(below, above, delta, service.cfg.continuation.certificate_sides)
        extra = f"; stiff orbit, released again from target offset{'s -/+' if len(sides) == 2 else ''} " \
                f"{' '.join(f'{sgn * big:+.3g}' for sgn in sides)}"
        if stability == "undetermined":
            stability, why = _response(service, prob, sol, orbit, A1t, slope)
            extra += why
    dc = service.cost - c0
    method = (f"releases from held orbits below/above the branch (d0 {b.d0:+.3g} / {a.d0:+.3g}): "
              f"{b.verdict} / {a.verdict}, departure rates {b.rate:+.3g} / {a.rate:+.3g} 1/s{extra}")
    pt = make_point("cbc", corrector, p_new, A1t, orbit, dc.evaluations, dc.sim_time, dc.wall_time,
                    stability=stability, method=method, note=note)
    pt.growth_below, pt.growth_above = b.rate, a.rate
    pt.certificate_delta = max(abs(b.d0) if math.isfinite(b.d0) else 0.0, abs(a.d0) if math.isfinite(a.d0) else 0.0)
    pt.exponent, pt.exponent_err = lam, lam_err
    dp_dx = {"parameter": 1.0, "amplitude": 0.0, "line": prob.direction[0]}[prob.unknown]
    pt.parameter_err, pt.A1_err = abs(dp_dx) * sol.value_err, sol.A1_err
    return pt, decided_by


def _accept(service: EvaluationService, prob: Problem, sol, history: list[PointRecord], corrector: Corrector,
            anchor: Anchor | None, c0: Cost, note: str,
            stiff_side: int = 0) -> tuple[PointRecord, int | None]:
    """A solution becomes a point: from its bracket when it has one, else certified by three
    evaluations at the root (the accepted point's own and releases just below and above it)."""
    if sol.bracket is not None:
        return bracket_point(service, prob, sol, history, corrector.name, c0, note, stiff_side)
    p_new, A1t = prob.at(sol.value)
    cert = certify(service, p_new, A1t, prob.A0, prob.omega, anchor, harmonics=corrector.harmonics)
    return _point(cert, corrector.name, p_new, A1t, service.cost - c0, note), None


def solve_point(service: EvaluationService, prob: Problem, corrector: Corrector, history: list[PointRecord] = (),
                note: str = "") -> PointRecord | None:
    """One CBC point of `prob`, solved and accepted (certified) as the trace accepts its points, with the
    cost of its attempts; None when the corrector finds no root. Why public: a study that places points
    itself (the chart's fold tracking) gets exactly the trace's points."""
    c0 = service.cost.copy()
    sol = corrector.solve(service, prob)
    if sol is None:
        return None
    return _accept(service, prob, sol, list(history), corrector, prob.anchor, c0, note + sol.note)[0]


def certificate_offset(service: EvaluationService, A1: float) -> float:
    """Amplitude offset of the certificate's held orbits from the branch: large enough to stand out
    of the noise, small enough for the linear regime. The floor certificate_delta_min shrinks with A1
    below [measure] small_amplitude: near a Hopf point a fixed floor is a large part of the orbit
    (1e-3 rad was 5-16 % of A1 on the tyre's last three points and put their chords up to 1.8 % low)."""
    c = service.cfg.continuation
    return max(c.certificate_delta * A1, c.certificate_delta_min * service.cfg.measure.floor_scale(A1))


def enter_unstable_branch(service: EvaluationService, stable: PointRecord, walk_step: float, half_width: float,
                          anchor_time: float, corrector: Corrector | None = None, A1_floor: float = 1e-3,
                          progress: Progress = _quiet) -> PointRecord | None:
    """The unstable orbit below the stable one (None if there is none): :func:`branch_entry`'s point."""
    return branch_entry(service, stable, walk_step, half_width, anchor_time, corrector, A1_floor,
                        progress)[0]


def branch_entry(service: EvaluationService, stable: PointRecord, walk_step: float, half_width: float,
                 anchor_time: float, corrector: Corrector | None = None, A1_floor: float = 1e-3,
                 progress: Progress = _quiet) -> tuple[PointRecord | None, str]:
    """At the stable orbit's parameter, lower the target amplitude until Phi changes sign, then
    solve for the unstable orbit's target amplitude (seed Sect. 4.1). For the bracket corrector the
    walk's steps grow by half each time (the unstable orbit may lie far below the stable one), the
    root is first placed by the secant of the walk's last two values of Phi and held from there;
    the mesh correctors get the seed's even walk and the bracket's midpoint (their contracts).
    Returns (point, "") or (None, why there is none: no sign change, or none the corrector accepts)."""
    corrector = corrector or make_corrector(DEFAULT_CORRECTOR)
    bracketing = isinstance(corrector, BracketCorrector)
    p = stable.parameter
    K = corrector.harmonics
    anchor = Anchor(p, stable.A1, stable.A0, stable.omega, anchor_time, K)
    c0 = service.cost.copy()
    A_hi, phi_hi = stable.A1, 0.0
    step = walk_step
    A = stable.A1 - step
    bracket = None
    walk: list[tuple[float, EvalResult]] = []
    while A > A1_floor:
        r = service.evaluate([EvalRequest(p, A, stable.A0, stable.omega, anchor=anchor, harmonics=K)])[0]
        walk.append((A, r))
        if r.settled:
            phi = corrector.phi(A, r)
            progress(f"entering unstable branch: A1_target={A:.5g} Phi={phi:+.3g}")
            if phi > 0:
                bracket = (A, A_hi, phi, phi_hi)
                break
            A_hi, phi_hi = A, phi
        step *= 1.5 if bracketing else 1.0
        if A - step > A1_floor:
            A -= step
        elif A > 2 * A1_floor:
            A = 0.5 * (A + A1_floor)
        else:
            break
    if bracket is None:
        held = _not_held(service, stable, walk)
        if held:
            return None, held
        return None, (f"Phi kept its sign from A1_target={stable.A1 - walk_step:.4g} down to {A:.4g} (no unstable orbit "
                      f"below the stable one at {service.cfg.parameter}={p:.6g})")
    lo_A, hi_A, phi_lo, phi_hi = bracket
    half_width = max(half_width, 0.5 * (hi_A - lo_A))  # the root lies in the walk's last step: reach all of it
    if bracketing:
        centre = lo_A + (hi_A - lo_A) * phi_lo / (phi_lo - phi_hi) if phi_hi < 0 else 0.5 * (lo_A + hi_A)
        # hold from near the root, not from the stable orbit: a hold that must travel far is not settled
        # to the accuracy of Phi when the gate lets it go
        anchor = Anchor(p, centre, stable.A0, stable.omega, anchor_time, K)
    else:
        centre = 0.5 * (lo_A + hi_A)
    prob = Problem("amplitude", p, centre, half_width,
                   stable.A0, stable.omega, anchor, (A1_floor, stable.A1), K, offset=certificate_offset(service, centre),
                   release=service.cfg.continuation.certificate_periods)
    sol = corrector.solve(service, prob)
    if sol is None:
        return None, (f"Phi changed sign between A1_target={lo_A:.4g} and {hi_A:.4g}, but the {corrector.name} "
                      "corrector found no root there it accepts")
    return _accept(service, prob, sol, [], corrector, anchor, c0,
                   "branch start from the stable orbit")[0], ""


#: the held orbit moved less than this fraction of the way from the free stable orbit to its target:
#: the gains are too weak to hold it (unless it moved away by more than WRONG_SIGN_MARGIN)
FOLLOW_MARGIN = 0.25
#: ... moved away from its target by more than this fraction of the way: kd has the wrong sign. Twice
#: the largest outward shift the angle gain alone was seen to cause (the tyre, kp = -20, kd = +-0.01: 2.4 %)
WRONG_SIGN_MARGIN = 0.05


def _fmu_refusal(r: EvalResult) -> bool:
    """Did the run end on an FMU refusal (not on the gate's own "not settled")?"""
    return bool(r.error) and not r.error.startswith(("not settled", "no whole period"))


def _not_held(service: EvaluationService, stable: PointRecord, walk: list[tuple[float, EvalResult]]) -> str | None:
    """Why the walk into the unstable branch says nothing about the plant, from its own evaluations,
    or None when the held orbits followed their targets (then Phi keeping its sign is the plant's:
    no unstable orbit below the stable one).

    The evidence and the rule (docs/rig-file.md, "What a run names"):

    - No hold settled. If holds ended on the FMU's refusal (the plant was driven out of its range
      although the free stable orbit runs), the control drove the motion away: a rate gain kd of the
      wrong sign (or gains too large for dt). Else, if fewer whole periods fitted in [measure] max_time
      than the gate needs, max_time is too short (the time it needs is named).
    - Holds settled: at the lowest target held, f = (free A1 - held A1) / (free A1 - target), the
      fraction of the way the held orbit moved from the free stable orbit to its target (1: on the
      target, 0: where the free orbit is, < 0: pushed further out). Why these cut-offs: averaged to
      one amplitude, dA/dt = h(A) + g (A_target - A) with the free orbit attracting (h' < 0), a rate
      gain g moves the held orbit by f = g / (g + |h'|): towards the target for g > 0, away for g < 0
      (f = -|g| / (|h'| - |g|)), by about |g| / |h'| either way while the gain is weak; the angle gain
      kp does no work on the first harmonic and moves it only through the plant's frequency-amplitude
      relation, a little, either way (the tyre, kp = -20 and kd = +-0.01 or 0.1: 0.8-2.4 % away). So
      f <= -WRONG_SIGN_MARGIN (pushed out by 5 % of the way or more: twice what kp was seen to do) says
      the wrong sign; otherwise f < FOLLOW_MARGIN says too weak (it moved, but too little to hold it or
      to tell a sign), with the factor the averaged model says brings f to 3/4 (g / |h'| from
      |f| / (1 - |f|) to 3: at least 9 x); f >= FOLLOW_MARGIN says the orbit followed. Following the
      advice does not give the same verdict: a weak gain made that much larger either follows or,
      pushed out, shows its sign; a flipped kd moves the orbit towards the target (if it is pushed
      out again, kp moves it: the advice says so)."""
    if not walk:
        return None
    cfg = service.cfg
    m = getattr(cfg, "measure", None)
    name = cfg.parameter
    kp, kd = getattr(cfg, "kp", math.nan), getattr(cfg, "kd", math.nan)
    settled = [(A, r) for A, r in walk if r.settled]
    T = 2 * math.pi / stable.omega if stable.omega > 0 else math.nan
    where = f"at {name}={stable.parameter:.6g}"
    if not settled:
        refused = [(A, r) for A, r in walk if _fmu_refusal(r)]
        if refused:
            A, r = refused[0]
            err, *log = r.error.splitlines()
            dt = getattr(cfg, "dt", math.nan)
            flip = f"kd = {-kd:g}" if kd else "a kd of the sign that damps the plant"
            return (f"{len(refused)} of the {len(walk)} held orbits entering the unstable branch {where} stopped on the "
                    f"FMU's refusal (the first, held at A1_target={A:.4g} next to the free stable orbit's A1="
                    f"{stable.A1:.4g}: {err}), while the free stable orbit runs: the control drove the plant away, "
                    f"the [control] rate gain kd = {kd:g} (kp = {kp:g}) has the wrong sign for this plant, or the gains "
                    f"are too large for [step] dt = {dt:g} s, so the walk says nothing about an unstable orbit (change "
                    f"the sign of kd, {flip}; if that sign failed too, make the gains smaller or [step] dt smaller)"
                    + "".join(f"\n{x}" for x in log if x.strip()))
    if not settled and m is not None:
        most = max(r.periods for _, r in walk)
        need = m.skip + 2 * m.window
        enough = 1.5 * (need + 1) * T
        scatter = _scatter_limited(walk[0][1].gate_check)
        if scatter is not None:  # held near the free orbit, the gate failed on the scatter of sampled periods
            head, fix = _sampling_diagnosis(cfg, f"none of the {len(walk)} held orbits entering the unstable branch "
                                                 f"{where} settled", walk[0][1], T, scatter)
            return f"{head}, so the walk says nothing about an unstable orbit ({fix})"
        if m.max_time < enough:
            return (f"none of the {len(walk)} held orbits entering the unstable branch {where} "
                    f"settled within [measure] max_time = {m.max_time:g} s (at most {most} whole period"
                    f"{'s' if most != 1 else ''} measured; the gate needs {need}: skip + 2 x window, periods of about "
                    f"{T:.3g} s at the stable orbit): the orbit was never measured, so the walk says nothing about an "
                    f"unstable orbit (raise [measure] max_time to at least {enough:.3g} s)")
        return (f"none of the {len(walk)} held orbits entering the unstable branch {where} settled within "
                f"[measure] max_time = {m.max_time:g} s, time for {m.max_time / T:.3g} periods of the stable orbit's "
                f"{T:.3g} s (at most {most} whole period{'s' if most != 1 else ''} measured; the gate needs {need}): "
                f"the control kept the held motion from settling, the [control] gains kp = {kp:g}, kd = {kd:g} do not "
                "hold it, so the walk says nothing about an unstable orbit (change the sign of kd; if that sign "
                "failed too, make the gains smaller or [step] dt smaller)")
    if not settled:
        return None
    A, r = min(settled, key=lambda x: x[0])  # the lowest target that was held
    gap = stable.A1 - A
    if not (gap > 0 and math.isfinite(r.A1)):
        return None
    follow = (stable.A1 - r.A1) / gap  # 1: on the target; 0: where the free orbit is; < 0: pushed away
    if follow >= FOLLOW_MARGIN:
        return None
    unsettled = len(walk) - len(settled)
    ce = (f"; control error {r.control_error:+.3g}, {abs(r.control_error) / A:.3g} x the target"
          if math.isfinite(r.control_error) and A > 0 else "")
    seen = (f"{where}, A1_target={A:.4g} the held orbit had A1={r.A1:.4g}, the free "
            f"stable orbit's is {stable.A1:.4g}{ce}" + (f"; {unsettled} of {len(walk)} holds did not settle"
                                                       if unsettled else ""))
    if follow <= -WRONG_SIGN_MARGIN:
        flip = f"kd = {-kd:g}" if kd else "a kd of the sign that damps the plant"
        return (f"the held orbit did not follow its target, the control pushed it away, {100 * -follow:.2g} % of the "
                f"distance from the free stable orbit to the target further out ({seen}): more than the "
                f"{100 * WRONG_SIGN_MARGIN:g} % the angle gain alone moves it, so the [control] rate gain kd = {kd:g} "
                f"(kp = {kp:g}) has the wrong sign for this plant, and the walk says nothing about an unstable orbit "
                f"(change the sign of kd, {flip}: of the gains, kd is the one that acts on the amplitude; if that pushes "
                "it out too, kp does: make kp smaller)")
    way = "towards the target" if follow >= 0 else "away from the target"
    if kd:
        factor = float(f"{max(3.0 * (1.0 - abs(follow)) / max(abs(follow), 1e-3), 3.0 * (1 - FOLLOW_MARGIN) / FOLLOW_MARGIN):.2g}")
        larger = (f"make the gains larger where they act on the amplitude: kd about {factor:g} x (kd = "
                  f"{factor * kd:.3g}), keeping its sign")
    else:
        larger = "make the gains act on the amplitude: give kd a value (kp alone does no work on the orbit's amplitude)"
    return (f"the held orbit did not follow its target, it moved only {100 * abs(follow):.2g} % of the way from the free "
            f"stable orbit {way} ({seen}), under the {100 * FOLLOW_MARGIN:g} % a holding control moves it "
            f"towards it, and less than the {100 * WRONG_SIGN_MARGIN:g} % outwards that would tell kd's sign: "
            f"the [control] gains kp = {kp:g}, kd = {kd:g} are too weak to hold it (or to tell their sign), so the "
            f"walk says nothing about an unstable orbit ({larger}; the next run tells the sign if it is wrong)")


def _line_problem(history: list[PointRecord], ds: float, sp: float, sA: float, anchor: Anchor,
                  K: int, offset: float, floor: float) -> Problem:
    """Pseudo-arclength: predict along the branch's own history in scaled (parameter, amplitude)
    coordinates and correct on the line through the prediction orthogonal to it.

    With three points the prediction follows the parabola through them in arclength (a secant of
    two otherwise), and the step is cut so that the tangent turns by at most 0.35 rad: the branch
    bends sharply into a fold, where a straight step overshoots its tip. The bracket half-width
    `offset` (in units of the line) is kept within [floor, 1] x the step (a wider bracket would
    interpolate the root over a nonlinear Phi; stiff orbits get releases of their own). The lower
    bound (the rig's bracket_floor) binds near a Hopf point, where A1 is small next to the step:
    there the chord's error grows as (half-width / A1)^2 (clean tyre, floor 0.05: A1 4.8 % low at
    A1 = 0.35 deg; 0.025: 1.9 %, against benchmarks/branch_reference.py), while on a noisy rig held
    orbits that close to the branch are lost in the noise (its study keeps 0.05)."""
    q = [np.array([p.parameter / sp, p.A1_target / sA]) for p in history[-3:]]
    b = q[-1]
    t = q[-1] - q[-2]
    t = t / np.linalg.norm(t)
    bend = 0.0
    if len(q) == 3:
        s1 = -float(np.linalg.norm(q[1] - q[0])) - float(np.linalg.norm(q[2] - q[1]))
        s2 = -float(np.linalg.norm(q[2] - q[1]))
        S = np.array([[s1 * s1, s1, 1.0], [s2 * s2, s2, 1.0], [0.0, 0.0, 1.0]])
        c = np.linalg.solve(S, np.array(q))  # rows: second-order, first-order, constant coefficients
        d1, d2 = c[1], 2 * c[0]
        speed = float(np.linalg.norm(d1))
        if speed > 0:
            bend = abs(float(d1[0] * d2[1] - d1[1] * d2[0])) / speed**3  # curvature at the last point
            if bend * ds > 0.35:
                ds = 0.35 / bend
            pred = c[0] * ds * ds + c[1] * ds + c[2]
            t = 2 * c[0] * ds + c[1]
            t = t / np.linalg.norm(t)
        else:
            pred = b + ds * t
    else:
        pred = b + ds * t
    tp, tA = float(t[0]), float(t[1])
    h = min(max(offset, floor * ds), 1.0 * ds)
    last = history[-1]
    return Problem("line", float(pred[0]) * sp, float(pred[1]) * sA, 0.5 * ds, last.A0, last.omega, anchor,
                   (-2.0 * ds, 2.0 * ds), K, direction=(-tA * sp, tp * sA), offset=h)


def _geometric_offset(history: list[PointRecord], sp: float, sA: float, delta: float) -> float:
    """Bracket half-width on the line that moves a held orbit off the branch by `delta` at fixed
    parameter, if the control could hold it anywhere: delta |tp| / sA (tp: the parameter component
    of the unit tangent)."""
    a, b = history[-2], history[-1]
    tp, tA = (b.parameter - a.parameter) / sp, (b.A1_target - a.A1_target) / sA
    return delta * abs(tp) / math.hypot(tp, tA) / sA


def _fold_tip(service: EvaluationService, a: PointRecord, b: PointRecord, anchor: Anchor, corrector: Corrector,
              bounds: tuple[float, float], c0: Cost, progress: Progress) -> PointRecord | None:
    """One more point where the branch turned between a and b (the parameter went one way, then
    the other): the parameter at the target amplitude between theirs, bracketed from the smaller of
    their parameters. Why: a pseudo-arclength step passes the tip of a sharp fold (the tyre's
    full-sliding corner) rather than landing on it; this locates the fold for a few evaluations.
    None if there is no root there (the mid amplitude is beyond the tip)."""
    A_mid = 0.5 * (a.A1_target + b.A1_target)
    p_min = min(a.parameter, b.parameter)
    width = max(abs(b.parameter - a.parameter), 1e-3 * abs(p_min) + 1e-9)
    prob = Problem("parameter", p_min, A_mid, width, a.A0, a.omega, anchor, bounds, corrector.harmonics,
                   offset=0.25 * width, release=service.cfg.continuation.certificate_periods)
    sol = corrector.solve(service, prob)
    if sol is None:
        progress("fold tip: no root between the two points where the parameter turned")
        return None
    tip, _ = _accept(service, prob, sol, [a], corrector, anchor, c0, "fold tip, " + sol.note)
    progress(f"fold tip: {service.cfg.parameter}={tip.parameter:.5g} A1={tip.A1:.5g} ({tip.evaluations} evaluations)")
    return tip


#: a release runs until a departure at the last measured exponent has grown by e^RELEASE_GROWTH (see release_periods)
RELEASE_GROWTH = 0.5


def release_periods(service: EvaluationService, history: list[PointRecord]) -> float:
    """Open-loop periods of a step's releases: the rig's certificate_periods, longer where the branch's last
    measured exponent is small (up to 10x). Why: towards a Hopf point the exponent tends to zero with A1 (the
    tyre: +0.64 1/s at A1 = 0.11 rad, +0.06 at 7e-4), so in a fixed number of periods a release from a small
    offset hardly departs and every certificate there fell back to extra releases (4 evaluations a point)."""
    c = service.cfg.continuation
    for p in reversed(history):  # the last measured exponent (a stiff point has none)
        needed = _periods_to_depart(p)
        if math.isfinite(needed):
            return min(max(c.certificate_periods, needed), 10 * c.certificate_periods)
    return c.certificate_periods


def _periods_to_depart(p: PointRecord) -> float:
    """Periods in which a departure from the orbit grows by e^RELEASE_GROWTH at its measured exponent (nan
    where the point has no positive exponent)."""
    lam, om = p.exponent, p.omega
    if math.isfinite(lam) and lam > 0 and math.isfinite(om) and om > 0:
        return RELEASE_GROWTH * om / (2 * math.pi * lam)
    return math.nan


def too_slow_to_certify(service: EvaluationService, pt: PointRecord) -> bool:
    """Would the releases of the next point need more than the longest release (10 x certificate_periods)?
    Why stop there: a certificate whose releases hardly depart says "within noise" at best, and at worst
    reads a slow drift of the hold as a return (the example Hopf oscillator at A1 = 0.005, exponent 2e-4 1/s:
    labelled stable). Towards a smooth Hopf point the exponent falls like A1^2, so the branch ends there."""
    return _periods_to_depart(pt) > 10 * service.cfg.continuation.certificate_periods  # (nan: False)


#: a descent step lowers the amplitude to no less than this fraction of the last point's (see trace)
DESCENT_RATIO = 0.5


def trace(service: EvaluationService, start: list[PointRecord], direction: int, A1_step: float, A1_min: float,
          A1_max: float, half_width: float, anchor_time: float, corrector: Corrector | None = None,
          max_points: int = 60, on_point: Callable[[PointRecord], None] | None = None,
          progress: Progress = _quiet, arclength: bool = True,
          parameter_window: tuple[float, float] | None = None,
          points_after_fold: int = 10**9) -> tuple[list[PointRecord], str]:
    """Continue the branch from the start point(s).

    The first step (or every step with ``arclength=False``, the seed's Sect. 3.2) fixes the target
    amplitude A1 + direction*A1_step and solves for the parameter with a secant predictor. Later
    steps are pseudo-arclength steps in (parameter, amplitude), scaled by (half_width, A1_step),
    which pass folds in either coordinate; a failed step is retried at half length twice, then,
    at a corner, as a step of the parameter back the way it came with the amplitude unknown. The
    trace stops `points_after_fold` points after the parameter has turned. Towards a Hopf point a
    step at most halves the amplitude and ends on A1_min; the descent also stops where the exponent
    is too small to certify the next point (:func:`too_slow_to_certify`). Releases last as long as
    the last exponent needs (:func:`release_periods`); below [continuation] refine_below every other
    point gets a third hold and the ones between carry the bend it measured (BracketCorrector).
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
    c0 = service.cost.copy()  # a point's cost includes its failed attempts
    reach = 0.0               # departure from the branch per unit of bracket half-width, last bracket
    stiff: int | None = None  # the last point was a stiff orbit, decided by a release on this side
    kappa = math.nan          # Phi's bend relative to the orbit, measured at the last refined point
    last_refined: bool | None = None  # the last point lay below refine_below: was it refined?
    while len(new) < max_points:
        last = pts[-1]
        anchor = Anchor(last.parameter, last.A1_target, last.A0, last.omega, anchor_time, K)
        if arclength and len(pts) >= 2:
            delta = certificate_offset(service, last.A1)
            # the held orbit moves off the branch by less than its target (the more, the more the orbit
            # attracts): scale the bracket by what the last bracket achieved
            offset = delta / reach if reach else _geometric_offset(pts, half_width, A1_step, delta)
            floor = service.cfg.continuation.bracket_floor * service.cfg.measure.floor_scale(last.A1)
            prob = _line_problem(pts, ds, half_width, A1_step, anchor, K, offset, floor)
            lowest = max(DESCENT_RATIO * last.A1, A1_min)
            if prob.at(prob.centre)[1] < lowest and last.A1 > 1.25 * A1_min:
                # towards a Hopf point the branch flattens onto the parameter axis: shorten the step until
                # the amplitude at most halves (and lands on A1_min rather than below it)
                for _ in range(20):
                    ds *= 0.7
                    prob = _line_problem(pts, ds, half_width, A1_step, anchor, K, offset, floor)
                    if prob.at(prob.centre)[1] >= lowest:
                        break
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
        # the bracket's releases cannot move a stiff orbit: hold only, and release it on its side
        release = 0.0 if stiff else release_periods(service, pts)
        # below refine_below every other point gets a third hold; the ones between carry its measured bend
        small = A_pred < service.cfg.continuation.refine_below
        refine = small and (last_refined is not True or not math.isfinite(kappa))
        prob = replace(prob, release=release, refine=refine, curvature=kappa if small and not refine else math.nan)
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
                           A1_step, last.A0, last.omega, anchor, (A1_min, A1_max), K,
                           offset=certificate_offset(service, last.A1_target), release=release)
            progress(f"turning point: solving for the amplitude at {service.cfg.parameter}={prob.parameter:.5g}")
            sol = corrector.solve(service, prob)
        if sol is None:
            reason = f"no root near {service.cfg.parameter}={p_pred:.5g}, A1_target={A_pred:.5g}"
            break
        pt, stiff = _accept(service, prob, sol, pts, corrector, anchor, c0, sol.note, stiff or 0)
        if prob.refine and math.isfinite(sol.curvature):
            kappa = sol.curvature
        last_refined = prob.refine if small else None
        progress(f"CBC point {service.cfg.parameter}={pt.parameter:.5g} A1_target={pt.A1_target:.5g} A1={pt.A1:.5g} "
                 f"{pt.stability} (exponent {pt.exponent:+.3g} 1/s; {pt.evaluations} evaluations, "
                 f"{pt.sim_time:.0f} s simulated)"
                 + (f"; {sol.note}" if "fallback" in sol.note else ""))
        if prob.unknown == "line" and sol.bracket is not None and pt.certificate_delta > 0:
            reach = pt.certificate_delta / max(abs(x - sol.value) for x, _ in sol.released)
        turned = len(pts) >= 2 and (pt.parameter - pts[-1].parameter) * (pts[-1].parameter - pts[-2].parameter) < 0
        if turned:
            progress(f"the parameter turned: fold near {service.cfg.parameter}={pts[-1].parameter:.5g}")
            after_fold = max(after_fold, 1)
            tip = _fold_tip(service, pts[-1], pt, anchor, corrector, (lo, hi), service.cost.copy(), progress)
            if tip is not None:
                pts.append(tip)
                new.append(tip)
                if on_point:
                    on_point(tip)
        elif after_fold:
            after_fold += 1
        descending = direction < 0 and pt.A1 < pts[-1].A1
        pts.append(pt)
        new.append(pt)
        c0 = service.cost.copy()
        ds = min(1.0, ds * 1.5)
        if on_point:
            on_point(pt)
        if after_fold > points_after_fold:
            reason = f"{points_after_fold} points past the fold"
            break
        if descending and too_slow_to_certify(service, pt):
            reason = (f"the orbit's exponent ({pt.exponent:.3g} 1/s at A1={pt.A1:.4g}) is too small for a release of "
                      f"{10 * service.cfg.continuation.certificate_periods:g} periods to certify the next, smaller one "
                      "(near a smooth Hopf point the exponent falls like A1^2)")
            break
    return new, reason


__all__ = ["SweepResult", "Certificate", "open_loop_sweep", "enter_unstable_branch", "branch_entry", "trace",
           "certify", "solve_point"]
