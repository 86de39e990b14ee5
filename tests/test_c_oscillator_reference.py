"""The shooting reference of the plain-C example plant (tests/c_oscillator_reference.py) as a function of b.

The two-parameter chart over b is checked against ``ref.fold(b=...)`` and ``ref.hopf(b=...)``; here that
reference is checked against an independent computation of the fold of cycles: another Poincare section
(the turning point x' = 0, x > 0, instead of x = 0), another integrator (DOP853 instead of RK45, tighter
tolerance), and another fold condition (Newton on the extended system Q = 0, dQ/dx0 = 0 instead of
brentq on the height of the return gap), with its own first-harmonic amplitude. About 25 s.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c_oscillator_reference as ref  # noqa: E402

sys.path.pop(0)

W0, C3, G = 5.0, -2.0, 0.75  # the example plant's constants, written out again (not read from ref)


def _f(t, y, eps, b):
    x, v = y
    s2 = (v / W0) ** 2
    return [v, -W0**2 * x - C3 * x**3 + (eps + b * s2 - G * s2 * s2) * v]


def _turn(t, y, eps, b):  # x' = 0 falling through zero: the turning point at x > 0
    return y[1]


_turn.direction = -1
_turn.terminal = True


def _period(x0: float, eps: float, b: float) -> tuple[float, float]:
    """(T, x at return): from the turning point (x0, 0) to the next turning point at x > 0 (the one at
    x < 0 has x' rising through 0). The first 0.1 s is integrated apart: the start itself is on the section."""
    first = solve_ivp(_f, (0.0, 0.1), [x0, 0.0], args=(eps, b), method="DOP853", rtol=1e-12, atol=1e-13)
    r = solve_ivp(_f, (0.1, 20.0), first.y[:, -1], args=(eps, b), method="DOP853", rtol=1e-12, atol=1e-13,
                  events=_turn)
    assert r.t_events[0].size, "no return to the turning-point section"
    return float(r.t_events[0][0]), float(r.y_events[0][0][0])


def _Q(x0: float, eps: float, b: float) -> float:
    return _period(x0, eps, b)[1] - x0


def independent_fold(b: float) -> tuple[float, float, float]:
    """(eps_fold, A1, omega): Q(x0) = 0 and Q'(x0) = 0 on the turning-point section, started from averaging."""
    d = 1e-4

    def F(z):
        eps, x0 = z
        qp, qm = _Q(x0 + d, eps, b), _Q(x0 - d, eps, b)
        return [_Q(x0, eps, b), (qp - qm) / (2 * d)]

    eps0, s_amp = -9 * b**2 / (40 * G), math.sqrt(3 * b / (5 * G))
    (eps, x0), info, ier, msg = fsolve(F, [eps0, s_amp], full_output=True, xtol=1e-11)
    assert ier == 1, msg
    T, _ = _period(x0, eps, b)
    t = np.linspace(0.0, T, 4096, endpoint=False)
    x = solve_ivp(_f, (0.0, T), [x0, 0.0], args=(eps, b), method="DOP853", rtol=1e-12, atol=1e-13, t_eval=t).y[0]
    A1 = 2 * abs(np.fft.fft(x)[1]) / t.size
    return float(eps), float(A1), 2 * math.pi / T


@pytest.mark.parametrize("b", [ref.B_RANGE[0], ref.B_RANGE[1]])
def test_fold_against_turning_point_section_and_newton(b):
    eps_f, A1, omega, v0 = ref.fold_point(b=b)
    e_ind, A_ind, w_ind = independent_fold(b)
    assert eps_f == pytest.approx(e_ind, abs=2e-6)
    assert A1 == pytest.approx(A_ind, rel=1e-5)
    assert omega == pytest.approx(w_ind, rel=1e-6)
    # the fold cycle is far inside the softening well: its largest |x| is well under the barrier
    assert ref.max_displacement(v0, eps_f, b=b) < 0.5 * ref.X_BARRIER
    # two cycles just above the fold (the return gap rises above zero between them), none just below
    assert ref._height(eps_f + 0.005, b=b)[0] > 0 > ref._height(eps_f - 0.005, b=b)[0]
    # averaging (c3 = 0) is close; the softening spring moves the fold by under 1 %
    assert eps_f == pytest.approx(ref.averaged_fold(b=b)[0], rel=1e-2)


def test_defaults_unchanged():
    """Every b-less call is the b = B call, with the values of docs/examples/c_oscillator/README.md."""
    assert ref.fold() == ref.fold(b=ref.B) == ref.fold_point(ref.B)[:2]
    eps_f, A1 = ref.fold()
    assert eps_f == pytest.approx(-0.672678, abs=1e-6) and A1 == pytest.approx(1.129276, abs=1e-6)
    assert ref.fold_omega() == pytest.approx(4.80356, abs=1e-5)
    assert ref.cycle(-0.3, "unstable") == ref.cycle(-0.3, "unstable", b=ref.B)
    assert ref.cycle(-0.3, "unstable")[0] == pytest.approx(0.557279, abs=1e-6)


def test_hopf_does_not_depend_on_b():
    """b multiplies s^2 x', which is cubic: the linearisation, hence the Hopf point, is eps = 0, omega0."""
    for b in (0.8, 1.5, 2.5):
        eps_h, om_h = ref.hopf(b=b)
        assert abs(eps_h) < 1e-12 and om_h == pytest.approx(ref.OMEGA0, rel=1e-12)
