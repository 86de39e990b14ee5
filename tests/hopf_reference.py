"""Independent reference for the example plant: periodic orbits by shooting with scipy.

Section x = 0 with v > 0; the return map P(v0) is computed with solve_ivp (DOP853, rtol 1e-11), cycles
are roots of P(v0) - v0, the fold is where max_v0 (P(v0) - v0) reaches zero. Amplitudes are the
first-harmonic amplitude of x(t) over one period, the quantity the master measures.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

W0, BETA, GAMMA, KAPPA = 2 * math.pi, 2.0, 1.0, 15.0
METHOD = "DOP853"  # 8th order: at rtol 1e-11 about 3.5x fewer steps than RK45, the same orbits to 1e-11


def _rhs(t, y, mu):
    x, v = y
    E = x * x + (v / W0) ** 2
    return [v, -W0**2 * x - KAPPA * x**3 + (mu + BETA * E - GAMMA * E * E) * v]


def _crossing(t, y, mu):
    return y[0]


_crossing.direction = 1
_crossing.terminal = True


def _orbit(v0: float, mu: float):
    first = solve_ivp(_rhs, (0, 0.1), [0.0, v0], args=(mu,), method=METHOD, rtol=1e-11, atol=1e-13, dense_output=True)
    rest = solve_ivp(_rhs, (0.1, 20.0), first.y[:, -1], args=(mu,), method=METHOD, rtol=1e-11, atol=1e-13, events=_crossing,
                     dense_output=True)
    if not rest.t_events[0].size:
        return None
    return first, rest, float(rest.t_events[0][0]), float(rest.y_events[0][0][1])


def return_gap(v0: float, mu: float) -> float:
    o = _orbit(v0, mu)
    return (o[3] - v0) if o else -math.inf


def _first_harmonic(v0: float, mu: float) -> tuple[float, float]:
    first, rest, T, _ = _orbit(v0, mu)
    t = np.linspace(0, T, 8192, endpoint=False)
    x = np.where(t <= 0.1, first.sol(np.minimum(t, 0.1))[0], rest.sol(np.maximum(t, 0.1))[0])
    th = 2 * np.pi * t / T
    return float(math.hypot(2 * np.mean(x * np.cos(th)), 2 * np.mean(x * np.sin(th)))), 2 * math.pi / T


@lru_cache(maxsize=None)
def _roots(mu: float) -> tuple[float, ...]:
    """Section velocities v0 of every cycle at mu, smallest first (the roots of P(v0) - v0)."""
    grid = np.linspace(0.05, 14.0, 80)
    g = [return_gap(v, mu) for v in grid]
    return tuple(brentq(return_gap, a, b, args=(mu,), xtol=1e-12)
                 for a, b, ga, gb in zip(grid[:-1], grid[1:], g[:-1], g[1:])
                 if np.isfinite(ga) and np.isfinite(gb) and ga * gb < 0)


@lru_cache(maxsize=None)
def cycles(mu: float) -> list[tuple[float, float]]:
    """(A1, omega) of every cycle at mu, smallest first."""
    return [_first_harmonic(v, mu) for v in _roots(mu)]


def fold() -> float:
    """Parameter of the fold of cycles."""

    def height(mu):
        r = minimize_scalar(lambda v: -return_gap(v, mu), bounds=(2.0, 12.0), method="bounded",
                            options={"xatol": 1e-10})
        return -r.fun

    return brentq(height, -1.6, -0.6, xtol=1e-9)


def floquet_exponent(mu: float, which: int = 0) -> float:
    """Nontrivial Floquet exponent ln|P'(v0)| / T of cycle `which` (0: smallest) at mu [1/s].

    P is the return map of the section x = 0, v > 0; for a planar flow its derivative at the fixed
    point is the cycle's nontrivial multiplier (central difference, step 1e-5 of v0)."""
    v = _roots(mu)[which]
    h = 1e-5
    dP = 1.0 + (return_gap(v + h, mu) - return_gap(v - h, mu)) / (2 * h)
    T = _orbit(v, mu)[2]
    return math.log(abs(dP)) / T
