"""Independent reference for the plain-C example plant (docs/examples/c_oscillator): shooting with scipy.

    x'' + omega0^2 x + c3 x^3 = (eps + b s^2 - g s^4) x' + F,     s = x'/omega0,   F = 0 here

Periodic orbits: Poincare section x = 0 with x' > 0; the return map P(v0) is computed with
solve_ivp (rtol 1e-11), cycles are the roots of P(v0) - v0 (brentq), the stable one is the
outermost. The fold of cycles is where max_v0 (P(v0) - v0) reaches zero. Amplitudes are the
first-harmonic amplitude of the displacement over one period, A1 = |2/T int_0^T x e^{-i w t} dt|,
with w = 2 pi / T: the quantity the CBC master measures. The Hopf point is where the eigenvalues
of the linearisation at the origin cross the imaginary axis.

The constants are this module's own (the test checks that the FMU's start values equal them);
nothing here imports the FMU or its build script.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

OMEGA0, C3, B, G = 5.0, -2.0, 1.5, 0.75
EPS_RANGE = (-3.0, 1.0)
RTOL, ATOL = 1e-11, 1e-12
V_MAX = 11.0      # section velocities searched: the softening well's separatrix is at v0 = omega0^2/sqrt(2|c3|) = 12.5
_T_SPLIT = 0.1    # the section is also crossed at t = 0: integrate past it before looking for the return


def rhs(t, y, eps, F=0.0):
    x, v = y
    s2 = (v / OMEGA0) ** 2
    return [v, -OMEGA0**2 * x - C3 * x**3 + (eps + B * s2 - G * s2 * s2) * v + F]


def _crossing(t, y, eps, F=0.0):
    return y[0]


_crossing.direction = 1
_crossing.terminal = True


def _orbit(v0: float, eps: float):
    first = solve_ivp(rhs, (0, _T_SPLIT), [0.0, v0], args=(eps,), rtol=RTOL, atol=ATOL, dense_output=True)
    rest = solve_ivp(rhs, (_T_SPLIT, 20.0), first.y[:, -1], args=(eps,), rtol=RTOL, atol=ATOL, events=_crossing,
                     dense_output=True)
    if not rest.t_events[0].size:
        return None
    return first, rest, float(rest.t_events[0][0]), float(rest.y_events[0][0][1])


def return_gap(v0: float, eps: float) -> float:
    """P(v0) - v0 on the section x = 0, x' > 0 (-inf when the orbit does not return)."""
    o = _orbit(v0, eps)
    return (o[3] - v0) if o else -math.inf


def first_harmonic(t: np.ndarray, x: np.ndarray, T: float) -> float:
    """|2/T int_0^T x e^{-i w t} dt| for samples on a uniform grid over one period (endpoint excluded)."""
    return float(abs(2 * np.mean(x * np.exp(-2j * np.pi * t / T))))


def _harmonic(v0: float, eps: float) -> tuple[float, float]:
    first, rest, T, _ = _orbit(v0, eps)
    t = np.linspace(0, T, 8192, endpoint=False)
    x = np.where(t <= _T_SPLIT, first.sol(np.minimum(t, _T_SPLIT))[0], rest.sol(np.maximum(t, _T_SPLIT))[0])
    return first_harmonic(t, x, T), 2 * math.pi / T


@lru_cache(maxsize=None)
def cycles(eps: float) -> tuple[tuple[float, float, float], ...]:
    """(v0, A1, omega) of every cycle at eps, innermost first (v0: velocity at the section x = 0)."""
    grid = np.linspace(0.05, V_MAX, 56)
    g = [return_gap(v, eps) for v in grid]
    out = []
    for a, b, ga, gb in zip(grid[:-1], grid[1:], g[:-1], g[1:]):
        if np.isfinite(ga) and np.isfinite(gb) and ga * gb < 0:
            v = brentq(return_gap, a, b, args=(eps,), xtol=1e-13)
            out.append((v, *_harmonic(v, eps)))
    return tuple(out)


def cycle(eps: float, which: str = "stable") -> tuple[float, float]:
    """(A1, omega) of the stable (outermost) or unstable (inner) cycle at eps; ValueError if there is none."""
    cs = cycles(float(eps))
    if which == "stable":
        # outermost cycle; it is attracting when the gap changes sign from + to - across it
        if cs and return_gap(cs[-1][0] * 1.02, eps) < 0:
            return cs[-1][1], cs[-1][2]
    elif which == "unstable":
        if len(cs) >= 2 or (len(cs) == 1 and return_gap(cs[0][0] * 1.02, eps) > 0):
            return cs[0][1], cs[0][2]
    else:
        raise ValueError(f"which={which!r}: expected 'stable' or 'unstable'")
    raise ValueError(f"no {which} cycle at eps={eps}")


def _height(eps: float) -> tuple[float, float]:
    """(max over v0 of P(v0) - v0 between the cycles, its v0): zero at the fold, negative beyond it."""
    r = minimize_scalar(lambda v: -return_gap(v, eps), bounds=(2.5, 9.0), method="bounded", options={"xatol": 1e-9})
    return -r.fun, r.x


@lru_cache(maxsize=None)
def fold() -> tuple[float, float]:
    """(eps_fold, A1_fold): the fold of cycles, where the stable and the unstable cycle meet."""
    eps_f = brentq(lambda e: _height(e)[0], -0.9, -0.45, xtol=1e-10)
    return eps_f, _harmonic(_height(eps_f)[1], eps_f)[0]


@lru_cache(maxsize=None)
def fold_omega() -> float:
    eps_f = fold()[0]
    return _harmonic(_height(eps_f)[1], eps_f)[1]


def hopf() -> tuple[float, float]:
    """(eps_H, omega_H): the eigenvalues of the linearisation at x = x' = 0 cross the imaginary axis."""

    def growth(eps):
        J = np.array([[0.0, 1.0], [-OMEGA0**2, eps]])
        return float(np.max(np.linalg.eigvals(J).real))

    eps_h = brentq(growth, -1.0, 1.0, xtol=1e-14)
    J = np.array([[0.0, 1.0], [-OMEGA0**2, eps_h]])
    return eps_h, float(np.max(np.abs(np.linalg.eigvals(J).imag)))


def averaged_fold() -> tuple[float, float]:
    """First-order averaging (c3 = 0): eps_fold = -9 b^2 / (40 g), velocity amplitude/omega0 = sqrt(3 b / (5 g))."""
    return -9 * B**2 / (40 * G), math.sqrt(3 * B / (5 * G))
