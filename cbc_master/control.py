"""PD control on the phase-locked target of the seed, eqs. (29)-(35), optionally shape-matched.

Why phase-locked: an autonomous plant has no forcing to lock to, so the target's phase is taken
from the measured state itself, phi = atan2(rate, omega (angle - A0)), and only the amplitudes
A0, A1 (and, by fixed point, omega) are free.

In the plane (angle - A0, rate/omega) the seed's target is a circle of radius A1. Written in polar
form the control error is purely radial,

    x_t - x = (R_t(phi) - R) cos(phi),   v_t - v = omega (R_t(phi) - R) sin(phi),

so a target radius R_t(phi) = A1 + sum_k (c_k cos k phi + s_k sin k phi) whose higher harmonics
follow the measured orbit (a fixed point, like A0 and omega) leaves only the mean radius to solve
for; where that zero problem is met the control vanishes along the whole orbit (up to the K
harmonics kept), which removes the seed's bias on non-circular orbits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class PhaseLockedPD:
    """M = k_p (x_t - x) + k_d (v_t - v) on the target curve of radius R_t(phi) about (A0, 0)."""

    kp: float
    kd: float
    A1: float
    A0: float
    omega: float
    enabled: bool = True
    shape: list[float] = field(default_factory=list)  # c_1, s_1, ..., c_K, s_K (empty: the seed's circle)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.omega) and self.omega > 0):
            raise ValueError(f"omega={self.omega!r} out of range: must be finite and > 0")
        if not (math.isfinite(self.A1) and self.A1 >= 0):
            raise ValueError(f"A1={self.A1!r} out of range: must be finite and >= 0")

    def radius(self, phi: float) -> float:
        r = self.A1
        for k in range(len(self.shape) // 2):
            r += self.shape[2 * k] * math.cos((k + 1) * phi) + self.shape[2 * k + 1] * math.sin((k + 1) * phi)
        return r

    def torque(self, x: float, v: float) -> tuple[float, float, float]:
        """(torque, phase, target angle) for the measured angle x and rate v."""
        phi = math.atan2(v, self.omega * (x - self.A0))
        r = self.radius(phi) if self.shape else self.A1
        xt = self.A0 + r * math.cos(phi)
        if not self.enabled:
            return 0.0, phi, xt
        vt = self.omega * r * math.sin(phi)
        return self.kp * (xt - x) + self.kd * (vt - v), phi, xt
