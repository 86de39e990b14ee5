"""Tests written against the mutmut survivors (issue 14): measure (periods, projection, gate) and
correctors.

The measurement is checked on synthetic signals whose first harmonic, rms values and periods are
known in closed form; the gate on hand-made period lists against its stated rule.
"""
import math

import numpy as np
import pytest

from cbc_master.measure import PeriodStats, PeriodTracker, analyse_period, polar_harmonics, steady_state
from cbc_master.rig import MeasureSettings


# ---- measure: one period -----------------------------------------------------------------------
def sampled(A0, A1, om, th0, alpha, beta, n=4001, periods=1.0, t0=0.3, mp=None, recs=()):
    """Rows t, x, v, u, xt, mp, records... of x = A0 + A1 cos(psi), psi = om (t - t0) - th0,
    and a control u = alpha (x - A0) + beta v (in phase with the angle and with the rate)."""
    t = np.linspace(t0, t0 + periods * 2 * math.pi / om, n)
    psi = om * (t - t0) - th0
    x = A0 + A1 * np.cos(psi)
    v = -A1 * om * np.sin(psi)
    u = alpha * (x - A0) + beta * v
    cols = [t, x, v, u, np.zeros_like(t), np.ones_like(t) * 0.0 if mp is None else mp(t)]
    cols += [r(t) for r in recs]
    return np.column_stack(cols)


def test_a_period_of_a_pure_harmonic_measures_its_mean_amplitude_and_control_components():
    A0, A1, om, th0, alpha, beta = 0.05, 0.4, 5.0, 0.7, 1.3, -0.2
    T = 2 * math.pi / om
    S = sampled(A0, A1, om, th0, alpha, beta, mp=lambda t: 0.8 * np.sin(om * t) + 0.1,
                recs=(lambda t: 2.0 + np.cos(om * t), lambda t: np.where(t < 0.5, np.nan, 3.0),
                      lambda t: np.full_like(t, np.nan)))
    st = analyse_period(S, 0.3, 0.3 + T, K=2)
    assert st.t0 == 0.3 and st.period == pytest.approx(T, rel=1e-15) and st.omega == pytest.approx(om, rel=1e-12)
    assert st.A0 == pytest.approx(A0, abs=1e-9) and st.A1 == pytest.approx(A1, rel=1e-7)
    assert st.peak == pytest.approx(A1, rel=1e-6) and st.top == pytest.approx(A0 + A1, rel=1e-6)
    # u = alpha (x - A0) + beta v = alpha A1 cos(psi) - beta A1 om sin(psi): components alpha A1, beta A1 om
    assert st.u_psi == pytest.approx(alpha * A1, rel=1e-6)
    assert st.u_rate == pytest.approx(beta * A1 * om, rel=1e-6)
    amp_u = A1 * math.hypot(alpha, beta * om)
    assert st.u_rms == pytest.approx(amp_u / math.sqrt(2), rel=1e-6)
    assert st.u_peak == pytest.approx(amp_u, rel=1e-5)
    assert st.plant_rms == pytest.approx(math.sqrt(0.8**2 / 2 + 0.1**2), rel=1e-6)
    assert st.records[0] == pytest.approx(2.0, abs=1e-3)       # the mean of the samples
    assert st.records[1] == 3.0                                 # NaN samples left out
    assert math.isnan(st.records[2]) and len(st.records) == 3  # no finite sample: NaN
    assert st.R_mean == pytest.approx(A1, rel=1e-9)            # a circle in (x - A0, v / om)
    assert len(st.R_shape) == 4 and max(map(abs, st.R_shape)) < 1e-9


def test_a_period_cut_inside_the_samples_is_interpolated_at_its_ends():
    """The period [t0, t1] need not start or end on a sample: its ends are interpolated."""
    A0, A1, om = -0.1, 0.3, 4.0
    T = 2 * math.pi / om
    S = sampled(A0, A1, om, 0.0, 0.0, 1.0, n=6001, periods=2.0, t0=0.0)
    t0 = 0.37 * T
    st = analyse_period(S, t0, t0 + T)
    assert st.A0 == pytest.approx(A0, abs=1e-7) and st.A1 == pytest.approx(A1, rel=1e-6)
    assert st.u_psi == pytest.approx(0.0, abs=1e-6) and st.u_rate == pytest.approx(A1 * om, rel=1e-6)
    assert st.R_shape == []  # K = 0: the mean radius only


def test_the_plant_rms_is_nan_where_the_plant_torque_is_not_measured():
    S = sampled(0.0, 0.2, 3.0, 0.0, 1.0, 0.0, mp=lambda t: np.where(t > 1.0, np.nan, 1.0))
    st = analyse_period(S, 0.3, 0.3 + 2 * math.pi / 3.0)
    assert math.isnan(st.plant_rms) and st.A1 == pytest.approx(0.2, rel=1e-6)


def test_the_polar_harmonics_of_a_shaped_orbit_are_its_radius_coefficients():
    phi = np.linspace(-math.pi, math.pi, 301, endpoint=False)
    A0, om = 0.2, 2.5
    R = 0.5 + 0.1 * np.cos(phi) - 0.05 * np.sin(2 * phi) + 0.02 * np.cos(3 * phi)
    x, v = A0 + R * np.cos(phi), om * R * np.sin(phi)
    mean, shape = polar_harmonics(x, v, A0, om, 3)
    assert mean == pytest.approx(0.5, abs=1e-12)
    assert shape == pytest.approx([0.1, 0.0, 0.0, -0.05, 0.02, 0.0], abs=1e-12)
    mean, shape = polar_harmonics(x, v, A0, om, 0)
    assert mean == pytest.approx(0.5, abs=1e-12) and shape == []


# ---- measure: periods from the upward zero crossings of the rate ---------------------------------
def test_periods_close_at_upward_rate_zero_crossings():
    om, A1 = 2 * math.pi / 0.8, 0.3  # T = 0.8 s
    tr = PeriodTracker()
    closed = []
    for t in np.arange(0.0, 4.05, 0.0005):
        psi = om * t + 0.4
        st = tr.add([t, A1 * math.cos(psi), -A1 * om * math.sin(psi), 0.0, 0.0, 0.0])
        if st is not None:
            closed.append(st)
    # upward crossings of v = -A1 om sin(psi): psi = pi (mod 2 pi)
    expected = [(math.pi * (2 * k + 1) - 0.4) / om for k in range(6)]
    expected = [t for t in expected if 0 < t <= 4.0]
    assert tr.crossings == pytest.approx(expected, abs=1e-7)
    assert len(closed) == len(expected) - 1 and tr.periods == closed
    for st, a in zip(closed, expected):
        assert st.t0 == pytest.approx(a, abs=1e-7) and st.period == pytest.approx(0.8, abs=1e-7)
        assert st.A1 == pytest.approx(A1, rel=1e-5) and st.A0 == pytest.approx(0.0, abs=1e-6)
    assert np.all(tr.series(2.0)[:, 0] >= 2.0) and tr.series(2.0)[0, 0] == pytest.approx(2.0)
    assert len(tr.series(0.0)) == len(tr.rows)


def test_a_rate_sample_exactly_at_zero_is_one_crossing_and_is_its_time():
    tr = PeriodTracker(harmonics=1)
    v = [-1.0, 0.0, 1.0, 2.0, -1.0, -2.0, 0.0, 3.0, 1.0, -1.0, 1.0]
    out = [tr.add([float(i), 0.1 * math.sin(i), vi, 0.0, 0.0, 0.0]) for i, vi in enumerate(v)]
    assert tr.crossings == [1.0, 6.0, 9.5]  # at the zero sample itself; linear in between
    assert [o is None for o in out] == [True] * 6 + [False, True, True, True, False]
    assert tr.periods[0].t0 == 1.0 and tr.periods[0].period == 5.0
    assert tr.periods[1].t0 == 6.0 and tr.periods[1].period == 3.5
    assert len(tr.periods[0].R_shape) == 2
    assert PeriodTracker().add([0.0, 0.0, 1.0, 0, 0, 0]) is None  # one sample: nothing yet


# ---- measure: the steady-state gate ------------------------------------------------------------
def stats(A1, A0=0.0, period=1.0):
    return PeriodStats(0.0, period, A0, A1, A1, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_the_gate_needs_two_windows_after_the_skipped_periods():
    cfg = MeasureSettings(window=3, skip=2)
    ps = [stats(9.0), stats(-9.0)] + [stats(0.5)] * 5
    assert steady_state(ps, cfg) is None
    v = steady_state(ps + [stats(0.5)], cfg)
    assert v is not None and v.settled and v.A1 == 0.5 and v.A0 == 0.0 and v.omega == pytest.approx(2 * math.pi)
    assert v.spread == 0.0 and len(v.window) == 3 and v.window == ps[-2:] + [stats(0.5)]


def test_the_gate_compares_the_window_means_against_its_tolerances():
    cfg = MeasureSettings(window=2, skip=0, tol_amplitude=1e-3, tol_omega=1e-2)
    prev = [stats(0.5), stats(0.5)]
    ok = steady_state(prev + [stats(0.5009), stats(0.5005)], cfg)
    assert ok.settled and ok.A1 == pytest.approx(0.5007) and ok.spread == pytest.approx(0.0002)
    assert not steady_state(prev + [stats(0.5011), stats(0.5011)], cfg).settled          # A1 moved
    assert not steady_state(prev + [stats(0.4989), stats(0.4989)], cfg).settled          # ... either way
    assert not steady_state(prev + [stats(0.5, A0=0.0011)] * 2, cfg).settled            # A0 moved
    assert not steady_state(prev + [stats(0.5, A0=-0.0011)] * 2, cfg).settled
    assert steady_state(prev + [stats(0.5, A0=0.0009)] * 2, cfg).settled
    # omega: relative change |d omega| / omega of the last window's mean
    assert steady_state(prev + [stats(0.5, period=1 / 1.0099)] * 2, cfg).settled
    assert not steady_state(prev + [stats(0.5, period=1 / 1.0102)] * 2, cfg).settled
    assert not steady_state(prev + [stats(0.5, period=1 / 0.9899)] * 2, cfg).settled
    v = steady_state(prev + [stats(0.5, period=0.5)] * 2, cfg)
    assert v.omega == pytest.approx(4 * math.pi) and not v.settled


def test_the_relative_tolerance_adds_a_fraction_of_the_last_amplitude():
    cfg = MeasureSettings(window=2, skip=0, tol_amplitude=1e-3, tol_relative=0.01)
    prev = [stats(0.5), stats(0.5)]
    # tol = 1e-3 + 0.01 * A1_last
    assert steady_state(prev + [stats(0.5055)] * 2, cfg).settled          # 0.0055 < 0.006055
    assert not steady_state(prev + [stats(0.5065)] * 2, cfg).settled      # 0.0065 > 0.006065
    assert steady_state(prev + [stats(0.5, A0=0.0055)] * 2, cfg).settled


# ---- correctors: the secant steps and the release-test mesh, on exact fakes ---------------------
from dataclasses import dataclass, field, replace  # noqa: E402

from cbc_master.correctors import (HarmonicTargetCorrector, Problem, ReleaseTestCorrector,  # noqa: E402
                                   SecantCorrector)
from cbc_master.evaluation import EvalResult  # noqa: E402

ROOT_P = 1.25  # dyadic, so that a secant step on a linear Phi lands on it exactly


@dataclass
class LinearService:
    """Phi(p) = k (p - ROOT_P) exactly (A1 measured = A1 target - Phi); released motion grows at rate
    Phi after a first period that carries a switch-off jump of `jump`."""

    k: float = 0.5
    unsettled: set = field(default_factory=set)   # evaluation numbers (from 0) that do not settle
    flat: bool = False
    seen: list = field(default_factory=list)

    def f(self, p):
        return self.k * (p - ROOT_P)

    def evaluate(self, requests):
        out = []
        for r in requests:
            n = len(self.seen)
            self.seen.append(r)
            f = 0.0 if self.flat else self.f(r.parameter)
            R = r.A1 - f       # the mean radius: the shape-matched target's measure, root at ROOT_P
            A1 = R + 0.05      # the first harmonic: biased (the seed's target would put the root elsewhere)
            ts = [0.25 * i for i in range(int(r.release))]
            amps = [R * math.exp(f * t) for t in ts]
            if amps:
                amps[0] *= 3.0  # the switch-off transient
            out.append(EvalResult(n not in self.unsettled, A1, 0.0, 6.0, A1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0,
                                  0.0, 10, release_amplitudes=amps, release_times=ts, R_mean=R))
        return out


def prob(centre, half, bounds=(-10.0, 10.0)):
    return Problem("parameter", centre, 0.4, half, 0.0, 6.0, None, bounds)


def test_secant_starts_a_quarter_width_either_side_and_steps_onto_a_linear_root():
    svc = LinearService()
    sol = SecantCorrector().solve(svc, prob(1.0, 0.5))
    assert [r.parameter for r in svc.seen] == [0.875, 1.125, 1.25]  # (Phi on the mean radius: the root of R)
    assert sol.value == ROOT_P and sol.corrector == "secant" and sol.unsettled == 0
    assert sol.note == "secant, 3 evaluations"
    assert sol.samples == [(0.875, -0.1875), (1.125, -0.0625), (1.25, 0.0)]
    # the first pair is clipped to the bounds
    svc = LinearService()
    SecantCorrector().solve(svc, prob(1.0, 0.5, bounds=(0.9, 1.1)))
    assert [r.parameter for r in svc.seen[:2]] == [0.9, 1.1]


def test_a_secant_step_onto_a_bound_or_four_half_widths_away_is_taken_and_beyond_is_not():
    for centre, bounds in ((1.0, (0.0, ROOT_P)), (1.5, (ROOT_P, 2.0))):
        sol = SecantCorrector().solve(LinearService(), prob(centre, 0.5, bounds))
        assert sol.note == "secant, 3 evaluations" and sol.value == ROOT_P
    hw = 0.0625
    sol = SecantCorrector().solve(LinearService(), prob(ROOT_P + 4 * hw, hw))   # exactly 4 half-widths
    assert sol.note == "secant, 3 evaluations" and sol.value == ROOT_P
    svc = LinearService()
    sol = SecantCorrector().solve(svc, prob(ROOT_P + 4.5 * hw, hw))             # beyond: the mesh instead
    assert sol.note.startswith("secant failed, mesh fallback: mesh [")
    assert sol.value == pytest.approx(ROOT_P, abs=1e-9) and sol.corrector == "harmonic-target"
    # the pair, then meshes of half-width 1, 2, 4, 8 x hw (the root 5 hw away is in the last), then the polish
    assert len(svc.seen) == 2 + 7 * 4 + 7


def test_secant_gives_up_on_unsettled_flat_or_unconverged_steps_and_falls_back_to_the_mesh():
    # one of the first pair unsettled: no secant step at all
    svc = LinearService(unsettled={0})
    sol = SecantCorrector().solve(svc, prob(1.0, 0.5))
    assert sol.note.startswith("secant failed, mesh fallback") and len(svc.seen) > 2
    assert [r.parameter for r in svc.seen[2:9]] == pytest.approx(list(np.linspace(0.5, 1.5, 7)))
    # the step itself unsettled
    svc = LinearService(unsettled={2})
    assert SecantCorrector().solve(svc, prob(1.0, 0.5)).note.startswith("secant failed")
    # Phi the same at both: no secant through them (and the mesh finds no root either)
    assert SecantCorrector().solve(LinearService(flat=True), prob(1.0, 0.5)) is None
    # a tolerance of zero is never met (|Phi| < tol), so the steps run out at max_evals
    svc = LinearService()
    sol = SecantCorrector(tol=0.0, max_evals=3).solve(svc, prob(1.0, 0.5))
    assert sol.note.startswith("secant failed") and len(svc.seen) == 3 + 7
    svc = LinearService()
    assert SecantCorrector(tol=0.0, max_evals=4).solve(svc, prob(1.0, 0.5)) is not None
    assert len(svc.seen) == 4 + 7  # max_evals counts the settled samples, first pair included
    # the fallback mesh solves the secant's zero problem (the mean radius), not the seed's (A1)
    sol = SecantCorrector().solve(LinearService(unsettled={0}), prob(1.0, 0.5))
    assert sol.value == pytest.approx(ROOT_P, abs=1e-9)
    sol = SecantCorrector(harmonics=0).solve(LinearService(unsettled={0}), prob(1.0, 0.5))
    assert sol.value == pytest.approx(ROOT_P + 0.1, abs=1e-9)  # target - A1 = 0 where Phi = -0.05


def test_the_release_test_fits_the_growth_rate_after_the_skipped_periods_on_a_widening_mesh():
    svc = LinearService()
    c = ReleaseTestCorrector()
    assert c.phi(0.4, EvalResult(True, 0.3, 0, 6, 0, 0, 0, 0, 0, 0, 0, {}, 0, 0, 1, R_mean=0.2)) == \
        pytest.approx(0.1)  # the seed's circle: Phi on A1 (a hold only; the residual is the growth rate)
    sol = c.solve(svc, prob(1.0, 0.1))  # the root 0.25 away: meshes of half-width 0.1, 0.2, 0.4, then the polish
    assert sol is not None and sol.value == pytest.approx(ROOT_P, abs=1e-9) and sol.corrector == "release-test"
    first, second = [r.parameter for r in svc.seen[:5]], [r.parameter for r in svc.seen[5:10]]
    assert first == pytest.approx(list(np.linspace(0.9, 1.1, 5)))
    assert second == pytest.approx(list(np.linspace(0.8, 1.2, 5)))  # widened by 2
    assert all(r.release == 6.0 and r.harmonics == 0 for r in svc.seen)  # the seed's circle, 6 periods released
    # the residual is the fitted growth rate after the first (transient) period: exactly Phi here
    r = EvalResult.failed("", 0.0, 0.0)
    r.release_times = [0.25 * i for i in range(6)]
    r.release_amplitudes = [0.4 * math.exp(0.125 * t) for t in r.release_times]
    r.release_amplitudes[0] *= 3.0
    assert c.residual(prob(1.0, 0.1), 1.5, r) == pytest.approx(0.125, rel=1e-9)
    assert ReleaseTestCorrector(skip=0).residual(prob(1.0, 0.1), 1.5, r) != pytest.approx(0.125, rel=1e-3)
    assert ReleaseTestCorrector(skip=2).residual(prob(1.0, 0.1), 1.5, r) == pytest.approx(0.125, rel=1e-9)
    svc = LinearService()
    ReleaseTestCorrector(harmonics=6, release_periods=8.0).solve(svc, prob(1.24, 0.1))
    assert all(r.release == 8.0 for r in svc.seen)


def test_the_harmonic_target_mesh_solves_for_the_mean_radius():
    c = HarmonicTargetCorrector()
    assert c.harmonics == 6 and c.name == "harmonic-target"
    r = EvalResult(True, 0.3, 0.0, 6.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10, R_mean=0.35)
    assert c.phi(0.4, r) == pytest.approx(0.05)           # target - mean radius
    assert HarmonicTargetCorrector(harmonics=0).phi(0.4, r) == pytest.approx(0.1)  # target - A1


# ---- the bracket corrector ----------------------------------------------------------------------
from cbc_master.correctors import BracketCorrector  # noqa: E402


@dataclass
class OffsetService(LinearService):
    """Phi = constant: never a sign change."""

    def evaluate(self, requests):
        out = super().evaluate(requests)
        for r in out:
            r.R_mean = 0.3
        return out


def test_a_bracket_across_the_root_interpolates_it_from_two_released_holds():
    svc = LinearService()
    pr = replace(prob(1.1875, 0.5), release=12.0)
    sol = BracketCorrector().solve(svc, pr)
    assert [r.parameter for r in svc.seen] == [1.0625, 1.3125]  # a quarter of the half-width either side
    assert all(r.release == 12.0 and r.release_until == 0.5 for r in svc.seen)
    assert sol.value == ROOT_P and sol.corrector == "bracket" and sol.unsettled == 0
    assert sol.note == "bracket, 2 evaluations, root interpolated at w=0.750"
    assert sol.samples == [(1.0625, -0.09375), (1.3125, 0.03125)]
    (xa, ra), (xb, rb), w = sol.bracket
    assert (xa, xb, w) == (1.0625, 1.3125, 0.75) and ra is not rb and ra.R_mean == pytest.approx(0.4 + 0.09375)
    assert [x for x, _ in sol.released] == [1.0625, 1.3125]
    # no release asked for: holds only, and no early end either
    svc = LinearService()
    BracketCorrector().solve(svc, prob(1.1875, 0.5))
    assert all(r.release == 0.0 and r.release_until == 0.0 for r in svc.seen)
    # the problem's offset, when given, is the bracket's half-width; the bounds clip it
    svc = LinearService()
    sol = BracketCorrector().solve(svc, replace(prob(1.1875, 0.5), offset=0.125))
    assert [r.parameter for r in svc.seen] == [1.0625, 1.3125] and sol.value == ROOT_P
    svc = LinearService()
    BracketCorrector().solve(svc, prob(1.1875, 0.5, bounds=(1.125, 1.28125)))
    assert [r.parameter for r in svc.seen[:2]] == [1.125, 1.28125]


def test_without_a_sign_change_the_bracket_aims_a_half_width_past_the_secant_root():
    svc = LinearService()
    sol = BracketCorrector().solve(svc, prob(1.0, 0.5))
    assert [r.parameter for r in svc.seen] == [0.875, 1.125, 1.375]  # the secant root 1.25, plus h = 0.125
    assert sol.value == ROOT_P and sol.note == "bracket, 3 evaluations, root interpolated at w=0.500"
    assert sol.samples == [(0.875, -0.1875), (1.125, -0.0625), (1.375, 0.0625)]
    # from above: past the root the other way
    svc = LinearService()
    sol = BracketCorrector().solve(svc, prob(1.5, 0.5))
    assert [r.parameter for r in svc.seen] == [1.375, 1.625, 1.125] and sol.value == ROOT_P


def test_a_wide_bracket_is_narrowed_around_its_root_before_it_is_interpolated():
    svc = LinearService()
    sol = BracketCorrector().solve(svc, replace(prob(1.0, 0.5), offset=0.03125))
    xs = [r.parameter for r in svc.seen]
    assert xs[:3] == [0.96875, 1.03125, 1.28125]         # the pair, then past the secant root by h
    assert xs[3:] == pytest.approx([1.21875, 1.28125], abs=1e-9)  # the root +- h, within the wide bracket
    assert sol.value == pytest.approx(ROOT_P, abs=1e-12) and len(sol.released) == 5
    (xa, _), (xb, _), w = sol.bracket
    assert xb - xa == pytest.approx(0.0625, abs=1e-9) and w == pytest.approx(0.5, abs=1e-9)


def test_no_sign_change_falls_back_to_the_mesh_except_on_a_line():
    svc = OffsetService()
    assert BracketCorrector().solve(svc, prob(1.0, 0.5)) is None
    assert len(svc.seen) == 2 + 7 * 4  # Phi the same at both: no secant; the mesh finds nothing either
    svc = LinearService()
    sol = BracketCorrector(max_evals=2).solve(svc, prob(1.0, 0.5))
    assert sol.note.startswith("no sign change of Phi in 2 bracket evaluations, mesh fallback: mesh [")
    assert sol.value == pytest.approx(ROOT_P, abs=1e-9) and sol.corrector == "harmonic-target"
    svc = LinearService()
    sol = BracketCorrector(max_evals=3).solve(svc, prob(1.0, 0.5))
    assert sol.note.startswith("bracket, 3 evaluations")
    # a secant step out of bounds or beyond four half-widths ends the bracket
    svc = LinearService()
    sol = BracketCorrector().solve(svc, prob(1.0, 0.5, bounds=(-10.0, 1.3)))
    assert len(svc.seen) > 3 and sol.note.startswith("no sign change of Phi in 2 bracket evaluations")
    svc = LinearService()
    sol = BracketCorrector().solve(svc, prob(0.0, 0.0625))  # the root 20 half-widths away
    assert sol is None or sol.note.startswith("no sign change of Phi in 2")
    # on a pseudo-arclength line: one secant step at most, then None (the continuation shortens the step)
    class Cubic(LinearService):
        def f(self, p):
            return (p - ROOT_P) ** 3  # the secant from two points below falls short of the root

    line = Problem("line", 1.0, 0.4, 0.5, 0.0, 6.0, None, (-10.0, 10.0), direction=(1.0, 0.0), offset=0.01)
    svc = Cubic()
    assert BracketCorrector().solve(svc, line) is None and len(svc.seen) == 3
    svc = Cubic()
    assert BracketCorrector().solve(svc, replace(line, unknown="parameter")).note.startswith(
        "no sign change of Phi in 6 bracket evaluations")  # off a line: up to max_evals, then the mesh
    svc = LinearService(unsettled={0})
    assert BracketCorrector().solve(svc, line) is None and len(svc.seen) == 2  # fewer than two settled


def test_an_unsettled_hold_is_counted_and_kept_among_the_releases():
    svc = LinearService(unsettled={2})
    sol = BracketCorrector().solve(svc, prob(1.0, 0.5))
    assert [r.parameter for r in svc.seen] == [0.875, 1.125, 1.375, 1.375]  # the same step again
    assert sol.unsettled == 1 and sol.note.startswith("bracket, 4 evaluations") and len(sol.released) == len(svc.seen) and sol.value == pytest.approx(ROOT_P)
    assert all(math.isfinite(y) for _, y in sol.samples) and len(sol.samples) == len(svc.seen) - 1


def test_secant_steps_stop_at_six_evaluations_on_a_slowly_converging_phi():
    """A triple root: secant steps converge only linearly, so the default six evaluations end in the mesh."""
    class Triple(LinearService):
        def f(self, p):
            return 100.0 * (p - ROOT_P) ** 3

    svc = Triple()
    sol = SecantCorrector().solve(svc, prob(1.0, 0.5))
    secant = [r.parameter for r in svc.seen[:6]]
    assert sol.note.startswith("secant failed, mesh fallback")
    assert [r.parameter for r in svc.seen[6:13]] == pytest.approx(list(np.linspace(0.5, 1.5, 7)))  # then the mesh
    assert all(abs(Triple().f(x)) >= 2e-5 for x in secant)  # none of the six met the tolerance
    # with more evaluations allowed the same steps go on towards the root
    svc = Triple()
    sol = SecantCorrector(max_evals=30).solve(svc, prob(1.0, 0.5))
    assert sol.note.startswith("secant, ") and [r.parameter for r in svc.seen[:6]] == secant
    assert abs(Triple().f(sol.value)) < 2e-5


def test_the_release_test_widens_at_most_three_times():
    for far, found in ((0.65, True), (1.3, False)):  # meshes of half-width 0.1, 0.2, 0.4, 0.8
        svc = LinearService(k=0.1)
        sol = ReleaseTestCorrector().solve(svc, prob(ROOT_P + far, 0.1))
        assert (sol is not None) == found, far
    assert len(svc.seen) == 4 * 5


def test_the_release_tests_residual_is_the_growth_rate_after_the_first_period():
    from cbc_master.records import growth_rate

    r = EvalResult.failed("", 0.0, 0.0)
    r.release_times = [0.25 * i for i in range(7)]
    r.release_amplitudes = [0.4 * math.exp(0.125 * t) for t in r.release_times]
    r.release_amplitudes[0] *= 3.0   # the switch-off transient
    r.release_amplitudes[1] *= 1.05  # and a little of it still in the second period
    got = ReleaseTestCorrector().residual(prob(1.0, 0.1), 1.0, r)
    assert got == growth_rate(r, skip=1) and got != pytest.approx(growth_rate(r, skip=2), rel=1e-6)


def test_release_bisection_stops_at_an_unusable_midpoint_with_the_bracket_it_has():
    from cbc_master.correctors import ReleaseBisectionCorrector

    svc = LinearService(unsettled={4})  # the third midpoint does not settle
    sol = ReleaseBisectionCorrector().solve(svc, prob(1.1875, 0.5))
    assert len(svc.seen) == 5 and len(sol.samples) == 4  # the pair, two midpoints; the third unusable
    lo, hi = map(float, sol.note.split("[")[1].rstrip("]").split(", "))
    assert hi - lo == pytest.approx(1.0 / 4) and lo <= ROOT_P <= hi  # [0.6875, 1.6875] halved twice and sol.value == pytest.approx(0.5 * (lo + hi))


def test_a_regression_root_above_every_settled_node_takes_the_brackets_upper_node_for_the_orbit():
    """The fitted line may put the root past the last settled node (here the bracket's upper Phi is an
    outlier with a huge stated error, so the line follows the other nodes to a root above it): the
    orbit's other measures then come from the nearest settled node, here the bracket's own upper node,
    on both sides (weight 1/2), not from an empty list."""
    from cbc_master.correctors import RegressionCorrector

    X0 = 1.024

    @dataclass
    class Outlier:
        seen: list = field(default_factory=list)

        def evaluate(self, requests):
            out = []
            for r in requests:
                first_upper = len(self.seen) == 1
                self.seen.append(r)
                phi = 0.05 if first_upper else r.parameter - X0
                sem = 1e3 if first_upper else 1e-4
                R = r.A1 - phi
                out.append(EvalResult(True, R, 0.0, 6.0, R, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10,
                                      R_mean=R, A1_sem=sem, R_sem=sem))
            return out

    svc = Outlier()
    sol = RegressionCorrector().solve(svc, prob(1.0, 0.08))
    xs = [r.parameter for r in svc.seen]
    assert xs[:2] == [0.98, 1.02] and len(xs) == 4 and max(xs) < X0   # every node below the line's root
    chord = 0.98 + 0.04 * (0.98 - X0) / ((0.98 - X0) - 0.05)                # the bracket's root
    assert xs[2:] == pytest.approx([chord - 0.01, chord + 0.01], abs=1e-12)  # a half-width 0.02, nodes at -/+ h/2
    assert sol.value == pytest.approx(X0, abs=1e-6) and sol.A1 == pytest.approx(0.4, abs=1e-6)
    (xa, _), (xb, rb), w = sol.bracket
    assert xa == xb == 1.02 and rb is sol.released[1][1] and w == 0.5


def test_the_shape_matched_correctors_hold_the_same_target_as_the_bracket():
    """The unbiased correctors solve one zero problem (Phi on the mean radius of an orbit held by a
    six-harmonic shape-matched target), so that their branches can be compared point by point
    (tests/test_correctors_unbiased.py); the seed's and the release test's targets are one harmonic."""
    from cbc_master.correctors import make_corrector

    six = {name: make_corrector(name).harmonics for name in ("bracket", "secant", "harmonic", "release-harmonic")}
    assert six == dict.fromkeys(six, 6)
    assert make_corrector("seed").harmonics == make_corrector("release").harmonics == 0


def test_a_bracket_whose_line_cannot_be_fitted_states_no_error_instead_of_failing():
    """The bracket's stated errors come from a line fit over its two nodes; where that fit has nothing
    to work on (here the first harmonic A1 is not finite although the mean radius, Phi's measure,
    is), the root is still the chord's and its errors are nan."""
    class NoA1(LinearService):
        def evaluate(self, requests):
            out = super().evaluate(requests)
            for r in out:
                r.A1 = math.nan
            return out

    sol = BracketCorrector().solve(NoA1(), prob(1.1875, 0.5))
    assert sol.value == ROOT_P and math.isnan(sol.value_err) and math.isnan(sol.A1_err)
