"""An emulated test rig between the master and a plant FMU: what a treadmill adds to a perfect plant.

Why here and not in the plant: a lab's noise, sensors and actuator belong to the rig, not to the
physics, and any plant FMU (ours or one we did not write) should meet the same rig. The master sees
the plant only through :class:`~cbc_master.rig.Rig`, which passes every measurement through
:meth:`RigEmulator.sense` and every command through :meth:`RigEmulator.actuate`.

Signal path of one communication step k (dt):

- process: a disturbance d_k (white noise through a first-order low-pass, stationary RMS
  ``disturbance_rms``) is added to the applied input; a tunable parameter is multiplied by
  1 + r_k (the same kind of noise, RMS ``parameter_ripple``), like a belt-speed ripple;
- sensors, sampled every ``sample_steps`` steps and held between: angle + white noise, quantised to
  the encoder's step; the rate is the plant's, the plant's plus white noise, or *derived* as a rig
  derives it, the difference of the measured angle over the sample interval through a first-order
  low-pass at ``rate_filter``;
- actuator: the command reaches the actuator ``latency`` steps later, is saturated at
  ``torque_limit`` and passes a first-order lag of time constant ``lag``.

Determinism: the noise stream is reseeded from (``seed``, a key) at the start of each evaluation
and of each anchor run (evaluation.py), and the emulator's state (filters, delay line, held sample,
random generator) is part of every FMU snapshot, so an evaluation gives the same numbers in any
process, after a resume, and with any number of workers.
"""
from __future__ import annotations

import hashlib
import math
from collections import deque

import numpy as np

from .rig_file import Emulator

__all__ = ["Emulator", "RigEmulator", "ar1_coefficient"]


def ar1_coefficient(bandwidth: float, dt: float) -> float:
    """Pole of the sampled first-order low-pass with corner `bandwidth` [Hz] at step `dt`."""
    return math.exp(-2.0 * math.pi * bandwidth * dt)


class _ColouredNoise:
    """x_{k+1} = a x_k + sqrt(1 - a^2) sigma xi_k: stationary, RMS sigma, corner at the given bandwidth.
    Started from its stationary distribution, so its RMS holds from the first sample."""

    def __init__(self, sigma: float, bandwidth: float, dt: float):
        self.sigma = sigma
        self.a = ar1_coefficient(bandwidth, dt)
        self.b = math.sqrt(1.0 - self.a * self.a) * sigma
        self.x = math.nan

    def next(self, rng: np.random.Generator) -> float:
        if self.sigma == 0.0:
            return 0.0
        if not math.isfinite(self.x):
            self.x = self.sigma * float(rng.standard_normal())
        else:
            self.x = self.a * self.x + self.b * float(rng.standard_normal())
        return self.x


class RigEmulator:
    """The rig between master and plant: call :meth:`sense` once per communication step before the
    control law, :meth:`actuate` with the command, and :meth:`parameter_factor` for a tunable
    parameter's ripple (in that order, once each per step; rig.py does)."""

    def __init__(self, settings: Emulator, dt: float):
        self.s = settings
        self.dt = dt
        #: pole of the derived rate's low-pass at the sample interval
        self.rate_pole = ar1_coefficient(settings.rate_filter, settings.sample_steps * dt)
        self.rng = np.random.default_rng(settings.seed)
        self.reset()

    # ---- state --------------------------------------------------------------------------------------
    def reset(self) -> None:
        """A rig switched on with the plant at rest: empty delay line, filters at zero (a cold start)."""
        s, dt = self.s, self.dt
        self.disturbance = _ColouredNoise(s.disturbance_rms, s.disturbance_bandwidth, dt)
        self.ripple = _ColouredNoise(s.parameter_ripple, s.parameter_ripple_bandwidth, dt)
        self.queue: deque[float] = deque([0.0] * s.latency)
        self.actuator = 0.0           # output of the lag
        self.held: tuple[float, float] | None = None   # the sample the master sees
        self.last_angle: float | None = None           # previous sampled angle (derived rate)
        self.rate_state = 0.0
        self.steps = 0

    def reseed(self, *keys: str) -> None:
        """A new noise stream fixed by the rig's seed and the keys (an evaluation's request)."""
        h = hashlib.sha256("\x1f".join(keys).encode()).digest()
        self.rng = np.random.default_rng([self.s.seed, int.from_bytes(h[:8], "little")])

    def state(self) -> tuple:
        return (self.disturbance.x, self.ripple.x, tuple(self.queue), self.actuator, self.held,
                self.last_angle, self.rate_state, self.steps, self.rng.bit_generator.state)

    def set_state(self, st: tuple) -> None:
        (self.disturbance.x, self.ripple.x, queue, self.actuator, self.held, self.last_angle, self.rate_state,
         self.steps, rng_state) = st
        self.queue = deque(queue)
        self.rng.bit_generator.state = rng_state

    # ---- the signal path ----------------------------------------------------------------------------
    def quantise(self, angle: float) -> float:
        q = self.s.quantum
        return q * math.floor(angle / q + 0.5) if q else angle

    def sense(self, angle: float, rate: float) -> tuple[float, float]:
        """What the master measures this step from the plant's true angle and rate."""
        s = self.s
        if self.held is None or self.steps % s.sample_steps == 0:
            x = angle + (s.angle_noise * float(self.rng.standard_normal()) if s.angle_noise else 0.0)
            x = self.quantise(x)
            if s.rate == "derived":
                h = s.sample_steps * self.dt
                raw = 0.0 if self.last_angle is None else (x - self.last_angle) / h
                self.last_angle = x
                a = self.rate_pole
                self.rate_state = a * self.rate_state + (1.0 - a) * raw
                v = self.rate_state
            elif s.rate == "measured":
                v = rate + (s.rate_noise * float(self.rng.standard_normal()) if s.rate_noise else 0.0)
            else:
                v = rate
            self.held = (x, v)
        self.steps += 1
        return self.held

    def actuate(self, command: float) -> float:
        """The input the plant receives this step for the master's command."""
        s = self.s
        if s.latency:
            self.queue.append(command)
            command = self.queue.popleft()
        if s.torque_limit is not None:
            command = min(max(command, -s.torque_limit), s.torque_limit)
        if s.lag > 0:
            self.actuator += (1.0 - math.exp(-self.dt / s.lag)) * (command - self.actuator)
            command = self.actuator
        return command + self.disturbance.next(self.rng)

    def parameter_factor(self) -> float:
        """1 + this step's ripple of a tunable parameter."""
        return 1.0 + self.ripple.next(self.rng)
