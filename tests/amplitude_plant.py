"""An averaged plant for the continuation layer: the amplitude obeys dA/dt = f(A, mu) in closed form.

Why: the paths of ``continuation.py`` that only the tyre reaches (its fold, the strongly attracting
full-sliding side whose held orbits the control hardly moves off the branch, the corner of a sharp
fold) need minutes of tyre simulation; this stand-in for the evaluation service has the same
features and answers in milliseconds, with an exact branch and exact Floquet exponents to test
against.

    f(A, mu) = s A (mu + A^2 - A^4)

is the normal form of a subcritical Hopf point (mu = 0) whose unstable branch of periodic orbits
folds back at A^2 = 1/2, mu = -1/4 into a stable one: on the branch mu = A^4 - A^2 and the Floquet
exponent (the amplitude's growth rate near the orbit) is df/dA = s (2 A^2 - 4 A^4). Held by a
control of gain g, the amplitude settles where f(A) + g (A_target - A) = 0, so
d A_held / d A_target = g / (g - f'), well below 1 where the orbit attracts strongly: the stiff orbit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from cbc_master.evaluation import EvalResult
from cbc_master.records import make_point
from cbc_master.rig_file import Continuation, MeasureSettings
from cbc_master.service import Cost

PERIOD = 2 * math.pi   # omega = 1


def branch_mu(A: float) -> float:
    """The parameter of the periodic orbit of amplitude A."""
    return A**4 - A**2


def branch_A(mu: float, side: int) -> float:
    """Amplitude of the orbit at mu: side -1 the unstable branch, +1 the stable one."""
    return math.sqrt((1 + side * math.sqrt(1 + 4 * mu)) / 2)


def corner_mu(A: float, A_c: float, k: float) -> float:
    """A branch with a corner instead of a smooth fold: mu = -A^2 up to A_c (unstable), then rising
    with slope k (stable, exponent -s k A: strongly attracting, like the tyre's full sliding)."""
    return -A * A if A <= A_c else -A_c * A_c + k * (A - A_c)


def exponent(A: float, s: float = 1.0) -> float:
    """Floquet exponent of the orbit of amplitude A [1/s]."""
    return s * (2 * A**2 - 4 * A**4)


def settings(**kw) -> Continuation:
    base = dict(start=-0.1, A1_step=0.04, A1_min=0.1, A1_max=1.2, dV=0.01, dA=0.02, anchor_time=10.0,
                certificate_delta=0.04, certificate_delta_min=1e-3, certificate_periods=4.0,
                certificate_noise=0.002, certificate_stiff=0.15)
    return Continuation(**{**base, **kw})


@dataclass
class AmplitudePlant:
    """The evaluation service's contract (``cfg``, ``cost``, ``evaluate``) for f above; every
    request is recorded in `seen`. Holds whose target lies in `lost` = (mu_min, A_min) (mu below
    mu_min and target above A_min) do not settle: a region the control cannot hold, as at a corner."""

    s: float = 1.0
    g: float = 2.0
    corner: tuple[float, float] | None = None   # (A_c, k): the branch turns sharply at A_c (see corner_mu)
    continuation: Continuation = field(default_factory=settings)
    lost: tuple[float, float] | None = None
    cost: Cost = field(default_factory=Cost)
    seen: list = field(default_factory=list)

    def __post_init__(self):
        self.cfg = SimpleNamespace(parameter="mu", parameter_range=(-1.0, 0.5), continuation=self.continuation,
                                   measure=MeasureSettings())

    def mu_of(self, A: float) -> float:
        return branch_mu(A) if self.corner is None else corner_mu(A, *self.corner)

    def f(self, A: float, mu: float) -> float:
        return self.s * A * (mu - self.mu_of(A))

    def held(self, mu: float, target: float) -> float:
        """The held amplitude: the one root of f(A) + g (target - A) (g beats the largest f', so the
        left side falls monotonically in A), by bisection."""
        lo, hi = 0.0, 2.0
        h = lambda A: self.f(A, mu) + self.g * (target - A)  # noqa: E731
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if h(mid) > 0 else (lo, mid)
        return 0.5 * (lo + hi)

    def release(self, mu: float, A: float, periods: int) -> list[float]:
        """Amplitudes at the middle of each released period (RK4, 200 steps a period)."""
        out, n, dt, t = [], 200, PERIOD / 200, 0.0
        for k in range(periods):
            for _ in range(n):
                if A > 3.0 or A < 1e-12:
                    break
                k1 = self.f(A, mu)
                k2 = self.f(A + 0.5 * dt * k1, mu)
                k3 = self.f(A + 0.5 * dt * k2, mu)
                k4 = self.f(A + dt * k3, mu)
                A += dt * (k1 + 2 * k2 + 2 * k3 + k4) / 6
                t += dt
                if abs(t - (k + 0.5) * PERIOD) < 0.5 * dt:
                    out.append(A)
        return out

    def evaluate(self, requests):
        out = []
        for r in requests:
            self.seen.append(r)
            self.cost.evaluations += 1
            self.cost.sim_time += 20.0 + r.release * PERIOD
            if self.lost and r.parameter < self.lost[0] and r.A1 > self.lost[1]:
                out.append(EvalResult.failed("hold lost", 20.0, 0.0))
                continue
            A = self.held(r.parameter, r.A1)
            periods = int(r.release)
            amps = self.release(r.parameter, A, periods) if periods else []
            u = self.g * (r.A1 - A)
            out.append(EvalResult(True, A, 0.0, 1.0, A, 0.0, abs(u), abs(u), u, 0.0, 1.0, {}, 20.0, 0.0, 10,
                                  release_amplitudes=amps,
                                  release_times=[20.0 + k * PERIOD for k in range(len(amps))],
                                  release_lengths=[PERIOD] * len(amps), release_start=20.0 if periods else math.nan,
                                  R_mean=A, top=A))
        return out

    def stable_point(self, mu: float):
        """The stable orbit at mu as an open-loop sweep would give it."""
        A = branch_A(mu, +1) if self.corner is None else self.corner[0] + (mu + self.corner[0]**2) / self.corner[1]
        res = EvalResult(True, A, 0.0, 1.0, A, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, {}, 50.0, 0.0, 10, R_mean=A)
        return make_point("stable-openloop", "open-loop run", mu, math.nan, res, 1, 50.0, 0.0, stability="stable")


def on_branch(points, tol: float) -> list:
    """The points further than `tol` in mu from the exact branch at their A1."""
    return [(p.parameter, p.A1) for p in points if abs(p.parameter - branch_mu(p.A1)) > tol]


__all__ = ["AmplitudePlant", "branch_mu", "branch_A", "exponent", "settings", "on_branch"]
