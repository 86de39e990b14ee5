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

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .evaluation import Anchor, EvalRequest
from .records import growth_rate
from .service import EvaluationService


@dataclass
class Problem:
    """unknown "parameter": solve for the parameter at target A1; "amplitude": for the target at
    the parameter; "line": for x on the line (parameter, A1) + x * direction (pseudo-arclength)."""

    unknown: str                  # "parameter", "amplitude" or "line"
    parameter: float              # value (or centre, if unknown)
    A1: float                     # target amplitude (or centre, if unknown)
    half_width: float
    A0: float
    omega: float
    anchor: Anchor | None
    bounds: tuple[float, float]   # admissible range of the unknown
    harmonics: int = 0            # shape-matched target (control.py) when > 0
    polished: bool = False        # already re-solved around a root found on a widened mesh
    direction: tuple[float, float] = (0.0, 0.0)  # (d parameter, d A1) per unit x, for "line"
    offset: float = 0.0           # bracket half-width in the unknown (BracketCorrector; 0: a quarter of half_width)
    release: float = 0.0          # BracketCorrector: release each hold for this many periods (the certificate)
    refine: bool = False          # BracketCorrector: a third hold (no release) at the chord's root places the root
    curvature: float = math.nan   # BracketCorrector, not refining: Phi's relative bend measured at an earlier point
                                  # (Solution.curvature), which corrects the chord's root instead of a third hold

    @property
    def centre(self) -> float:
        return {"parameter": self.parameter, "amplitude": self.A1, "line": 0.0}[self.unknown]

    def at(self, x: float) -> tuple[float, float]:
        """(parameter, target amplitude) of the unknown's value x."""
        if self.unknown == "parameter":
            return float(x), self.A1
        if self.unknown == "amplitude":
            return self.parameter, float(x)
        return self.parameter + x * self.direction[0], self.A1 + x * self.direction[1]

    def recentred(self, x: float) -> "Problem":
        p, a = self.at(x)
        return replace(self, parameter=p, A1=a, polished=True,
                       bounds=(self.bounds[0] - x, self.bounds[1] - x) if self.unknown == "line" else self.bounds)

    def request(self, x: float) -> EvalRequest:
        p, a = self.at(x)
        return EvalRequest(p, a, self.A0, self.omega, anchor=self.anchor, harmonics=self.harmonics)


@dataclass
class Solution:
    value: float
    corrector: str
    samples: list[tuple[float, float]] = field(default_factory=list)  # (unknown, Phi) of settled evaluations
    unsettled: int = 0
    note: str = ""
    bracket: tuple | None = None  # ((x_a, result_a), (x_b, result_b), w): the root interpolated at weight w
    released: list = field(default_factory=list)  # (x, result) of every evaluation released after its hold
    value_err: float = math.nan   # standard error of the unknown's value from the measurement noise
    A1: float = math.nan          # the orbit's A1 at the root, where fitted (RegressionCorrector; else nan)
    A1_err: float = math.nan      # its standard error
    curvature: float = math.nan   # BracketCorrector with refine: Phi's bend relative to the orbit, kappa =
                                  # (Phi'' / 2 Phi') A1 in amplitude (see BracketCorrector._bend)


def poly_root(xs: np.ndarray, ys: np.ndarray, centre: float, lo: float, hi: float, degree: int = 3) -> float | None:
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
    harmonics: int = 0   # target harmonics the corrector's evaluations use (0: the seed's circle)

    def phi(self, A1_target: float, result) -> float:
        """Amplitude error Phi = target - response of the measure this corrector's target controls."""
        return A1_target - (result.R_mean if self.harmonics else result.A1)

    @abstractmethod
    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        """Locate the open-loop orbit; None if there is no root near the guess."""


class MeshCorrector(Corrector):
    """A uniform mesh in the unknown, one evaluation per node, a least-squares polynomial of a
    per-node residual and its root nearest the centre; the mesh widens when no root lies inside,
    and a root found on a widened mesh is solved again on a mesh of the original width around it."""

    nodes: int
    degree: int
    max_widen: int
    widen_factor: float

    def request(self, problem: Problem, x: float) -> EvalRequest:
        return problem.request(x)

    @abstractmethod
    def residual(self, problem: Problem, x: float, result) -> float:
        """The quantity whose zero is the open-loop orbit (NaN: unusable evaluation)."""

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        half = problem.half_width
        lo_b, hi_b = problem.bounds
        samples: list[tuple[float, float]] = []
        unsettled = 0
        for attempt in range(self.max_widen + 1):
            lo = max(problem.centre - half, lo_b)
            hi = min(problem.centre + half, hi_b)
            mesh = np.linspace(lo, hi, self.nodes)
            for x, r in zip(mesh, service.evaluate([self.request(problem, x) for x in mesh])):
                y = self.residual(problem, x, r) if r.settled else float("nan")
                if np.isfinite(y):
                    samples.append((float(x), y))
                else:
                    unsettled += 1
            cur = [(x, y) for x, y in samples if lo <= x <= hi]
            if len(cur) > self.degree:
                xs, ys = np.array(cur).T
                root = poly_root(xs, ys, problem.centre, lo, hi, self.degree)
                if root is not None:
                    if attempt > 0 and not problem.polished:
                        # a root from a widened mesh rests on a coarse fit: solve again around it
                        again = self.solve(service, problem.recentred(root))
                        if again is not None:
                            if problem.unknown == "line":
                                again.value += root
                            again.samples = samples + again.samples
                            again.unsettled += unsettled
                            return again
                    return Solution(root, self.name, samples, unsettled, f"mesh [{lo:.6g}, {hi:.6g}]")
            if lo <= lo_b and hi >= hi_b:
                break
            half *= self.widen_factor
        return None


class SeedSurrogateCorrector(MeshCorrector):
    """The seed's corrector: N-node uniform mesh, degree-M least-squares fit of Phi, root; widen if none."""

    name = "seed-surrogate"

    def __init__(self, nodes: int = 7, degree: int = 3, max_widen: int = 3, widen_factor: float = 2.0):
        self.nodes, self.degree, self.max_widen, self.widen_factor = nodes, degree, max_widen, widen_factor

    def residual(self, problem: Problem, x: float, result) -> float:
        return self.phi(problem.at(x)[1], result)


class HarmonicTargetCorrector(SeedSurrogateCorrector):
    """The seed's mesh and cubic on an unbiased zero problem: the target's shape follows the orbit
    (K harmonics of its polar radius, a fixed point) and Phi = A1_target - mean radius, so at the
    root the control torque vanishes along the whole orbit (control.py)."""

    name = "harmonic-target"

    def __init__(self, harmonics: int = 6, **kw):
        super().__init__(**kw)
        self.harmonics = harmonics


class ReleaseTestCorrector(MeshCorrector):
    """Hold the orbit with the controller, switch the control off, and locate where the open-loop
    growth rate of the released motion changes sign.

    Each mesh node is one evaluation: settle under control (from the step's warm-start anchor),
    then run `release_periods` periods open loop and fit d ln(A1)/dt. The growth rate is fitted
    against the unknown (parameter or target amplitude) and its root is taken as the open-loop
    orbit: there the released motion neither grows nor decays. Works for any plant through the
    same rig; with ``harmonics`` > 0 the orbit is held with the shape-matched target.
    """

    name = "release-test"

    def __init__(self, nodes: int = 5, degree: int = 2, release_periods: float = 6.0, max_widen: int = 3,
                 widen_factor: float = 2.0, harmonics: int = 0, skip: int = 1):
        self.nodes, self.degree, self.release_periods = nodes, degree, release_periods
        self.max_widen, self.widen_factor, self.harmonics, self.skip = max_widen, widen_factor, harmonics, skip

    def request(self, problem: Problem, x: float) -> EvalRequest:
        return replace(problem.request(x), release=self.release_periods)

    def residual(self, problem: Problem, x: float, result) -> float:
        return growth_rate(result, self.skip)


class ReleaseBisectionCorrector(Corrector):
    """Release test by classification: hold the orbit (shape-matched target), switch the control
    off for `release_periods` periods, and call the run growing or decaying by the sign of
    ln(A_end / A_start); bisect the unknown between a growing and a decaying release. The sign is
    decided by which side of the orbit's stable manifold the released state lies, which a long
    run reads off without fitting a rate (the seed's experimental separatrix test, under control)."""

    name = "release-bisection"

    def __init__(self, harmonics: int = 6, release_periods: float = 15.0, bisections: int = 9,
                 max_widen: int = 3):
        self.harmonics, self.release_periods = harmonics, release_periods
        self.bisections, self.max_widen = bisections, max_widen

    def _sign(self, service: EvaluationService, problem: Problem, xs: list[float]) -> list[float]:
        reqs = [replace(problem.request(x), release=self.release_periods) for x in xs]
        out = []
        for r in service.evaluate(reqs):
            A = r.release_amplitudes
            out.append(float(np.sign(np.log(A[-1] / A[1]))) if r.settled and len(A) > 3 and A[1] > 0 and A[-1] > 0
                       else float("nan"))
        return out

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        lo_b, hi_b = problem.bounds
        half = problem.half_width
        for _ in range(self.max_widen + 1):
            lo, hi = max(problem.centre - half, lo_b), min(problem.centre + half, hi_b)
            s_lo, s_hi = self._sign(service, problem, [lo, hi])
            if np.isfinite(s_lo) and np.isfinite(s_hi) and s_lo != s_hi:
                break
            half *= 2.0
        else:
            return None
        samples = [(lo, s_lo), (hi, s_hi)]
        for _ in range(self.bisections):
            mid = 0.5 * (lo + hi)
            (s_mid,) = self._sign(service, problem, [mid])
            if not np.isfinite(s_mid):
                break
            samples.append((mid, s_mid))
            if s_mid == s_lo:
                lo = mid
            else:
                hi = mid
        return Solution(0.5 * (lo + hi), self.name, samples, 0, f"release bisection, bracket [{lo:.6g}, {hi:.6g}]")


class SecantCorrector(Corrector):
    """Cheaper than a mesh where the zero problem is smooth: two evaluations either side of the
    prediction (one parallel batch), then secant steps on Phi until it is below `tol`, on the
    shape-matched target. Where that fails (non-smooth or noisy Phi, e.g. full-sliding orbits near a
    fold) it falls back to the harmonic-target mesh corrector, and says so in the solution."""

    name = "secant"

    def __init__(self, harmonics: int = 6, tol: float = 2e-5, max_evals: int = 6):
        self.harmonics, self.tol, self.max_evals = harmonics, tol, max_evals

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        sol = self._secant(service, problem)
        if sol is not None:
            return sol
        sol = HarmonicTargetCorrector(self.harmonics).solve(service, problem)
        if sol is not None:
            sol.note = f"secant failed, mesh fallback: {sol.note}"
        return sol

    def _secant(self, service: EvaluationService, problem: Problem) -> Solution | None:
        h = 0.25 * problem.half_width
        lo_b, hi_b = problem.bounds
        c = problem.centre
        xs = [max(c - h, lo_b), min(c + h, hi_b)]
        samples: list[tuple[float, float]] = []
        for x, r in zip(xs, service.evaluate([problem.request(x) for x in xs])):
            if r.settled:
                samples.append((float(x), self.phi(problem.at(x)[1], r)))
        while len(samples) >= 2 and len(samples) < self.max_evals:
            (x0, f0), (x1, f1) = sorted(samples, key=lambda s: abs(s[1]))[:2]
            if f1 == f0:
                return None
            x = x1 - f1 * (x1 - x0) / (f1 - f0)
            if not lo_b <= x <= hi_b or abs(x - c) > 4 * problem.half_width:
                return None
            r = service.evaluate([problem.request(x)])[0]
            if not r.settled:
                return None
            f = self.phi(problem.at(x)[1], r)
            samples.append((float(x), f))
            if abs(f) < self.tol:
                return Solution(float(x), self.name, samples, 0, f"secant, {len(samples)} evaluations")
        return None


def _parabola_root(ok: list, a: tuple, b: tuple, linear: float) -> float:
    """Root in (a, b) of the parabola through a, b and the next-nearest sample; the linear root when
    there is no third sample or the parabola has no root between a and b."""
    others = [e for e in ok if e is not a and e is not b]
    if not others:
        return linear
    c = min(others, key=lambda e: min(abs(e[0] - a[0]), abs(e[0] - b[0])))
    xs, ys = np.array([a[0], b[0], c[0]]), np.array([a[2], b[2], c[2]])
    roots = np.roots(np.polyfit(xs - linear, ys, 2)) + linear
    inside = [float(r.real) for r in roots if abs(r.imag) < 1e-12 and min(a[0], b[0]) < r.real < max(a[0], b[0])]
    return min(inside, key=lambda r: abs(r - linear)) if inside else linear


@dataclass(frozen=True)
class RootFit:
    """A weighted straight line through noisy values of Phi and A1 against the unknown x, its root
    and the standard errors that the nodes' own scatter (EvalResult.A1_sem / R_sem) implies."""

    x: float        # root of Phi
    x_err: float
    A1: float       # measured A1 of the held orbit at the root
    A1_err: float
    nodes: int


def _wls(x: np.ndarray, y: np.ndarray, sd: np.ndarray):
    """Weighted least-squares line y = c0 + c1 (x - xm): (xm, c, covariance), the covariance widened by
    the reduced chi-square when the line's residuals scatter more than the stated errors do."""
    w = 1.0 / sd**2
    xm = float(np.sum(w * x) / np.sum(w))
    X = np.column_stack([np.ones_like(x), x - xm])
    cov = np.linalg.inv(X.T @ (w[:, None] * X))
    c = cov @ (X.T @ (w * y))
    if len(x) > 2:
        chi2 = float(np.sum(w * (y - X @ c) ** 2)) / (len(x) - 2)
        cov = cov * max(chi2, 1.0)
    return xm, c, cov


def _floored(errors, floor: float) -> np.ndarray:
    """Standard errors for weights: a missing (nan) or tiny one counts as `floor` (a clean rig's node)."""
    return np.array([max(e, floor) if math.isfinite(e) else floor for e in errors])


def fit_root(nodes: list, phi: Callable, sem: Callable, floor: float = 1e-12) -> RootFit | None:
    """The root of Phi on a weighted line through the nodes (x, result) and the orbit's A1 there.
    Why a fit and not the two nearest values: on a noisy rig each Phi carries the held orbit's noise,
    and a line through all nodes near the root averages it, with an error that says how well."""
    ok = [(x, r) for x, r in nodes if r.settled and math.isfinite(phi(x, r)) and math.isfinite(r.A1)]
    if len(ok) < 2 or len({x for x, _ in ok}) < 2:
        return None
    x = np.array([e[0] for e in ok], dtype=float)
    sd = _floored([sem(r) for _, r in ok], floor)
    y = np.array([phi(xi, r) for xi, r in ok])
    xm, c, cov = _wls(x, y, sd)
    if not abs(c[1]) * float(np.ptp(x)) > 1e-12 * float(np.max(np.abs(y))):
        return None  # flat within rounding (an exact 0 slope comes out as ~1e-17): no root, not one at 1e16
    u = -c[0] / c[1]  # root, relative to xm
    x_err = math.sqrt(max(cov[0, 0] + u * u * cov[1, 1] + 2 * u * cov[0, 1], 0.0)) / abs(c[1])
    sdA = _floored([r.A1_sem for _, r in ok], floor)
    xa, a, covA = _wls(x, np.array([r.A1 for _, r in ok]), sdA)
    v = xm + u - xa
    A1 = float(a[0] + a[1] * v)
    A1_err = math.sqrt(max(covA[0, 0] + v * v * covA[1, 1] + 2 * v * covA[0, 1], 0.0) + (a[1] * x_err) ** 2)
    return RootFit(float(xm + u), x_err, A1, A1_err, len(ok))


class BracketCorrector(Corrector):
    """Two held orbits either side of the prediction in one parallel batch, each released after its
    hold; the root of Phi is interpolated between them (secant steps until Phi changes sign), and the
    same releases certify the orbit's stability (continuation.py), so a point costs two evaluations
    when the predictor is good. Where no sign change is found within `max_evals`: on a
    pseudo-arclength line None (the continuation shortens the step, which is cheaper than a mesh),
    otherwise the harmonic-target mesh, which says so in its note."""

    name = "bracket"
    mesh_fallback = True   # where no sign change is found off a pseudo-arclength line

    def __init__(self, harmonics: int = 6, release_until: float = 0.5, max_evals: int = 6):
        self.harmonics, self.release_until, self.max_evals = harmonics, release_until, max_evals

    def sem(self, result) -> float:
        """Standard error of the measure Phi is built on (the noise of one evaluation's Phi)."""
        return result.R_sem if self.harmonics else result.A1_sem

    def _phi_of(self, problem: Problem) -> Callable:
        return lambda x, r: self.phi(problem.at(x)[1], r)

    def _evaluate(self, service: EvaluationService, problem: Problem, xs: list[float]) -> list:
        """Hold, then release for problem.release periods (ended early once the motion is gone)."""
        periods = problem.release
        reqs = [replace(problem.request(x), release=periods, release_until=self.release_until if periods else 0.0)
                for x in xs]
        return [(float(x), r, self.phi(problem.at(x)[1], r) if r.settled else float("nan"))
                for x, r in zip(xs, service.evaluate(reqs))]

    @staticmethod
    def _per_unknown(problem: Problem) -> float:
        """Amplitude per unit of the unknown (0 where the unknown is the parameter)."""
        return {"parameter": 0.0, "amplitude": 1.0, "line": problem.direction[1]}[problem.unknown]

    def _bend(self, problem: Problem, a: tuple, b: tuple, chord: float, root: float) -> float:
        """kappa from a refined point: the chord's root lies at chord - root = -(q/k) (x_a - root)(x_b - root)
        for Phi = k (x - root) + q (x - root)^2, and kappa = (q/k) A1 / (dA1/dx), dimensionless, so that it
        carries to the next, smaller orbit (on the tyre's descent it changes little from point to point)."""
        dadx = self._per_unknown(problem)
        A = problem.at(root)[1]
        prod = (a[0] - root) * (b[0] - root)
        if not dadx or not prod or not A > 0:
            return math.nan
        return -(chord - root) / prod * A / dadx

    def _bent_chord(self, problem: Problem, a: tuple, b: tuple, chord: float) -> float:
        """The chord's root corrected by a bend kappa measured at an earlier point (problem.curvature)."""
        dadx = self._per_unknown(problem)
        A = problem.at(chord)[1]
        if not (math.isfinite(problem.curvature) and dadx and A > 0):
            return chord
        q_over_k = problem.curvature * dadx / A
        x = chord + q_over_k * (a[0] - chord) * (b[0] - chord)
        return min(max(x, min(a[0], b[0])), max(a[0], b[0]))

    def _refined(self, service: EvaluationService, problem: Problem, a: tuple, b: tuple, root: float, note: str):
        """A hold at the chord's root, then the root of the parabola through the three values of Phi, and the
        orbit interpolated between the hold and the end of the bracket on the other side of that root.
        Why: where Phi bends on the orbit's own scale (a small orbit near a Hopf point: the tyre's Phi has a
        relative curvature of about 1.5 / A1) the chord's root is off by about 0.75 x the product of the two
        relative offsets, 0.2 % at the certificate's 3-5 %; the third value removes that bend. Returns the
        new (a, b, w, root, note); the chord's where the hold does not settle."""
        (x, r, f), = self._evaluate(service, replace(problem, release=0.0), [root])
        if not math.isfinite(f):
            return a, b, a[2] / (a[2] - b[2]), root, note + "; refining hold unsettled, chord root kept"
        c = (x, r, f)
        better = _parabola_root([a, b, c], a, b, root)
        lo, hi = (c, b) if f != 0 and (f > 0) == (a[2] > 0) else (a, c)  # c replaces the end of its own sign
        if not min(lo[0], hi[0]) <= better <= max(lo[0], hi[0]):
            better = lo[0] + lo[2] / (lo[2] - hi[2]) * (hi[0] - lo[0]) if lo[2] != hi[2] else x
        w = (better - lo[0]) / (hi[0] - lo[0]) if hi[0] != lo[0] else 0.0
        return lo, hi, w, better, note + f"; refined by a hold at the chord's root (root moved {better - root:+.3g})"

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        lo_b, hi_b = problem.bounds
        c = problem.centre
        h = problem.offset or 0.25 * problem.half_width
        done = self._evaluate(service, problem, [max(c - h, lo_b), min(c + h, hi_b)])
        while True:
            ok = sorted((e for e in done if np.isfinite(e[2])), key=lambda e: e[0])
            pair = next(((a, b) for a, b in zip(ok, ok[1:]) if a[2] == 0.0 or a[2] * b[2] < 0), None)
            if pair is not None:
                a, b = pair
                w = a[2] / (a[2] - b[2])
                root = a[0] + w * (b[0] - a[0])
                if abs(b[0] - a[0]) > 4 * h and len(done) < self.max_evals:
                    # a wide bracket (the prediction was off): bracket again around its root (Phi bends
                    # across it: the parabola's root; one batch; the certificate wants releases from
                    # either side at the offset, not from afar)
                    guess = _parabola_root(ok, a, b, root)
                    done += self._evaluate(service, problem, [max(guess - h, a[0]), min(guess + h, b[0])])
                    continue
                err = fit_root([(a[0], a[1]), (b[0], b[1])], self._phi_of(problem), self.sem)
                note = f"bracket, {len(done)} evaluations, root interpolated at w={w:.3f}"
                kappa = math.nan
                if problem.refine:
                    chord, a0, b0 = root, a, b
                    a, b, w, root, note = self._refined(service, problem, a, b, root, note)
                    kappa = self._bend(problem, a0, b0, chord, root)
                elif math.isfinite(problem.curvature):
                    bent = self._bent_chord(problem, a, b, root)
                    w = (bent - a[0]) / (b[0] - a[0])
                    note += f"; chord root moved {bent - root:+.3g} by the bend kappa = {problem.curvature:.3g} measured before"
                    root = bent
                return Solution(root, self.name, [(e[0], e[2]) for e in ok], len(done) - len(ok),
                                note, bracket=((a[0], a[1]), (b[0], b[1]), w),
                                released=[(e[0], e[1]) for e in done],
                                value_err=err.x_err if err else math.nan, A1_err=err.A1_err if err else math.nan,
                                curvature=kappa)
            if len(done) >= (3 if problem.unknown == "line" else self.max_evals) or len(ok) < 2:
                break  # on a line one secant step only: a miss there is cheaper to retry shorter
            (x0, _, f0), (x1, _, f1) = sorted(ok, key=lambda e: abs(e[2]))[:2]
            if f1 == f0:
                break
            x = x1 - f1 * (x1 - x0) / (f1 - f0)
            x += math.copysign(h, x - x1)  # aim past the root, so that the next evaluation brackets it
            if not lo_b <= x <= hi_b or abs(x - c) > 4 * problem.half_width:
                break
            done += self._evaluate(service, problem, [x])
        if problem.unknown == "line" or not self.mesh_fallback:
            return None
        sol = HarmonicTargetCorrector(self.harmonics).solve(service, problem)
        if sol is not None:
            sol.note = f"no sign change of Phi in {len(done)} bracket evaluations, mesh fallback: {sol.note}"
        return sol


class RegressionCorrector(BracketCorrector):
    """For noisy rigs: the bracket, then more held (and released) orbits around its root, one batch
    of two per round, until a weighted line through every node near the root places the orbit's A1
    to within `[continuation] uncertainty_target` x A1 (standard error) or `max_nodes` are spent.

    Why: on a rig with noise an interpolation between two noisy Phi values puts the root wherever
    the noise does; the seed fits a polynomial surrogate for this reason (Sect. 5), and local
    regression is what CBC on real rigs does. The line's standard errors, widened by its residual
    scatter, are the point's stated uncertainty (PointRecord.parameter_err, A1_err).

    Fewer target harmonics than the bracket's six (`[continuation] target_harmonics`, default 2): on a
    rig whose rate is derived from a noisy, quantised angle the higher harmonics of the measured orbit
    are mostly noise, and a target that follows them pushes the held orbit around until the hold is
    lost (the tyre at the moderate noise level of docs/noisy-rig.md: 2 of 3 holds lost with six
    harmonics, none with two; the tyre's noise study uses four, which follow its non-circular
    full-sliding orbits better)."""

    name = "regression"
    mesh_fallback = False   # a cubic through noisy mesh values puts its root wherever the noise does
    #: a point whose A1 is less certain than this fraction of it is no point (the noise hides it)
    give_up = 0.1

    def __init__(self, harmonics: int = 2, release_until: float = 0.5, max_evals: int = 6, max_nodes: int = 6,
                 uncertainty_target: float = 0.005, zero_problem: str = "amplitude"):
        super().__init__(harmonics, release_until, max_evals)
        if not (math.isfinite(uncertainty_target) and uncertainty_target > 0):
            raise ValueError(f"uncertainty_target={uncertainty_target!r} out of range: must be finite and > 0")
        if zero_problem not in ("amplitude", "control"):
            raise ValueError(f"zero_problem={zero_problem!r}: must be 'amplitude' or 'control'")
        self.max_nodes, self.uncertainty_target, self.zero_problem = max_nodes, uncertainty_target, zero_problem

    def phi(self, A1_target: float, result) -> float:
        """``control``: the radial error the control's first harmonic says the target has. Why: it is
        linear in the measured signals, so white sensor noise averages out of it, while the mean radius
        of a noisy orbit is biased upwards by the noise (by sigma^2 / 2R), which makes the held orbit's
        control invasive by that much exactly where the amplitude is small."""
        if self.zero_problem == "control":
            return result.control_error
        return super().phi(A1_target, result)

    def sem(self, result) -> float:
        return result.control_error_sem if self.zero_problem == "control" else super().sem(result)

    def solve(self, service: EvaluationService, problem: Problem) -> Solution | None:
        sol = super().solve(service, problem)
        if sol is None or sol.bracket is None:
            return sol
        target = self.uncertainty_target
        (xa, _), (xb, _), _ = sol.bracket
        h = 0.5 * abs(xb - xa)
        nodes = list(sol.released)
        phi = self._phi_of(problem)
        lo_b, hi_b = problem.bounds
        while True:
            near = [(x, r) for x, r in nodes if abs(x - sol.value) <= 3 * h]
            fit = fit_root(near, phi, self.sem)
            if fit is None or not lo_b <= fit.x <= hi_b or abs(fit.x - sol.value) > 3 * h:
                fit = None
                break
            if fit.A1_err <= target * abs(fit.A1) or len(nodes) + 2 > self.max_nodes:
                break
            xs = [min(max(fit.x + d, lo_b), hi_b) for d in (-0.5 * h, 0.5 * h)]
            nodes += [(x, r) for x, r, _ in self._evaluate(service, problem, xs)]
        if fit is None:  # the line does not hold (Phi bends, or noise swamps it): keep the bracket
            sol.released = nodes
            return sol
        if fit.A1_err > self.give_up * abs(fit.A1):
            return None
        # the orbit's other measures come from the two nodes nearest the root on either side
        below = [(x, r) for x, r in nodes if x <= fit.x and r.settled]
        above = [(x, r) for x, r in nodes if x > fit.x and r.settled]
        a = max(below, key=lambda e: e[0]) if below else sol.bracket[0]
        b = min(above, key=lambda e: e[0]) if above else sol.bracket[1]
        w = (fit.x - a[0]) / (b[0] - a[0]) if b[0] != a[0] else 0.5
        return replace(sol, value=fit.x, bracket=(a, b, w), released=nodes, value_err=fit.x_err, A1=fit.A1,
                       A1_err=fit.A1_err,
                       note=f"regression over {fit.nodes} nodes ({len(nodes)} evaluations), A1 +- {fit.A1_err:.3g}")


CORRECTORS = {
    "bracket": BracketCorrector,
    "regression": RegressionCorrector,
    "seed": SeedSurrogateCorrector,
    "harmonic": HarmonicTargetCorrector,
    "release": ReleaseTestCorrector,
    "release-harmonic": lambda: ReleaseTestCorrector(harmonics=6),
    "secant": SecantCorrector,
    "release-bisection": ReleaseBisectionCorrector,
}


def make_corrector(name: str, settings=None) -> Corrector:
    """A corrector by its short name (see CORRECTORS), with its options from the rig file's
    [continuation] section `settings` where it has any (regression: target_harmonics, zero_problem,
    uncertainty_target)."""
    if name not in CORRECTORS:
        raise ValueError(f"corrector {name!r} not one of {sorted(CORRECTORS)}")
    if name == "regression" and settings is not None:
        return RegressionCorrector(harmonics=settings.target_harmonics, uncertainty_target=settings.uncertainty_target,
                                   zero_problem=settings.zero_problem)
    return CORRECTORS[name]()
