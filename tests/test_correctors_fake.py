"""Every corrector on a fake evaluation service with an exactly known root.

The fake answers requests from closed forms instead of a plant, so each corrector's contract can be
checked exactly: it finds the root to its stated tolerance, in its stated number of evaluations, and
a fallback is reported in the solution's note, never silent.
"""
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from cbc_master.correctors import CORRECTORS, Problem, SecantCorrector, make_corrector
from cbc_master.evaluation import EvalResult
from cbc_master.service import Cost

P_STAR, A_STAR = 1.3, 0.4


@dataclass
class FakeService:
    """Phi(p, A1t) = A1t - A1 = k (p - P*) + c (p - P*)^3 (smooth, one root in p at any target);
    released motion grows at rate lam = k (p - P*)."""

    k: float = 0.8
    c: float = 0.5
    noise: float = 0.0
    cost: Cost = field(default_factory=Cost)
    seen: list = field(default_factory=list)

    def phi(self, p: float, a: float) -> float:
        d = p - P_STAR + (a - A_STAR)  # the root moves along a line in (p, A1t): solvable in either unknown
        return self.k * d + self.c * d**3 + self.noise * math.sin(1e4 * p)

    def evaluate(self, requests):
        out = []
        for r in requests:
            self.seen.append(r)
            self.cost.evaluations += 1
            A1 = r.A1 - self.phi(r.parameter, r.A1)
            lam = self.k * (r.parameter - P_STAR + (r.A1 - A_STAR))
            ts = list(np.arange(int(r.release)) * 0.3)
            res = EvalResult(True, A1, 0.0, 6.0, A1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10,
                             release_amplitudes=[A1 * math.exp(lam * t) for t in ts], release_times=ts,
                             R_mean=A1)
            out.append(res)
        return out


def problem(unknown: str, centre: float) -> Problem:
    p, a = (centre, A_STAR) if unknown == "parameter" else (P_STAR, centre)
    return Problem(unknown, p, a, 0.05, 0.0, 6.0, None, (-10.0, 10.0))


# name -> (tolerance on the unknown, most evaluations)
CONTRACT = {"seed": (1e-9, 7), "harmonic": (1e-9, 7), "release": (1e-6, 5), "release-harmonic": (1e-6, 5),
            "secant": (2e-5 / 0.8 * 1.01, 6), "release-bisection": (0.1 / 2**9 * 1.01, 11),
            "bracket": (1e-5, 4), "regression": (1e-5, 4)}


@pytest.mark.parametrize("name", sorted(CORRECTORS))
@pytest.mark.parametrize("unknown, centre, root", [("parameter", 1.32, P_STAR), ("amplitude", 0.385, A_STAR)])
def test_each_corrector_finds_the_known_root_within_its_contract(name, unknown, centre, root):
    tol, most = CONTRACT[name]
    svc = FakeService()
    sol = make_corrector(name).solve(svc, problem(unknown, centre))
    assert sol is not None
    assert abs(sol.value - root) <= tol, (sol.value, root, sol.note)
    assert svc.cost.evaluations <= most
    assert "fallback" not in sol.note


def test_every_corrector_has_a_contract():
    assert set(CONTRACT) == set(CORRECTORS)


def test_secant_steps_towards_the_root():
    """The secant iteration itself (not its fallback) converges on a smooth problem, in few evaluations."""
    svc = FakeService()
    sol = SecantCorrector()._secant(svc, problem("parameter", 1.33))
    assert sol is not None and abs(sol.value - P_STAR) < 3e-5 and svc.cost.evaluations <= 6


def test_a_fallback_is_reported_not_silent():
    svc = FakeService(noise=0.02)  # Phi too rough for secant steps at its tolerance
    sol = SecantCorrector().solve(svc, problem("parameter", 1.32))
    assert sol is not None and sol.note.startswith("secant failed, mesh fallback")
    assert svc.cost.evaluations > 6


def test_no_root_near_the_guess_gives_none():
    """Phi never changes sign and every release grows: each kind of corrector says None."""

    class NoRoot(FakeService):
        def phi(self, p, a):
            return 0.1

        def evaluate(self, requests):
            out = super().evaluate(requests)
            for r in out:
                r.release_amplitudes = [r.A1 * math.exp(0.5 * t) for t in r.release_times]
            return out

    for name in sorted(CORRECTORS):
        assert make_corrector(name).solve(NoRoot(), problem("parameter", 1.32)) is None, name


@dataclass
class NoisyService(FakeService):
    """The fake with Gaussian noise of known standard deviation on every measured amplitude, stated in
    the result (A1_sem, R_sem) as a noisy rig's measurement states it."""

    sigma: float = 2e-3
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def evaluate(self, requests):
        out = super().evaluate(requests)
        for r in out:
            e = self.sigma * float(self.rng.standard_normal())
            r.A1 += e
            r.R_mean += e
            r.A1_sem = r.R_sem = self.sigma
        return out


def test_regression_states_an_uncertainty_that_covers_the_true_root():
    """Over many noisy solves, the error of the regression corrector's root has the spread it states
    (value_err), and A1 = A1_target at a parameter root lies within its stated A1_err as often as a
    normal error should. The true root is known exactly (P*)."""
    from cbc_master.correctors import RegressionCorrector

    errs, stated, a_errs, a_stated = [], [], [], []
    for seed in range(120):
        svc = NoisyService(rng=np.random.default_rng(seed))
        sol = RegressionCorrector(uncertainty_target=0.004).solve(svc, problem("parameter", 1.31))
        assert sol is not None and math.isfinite(sol.value_err) and sol.value_err > 0
        errs.append(sol.value - P_STAR)
        stated.append(sol.value_err)
        # at the root the held orbit is the open-loop one: its A1 equals the target A*
        a_errs.append(sol.A1 - A_STAR)
        a_stated.append(sol.A1_err)
        assert svc.cost.evaluations <= 6
    z = np.array(errs) / np.array(stated)
    assert 0.7 < float(np.std(z)) < 1.4          # the stated error is the real spread (within sampling)
    assert np.mean(np.abs(z) <= 2.0) >= 0.9      # ~95 % inside 2 standard errors
    assert abs(float(np.mean(errs))) < 3 * float(np.std(errs)) / math.sqrt(len(errs))  # no bias
    za = np.array(a_errs) / np.array(a_stated)
    assert np.mean(np.abs(za) <= 2.0) >= 0.9
    # more nodes than the bracket were spent where the bracket alone left A1 too uncertain
    svc = NoisyService(rng=np.random.default_rng(1))
    sol = RegressionCorrector(uncertainty_target=1e-9).solve(svc, problem("parameter", 1.31))
    assert svc.cost.evaluations == 6 and "regression over" in sol.note


def test_regression_refuses_a_bad_uncertainty_target():
    from cbc_master.correctors import RegressionCorrector

    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="uncertainty_target"):
            RegressionCorrector(uncertainty_target=bad)


def test_the_rig_files_options_reach_the_regression_corrector():
    from cbc_master.rig_file import Continuation

    c = Continuation(start=1.5, A1_step=0.03, A1_min=0.01, dV=0.03, dA=0.02, anchor_time=2.0,
                     corrector="regression", target_harmonics=4, zero_problem="control", uncertainty_target=0.002)
    corr = make_corrector("regression", c)
    assert (corr.harmonics, corr.zero_problem, corr.uncertainty_target) == (4, "control", 0.002)
    assert make_corrector("regression").harmonics == Continuation.model_fields["target_harmonics"].default
    # without a rig file, the corrector's own defaults are the rig file's documented ones
    d = make_corrector("regression")
    for name in ("uncertainty_target", "zero_problem"):
        assert getattr(d, name) == Continuation.model_fields[name].default, name


def test_the_regression_root_lies_between_the_nodes_it_reports_as_its_bracket():
    """The orbit's other measures are interpolated between the settled nodes nearest the fitted root
    on either side: the reported bracket must straddle the root (weight in [0, 1])."""
    from cbc_master.correctors import RegressionCorrector

    for seed in range(10):
        svc = NoisyService(rng=np.random.default_rng(seed))
        sol = RegressionCorrector(uncertainty_target=1e-9).solve(svc, problem("parameter", 1.31))
        (xa, ra), (xb, rb), w = sol.bracket
        assert xa <= sol.value < xb and 0.0 <= w <= 1.0 and ra.settled and rb.settled
        xs = sorted(x for x, _ in sol.released)
        assert xa == max(x for x in xs if x <= sol.value) and xb == min(x for x in xs if x > sol.value)


# ---- the paths a good guess never takes ------------------------------------------------------------
@dataclass
class PatchyService(FakeService):
    """The fake whose holds do not settle where `unsettled(p, n)` says so (n: evaluations so far):
    a region of the parameter the controller cannot hold, or a rig that stops holding at all."""

    unsettled: object = None

    def evaluate(self, requests):
        out = []
        for req in requests:
            r = super().evaluate([req])[0]
            if self.unsettled(req.parameter, self.cost.evaluations):
                r.settled = False
            out.append(r)
        return out


def test_a_mesh_without_enough_settled_nodes_widens_then_polishes_around_the_root():
    """seed corrector (7 nodes, cubic, widen x2): nothing settles above p = 1.38, so the first mesh
    [1.35, 1.45] has 2 settled nodes (< 4 for a cubic); the widened [1.30, 1.50] holds the root, and
    it is solved again on a mesh of the first width around it."""
    svc = PatchyService(unsettled=lambda p, n: p > 1.38)
    sol = make_corrector("seed").solve(svc, problem("parameter", 1.40))
    assert sol is not None and abs(sol.value - P_STAR) < 1e-9
    assert svc.cost.evaluations == 3 * 7           # first mesh, widened mesh, polish
    first, widened, polish = (svc.seen[7 * i:7 * i + 7] for i in range(3))
    assert [r.parameter for r in first][0] == pytest.approx(1.35) and widened[0].parameter == pytest.approx(1.30)
    assert min(r.parameter for r in polish) == pytest.approx(sol.value - 0.05, abs=1e-6)  # centred on the root
    assert sol.unsettled == sum(r.parameter > 1.38 for r in svc.seen)


def test_a_widened_root_stands_when_its_polish_finds_nothing():
    """The rig stops settling after the widened mesh: the polish around its root gives no root, so the
    widened mesh's own root is returned, with that mesh's interval in its note (not silently dropped)."""
    svc = PatchyService(unsettled=lambda p, n: p > 1.38 or n > 14)
    sol = make_corrector("seed").solve(svc, problem("parameter", 1.40))
    assert sol is not None and sol.note == "mesh [1.3, 1.5]"
    assert abs(sol.value - P_STAR) < 1e-3          # a cubic over the wide mesh: close, not polished
    assert svc.cost.evaluations > 21                # the polish was tried (and widened) before giving up


@dataclass
class StatedNoise(FakeService):
    """The fake with a stated noise `sem` on A1 and R (its values stay exact) and, after the first
    `outliers_after` evaluations, a gross error of -1 on both (None: never)."""

    sem: float = 0.01
    outliers_after: int | None = None

    def evaluate(self, requests):
        out = super().evaluate(requests)
        for r in out:
            r.A1_sem = r.R_sem = self.sem
            if self.outliers_after is not None and self.cost.evaluations > self.outliers_after:
                r.A1 -= 1.0
                r.R_mean -= 1.0
        return out


@pytest.fixture
def outliers():
    """Every evaluation after the bracket's two is an outlier: the regression's extra nodes lie far off
    the line through the bracket."""
    return StatedNoise(k=1.0, c=0.0, outliers_after=2)


def test_a_regression_line_swamped_by_outliers_keeps_the_brackets_root(outliers):
    from cbc_master.correctors import RegressionCorrector

    sol = RegressionCorrector(uncertainty_target=1e-6).solve(outliers, problem("parameter", 1.301))  # straddles P*
    assert sol is not None and sol.value == pytest.approx(P_STAR, abs=1e-12)  # linear Phi: the bracket is exact
    assert sol.note.startswith("bracket, 2 evaluations")  # says it is the bracket's root, not a regression
    assert math.isnan(sol.A1)                              # no fitted A1 claimed
    assert outliers.cost.evaluations == 4 and len(sol.released) == 4  # the extra nodes are kept as released


def test_a_regression_root_still_too_uncertain_after_its_node_budget_is_refused():
    """Stated noise 0.5 on A1 ~ 0.4: after max_nodes evaluations the root's A1 error is still above
    give_up (10 %) of A1: no solution rather than an amplitude that is mostly noise."""
    from cbc_master.correctors import RegressionCorrector

    svc = StatedNoise(sem=0.5)
    assert RegressionCorrector().solve(svc, problem("parameter", 1.32)) is None
    # the bracket (3 evaluations here: a secant step), then extra pairs until another would pass max_nodes
    assert 3 < svc.cost.evaluations <= RegressionCorrector().max_nodes < svc.cost.evaluations + 2
    # the same noise stated ten times smaller is accepted, at the same root
    svc = StatedNoise(sem=0.05)
    sol = RegressionCorrector().solve(svc, problem("parameter", 1.32))
    assert sol is not None and abs(sol.value - P_STAR) < 1e-3


def test_unknown_corrector_names_and_zero_problems_are_refused_by_name():
    from cbc_master.correctors import RegressionCorrector

    with pytest.raises(ValueError, match=r"corrector 'mesh' not one of \['bracket'"):
        make_corrector("mesh")
    with pytest.raises(ValueError, match="zero_problem='radius': must be 'amplitude' or 'control'"):
        RegressionCorrector(zero_problem="radius")


def test_the_regression_adds_nodes_exactly_until_A1_is_known_to_its_relative_target():
    """uncertainty_target is relative to A1 (0.005 of A1 = 0.4: 0.002): with a stated noise of 0.001 the
    bracket's two nodes already give A1 to 0.00103, so no node is added; with 0.002 they give 0.00206,
    so a pair is added, after which A1 is known to 0.00143 and the corrector stops."""
    from cbc_master.correctors import RegressionCorrector

    for sem, evaluations in ((0.001, 3), (0.002, 5)):
        svc = StatedNoise(sem=sem)
        sol = RegressionCorrector(uncertainty_target=0.005).solve(svc, problem("parameter", 1.32))
        assert svc.cost.evaluations == evaluations, sem  # (the bracket itself: 3 here, one secant step)
        assert sol.A1_err <= 0.005 * abs(sol.A1) and abs(sol.value - P_STAR) < 1e-5  # its contract


def test_a_mesh_that_already_spans_the_bounds_is_not_widened():
    """The seed corrector's first mesh covers the whole admissible range (bounds = centre -/+ half-width):
    without a root there it gives up after that one mesh, not after max_widen more over the same range."""
    from cbc_master.correctors import SeedSurrogateCorrector

    class NoRoot(FakeService):
        def phi(self, p, a):
            return 0.1

    svc = NoRoot()
    prob = Problem("parameter", 1.32, A_STAR, 0.05, 0.0, 6.0, None, (1.27, 1.37))
    assert SeedSurrogateCorrector().solve(svc, prob) is None
    assert svc.cost.evaluations == 7
