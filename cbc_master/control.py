"""PD control on the phase-locked target of the seed, eqs. (29)-(35).

Why phase-locked: an autonomous plant has no forcing to lock to, so the target's phase is taken
from the measured state itself, phi = atan2(rate, omega (angle - A0)), and only the amplitudes
A0, A1 (and, by fixed point, omega) are free.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class PhaseLockedPD:
    """M = k_p (x_t - x) + k_d (v_t - v), x_t = A0 + A1 cos(phi), v_t = omega A1 sin(phi)."""

    kp: float
    kd: float
    A1: float
    A0: float
    omega: float
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.omega) and self.omega > 0):
            raise ValueError(f"omega={self.omega!r} out of range: must be finite and > 0")
        if not (math.isfinite(self.A1) and self.A1 >= 0):
            raise ValueError(f"A1={self.A1!r} out of range: must be finite and >= 0")

    def phase(self, x: float, v: float) -> float:
        return math.atan2(v, self.omega * (x - self.A0))

    def torque(self, x: float, v: float) -> tuple[float, float, float]:
        """(torque, phase, target angle) for the measured angle x and rate v."""
        phi = math.atan2(v, self.omega * (x - self.A0))
        xt = self.A0 + self.A1 * math.cos(phi)
        if not self.enabled:
            return 0.0, phi, xt
        vt = self.omega * self.A1 * math.sin(phi)
        return self.kp * (xt - x) + self.kd * (vt - v), phi, xt
