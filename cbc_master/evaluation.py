"""One plant evaluation: run the rig at a parameter value and target until steady, and measure.

Contract: an :class:`EvalRequest` fully determines its :class:`EvalResult` (for FMUs with state
snapshots): the start is either a cold start from the rig's start values or the snapshot at the
end of a fixed *anchor* run, which any process can recompute and caches. That is what makes
serial, parallel and resumed runs give identical branches without moving FMU states between
processes. FMUs without snapshots fall back to running on from the instance's last state.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .control import PhaseLockedPD
from .fmu import FMUStepError
from .measure import PeriodTracker, extended, mean_sem, steady_state
from .rig import Rig


@dataclass(frozen=True)
class Anchor:
    """A closed-loop run of fixed length from a cold start; its end state is a warm start."""

    parameter: float
    A1: float
    A0: float
    omega: float
    duration: float
    harmonics: int = 0


@dataclass(frozen=True)
class EvalRequest:
    """What to run. ``control=False`` is an open-loop run (A1 then only seeds omega)."""

    parameter: float
    A1: float
    A0: float
    omega: float
    control: bool = True
    anchor: Anchor | None = None
    kick: bool = False            # the rig's [kick]: start values, torque pulse or drive (large excitation)
    release: float = 0.0          # after settling, run this many periods open loop (stability probe)
    release_until: float = 0.0    # > 0: end the release early once A1 has left the held value by this
                                  # fraction (the motion is gone; later periods add nothing)
    keep_series: bool = False
    start: str = "auto"           # "auto": kick / anchor / cold start as above; "continue": run on from
                                  # the instance's current state (sweeps; never journaled as replayable)
    gate: tuple[int, float, float, float] | None = None  # (window, tol_amplitude, tol_omega, max_time)
    harmonics: int = 0            # K > 0: shape-matched target with K harmonics (control.py)
    start_values: tuple[tuple[str, float], ...] = ()  # a cold start with these start values (with kick:
                                                      # on top of the [kick] ones)
    decided_outside: tuple[float, float] | None = None  # (lo, hi): end the run once a period's A1 is below lo
                                                        # or above hi (the outcome is decided)

    @property
    def runs_on(self) -> bool:
        """Does the result depend on the instance's state before it? Only for "continue" without a
        kick or start values (those are cold starts whatever start says): such runs stay on their
        instance, in order, and are never journaled as replayable."""
        return self.start == "continue" and not (self.kick or self.start_values)

    def key(self) -> str:
        d = asdict(self)
        if d["decided_outside"] is None:  # keys of requests without it are those of before it existed
            del d["decided_outside"]
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()


@dataclass
class EvalResult:
    """Measured steady state (means over the gate's last window) and the cost of getting it."""

    settled: bool
    A1: float
    A0: float
    omega: float
    peak: float
    spread: float
    u_rms: float
    u_peak: float
    u_psi: float
    u_rate: float
    plant_rms: float
    records: dict[str, float]
    sim_time: float
    wall_time: float
    periods: int
    error: str | None = None
    release_amplitudes: list[float] = field(default_factory=list)
    release_times: list[float] = field(default_factory=list)      # start of each released period
    release_lengths: list[float] = field(default_factory=list)    # its length
    release_start: float = math.nan  # when the control was switched off
    series: dict[str, list[float]] | None = None
    R_mean: float = math.nan      # mean polar radius of the orbit (the harmonic target's zero problem)
    shape: list[float] = field(default_factory=list)
    restarts: int = 0             # new FMU instances this evaluation needed for a fixed parameter
    top: float = math.nan         # mean largest angle per period (the orbit's turning point)
    A1_sem: float = math.nan      # standard error of A1 (and of R_mean) from the window's period-to-period
    R_sem: float = math.nan       # scatter (measure.mean_sem); what the noise leaves uncertain
    control_error: float = math.nan      # the target's radial error read from the control's first harmonic,
    control_error_sem: float = math.nan  # (kp u_psi + kd omega u_rate) / (kp^2 + (kd omega)^2), and its s.e.
    gate_check: dict[str, float] = field(default_factory=dict)  # the gate's last comparison (GateVerdict.check):
                                                                 # why an unsettled run did not settle

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EvalResult":
        return cls(**d)

    @classmethod
    def failed(cls, message: str, sim_time: float, wall_time: float) -> "EvalResult":
        nan = math.nan
        return cls(False, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, {}, sim_time, wall_time, 0, message)


def _ignore_interrupts_in_worker() -> None:
    """A pool worker (a child process of the master) ignores SIGINT: Ctrl-C reaches the whole process
    group, and the master, not each worker, ends the run (raised inside a Python FMU's code the
    interrupt would become a failed evaluation sent back as a result)."""
    import multiprocessing
    import signal
    import threading

    if multiprocessing.parent_process() is not None and threading.current_thread() is threading.main_thread():
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        except (ValueError, OSError):
            pass


class Evaluator:
    """Runs requests on one rig; keeps a small cache of anchor snapshots (per process)."""

    def __init__(self, rig: Rig, cache_size: int = 6):
        _ignore_interrupts_in_worker()
        self.rig = rig
        self._anchors: OrderedDict[Anchor, object] = OrderedDict()
        self.cache_size = cache_size
        self.anchor_steps = 0                   # steps of anchor runs (the service counts those, once each)
        self.restarts = 0                       # new instances made to change a fixed parameter

    # ---- starts ---------------------------------------------------------------------------------
    def _on_orbit_values(self, A1: float, A0: float, omega: float) -> dict[str, float]:
        m = self.rig.cfg.on_orbit_start
        vals = {}
        if m.angle is not None:
            vals[m.angle] = A0
        if m.rate is not None:
            vals[m.rate] = omega * A1
        return vals

    def _kick(self, parameter: float, extra: dict[str, float] | None = None) -> None:
        """Cold start with the [kick] start values, then the pulse or drive through the input, if any."""
        rig = self.rig
        kick = rig.cfg.kick
        rig.cold_start(parameter, {**kick.start, **(extra or {})})
        if kick.pulse is not None:
            n = max(1, round(kick.pulse.duration / rig.cfg.dt))
            for _ in range(n):
                rig.step(kick.pulse.torque)
        elif kick.drive is not None:
            self._drive(kick.drive)

    def _drive(self, d) -> None:
        """Closed-loop drive to the amplitude d.amplitude. From rest the measured phase is undefined,
        so until the plant moves (1 % of the amplitude) the target's phase runs with time instead."""
        rig = self.rig
        ctl = PhaseLockedPD(rig.cfg.kp, rig.cfg.kd, d.amplitude, 0.0, d.omega)
        t0 = rig.fmu.time
        n = max(1, round(d.duration / rig.cfg.dt))
        moving = False
        for _ in range(n):
            x, v = rig.measure()
            moving = moving or math.hypot(x, v / d.omega) >= 0.01 * d.amplitude
            if moving:
                u = ctl.torque(x, v)[0]
            else:
                phi = -d.omega * (rig.fmu.time - t0)
                u = (rig.cfg.kp * (d.amplitude * math.cos(phi) - x)
                     + rig.cfg.kd * (d.omega * d.amplitude * math.sin(phi) - v))
            rig.step(u)

    def _restart_near(self, parameter: float, A1: float, A0: float, omega: float, top: float | None = None) -> None:
        """A new instance at ``parameter`` near the orbit (A1, A0, omega): on-orbit start values where
        the rig names them, else the kick. The only way to change a fixed parameter.

        With ``top`` (a measured orbit, running on) and a settable angle, the start is the orbit's
        turning point (angle = top, rate = 0), which lies on the orbit whatever its shape; the circle
        point (A0, omega A1) of a target can lie inside a nearby unstable cycle on non-circular orbits."""
        m = self.rig.cfg.on_orbit_start
        if m.angle and top is not None and math.isfinite(top):
            vals = {m.angle: top}
            if m.rate:
                vals[m.rate] = 0.0
            self.rig.cold_start(parameter, vals)
        elif (m.angle or m.rate) and A1 > 0:
            self.rig.cold_start(parameter, self._on_orbit_values(A1, A0, omega))
        else:
            self._kick(parameter)
        self.restarts += 1

    def _move_to(self, parameter: float) -> None:
        """Run on at another parameter value: set it if tunable, else restart near the last orbit."""
        rig = self.rig
        if rig.tunable:
            rig.set_parameter(parameter)
        elif parameter != rig.value:
            rig._check_range(parameter)
            self._restart_near(parameter, *rig.orbit)

    def _start(self, req: EvalRequest) -> list[float]:
        """Put the rig in the request's start state; returns the target shape to start from."""
        rig = self.rig
        if req.kick:
            self._kick(req.parameter, dict(req.start_values))
            return []
        if req.start_values:
            rig.cold_start(req.parameter, dict(req.start_values))
            return []
        if req.start == "continue" and rig.active:
            self._move_to(req.parameter)
            return []
        if req.anchor is None:
            rig.cold_start(req.parameter, self._on_orbit_values(req.A1, req.A0, req.omega))
            return []
        if not rig.supports_snapshots:
            if not rig.tunable:  # no state to run on from at another value: start near the target orbit
                self._restart_near(req.parameter, req.A1, req.A0, req.omega)
                return []
            if not rig.active:  # running on from the last state
                rig.cold_start(req.parameter, self._on_orbit_values(req.A1, req.A0, req.omega))
            self._move_to(req.parameter)
            return []
        a = req.anchor
        if not rig.tunable:  # a fixed parameter: the anchor run itself is at the request's value
            a = replace(a, parameter=req.parameter)
        cached = self._anchors.get(a)
        if cached is None:
            rig.reseed("anchor", json.dumps(asdict(a), sort_keys=True))
            if rig.tunable:
                rig.cold_start(a.parameter, self._on_orbit_values(a.A1, a.A0, a.omega))
            else:
                self._restart_near(a.parameter, a.A1, a.A0, a.omega)
            ctl = PhaseLockedPD(rig.cfg.kp, rig.cfg.kd, a.A1, a.A0, a.omega, shape=[0.0] * (2 * a.harmonics))
            n0 = rig.steps
            _run(rig, ctl, a.duration, None, harmonics=a.harmonics)
            self.anchor_steps += rig.steps - n0
            cached = (rig.snapshot(), list(ctl.shape))
            self._anchors[a] = cached
            while len(self._anchors) > self.cache_size:
                _, old = self._anchors.popitem(last=False)
                rig.free(old[0])
        else:
            self._anchors.move_to_end(a)
        rig.restore(cached[0])
        rig.reseed("request", req.key())
        if rig.tunable:
            rig.set_parameter(req.parameter)
        return list(cached[1]) if a.harmonics == req.harmonics else []

    # ---- evaluation -----------------------------------------------------------------------------
    def evaluate(self, req: EvalRequest) -> EvalResult:
        rig = self.rig
        w0 = time.perf_counter()
        start = (rig.steps - self.anchor_steps, rig.odd_time)  # anchors are counted by the service, once each

        def simulated() -> float:
            """Seconds this evaluation simulated: counted in steps, so exact whatever ran before it."""
            return (rig.steps - self.anchor_steps - start[0]) * rig.cfg.dt + (rig.odd_time - start[1])

        r0 = self.restarts
        rig.reseed("request", req.key())
        try:
            shape = self._start(req)
            if len(shape) != 2 * req.harmonics:  # cold starts and anchors of another target start circular
                shape = [0.0] * (2 * req.harmonics)
            ctl = PhaseLockedPD(rig.cfg.kp, rig.cfg.kd, req.A1, req.A0, req.omega, enabled=req.control,
                                shape=shape)
            gate = rig.cfg.measure
            if req.gate is not None:
                w, tol_a, tol_w, tmax = req.gate
                gate = gate.model_copy(update=dict(window=int(w), tol_amplitude=tol_a, tol_omega=tol_w, max_time=tmax))
            tracker, verdict = _run(rig, ctl, gate.max_time, gate, harmonics=req.harmonics,
                                    band=req.decided_outside)
        except (FMUStepError, ValueError) as e:
            sim = simulated()
            rig.close()
            self._anchors.clear()
            res = EvalResult.failed(str(e), sim, time.perf_counter() - w0)
            res.restarts = self.restarts - r0
            return res
        res = _result(rig, tracker, verdict)
        if res.settled and res.A1 > rig.cfg.openloop.alive and math.isfinite(res.top):
            rig.orbit = (res.A1, res.A0, res.omega, res.top)
        res.shape = list(ctl.shape)
        if req.keep_series and verdict is not None:
            S = tracker.series(verdict.window[0].t0)
            names = ["t", "angle", "rate", "control", "target", "plant_torque", *rig.record_names]
            res.series = {n: S[:, j].tolist() for j, n in enumerate(names)}
        if req.release > 0 and verdict is not None and verdict.settled:
            try:
                rel = PhaseLockedPD(rig.cfg.kp, rig.cfg.kd, res.A1, res.A0, res.omega, enabled=False)
                res.release_start = rig.fmu.time
                leave = (res.A1, req.release_until) if req.release_until > 0 else None
                tr, _ = _run(rig, rel, req.release * 2 * math.pi / res.omega, None, leave=leave)
                res.release_amplitudes = [p.A1 for p in tr.periods]
                res.release_times = [p.t0 for p in tr.periods]
                res.release_lengths = [p.period for p in tr.periods]
            except FMUStepError as e:
                res.error = f"release probe: {e}"
        res.sim_time = simulated()
        res.wall_time = time.perf_counter() - w0
        res.restarts = self.restarts - r0
        return res


def steps_for(duration: float, dt: float) -> int:
    """Communication steps a run of ``duration`` takes (the cost accounting counts the same)."""
    return int(math.ceil(duration / dt - 1e-9))


def _run(rig: Rig, ctl: PhaseLockedPD, duration: float, gate, harmonics: int = 0,
         leave: tuple[float, float] | None = None, band: tuple[float, float] | None = None):
    """Closed (or open) loop for at most `duration`; stops early when the gate says settled, or,
    with ``leave = (A_held, fraction)``, after two periods once A1 has moved from A_held by more than
    that fraction of it, or, with ``band = (lo, hi)``, from the fourth period on once two periods in a row
    lie below lo or above hi.

    After each whole period an enabled controller's target follows the measurement (fixed points):
    A0, omega and, for a shape-matched target, the harmonics of the orbit's polar radius.
    """
    tracker = PeriodTracker(harmonics, rig.cfg.measure.rate_hysteresis)
    dt = rig.cfg.dt
    n = steps_for(duration, dt)
    verdict = None
    sem = gate.sem_relative if gate is not None else 0.0
    settled_from: int | None = None  # measuring on after settling (sem): the window's first period
    fmu = rig.fmu
    has_torque = bool(rig.vr_torque)
    has_rec = bool(rig.record_names)
    for _ in range(n):
        x, v = rig.measure()
        u, phi, xt = ctl.torque(x, v)
        row = [fmu.time, x, v, u, xt, rig.plant_torque() if has_torque else math.nan]
        if has_rec:
            row += rig.record()
        st = tracker.add(row)
        if st is not None:
            if ctl.enabled:
                ctl.A0 = st.A0
                ctl.omega = st.omega
                if harmonics:
                    ctl.shape = list(st.R_shape)
            if settled_from is not None:
                verdict = extended(tracker.periods, settled_from)
                # the scatter of a few periods says little about the noise: judge it on 3 windows at least
                if (len(verdict.window) >= 3 * gate.window
                        and mean_sem([p.A1 for p in verdict.window]) <= sem * abs(verdict.A1)):
                    break
            elif gate is not None:
                verdict = steady_state(tracker.periods, gate)
                if verdict is not None and verdict.settled:
                    if not sem:
                        break
                    settled_from = len(tracker.periods) - len(verdict.window)
            if band is not None and len(tracker.periods) >= 4 and _outside(tracker.periods[-2:], band):
                break
            if leave is not None and len(tracker.periods) >= 2 and abs(st.A1 - leave[0]) > leave[1] * leave[0]:
                break
        rig.step(u, dt)
    return tracker, verdict


def _outside(periods, band: tuple[float, float]) -> bool:
    """Both periods' A1 on the same side outside [lo, hi] (one period may still be a transient)."""
    lo, hi = band
    return all(p.A1 < lo for p in periods) or all(p.A1 > hi for p in periods)


def _result(rig: Rig, tracker: PeriodTracker, verdict) -> EvalResult:
    if verdict is None:
        ps = tracker.periods[-1:] or []
        if not ps:
            return EvalResult(False, 0.0, 0.0, math.nan, 0.0, math.nan, 0.0, 0.0, 0.0, 0.0, math.nan,
                              {n: math.nan for n in rig.record_names}, 0.0, 0.0, 0, "no whole period measured")
        window = ps
        settled, A1, A0, om, spread = False, ps[-1].A1, ps[-1].A0, ps[-1].omega, math.nan
        sems_check = {}
    else:
        window = verdict.window
        settled, A1, A0, om, spread = verdict.settled, verdict.A1, verdict.A0, verdict.omega, verdict.spread
        sems_check = dict(verdict.check) if not settled else {}

    def mean(attr):
        return float(np.mean([getattr(p, attr) for p in window]))

    kp, kd = rig.cfg.kp, rig.cfg.kd
    delta = [(kp * p.u_psi + kd * p.omega * p.u_rate) / (kp * kp + (kd * p.omega) ** 2) if kp or kd else math.nan
             for p in window]
    sems = dict(A1_sem=mean_sem([p.A1 for p in window]), R_sem=mean_sem([p.R_mean for p in window]),
                control_error=float(np.mean(delta)), control_error_sem=mean_sem(delta))
    recs = {}
    for j, name in enumerate(rig.record_names):
        vals = [p.records[j] for p in window]
        recs[name] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else math.nan
    return EvalResult(settled, A1, A0, om, mean("peak"), spread, mean("u_rms"),
                      float(max(p.u_peak for p in window)), mean("u_psi"), mean("u_rate"), mean("plant_rms"),
                      recs, 0.0, 0.0, len(tracker.periods), None if settled else "not settled within max_time",
                      R_mean=mean("R_mean"), top=mean("top"), gate_check=sems_check, **sems)
