"""Independent reference for the plain-C example plant (docs/examples/c_oscillator): shooting with scipy.

    x'' + omega0^2 x + c3 x^3 = (eps + b s^2 - g s^4) x' + F,     s = x'/omega0,   F = 0 here

Periodic orbits: Poincare section x = 0 with x' > 0; the return map P(v0) is computed with
solve_ivp (DOP853, rtol 1e-11), cycles are the roots of P(v0) - v0 (brentq), the stable one is the
outermost. The fold of cycles is where max_v0 (P(v0) - v0) reaches zero. Amplitudes are the
first-harmonic amplitude of the displacement over one period, A1 = |2/T int_0^T x e^{-i w t} dt|,
with w = 2 pi / T: the quantity the CBC master measures. The Hopf point is where the eigenvalues
of the linearisation at the origin cross the imaginary axis.

Every function takes the damping coefficient ``b`` as a keyword (default: the module constant B), so
the references of a two-parameter chart over b (Hopf point and fold of cycles per slice) come from
the same shooting. The fold's searches are scaled by first-order averaging's fold (``averaged_fold``)
and checked for b in [0.8, 2.5] (tests/test_c_oscillator_reference.py): there the fold cycle stays
well inside the softening well's barrier |x| < omega0/sqrt(|c3|).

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
B_RANGE = (0.8, 2.5)   # the b range over which the fold's brackets are checked
RTOL, ATOL = 1e-11, 1e-12
METHOD = "DOP853"  # 8th order: at rtol 1e-11 several times fewer steps than RK45, the same orbits to 1e-11
V_MAX = 11.0      # section velocities searched: the softening well's separatrix is at v0 = omega0^2/sqrt(2|c3|) = 12.5
X_BARRIER = OMEGA0 / math.sqrt(abs(C3))      # the top of the softening well's potential barrier (3.54)
_T_SPLIT = 0.1    # the section is also crossed at t = 0: integrate past it before looking for the return


def rhs(t, y, eps, F=0.0, b=B):
    x, v = y
    s2 = (v / OMEGA0) ** 2
    return [v, -OMEGA0**2 * x - C3 * x**3 + (eps + b * s2 - G * s2 * s2) * v + F]


def _crossing(t, y, eps, F=0.0, b=B):
    return y[0]


_crossing.direction = 1
_crossing.terminal = True


def _escape(t, y, eps, F=0.0, b=B):
    """Zero when |x| reaches 1.5 X_BARRIER: past the barrier the spring pushes outwards and the orbit
    escapes to infinity in finite time (without this event solve_ivp crawls after it)."""
    return abs(y[0]) - 1.5 * X_BARRIER


_escape.terminal = True


def _orbit(v0: float, eps: float, b: float = B):
    args = (eps, 0.0, b)
    first = solve_ivp(rhs, (0, _T_SPLIT), [0.0, v0], args=args, method=METHOD, rtol=RTOL, atol=ATOL, events=_escape,
                      dense_output=True)
    if first.t_events[0].size:
        return None
    rest = solve_ivp(rhs, (_T_SPLIT, 20.0), first.y[:, -1], args=args, method=METHOD, rtol=RTOL, atol=ATOL,
                     events=(_crossing, _escape), dense_output=True)
    if not rest.t_events[0].size:
        return None
    return first, rest, float(rest.t_events[0][0]), float(rest.y_events[0][0][1])


def return_gap(v0: float, eps: float, b: float = B) -> float:
    """P(v0) - v0 on the section x = 0, x' > 0 (-inf when the orbit does not return: it escapes over the barrier)."""
    o = _orbit(v0, eps, b)
    return (o[3] - v0) if o else -math.inf


def first_harmonic(t: np.ndarray, x: np.ndarray, T: float) -> float:
    """|2/T int_0^T x e^{-i w t} dt| for samples on a uniform grid over one period (endpoint excluded)."""
    return float(abs(2 * np.mean(x * np.exp(-2j * np.pi * t / T))))


def _samples(v0: float, eps: float, b: float = B) -> tuple[np.ndarray, np.ndarray, float]:
    first, rest, T, _ = _orbit(v0, eps, b)
    t = np.linspace(0, T, 8192, endpoint=False)
    x = np.where(t <= _T_SPLIT, first.sol(np.minimum(t, _T_SPLIT))[0], rest.sol(np.maximum(t, _T_SPLIT))[0])
    return t, x, T


def _harmonic(v0: float, eps: float, b: float = B) -> tuple[float, float]:
    t, x, T = _samples(v0, eps, b)
    return first_harmonic(t, x, T), 2 * math.pi / T


def max_displacement(v0: float, eps: float, b: float = B) -> float:
    """max |x| over the orbit through (0, v0): below X_BARRIER for a cycle inside the softening well."""
    return float(np.max(np.abs(_samples(v0, eps, b)[1])))


@lru_cache(maxsize=None)
def cycles(eps: float, b: float = B) -> tuple[tuple[float, float, float], ...]:
    """(v0, A1, omega) of every cycle at eps, innermost first (v0: velocity at the section x = 0)."""
    grid = np.linspace(0.05, V_MAX, 56)
    g = [return_gap(v, eps, b) for v in grid]
    out = []
    for lo, hi, glo, ghi in zip(grid[:-1], grid[1:], g[:-1], g[1:]):
        if np.isfinite(glo) and np.isfinite(ghi) and glo * ghi < 0:
            v = brentq(return_gap, lo, hi, args=(eps, b), xtol=1e-13)
            out.append((v, *_harmonic(v, eps, b)))
    return tuple(out)


def cycle(eps: float, which: str = "stable", b: float = B) -> tuple[float, float]:
    """(A1, omega) of the stable (outermost) or unstable (inner) cycle at eps; ValueError if there is none."""
    cs = cycles(float(eps), float(b))
    if which == "stable":
        # outermost cycle; it is attracting when the gap changes sign from + to - across it
        if cs and return_gap(cs[-1][0] * 1.02, eps, b) < 0:
            return cs[-1][1], cs[-1][2]
    elif which == "unstable":
        if len(cs) >= 2 or (len(cs) == 1 and return_gap(cs[0][0] * 1.02, eps, b) > 0):
            return cs[0][1], cs[0][2]
    else:
        raise ValueError(f"which={which!r}: expected 'stable' or 'unstable'")
    raise ValueError(f"no {which} cycle at eps={eps} (b={b})")


def _v_window(b: float) -> tuple[float, float]:
    """Section velocities searched for the fold: around averaging's fold velocity omega0 sqrt(3 b/(5 g))."""
    v_avg = OMEGA0 * averaged_fold(b)[1]
    return 0.45 * v_avg, min(1.6 * v_avg, V_MAX)


def _height(eps: float, b: float = B) -> tuple[float, float]:
    """(max over v0 of P(v0) - v0 between the cycles, its v0): zero at the fold, negative beyond it.

    A coarse scan of the window first (the gap also tends to 0- as v0 -> 0 when eps < 0, so a local
    search alone could run to the origin), then a bounded search between the best grid point's neighbours.
    """
    lo, hi = _v_window(b)
    grid = np.linspace(lo, hi, 13)
    g = [return_gap(v, eps, b) for v in grid]
    i = int(np.argmax(g))
    r = minimize_scalar(lambda v: -return_gap(v, eps, b), bounds=(grid[max(i - 1, 0)], grid[min(i + 1, 12)]),
                        method="bounded", options={"xatol": 1e-9})
    return (-r.fun, r.x) if -r.fun >= g[i] else (g[i], grid[i])


def _eps_bracket(b: float) -> tuple[float, float]:
    """A sign change of _height around averaging's fold (the softening spring moves the fold a little)."""
    e_avg = averaged_fold(b)[0]
    lo, hi = 1.35 * e_avg, 0.65 * e_avg
    for _ in range(6):
        if _height(lo, b)[0] < 0 < _height(hi, b)[0]:
            return lo, hi
        lo, hi = lo * 1.3, hi * 0.7
    raise RuntimeError(f"no fold of cycles bracketed for b={b}")


def fold_point(b: float = B) -> tuple[float, float, float, float]:
    """(eps_fold, A1, omega, v0) of the fold of cycles at b: where the stable and the unstable cycle meet."""
    return _fold_point(float(b))


@lru_cache(maxsize=None)
def _fold_point(b: float) -> tuple[float, float, float, float]:
    eps_f = brentq(lambda e: _height(e, b)[0], *_eps_bracket(b), xtol=1e-10)
    v0 = _height(eps_f, b)[1]
    return (eps_f, *_harmonic(v0, eps_f, b), v0)


def fold(b: float = B) -> tuple[float, float]:
    """(eps_fold, A1_fold): the fold of cycles, where the stable and the unstable cycle meet."""
    return fold_point(b)[:2]


def fold_omega(b: float = B) -> float:
    return fold_point(b)[2]


def hopf(b: float = B) -> tuple[float, float]:
    """(eps_H, omega_H): the eigenvalues of the linearisation at x = x' = 0 cross the imaginary axis.

    b enters only the cubic and quintic damping terms (b s^2 x'), which vanish in the linearisation:
    the Hopf point is eps_H = 0, omega_H = omega0 for every b (b decides only that it is subcritical, b > 0).
    """

    def jac(eps):
        return np.array([[0.0, 1.0], [-OMEGA0**2, eps]])

    eps_h = brentq(lambda e: float(np.max(np.linalg.eigvals(jac(e)).real)), -1.0, 1.0, xtol=1e-14)
    return eps_h, float(np.max(np.abs(np.linalg.eigvals(jac(eps_h)).imag)))


def averaged_fold(b: float = B) -> tuple[float, float]:
    """First-order averaging (c3 = 0): eps_fold = -9 b^2 / (40 g), velocity amplitude/omega0 = sqrt(3 b / (5 g))."""
    return -9 * b**2 / (40 * G), math.sqrt(3 * b / (5 * G))
