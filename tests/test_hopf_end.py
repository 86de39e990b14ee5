"""The branch's Hopf end: small orbits held and placed as well as large ones, and the approach to the Hopf
point fitted in the form its own points show.

Checked against closed forms: branches V = V0 + c1 A^p + c2 A^(2p) of known V0 and order p (the tyre's
p = 1/2, a smooth Hopf point's p = 2), a gate whose tolerance is known per amplitude, and a zero problem
whose chord root is biased by a known curvature."""
import math
from dataclasses import dataclass, field
from dataclasses import replace as replace_problem
from types import SimpleNamespace

import numpy as np
import pytest

from cbc_master.continuation import RELEASE_GROWTH, release_periods
from cbc_master.correctors import BracketCorrector, Problem
from cbc_master.evaluation import EvalResult
from cbc_master.measure import PeriodStats, steady_state
from cbc_master.rig_file import MeasureSettings
from cbc_master.service import Cost
from cbc_master.study_common import fit_hopf_end


@pytest.mark.parametrize("p, V0, c1, c2", [(0.5, 1.8718, -1.07, 0.3), (2.0, 0.0, -2.0, 1.0), (1.0, 2.5, -4.0, 2.0)])
def test_fit_finds_the_order_of_the_approach_and_the_hopf_point(p, V0, c1, c2):
    A = np.geomspace(5e-4, 0.05, 7) if p < 1 else np.geomspace(0.02, 0.2, 7)
    V = V0 + c1 * A**p + c2 * A ** (2 * p)
    end = fit_hopf_end(list(A), list(V))
    assert end.exponent == p
    assert end.measured_exponent == pytest.approx(p, rel=0.15)
    assert abs(end.parameter - V0) <= 1e-9 * max(1.0, abs(V0))
    assert end.points == 5  # the five lowest
    wrong = [f for f in end.by_form if f != p]
    assert any(abs(end.by_form[f] - V0) > 1e-4 for f in wrong)  # another form misses it: the choice matters


def test_fit_uses_the_lowest_points_and_needs_four():
    A = [0.3, 0.2, 0.01, 0.004, 0.002, 0.001, 0.0005]
    V = [1.0 - math.sqrt(a) for a in A[:2]] + [2.0 - math.sqrt(a) for a in A[2:]]  # far points off the law
    assert fit_hopf_end(A, V).parameter == pytest.approx(2.0, abs=1e-9)
    assert math.isnan(fit_hopf_end(A[:3], V[:3]).parameter)


def _periods(A1: float, drift: float, n: int = 12) -> list[PeriodStats]:
    """Periods of amplitude A1 whose window means move by `drift` from window to window (4 periods)."""
    return [PeriodStats(0.3 * k, 0.3, 0.0, A1 + drift * (k // 4), A1, 0.0, 0.0, 0.0, 0.0, 1.0) for k in range(n)]


@pytest.mark.parametrize("A1", [1e-3, 0.01, 0.5])
def test_the_gate_holds_a_small_orbit_to_the_same_relative_tolerance(A1):
    plain = MeasureSettings(window=4, tol_amplitude=2e-4, tol_relative=2e-3, skip=0)
    scaled = MeasureSettings(window=4, tol_amplitude=2e-4, tol_relative=2e-3, skip=0, small_amplitude=0.2)
    tol_plain = 2e-4 + 2e-3 * A1
    tol_scaled = tol_plain * min(1.0, A1 / 0.2)
    for cfg, tol in ((plain, tol_plain), (scaled, tol_scaled)):
        assert steady_state(_periods(A1, 0.9 * tol), cfg).settled
        assert not steady_state(_periods(A1, 1.1 * tol), cfg).settled
    if A1 < 0.2:  # below small_amplitude the tolerance relative to A1 no longer grows as A1 shrinks
        assert tol_scaled / A1 == pytest.approx((2e-4 + 2e-3 * A1) / 0.2)
    assert scaled.floor_scale(A1) == min(1.0, A1 / 0.2) and plain.floor_scale(A1) == 1.0


def _point(exponent: float, omega: float = 20.0):
    return SimpleNamespace(exponent=exponent, omega=omega)


def test_releases_run_longer_where_the_exponent_is_small():
    svc = SimpleNamespace(cfg=SimpleNamespace(continuation=SimpleNamespace(certificate_periods=4.0)))
    T = 2 * math.pi / 20.0
    assert release_periods(svc, [_point(5.0)]) == 4.0                       # a fast departure: the rig's own
    assert release_periods(svc, [_point(0.1)]) == pytest.approx(RELEASE_GROWTH / (0.1 * T))
    assert release_periods(svc, [_point(1e-4)]) == 40.0                     # at most 10x
    # the last measured exponent counts, however many stiff points (no exponent) came after it
    assert release_periods(svc, [_point(0.1), _point(math.nan), _point(math.nan), _point(math.nan)]) == \
        pytest.approx(RELEASE_GROWTH / (0.1 * T))
    assert release_periods(svc, [_point(math.nan)]) == 4.0


@dataclass
class BentService:
    """Phi(A1t) = k (A1t - A*) + q (A1t - A*)^2 at any parameter: a chord across the root is off by about
    q h^2 / k; the held orbit A1 = A1t - Phi."""

    k: float = -0.05
    q: float = -40.0
    cost: Cost = field(default_factory=Cost)

    def evaluate(self, requests):
        out = []
        for r in requests:
            self.cost.evaluations += 1
            d = r.A1 - 0.004
            A1 = r.A1 - (self.k * d + self.q * d * d)
            out.append(EvalResult(True, A1, 0.0, 20.0, A1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10,
                                  R_mean=A1))
        return out


@pytest.mark.parametrize("refine", [False, True])
def test_a_third_hold_at_the_chord_root_removes_the_bend(refine):
    svc = BentService()
    prob = Problem("amplitude", 1.8, 0.00405, 1e-3, 0.0, 20.0, None, (1e-4, 0.01), harmonics=6, offset=2e-4,
                   refine=refine)
    sol = BracketCorrector().solve(svc, prob)
    chord_error = abs(svc.q) * 2e-4 * 2e-4 / abs(svc.k) / 0.004  # relative, about 0.2 % here
    err = abs(sol.value - 0.004) / 0.004
    assert svc.cost.evaluations == (3 if refine else 2)
    if refine:
        assert err < 0.01 * chord_error and "refined" in sol.note
        (xa, ra), (xb, rb), w = sol.bracket
        assert min(xa, xb) <= sol.value <= max(xa, xb) and 0.0 <= w <= 1.0
    else:
        assert err > 0.3 * chord_error  # the bias the third hold is for


def _descent(cfg, fmu, tmp_path, window):
    from cbc_master.continuation import branch_entry, kicked_orbit, trace
    from cbc_master.journal import Journal
    from cbc_master.service import EvaluationService

    c = cfg.continuation
    service = EvaluationService(cfg, fmu, Journal(tmp_path / "journal.jsonl"))
    try:
        stable, why = kicked_orbit(service, c.start)
        assert stable is not None, why
        p0, why = branch_entry(service, stable, 0.1, c.dA, c.anchor_time)
        assert p0 is not None, why
        down, reason = trace(service, [p0], -1, c.A1_step, c.A1_min, 2.0, c.dV, c.anchor_time,
                             parameter_window=window)
    finally:
        service.close()
    return p0, down, reason


def _rig(path, A1_min: float):
    import tomllib

    from cbc_master.rig import RigConfig

    doc = tomllib.loads(path.read_text())
    doc["continuation"]["A1_min"] = A1_min
    return RigConfig.from_dict(doc)


def _check_smooth_hopf_end(p0, down, reason, fold: float):
    """Both example plants have a smooth subcritical Hopf point at exactly 0 (their linear damping)."""
    assert "exponent" in reason and "too small" in reason, reason
    assert all(p.stability == "unstable" for p in down), [(p.parameter, p.stability) for p in down]
    low = sorted([p0, *down], key=lambda p: p.A1)
    end = fit_hopf_end([p.A1 for p in low], [p.parameter for p in low])
    assert end.exponent == 2.0 and end.measured_exponent == pytest.approx(2.0, rel=0.1)
    assert abs(end.parameter) <= 5e-4 * abs(fold)   # 0.05 % of the bistable range
    return low


def test_the_hopf_examples_branch_ends_at_its_hopf_point(hopf_fmu, tmp_path):
    """The known-answer plant (tests/hopf_reference.py): the descent runs until the exponent is too small to
    certify (it falls like A1^2 there), every point is certified unstable and matches shooting, and the
    fitted end is the smooth Hopf point's form at mu = 0."""
    import hopf_reference as ref
    from conftest import EXAMPLE

    p0, down, reason = _descent(_rig(EXAMPLE / "hopf_oscillator.rig.toml", 5e-4), hopf_fmu, tmp_path, (-1.4, 0.1))
    low = _check_smooth_hopf_end(p0, down, reason, ref.fold())
    assert low[0].A1 < 0.05
    for p in low[:3]:  # the smallest orbits against shooting
        assert p.A1 == pytest.approx(ref.cycles(p.parameter)[0][0], rel=0.01)


def test_the_c_examples_branch_ends_at_its_hopf_point(c_oscillator_fmus, tmp_path):
    """The plain-C example (docs/examples/c_oscillator: Hopf point at eps = 0, fold near -0.675 by averaging)."""
    from conftest import C_EXAMPLE

    cfg = _rig(C_EXAMPLE / "c_oscillator.rig.toml", 5e-4)
    p0, down, reason = _descent(cfg, c_oscillator_fmus["tunable"], tmp_path, (-0.9, 0.2))
    low = _check_smooth_hopf_end(p0, down, reason, -0.675)
    assert low[0].A1 < 0.06


def test_the_bend_measured_by_a_third_hold_corrects_the_next_chord():
    """Between refined points the chord's root is corrected by the bend kappa the last third hold measured
    (two evaluations). kappa is relative to A1, so it carries to an orbit of another size when Phi bends on
    the orbit's own scale: here q ~ 1 / A*, the tyre's descent in miniature."""
    first = BentService(q=-0.16 / 0.004)
    prob = Problem("amplitude", 1.8, 0.00405, 1e-3, 0.0, 20.0, None, (1e-4, 0.01), harmonics=6, offset=2e-4,
                   refine=True)
    sol = BracketCorrector().solve(first, prob)
    assert math.isfinite(sol.curvature)
    chord = BracketCorrector().solve(BentService(q=first.q), replace_problem(prob, refine=False))
    carried = BentService(q=first.q)
    sol2 = BracketCorrector().solve(carried, replace_problem(prob, refine=False, curvature=sol.curvature))
    assert carried.cost.evaluations == 2 and "bend" in sol2.note
    # first order in the bend (q/k times the offsets is 0.16 here, 0.05-0.1 on the tyre): a tenth of it is left
    assert abs(sol2.value - 0.004) < 0.15 * abs(chord.value - 0.004)
