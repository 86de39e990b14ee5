"""Correctors: find the open-loop orbit near a guess from plant evaluations.

Contract (one small interface, so better correctors can be added): a corrector gets an
:class:`EvaluationService` and a :class:`Problem` (which of parameter or target amplitude is
unknown, a centre and half-width for it, the warm-start anchor, the current A0 and omega) and
returns a :class:`Solution` with the unknown's value, or None when it finds no root. It never
talks to the FMU directly; the service counts evaluations and simulated seconds.

Baseline: the seed's surrogate corrector (Sect. 3.1-3.2): a uniform 7-node mesh, the zero problem
Phi = A1_target - A1_measured (eq. 40/43), a least-squares cubic and its root, widening the mesh
when no root lies inside.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from .evaluation import Anchor, EvalRequest
from .service import EvaluationService


@dataclass
class Problem:
    unknown: str                  # "parameter" or "amplitude"
    parameter: float              # value (or centre, if unknown)
    A1: float                     # target amplitude (or centre, if unknown)
    half_width: float
    A0: float
    omega: float
    anchor: Anchor | None
    bounds: tuple[float, float]   # admissible range of the unknown

    @property
    def centre(self) -> float:
        return self.parameter if self.unknown == "parameter" else self.A1

    def request(self, x: float) -> EvalRequest:
        if self.unknown == "parameter":
            return EvalRequest(float(x), self.A1, self.A0, self.omega, anchor=self.anchor)
        return EvalRequest(self.parameter, float(x), self.A0, self.omega, anchor=self.anchor)


@dataclass
class Solution:
    value: float
    corrector: str
    samples: list[tuple[float, float]] = field(default_factory=list)  # (unknown, Phi) of settled evaluations
    unsettled: int = 0
    note: str = ""


def cubic_root(xs: np.ndarray, ys: np.ndarray, centre: float, lo: float, hi: float, degree: int = 3) -> float | None:
    """Real root of the least-squares polynomial through (xs, ys) in [lo, hi], nearest the centre."""
    if len(xs) < degree + 1:
        return None
    scale = max(abs(hi - centre), abs(centre - lo), 1e-300)
    u = (np.asarray(xs) - centre) / scale
    c = np.polyfit(u, ys, degree)
    roots = np.roots(c)
    real = roots[np.abs(roots.imag) < 1e-9].real
    inside = real[(real >= (lo - centre) / scale) & (real <= (hi - centre) / scale)]
    if inside.size == 0:
        return None
    return float(centre + scale * inside[np.argmin(np.abs(inside))])


class Corrector(ABC):
    name: str = "corrector"

    @abstractmethod
    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        """Locate the open-loop orbit; None if there is no root near the guess."""


class SeedSurrogateCorrector(Corrector):
    """The seed's corrector: N-node uniform mesh, degree-M least-squares fit of Phi, root; widen if none."""

    name = "seed-surrogate"

    def __init__(self, nodes: int = 7, degree: int = 3, max_widen: int = 3, widen_factor: float = 2.0):
        self.nodes, self.degree, self.max_widen, self.widen_factor = nodes, degree, max_widen, widen_factor

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        half = problem.half_width
        lo_b, hi_b = problem.bounds
        samples: list[tuple[float, float]] = []
        unsettled = 0
        for attempt in range(self.max_widen + 1):
            lo = max(problem.centre - half, lo_b)
            hi = min(problem.centre + half, hi_b)
            mesh = np.linspace(lo, hi, self.nodes)
            results = service.evaluate([problem.request(x) for x in mesh])
            for x, r in zip(mesh, results):
                if r.settled:
                    A1t = problem.A1 if problem.unknown == "parameter" else x
                    samples.append((float(x), A1t - r.A1))
                else:
                    unsettled += 1
            cur = [(x, y) for x, y in samples if lo <= x <= hi]
            if len(cur) > self.degree:
                xs, ys = np.array(cur).T
                root = cubic_root(xs, ys, problem.centre, lo, hi, self.degree)
                if root is not None:
                    return Solution(root, self.name, samples, unsettled, f"mesh [{lo:.6g}, {hi:.6g}]")
            if lo <= lo_b and hi >= hi_b:
                break
            half *= self.widen_factor
        return None
