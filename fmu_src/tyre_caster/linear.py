"""Linear stability of the rectilinear motion (derivation in docs/linear_stability.md).

Two independent methods, so each checks the other:
* ``characteristic_function``: closed-form D(lambda; V) of the linearised delayed model;
  the boundary is D(i omega; V) = 0, solved by Newton on (omega, V).
* ``spectral_matrix``: Chebyshev collocation of the linearised string PDE on the patch (a method of
  lines, no delay formula used); eigenvalues give the spectral abscissa.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, fsolve

from .parameters import TyreParameters


def _damping_terms(p: TyreParameters, lam: complex, Q: complex, q_rear: complex, dq_rear: complex):
    """Linearised damping force and moment per unit psi amplitude (model.md section 8)."""
    a, l, b, sig, V = p.a, p.l, p.b, p.sigma, p.V
    if p.damping == "none" or b == 0.0:
        return 0.0, 0.0
    F = b * (2 * a * V + 2 * a * l * lam)
    M = -2.0 / 3.0 * b * a**3 * lam
    qdot_rear = V + (l + a) * lam + V * dq_rear
    if p.damping == "material":
        Ff, Fr = b * sig * (V + (l - a) * lam), b * sig * (qdot_rear - V * q_rear / sig)
    elif p.damping == "edge":
        Ff, Fr = b * sig * (V + (l - a) * lam), b * sig * (V + (l + a) * lam)
    elif p.damping == "partial":
        Ff, Fr = b * sig * lam * Q, b * sig * qdot_rear
    else:  # contact only
        Ff, Fr = 0.0, 0.0
    return F + Ff + Fr, M + (a + sig) * (Ff - Fr)


def characteristic_function(lam: complex, p: TyreParameters) -> complex:
    """D(lambda) = J lambda^2 + b_t lambda + l F(lambda) - M(lambda) for psi = e^{lambda t}."""
    a, l, k, sig, V = p.a, p.l, p.k, p.sigma, p.V
    T = 2 * a / V
    Q = (V + (l - a) * lam) / (lam + V / sig)
    eT = np.exp(-lam * T)
    if abs(lam) < 1e-8:
        E0, E1 = T - lam * T**2 / 2, T**2 / 2 - lam * T**3 / 3
    else:
        E0 = (1 - eT) / lam
        E1 = (1 - eT * (1 + lam * T)) / lam**2
    c = l - a
    I_q = Q * E0 + V * T**2 / 2 + c * (T - E0)             # int_0^T q dtau
    I_tq = Q * E1 + V * T**3 / 3 + c * (T**2 / 2 - E1)     # int_0^T tau q dtau
    int_q = V * I_q
    int_xq = V * (a * I_q - V * I_tq)
    q_rear = Q * eT + V * T + c * (1 - eT)
    dq_rear = -(-lam * Q * eT + V + c * lam * eT) / V
    Fk = k * (int_q + sig * Q + sig * q_rear)
    Mk = k * (int_xq + sig * (a + sig) * (Q - q_rear))
    Fb, Mb = _damping_terms(p, lam, Q, q_rear, dq_rear)
    return p.J_A * lam**2 + p.b_t * lam + l * (Fk + Fb) - (Mk + Mb)


def _cheb(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chebyshev points on [-1, 1] (x_0 = 1), differentiation matrix, Clenshaw-Curtis weights."""
    j = np.arange(n + 1)
    x = np.cos(np.pi * j / n)
    c = np.where((j == 0) | (j == n), 2.0, 1.0) * (-1.0) ** j
    X = np.tile(x, (n + 1, 1)).T
    dX = X - X.T
    D = np.outer(c, 1 / c) / (dX + np.eye(n + 1))
    D -= np.diag(D.sum(axis=1))
    theta = np.pi * j / n
    w = np.zeros(n + 1)
    v = np.ones(n - 1)
    if n % 2 == 0:
        w[0] = w[n] = 1.0 / (n**2 - 1)
        for kk in range(1, n // 2):
            v -= 2 * np.cos(2 * kk * theta[1:-1]) / (4 * kk**2 - 1)
        v -= np.cos(n * theta[1:-1]) / (n**2 - 1)
    else:
        w[0] = w[n] = 1.0 / n**2
        for kk in range(1, (n - 1) // 2 + 1):
            v -= 2 * np.cos(2 * kk * theta[1:-1]) / (4 * kk**2 - 1)
    w[1:-1] = 2 * v / n
    return x, D, w


def spectral_matrix(p: TyreParameters, n: int = 40) -> np.ndarray:
    """System matrix of the linearised model by Chebyshev collocation of the patch string.

    State: q(x_0 = a) = q_L, q(x_1) ... q(x_n = -a), psi, Omega.
    """
    a, l, k, sig, V, b = p.a, p.l, p.k, p.sigma, p.V, p.b
    xs, Ds, ws = _cheb(n)
    x = a * xs
    D = Ds / a
    w = ws * a
    N = n + 3
    ip, io = n + 1, n + 2
    A = np.zeros((N, N))
    # leading point: dq_L/dt = V psi + (l-a) Omega - V/sigma q_L
    A[0, 0] = -V / sig
    A[0, ip] = V
    A[0, io] = l - a
    # transport on the patch: dq/dt = V psi + (l - x) Omega + V dq/dx
    for i in range(1, n + 1):
        A[i, : n + 1] = V * D[i]
        A[i, ip] = V
        A[i, io] = l - x[i]
    A[ip, io] = 1.0
    # forces as linear functionals of the state
    Fk = np.zeros(N)
    Mk = np.zeros(N)
    Fk[: n + 1] = k * w
    Fk[0] += k * sig
    Fk[n] += k * sig
    Mk[: n + 1] = k * w * x
    Mk[0] += k * sig * (a + sig)
    Mk[n] -= k * sig * (a + sig)
    Fb = np.zeros(N)
    Mb = np.zeros(N)
    if p.damping != "none" and b > 0:
        Fb[ip] += b * 2 * a * V
        Fb[io] += b * 2 * a * l
        Mb[io] += -2.0 / 3.0 * b * a**3
        qdot_rear = np.zeros(N)
        qdot_rear[ip] = V
        qdot_rear[io] = l + a
        qdot_rear[: n + 1] += V * D[n]
        Ff = np.zeros(N)
        Fr = np.zeros(N)
        if p.damping in ("material", "edge"):
            Ff[ip], Ff[io] = b * sig * V, b * sig * (l - a)
        if p.damping == "material":
            Fr = b * sig * qdot_rear
            Fr[n] -= b * V
        elif p.damping == "edge":
            Fr[ip], Fr[io] = b * sig * V, b * sig * (l + a)
        elif p.damping == "partial":
            Ff = b * sig * A[0]
            Fr = b * sig * qdot_rear
        Fb += Ff + Fr
        Mb += (a + sig) * (Ff - Fr)
    A[io] = (-l * (Fk + Fb) + (Mk + Mb)) / p.J_A
    A[io, io] -= p.b_t / p.J_A
    return A


def spectral_abscissa(p: TyreParameters, n: int = 40) -> complex:
    """Rightmost eigenvalue of the spectral discretisation (the physically relevant mode)."""
    ev = np.linalg.eigvals(spectral_matrix(p, n))
    return ev[np.argmax(ev.real)]


@dataclass(frozen=True)
class StabilityBoundary:
    """A crossing of the stability boundary: V_cr [m/s], omega [rad/s], direction."""

    V_cr: float
    omega: float
    loses_stability: bool
    damping_option: str

    def as_dict(self) -> dict:
        return {"V_cr": self.V_cr, "omega": self.omega, "frequency_Hz": self.omega / (2 * np.pi),
                "loses_stability": self.loses_stability, "damping_option": self.damping_option}


def _refine_with_characteristic(p: TyreParameters, V0: float, w0: float) -> tuple[float, float]:
    def eqs(z):
        D = characteristic_function(1j * z[0], p.with_(V=z[1]))
        return [D.real, D.imag]

    sol, info, ier, msg = fsolve(eqs, [w0, V0], full_output=True, xtol=1e-13)
    if ier != 1:
        raise RuntimeError(f"characteristic-function refinement failed near V={V0}: {msg}")
    return float(sol[1]), float(abs(sol[0]))


#: how a boundary found on the spectral abscissa is finished: as it is, or refined on D(i omega) = 0
METHODS = ("characteristic", "spectral")


def critical_speeds(p: TyreParameters | None = None, V_min: float = 0.2, V_max: float = 12.0,
                    n_scan: int = 240, method: str = "characteristic") -> list[StabilityBoundary]:
    """All stability boundaries in [V_min, V_max], lowest first.

    The spectral abscissa is scanned on a geometric V grid; each sign change is located by brentq
    on the spectral abscissa (method="spectral") or refined by the characteristic function.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: must be one of {METHODS}")
    p = p or TyreParameters()
    Vs = np.geomspace(V_min, V_max, n_scan)
    re = [spectral_abscissa(p.with_(V=V)).real for V in Vs]
    out = []
    for i in range(n_scan - 1):
        if (re[i] < 0) != (re[i + 1] < 0):
            f = lambda V: spectral_abscissa(p.with_(V=V)).real  # noqa: E731
            Vc = brentq(f, Vs[i], Vs[i + 1], xtol=1e-12)
            wc = abs(spectral_abscissa(p.with_(V=Vc)).imag)
            if method == "characteristic":
                Vc, wc = _refine_with_characteristic(p, Vc, wc)
            out.append(StabilityBoundary(Vc, wc, re[i] < 0, p.damping))
    return out


def critical_speed(p: TyreParameters | None = None, method: str = "characteristic") -> StabilityBoundary:
    """The lowest speed at which the rectilinear motion loses stability."""
    for c in critical_speeds(p, method=method):
        if c.loses_stability:
            return c
    raise RuntimeError("no loss of stability found in the scanned speed range")
