"""The stability certificate on synthetic releases with known answers (records.departure, settling,
stability_from_departures) and the bracket's interpolated orbit."""
import math

import pytest

from cbc_master.evaluation import EvalResult
from cbc_master.records import (Departure, departure, interpolate_result, settling,
                                stability_from_departures)

T = 0.25  # period [s]


def released(A_hold: float, A_orbit: float, lam: float, n: int = 6, jump: float = 1.0, scatter=None) -> EvalResult:
    """A hold at A_hold released at t = 0: period k (start k T) has amplitude
    A_orbit + jump (A_hold - A_orbit) exp(lam (k + 1/2) T), plus an optional scatter per period."""
    d0 = A_hold - A_orbit
    amps = [A_orbit + jump * d0 * math.exp(lam * (k + 0.5) * T) + (scatter[k] if scatter else 0.0) for k in range(n)]
    return EvalResult(True, A_hold, 0.0, 2 * math.pi / T, A_hold, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10,
                      release_amplitudes=amps, release_times=[k * T for k in range(n)],
                      release_lengths=[T] * n, release_start=0.0)


@pytest.mark.parametrize("lam", [0.2, 1.0, 3.0])
@pytest.mark.parametrize("side", [-1, +1])
def test_departure_from_an_unstable_orbit_measures_its_exponent(lam, side):
    r = released(0.5 + side * 0.01, 0.5, lam, jump=1.7)  # the switch-off transient is in the intercept
    d = departure(r, 0.5, 1e-7)
    assert d.verdict == "away" and d.rate == pytest.approx(lam, rel=1e-6) and d.rate_err < 0.01 * lam
    assert d.d0 == pytest.approx(side * 0.01)


@pytest.mark.parametrize("side", [-1, +1])
def test_departure_towards_a_stable_orbit(side):
    d = departure(released(0.5 + side * 0.02, 0.5, -2.0), 0.5, 1e-6)
    assert d.verdict == "towards" and d.rate == pytest.approx(-2.0, rel=1e-6)


def test_a_strongly_attracting_orbit_is_back_within_the_noise_at_once():
    d = departure(released(0.52, 0.5, -60.0), 0.5, 1e-4)
    assert d.verdict == "towards" and math.isnan(d.rate_err) and d.rate < 0  # a bound only


def test_a_hold_within_the_noise_of_the_orbit_decides_nothing():
    assert departure(released(0.5 + 2e-4, 0.5, 1.0), 0.5, 1e-4).verdict == "within noise"


def test_the_fit_stops_where_the_motion_runs_away():
    """Beyond 15 % of the orbit the motion is no longer linear; a release that leaves at once is away."""
    r = released(0.51, 0.5, 1.0, n=40)
    d = departure(r, 0.5, 1e-7)
    assert d.verdict == "away" and d.rate == pytest.approx(1.0, rel=1e-6)
    assert d.periods < 40
    gone = released(0.51, 0.5, 30.0)
    assert departure(gone, 0.5, 1e-7).verdict == "away"


def test_settling_sees_a_return_through_scatter_and_a_drift_away():
    scatter = [0.004 * (-1) ** k for k in range(8)]
    back = released(0.56, 0.5, -40.0, n=8, scatter=scatter)  # the orbit scatters by 0.004 from period to period
    assert settling(back, 1e-4).verdict == "towards"
    drift = released(0.52, 0.5, 1.5, n=8)
    assert settling(drift, 1e-4).verdict == "away"
    still = released(0.5005, 0.5, -40.0, n=8, scatter=scatter)
    assert settling(still, 1e-4).verdict == "within noise"


def dep(verdict, rate=math.nan, err=math.nan, d0=0.01):
    return Departure(d0, rate, err, verdict)


def test_the_two_sides_decide_together():
    assert stability_from_departures(dep("away", 1.0, 0.1, -0.01), dep("away", 1.2, 0.1))[:1] == ("unstable",)
    assert stability_from_departures(dep("towards", -1.0, 0.1, -0.01), dep("towards", -3.0, 0.1))[0] == "stable"
    st, lam, err = stability_from_departures(dep("away", 1.0, 0.1, -0.01), dep("away", 1.2, 0.1))
    assert lam == pytest.approx(1.1) and err == pytest.approx(0.1)  # the mean; half the spread
    assert stability_from_departures(dep("towards", -1.0, 0.1), dep("within noise"))[0] == "stable"
    assert stability_from_departures(dep("away", 1.0, 0.1, -0.01), dep("towards", -1.0, 0.1))[0] == "undetermined"
    assert stability_from_departures(dep("within noise"), dep("within noise"))[0] == "undetermined"
    st, lam, err = stability_from_departures(dep("towards", -50.0), dep("towards", -40.0))
    assert st == "stable" and lam == -40.0 and math.isnan(err)  # bounds only: the weaker one


def test_the_interpolated_orbit_is_linear_in_its_measures_and_its_control_a_first_harmonic():
    a = EvalResult(True, 0.4, 0.0, 6.0, 0.41, 0.0, 9.0, 9.0, 2.0, -1.0, 5.0, {"x": 1.0}, 1.0, 0.1, 10, R_mean=0.39)
    b = EvalResult(True, 0.6, 0.2, 8.0, 0.61, 0.0, 9.0, 9.0, -2.0, 3.0, 7.0, {"x": 3.0}, 1.0, 0.1, 12, R_mean=0.59)
    m = interpolate_result(a, b, 0.25)
    assert (m.A1, m.A0, m.omega, m.plant_rms, m.records["x"]) == pytest.approx((0.45, 0.05, 6.5, 5.5, 1.5))
    assert (m.u_psi, m.u_rate) == pytest.approx((1.0, 0.0))
    assert m.u_rms == pytest.approx(1.0 / math.sqrt(2)) and m.settled
