"""Open-loop fold of limit cycles and first-harmonic amplitudes of settled cycles.

Why here and not in the master: the fold bracket is a property of the plant's discretisation (step,
split rear region) and is checked for convergence in h without any FMU or controller in the way. The
master finds its own fold through the FMU; this is the independent open-loop reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .parameters import ParameterError, TyreParameters
from .plant import PlantState, TyreCasterPlant


def first_harmonic(t: np.ndarray, psi: np.ndarray, Omega: np.ndarray, samples: int = 1024) -> np.ndarray:
    """First-harmonic amplitude of psi over each whole period (between upward zero crossings of Omega).

    Why A1 and not (max - min)/2: the peak of a sampled record jitters with the sample phase. So would
    a Fourier integral over a window of whole samples (its length misses the period by up to one step,
    an error of order A h / T); the crossings are therefore interpolated and psi is resampled over
    exactly one period.
    """
    up = np.nonzero((Omega[:-1] < 0) & (Omega[1:] >= 0))[0]
    tc = t[up] - Omega[up] * (t[up + 1] - t[up]) / (Omega[up + 1] - Omega[up])
    out = []
    for ta, tb in zip(tc[:-1], tc[1:]):
        ts = np.linspace(ta, tb, samples, endpoint=False)
        ps = np.interp(ts, t, psi)
        ph = 2 * math.pi * (ts - ta) / (tb - ta)
        out.append(2 * abs(np.mean(ps * np.exp(-1j * ph))))
    return np.array(out)


@dataclass
class Cycle:
    """A settled open-loop cycle: its state (to continue from) and per-period first-harmonic amplitudes."""

    V: float
    state: PlantState
    A1: np.ndarray  # [rad], one per period

    @property
    def amplitude(self) -> float:
        return float(np.mean(self.A1)) if self.A1.size else 0.0

    @property
    def fluctuation(self) -> float:
        """Cycle-to-cycle spread max - min of A1 [rad]."""
        return float(np.ptp(self.A1)) if self.A1.size else 0.0


def run_cycle(params: TyreParameters, V: float, start: PlantState | None, settle: float, record: float) -> Cycle:
    """Set V, run ``settle`` seconds, then record ``record`` seconds at every internal step.

    ``start`` None: from rest with a large rate kick (Omega0 = 18 rad/s), which reaches the large cycle
    at speeds well above the fold (1.5 m/s for Table 1).
    """
    if not (settle >= 0 and record > 0):
        raise ParameterError(f"settle={settle!r} must be >= 0 and record={record!r} > 0 [s]")
    pl = TyreCasterPlant(params, Omega0=18.0)
    if start is not None:
        pl.set_state(start)
    pl.set_speed(V)
    h = pl.params.step
    for _ in range(int(round(settle / h))):
        pl.step(h)
    n = int(round(record / h))
    t, psi, om = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        pl.step(h)
        t[i], psi[i], om[i] = pl.time, pl.psi, pl.Omega
    return Cycle(V, pl.get_state(), first_harmonic(t, psi, om))


def stable_cycle(params: TyreParameters, V: float, via: tuple[float, ...] = (1.5,), settle: float = 8.0,
                 record: float = 3.0) -> Cycle:
    """The large stable cycle at V, reached by continuation through the speeds ``via``."""
    state = None
    for v in via:
        state = run_cycle(params, v, state, settle, 0.5).state
    return run_cycle(params, V, state, settle, record)


def _alive(params: TyreParameters, V: float, start: PlantState, A_ref: float, T: float) -> tuple[bool, Cycle]:
    """Does the cycle survive T seconds at V from ``start``? (last periods above half of A_ref)"""
    c = run_cycle(params, V, start, T, 1.5)
    return c.amplitude > 0.5 * A_ref, c


@dataclass
class FoldBracket:
    alive: float  # lowest speed at which the large cycle survived [m/s]
    gone: float   # highest speed at which it decayed [m/s]
    runs: int


def fold_bracket(params: TyreParameters, V_alive: float = 1.2, V_gone: float = 1.14, tol: float = 5e-4,
                 T: float = 40.0) -> FoldBracket:
    """Bisect the open-loop fold: continuation downwards in V from the stable cycle at V_alive.

    Each trial starts from the settled cycle at the lowest speed known to keep it (as a slowly turned
    belt would), runs T seconds and asks whether the cycle is still there. Near the fold the cycle
    decays slowly (passage time ~ 1/sqrt(V_fold - V)), so T must cover tens of periods.
    """
    if not V_gone < V_alive:
        raise ParameterError(f"V_gone={V_gone!r} must be < V_alive={V_alive!r}")
    if not tol > 0:
        raise ParameterError(f"tol={tol!r} must be > 0 [m/s]")
    ref = stable_cycle(params, V_alive)
    alive_state, A_ref = ref.state, ref.amplitude
    ok, _ = _alive(params, V_gone, alive_state, A_ref, T)
    if ok:
        raise ParameterError(f"the cycle survives at V_gone={V_gone!r}: choose a lower V_gone")
    hi, lo, runs = V_alive, V_gone, 1
    while hi - lo > tol * (1 + 1e-9):
        mid = 0.5 * (hi + lo)
        ok, c = _alive(params, mid, alive_state, A_ref, T)
        runs += 1
        if ok:
            hi, alive_state = mid, c.state
        else:
            lo = mid
    return FoldBracket(hi, lo, runs)


__all__ = ["Cycle", "FoldBracket", "first_harmonic", "fold_bracket", "run_cycle", "stable_cycle"]
