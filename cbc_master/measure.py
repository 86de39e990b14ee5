"""Measurement: whole periods from rate zero crossings, first-harmonic projection, steady-state gate.

Why whole periods: a Fourier projection over an integer number of periods of the measured
signal has no leakage, and the per-period coefficients are the quantities whose settling the
gate watches (as in Barton's CBC codes), more robust than a fixed transient time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .rig import MeasureSettings

#: sample columns: t, angle, rate, control torque, target angle, plant torque, then records
T, X, V, U, XT, MP = range(6)


@dataclass
class PeriodStats:
    """Measures of one period [t0, t0 + period] of the angle."""

    t0: float
    period: float
    A0: float
    A1: float
    peak: float          # (max - min) / 2
    u_rms: float
    u_peak: float
    u_psi: float         # first harmonic of the control in phase with the angle
    u_rate: float        # ... in phase with the rate (the part that feeds or drains energy)
    plant_rms: float
    records: list[float] = field(default_factory=list)
    R_mean: float = math.nan  # mean polar radius in the (angle - A0, rate/omega) plane
    R_shape: list[float] = field(default_factory=list)  # its harmonics c_1, s_1, ... in the phase
    top: float = math.nan     # largest angle: the orbit's turning point (rate zero) lies there

    @property
    def omega(self) -> float:
        return 2 * math.pi / self.period


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def polar_harmonics(x: np.ndarray, v: np.ndarray, A0: float, omega: float, K: int) -> tuple[float, list[float]]:
    """Least-squares mean and harmonics 1..K of the polar radius R(phi) of the orbit."""
    phi = np.arctan2(v, omega * (x - A0))
    R = np.hypot(x - A0, v / omega)
    cols = [np.ones_like(phi)]
    for k in range(1, K + 1):
        cols += [np.cos(k * phi), np.sin(k * phi)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), R, rcond=None)
    return float(coef[0]), [float(c) for c in coef[1:]]


def analyse_period(S: np.ndarray, t0: float, t1: float, K: int = 0) -> PeriodStats:
    """Period statistics of samples S (rows: samples, columns as above) covering [t0, t1]."""
    t = S[:, T]
    inside = (t > t0) & (t < t1)
    rows = [np.interp(t0, t, S[:, j]) for j in range(S.shape[1])]
    rows_end = [np.interp(t1, t, S[:, j]) for j in range(S.shape[1])]
    P = np.vstack([rows, S[inside], rows_end])
    tt = P[:, T]
    period = t1 - t0
    th = 2 * math.pi * (tt - t0) / period
    c, s = np.cos(th), np.sin(th)
    x = P[:, X]
    A0 = _trapz(x, tt) / period
    a1 = 2 * _trapz(x * c, tt) / period
    b1 = 2 * _trapz(x * s, tt) / period
    A1 = math.hypot(a1, b1)
    th0 = math.atan2(b1, a1)
    u = P[:, U]
    ua = 2 * _trapz(u * c, tt) / period
    ub = 2 * _trapz(u * s, tt) / period
    u_psi = ua * math.cos(th0) + ub * math.sin(th0)
    u_rate = ua * math.sin(th0) - ub * math.cos(th0)
    u_rms = math.sqrt(max(_trapz(u * u, tt) / period, 0.0))
    mp = P[:, MP]
    plant_rms = math.sqrt(max(_trapz(mp * mp, tt) / period, 0.0)) if np.all(np.isfinite(mp)) else math.nan
    records = []
    for j in range(6, P.shape[1]):
        col = P[:, j]
        fin = np.isfinite(col)
        records.append(float(np.mean(col[fin])) if fin.any() else math.nan)
    seg = S[inside, X]
    peak = 0.5 * (max(seg.max(), x[0], x[-1]) - min(seg.min(), x[0], x[-1])) if seg.size else 0.0
    R_mean, R_shape = polar_harmonics(x[:-1], P[:-1, V], A0, 2 * math.pi / period, K)
    top = max(seg.max(), x[0], x[-1]) if seg.size else math.nan
    return PeriodStats(t0, period, A0, A1, peak, u_rms, float(np.max(np.abs(u))), u_psi, u_rate, plant_rms,
                       records, R_mean, R_shape, top)


class PeriodTracker:
    """Collects samples and closes a period at each upward zero crossing of the rate.

    With ``hysteresis`` h > 0 a crossing counts only if the rate has been below -h since the last
    one, and at least half the last period after it: a noisy rate crosses zero many times near each
    true crossing, and noise just after one can dip below -h."""

    def __init__(self, harmonics: int = 0, hysteresis: float = 0.0) -> None:
        self.harmonics = harmonics
        self.hysteresis = hysteresis
        self.rows: list[list[float]] = []
        self.crossings: list[float] = []
        self.periods: list[PeriodStats] = []
        self._start = 0
        self._armed = False

    def add(self, row: list[float]) -> PeriodStats | None:
        rows = self.rows
        rows.append(row)
        if row[V] < -self.hysteresis and (not self.hysteresis or len(self.crossings) < 2
                                          or row[T] - self.crossings[-1] > 0.5 * (self.crossings[-1] - self.crossings[-2])):
            self._armed = True
        if len(rows) < 2:
            return None
        va, vb = rows[-2][V], row[V]
        if not (va < 0.0 <= vb and self._armed):
            return None
        self._armed = False
        ta, tb = rows[-2][T], row[T]
        tc = ta - va * (tb - ta) / (vb - va)
        self.crossings.append(tc)
        if len(self.crossings) < 2:
            self._start = len(rows) - 2
            return None
        S = np.array(rows[self._start:])
        st = analyse_period(S, self.crossings[-2], tc, self.harmonics)
        self.periods.append(st)
        self._start = len(rows) - 2
        return st

    def series(self, t_from: float) -> np.ndarray:
        S = np.array(self.rows)
        return S[S[:, T] >= t_from]


def mean_sem(values) -> float:
    """Standard error of the mean of a series of per-period values, widened for their lag-1
    autocorrelation rho (clipped to [0, 0.9]) by sqrt((1 + rho) / (1 - rho)): a held orbit's noise
    is correlated from period to period. NaN for fewer than 3 values."""
    y = np.asarray(values, dtype=float)
    n = y.size
    if n < 3 or not np.all(np.isfinite(y)):
        return math.nan
    d = y - y.mean()
    var = float(d @ d) / (n - 1)
    if var == 0.0:
        return 0.0
    rho = min(max(float(d[1:] @ d[:-1]) / float(d @ d), 0.0), 0.9)
    return math.sqrt(var / n * (1 + rho) / (1 - rho))


@dataclass
class GateVerdict:
    settled: bool
    A1: float
    A0: float
    omega: float
    spread: float
    window: list[PeriodStats]
    #: what the gate compared (:func:`steady_state`): per measure (A1, A0, omega) the change of the two
    #: windows' means (omega's relative), the standard error of that change from the periods' scatter
    #: within the windows, and the tolerance it was held to
    check: dict[str, float] = field(default_factory=dict)


def steady_state(periods: list[PeriodStats], cfg: MeasureSettings) -> GateVerdict | None:
    """Settled when two consecutive windows agree: |dA1|, |dA0| < tol, |d omega|/omega < tol_omega."""
    W = cfg.window
    usable = periods[cfg.skip:]
    if len(usable) < 2 * W:
        return None
    last, prev = usable[-W:], usable[-2 * W: -W]

    def mean(ps, attr):
        return float(np.mean([getattr(p, attr) for p in ps]))

    dA1 = abs(mean(last, "A1") - mean(prev, "A1"))
    dA0 = abs(mean(last, "A0") - mean(prev, "A0"))
    om = mean(last, "omega")
    dom = abs(om - mean(prev, "omega")) / om
    A1 = mean(last, "A1")
    tol = (cfg.tol_amplitude + cfg.tol_relative * A1) * cfg.floor_scale(A1)  # small orbits: see floor_scale

    def se(attr):  # standard error of the difference of the two window means
        if W < 2:
            return math.nan
        return math.sqrt(np.var([getattr(p, attr) for p in last], ddof=1) / W
                         + np.var([getattr(p, attr) for p in prev], ddof=1) / W)
    check = dict(dA1=dA1, dA1_se=se("A1"), dA0=dA0, dA0_se=se("A0"), domega=dom, domega_se=se("omega") / om,
                 tol=tol, tol_omega=cfg.tol_omega)
    if cfg.tol_sigma:
        settled = (dA1 < tol + cfg.tol_sigma * se("A1") and dA0 < tol + cfg.tol_sigma * se("A0")
                   and dom < cfg.tol_omega + cfg.tol_sigma * se("omega") / om)
    else:
        settled = dA1 < tol and dA0 < tol and dom < cfg.tol_omega
    spread = float(np.std([p.A1 for p in last]))
    return GateVerdict(settled, mean(last, "A1"), mean(last, "A0"), om, spread, last, check)


def extended(periods: list[PeriodStats], first: int) -> GateVerdict:
    """The settled verdict over every period from index `first` on (measured on after settling)."""
    window = periods[first:]
    A = [p.A1 for p in window]
    return GateVerdict(True, float(np.mean(A)), float(np.mean([p.A0 for p in window])),
                       float(np.mean([p.omega for p in window])), float(np.std(A)), window)
