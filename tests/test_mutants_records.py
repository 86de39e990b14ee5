"""Tests written against the mutmut survivors (issue 14): records, journal, control.

Each checks a closed form, an independent computation or a contract stated in a docstring; no
expected number is copied from the code's own output.
"""
import json
import math

import pytest

from cbc_master.control import PhaseLockedPD
from cbc_master.journal import Journal, JournalError


# ---- control: the phase-locked PD law, eqs. (29)-(35) ------------------------------------------
@pytest.mark.parametrize("omega", [0.0, -1.0, math.nan, math.inf])
def test_the_controller_refuses_a_frequency_that_is_not_finite_and_positive(omega):
    with pytest.raises(ValueError, match=r"omega=.* out of range: must be finite and > 0"):
        PhaseLockedPD(1.0, 0.1, 0.5, 0.0, omega)


@pytest.mark.parametrize("A1", [-1e-9, math.nan, math.inf])
def test_the_controller_refuses_an_amplitude_that_is_not_finite_and_non_negative(A1):
    with pytest.raises(ValueError, match=r"A1=.* out of range: must be finite and >= 0"):
        PhaseLockedPD(1.0, 0.1, A1, 0.0, 2.0)


def test_the_controller_accepts_the_edges_of_its_ranges():
    assert PhaseLockedPD(1.0, 0.1, 0.0, 0.0, 1e-9).A1 == 0.0
    c = PhaseLockedPD(1.0, 0.1, 0.5, 0.2, 3.0)
    assert c.enabled is True and c.shape == []


def test_the_target_radius_is_the_mean_radius_plus_the_harmonics_kept():
    shape = [0.03, -0.02, 0.011, 0.007, -0.004, 0.005]
    c = PhaseLockedPD(1.0, 0.1, 0.5, 0.0, 2.0, shape=shape)
    for phi in (0.0, 0.4, 1.3, 2.9, -2.0):
        expected = 0.5 + sum(shape[2 * k] * math.cos((k + 1) * phi) + shape[2 * k + 1] * math.sin((k + 1) * phi)
                             for k in range(3))
        assert c.radius(phi) == pytest.approx(expected, abs=1e-15)
    assert PhaseLockedPD(1.0, 0.1, 0.5, 0.0, 2.0).radius(1.0) == 0.5
    assert PhaseLockedPD(1.0, 0.1, 0.5, 0.0, 2.0, shape=[0.1]).radius(1.0) == 0.5  # an unpaired term is no harmonic


@pytest.mark.parametrize("shape", [[], [0.05, -0.03, 0.01, 0.02]])
def test_the_control_error_is_purely_radial(shape):
    """x_t - x = (R_t - R) cos phi, v_t - v = omega (R_t - R) sin phi (module docstring)."""
    kp, kd, A1, A0, om = 2.5, 0.7, 0.4, 0.1, 3.0
    c = PhaseLockedPD(kp, kd, A1, A0, om, shape=list(shape))
    for x, v in [(0.6, 0.3), (-0.2, -0.9), (0.1 - 0.05, 0.4), (0.9, -0.1), (0.3, 0.0)]:
        phi = math.atan2(v, om * (x - A0))
        R = math.hypot(x - A0, v / om)
        Rt = A1 + sum(shape[2 * k] * math.cos((k + 1) * phi) + shape[2 * k + 1] * math.sin((k + 1) * phi)
                      for k in range(len(shape) // 2))
        M, phase, xt = c.torque(x, v)
        assert phase == pytest.approx(phi, abs=1e-15)
        assert xt == pytest.approx(A0 + Rt * math.cos(phi), abs=1e-14)
        assert M == pytest.approx(kp * (Rt - R) * math.cos(phi) + kd * om * (Rt - R) * math.sin(phi), abs=1e-13)
    on = (A0 + A1 * math.cos(0.7), om * A1 * math.sin(0.7))
    if not shape:
        assert c.torque(*on)[0] == pytest.approx(0.0, abs=1e-14)  # on the target: no control


def test_a_disabled_controller_gives_no_torque_but_still_reports_phase_and_target():
    on = PhaseLockedPD(2.0, 0.5, 0.4, 0.1, 3.0, shape=[0.02, 0.01])
    off = PhaseLockedPD(2.0, 0.5, 0.4, 0.1, 3.0, enabled=False, shape=[0.02, 0.01])
    M, phi, xt = off.torque(0.7, -0.5)
    assert M == 0.0
    assert (phi, xt) == on.torque(0.7, -0.5)[1:]
    assert on.torque(0.7, -0.5)[0] != 0.0


# ---- journal: modes, lock, damaged lines -------------------------------------------------------
def test_a_journal_refuses_an_unknown_mode(tmp_path):
    with pytest.raises(ValueError, match=r"mode='append': expected 'new', 'resume' or 'overwrite'"):
        Journal(tmp_path / "j.jsonl", "append")


def test_a_new_run_refuses_a_folder_with_a_journal_but_not_an_empty_one(tmp_path):
    path = tmp_path / "out" / "j.jsonl"
    j = Journal(path)  # creates the folder
    assert path.parent.is_dir() and j.entries == [] and j.evals == {} and j.problems == []
    j.close()
    Journal(path).close()  # an empty journal holds no earlier run
    j = Journal(path)
    j.append({"kind": "point", "seq": 0})
    j.close()
    with pytest.raises(JournalError, match=r"holds the journal of an earlier run \(j.jsonl\).*--resume.*--overwrite"):
        Journal(path)
    Journal(path, "resume").close()  # the refusal released the lock


def test_one_run_at_a_time_holds_the_folder(tmp_path):
    path = tmp_path / "j.jsonl"
    first = Journal(path)
    with pytest.raises(JournalError, match="is in use by another run"):
        Journal(path, "resume")
    with pytest.raises(JournalError, match="is in use by another run"):
        Journal(tmp_path / "other.jsonl", "overwrite")  # the lock is the folder's
    first.close()
    first.close()  # closing twice is harmless
    Journal(path, "overwrite").close()


def test_resume_indexes_entries_and_overwrite_discards_them(tmp_path):
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    entries = [{"kind": "eval", "key": "a", "result": {"A1": 0.5}}, {"kind": "point", "seq": 0, "p": 1.0},
               {"kind": "eval", "key": "b", "result": {"A1": math.nan}}, {"kind": "point", "seq": 1, "p": 2.0}]
    for e in entries:
        j.append(e)
    assert [json.loads(line)["kind"] for line in path.read_text().splitlines()] == ["eval", "point", "eval", "point"]
    j.close()
    r = Journal(path, "resume")
    assert r.entries[0] == entries[0] and r.entries[1] == entries[1] and r.entries[3] == entries[3]
    assert set(r.evals) == {"a", "b"} and r.evals["a"] == {"A1": 0.5} and math.isnan(r.evals["b"]["A1"])
    assert r.find("point", seq=1) == entries[3] and r.find("point") == entries[1]
    assert r.find("point", seq=2) is None and r.find("eval", key="b")["key"] == "b" and r.find("nope") is None
    r.append({"kind": "point", "seq": 2})
    r.close()
    assert len(path.read_text().splitlines()) == 5
    o = Journal(path, "overwrite")
    assert o.entries == [] and o.evals == {} and path.read_text() == ""
    o.close()
    n = Journal(tmp_path / "none.jsonl", "resume")  # nothing to resume: an empty journal
    assert n.entries == [] and n.problems == []
    n.close()


def test_damaged_lines_are_reported_by_number_and_skipped(tmp_path):
    path = tmp_path / "j.jsonl"
    lines = ['{"kind": "eval", "key": "a", "result": {"A1": 1}}',  # 1 fine
             '',                                                   # 2 blank: skipped silently
             '{"kind": "eval", "key": "b", "result": {',          # 3 not JSON
             '[1, 2]',                                             # 4 not an object
             '{"kind": 3}',                                        # 5 kind not a string
             '{"seq": 1}',                                         # 6 no kind
             '{"kind": "eval", "key": 5, "result": {}}',          # 7 key not a string
             '{"kind": "eval", "key": "c", "result": []}',        # 8 result not an object
             '{"kind": "eval", "key": "c"}',                      # 9 no result
             '{"kind": "point", "seq": 4}']                        # 10 fine (other kinds need no key)
    path.write_text("\n".join(lines) + "\n")
    j = Journal(path, "resume")
    assert [e.get("key", e.get("seq")) for e in j.entries] == ["a", 4] and set(j.evals) == {"a"}
    assert len(j.problems) == 7
    assert j.problems[0].startswith("j.jsonl line 3: not JSON (") and j.problems[0].endswith("; skipped, recomputed")
    for p, n in zip(j.problems[1:4], (4, 5, 6)):
        assert p == f"j.jsonl line {n}: not an object with a 'kind'; skipped, recomputed"
    for p, n in zip(j.problems[4:], (7, 8, 9)):
        assert p == (f"j.jsonl line {n}: an 'eval' entry without a string 'key' and an object 'result'; "
                     "skipped, recomputed")
    j.close()


def test_a_line_cut_by_a_kill_is_dropped_so_appends_stay_parseable(tmp_path):
    path = tmp_path / "j.jsonl"
    whole = '{"kind": "eval", "key": "a", "result": {"A1": 1}}\n'
    path.write_text(whole + '{"kind": "eval", "key": "b", "res')
    j = Journal(path, "resume")
    assert set(j.evals) == {"a"} and j.problems == [] and path.read_text() == whole
    j.append({"kind": "eval", "key": "b", "result": {"A1": 2}})
    j.close()
    r = Journal(path, "resume")
    assert set(r.evals) == {"a", "b"} and r.problems == []
    r.close()
    path.write_text('{"kind": "po')  # nothing but a cut line
    j = Journal(path, "resume")
    assert j.entries == [] and path.read_bytes() == b""
    j.close()


# ---- records: the release certificate (departure, settling, the two sides) ----------------------
import numpy as np  # noqa: E402

from cbc_master.evaluation import EvalResult  # noqa: E402
from cbc_master.records import (NO_DEPARTURE, Departure, departure, interpolate_result, make_point,  # noqa: E402
                                read_branch, settling, stability_from_departures, write_branch)

TP = 0.5  # period [s]


def release(A_hold, amps, T=TP, start=0.0, lengths=True, omega=None):
    """A hold at A_hold switched off at `start`; released period k starts at start + k T."""
    n = len(amps)
    return EvalResult(True, A_hold, 0.0, 2 * math.pi / T if omega is None else omega, A_hold, 0.0, 0.0, 0.0, 0.0,
                      0.0, 0.0, {}, 1.0, 0.0, 10, release_amplitudes=list(amps),
                      release_times=[start + k * T for k in range(n)],
                      release_lengths=[T] * n if lengths else [], release_start=start)


def wls(ts, ys, w):
    """Weighted least-squares line y = a + b t with 1/sigma = w: (b, its standard error), by numpy."""
    coef, cov = np.polyfit(ts, ys, 1, w=w, cov="unscaled")
    return coef[0], math.sqrt(cov[0, 0])


def test_departure_is_nothing_without_a_usable_release():
    ok = release(0.51, [0.512, 0.514, 0.516])
    for bad in (None, release(0.51, []), release(0.51, [0.52], start=math.nan)):
        assert departure(bad, 0.5, 1e-4) is NO_DEPARTURE
    assert departure(ok, math.nan, 1e-4) is NO_DEPARTURE and departure(ok, math.inf, 1e-4) is NO_DEPARTURE
    hold_nan = release(math.nan, [0.52, 0.53, 0.54])
    assert departure(hold_nan, 0.5, 1e-4) is NO_DEPARTURE
    assert NO_DEPARTURE.verdict == "within noise" and NO_DEPARTURE.periods == 0
    assert all(math.isnan(x) for x in (NO_DEPARTURE.d0, NO_DEPARTURE.rate, NO_DEPARTURE.rate_err))


def test_a_hold_within_three_noise_levels_of_the_orbit_is_within_the_noise():
    r = release(0.5 + 3e-4, [0.6, 0.7, 0.8])
    d = departure(r, 0.5, 1e-4)
    assert d.verdict == "within noise" and d.d0 == pytest.approx(3e-4) and d.periods == 0
    assert math.isnan(d.rate) and math.isnan(d.rate_err)
    d = departure(release(0.5 + 3.1e-4, [0.5 + 3.1e-4 * math.exp(0.5 * (k + 0.5) * TP) for k in range(5)]), 0.5, 1e-4)
    assert d.verdict != "within noise"
    # without a noise level the floor is relative: 3e-12 of the orbit
    assert departure(release(0.5 * (1 + 2e-12), [0.6] * 4), 0.5, 0.0).verdict == "within noise"
    assert departure(release(0.5 * (1 + 4e-12), [0.5 * (1 + 4e-12 * math.exp(k + 0.5)) for k in range(4)]),
                     0.5, 0.0).periods > 0


@pytest.mark.parametrize("lam, d0", [(0.8, 0.01), (0.8, -0.01), (-1.5, 0.02), (-1.5, -0.02)])
def test_an_exponential_departure_is_fitted_with_its_weighted_error(lam, d0):
    A_orb, noise = 0.5, 1e-5
    n = 4  # (all within the linear regime: below 15 % of the orbit)
    t = [(k + 0.5) * TP for k in range(n)]                     # mid-period times
    d = [d0 * 1.3 * math.exp(lam * tk) for tk in t]             # the switch-off jump (1.3) is in the intercept
    r = release(A_orb + d0, [A_orb + dk for dk in d])
    got = departure(r, A_orb, noise)
    floor = 3 * noise
    rate, err = wls(np.array(t), np.log(np.abs(d)), np.abs(d) / floor * 3.0)  # the first point (the hold) dropped
    assert got.rate == pytest.approx(lam, rel=1e-9) and got.rate == pytest.approx(rate, rel=1e-9)
    assert got.rate_err == pytest.approx(err, rel=1e-6)
    assert got.verdict == ("away" if lam > 0 else "towards") and got.periods == n and got.d0 == pytest.approx(d0)


def test_two_released_points_fit_through_the_hold_itself():
    """With fewer than three points the hold (at the switch-off) stays in the fit."""
    A_orb, d0, lam = 0.5, 0.01, 2.0
    t1 = 0.5 * TP
    d1 = d0 * math.exp(lam * t1)
    amps = [A_orb + d1, A_orb + 0.5 * A_orb]  # the second period has run away: beyond 15 % of the orbit
    got = departure(release(A_orb + d0, amps), A_orb, 1e-6)
    rate, err = wls(np.array([0.0, t1]), np.log([d0, d1]), np.array([d0, d1]) / 3e-6 * 3.0)
    assert got.rate == pytest.approx(lam, rel=1e-9) and got.rate_err == pytest.approx(err, rel=1e-9)
    assert got.periods == 1 and got.verdict == "away"


def test_a_scattered_departure_takes_the_larger_of_the_weighted_and_the_residual_error():
    A_orb, d0, lam, noise = 0.5, 0.01, 0.4, 1e-5
    t = np.array([(k + 0.5) * TP for k in range(6)])
    wiggle = np.array([1.0, 1.08, 0.93, 1.06, 0.95, 1.04])
    d = d0 * np.exp(lam * t) * wiggle
    got = departure(release(A_orb + d0, list(A_orb + d)), A_orb, noise)
    ys = np.log(np.abs(d))
    w = np.abs(d) / (3 * noise) * 3.0
    coef = np.polyfit(t, ys, 1, w=w)
    resid = ys - np.polyval(coef, t)
    resid_err = math.sqrt(np.sum(resid**2) / (len(t) - 2) / np.sum((t - t.mean())**2))
    _, w_err = wls(t, ys, w)
    assert resid_err > w_err  # (the scatter dominates here)
    assert got.rate == pytest.approx(coef[0], rel=1e-9) and got.rate_err == pytest.approx(resid_err, rel=1e-9)
    assert got.verdict == ("away" if coef[0] - 2 * resid_err > 0 else "within noise")
    # the same wiggle on a flat departure: no significant rate either way
    flat = d0 * wiggle
    got = departure(release(A_orb + d0, list(A_orb + flat)), A_orb, noise)
    assert abs(got.rate) < 2 * got.rate_err and got.verdict == "within noise"


def test_a_departure_that_leaves_at_once_is_away_with_a_bound_on_its_rate():
    A_orb, d0 = 0.5, 0.01
    limit = max(0.15 * A_orb, 1.5 * d0)
    got = departure(release(A_orb + d0, [A_orb + 0.2, A_orb + 0.3], start=1.0), A_orb, 1e-6)
    assert got.verdict == "away" and got.periods == 1 and math.isnan(got.rate_err)
    assert got.rate == pytest.approx(math.log(limit / d0) / (0.5 * TP), rel=1e-12)
    # the limit is 1.5 |d0| when that is beyond 15 % of the orbit
    big = 0.1
    got = departure(release(A_orb + big, [A_orb + 0.16, A_orb + 0.17]), A_orb, 1e-6)
    assert got.verdict == "away" and got.rate == pytest.approx(math.log(1.5) / (0.5 * TP), rel=1e-12)
    got = departure(release(A_orb + big, [A_orb + 0.149, A_orb + 0.16]), A_orb, 1e-6)
    assert got.periods == 1 and not math.isnan(got.rate_err)  # 0.149 < 1.5 d0: still fitted
    # below the orbit: the same, by |d|
    got = departure(release(A_orb - d0, [A_orb - 0.2]), A_orb, 1e-6)
    assert got.verdict == "away" and got.d0 == pytest.approx(-d0)


def test_a_release_back_on_the_orbit_at_once_is_towards_with_a_bound():
    A_orb, d0, noise = 0.5, 0.02, 1e-4
    floor = 3 * noise
    got = departure(release(A_orb + d0, [A_orb + 1e-4, A_orb - 2e-4, A_orb + 0.5e-4], start=2.0), A_orb, noise)
    assert got.verdict == "towards" and got.periods == 3 and math.isnan(got.rate_err)
    assert got.rate == pytest.approx(math.log(floor / d0) / (0.5 * TP), rel=1e-12)
    # back within the noise first, off it again later: nothing decided
    got = departure(release(A_orb + d0, [A_orb + 1e-4, A_orb + 0.01, A_orb + 0.012]), A_orb, noise)
    assert got.verdict == "within noise" and got.periods == 3 and math.isnan(got.rate)


def test_a_departure_that_decays_into_the_noise_is_towards():
    A_orb, d0, noise = 0.5, 0.02, 1e-4
    amps = [A_orb + 0.01, A_orb + 0.004, A_orb + 1e-4, A_orb - 1e-4]
    got = departure(release(A_orb + d0, amps), A_orb, noise)
    assert got.verdict == "towards" and got.periods == 2 and got.rate < 0
    # off the noise again after touching it: the verdict is the fit's
    amps = [A_orb + 0.01, A_orb + 0.02, A_orb + 1e-4, A_orb + 0.03]
    assert departure(release(A_orb + d0, amps), A_orb, noise).periods == 2


def test_the_release_times_are_mid_period_from_the_lengths_or_the_frequency():
    A_orb, d0, lam = 0.5, 0.01, 1.0
    amps = [A_orb + d0 * math.exp(lam * (k + 0.5) * TP) for k in range(4)]
    a = departure(release(A_orb + d0, amps), A_orb, 1e-6)
    b = departure(release(A_orb + d0, amps, lengths=False), A_orb, 1e-6)
    assert a.rate == pytest.approx(lam, rel=1e-9) and b.rate == pytest.approx(lam, rel=1e-9)
    # a longer stated length moves the mid-points: the rate seen is the same data over other times
    r = release(A_orb + d0, amps)
    r.release_lengths = [2 * TP] * 4
    c = departure(r, A_orb, 1e-6)
    t = np.array([k * TP + TP for k in range(4)])
    assert c.rate == pytest.approx(np.polyfit(t, np.log(np.array(amps) - A_orb), 1)[0], rel=1e-9)


def test_settling_is_nothing_without_three_released_periods():
    assert settling(None, 1e-4) is NO_DEPARTURE
    assert settling(release(0.5, [0.5, 0.49]), 1e-4) is NO_DEPARTURE
    assert settling(release(math.nan, [0.5, 0.49, 0.48]), 1e-4) is NO_DEPARTURE
    assert settling(release(0.5, [0.5, 0.49, 0.48]), 1e-4) is not NO_DEPARTURE


def test_settling_at_a_level_of_its_own_is_towards_with_the_first_periods_multiplier():
    level, hold = 0.4, 0.5
    got = settling(release(hold, [0.41] + [level] * 5), 1e-4)
    assert got.verdict == "towards" and got.periods == 6 and math.isnan(got.rate_err)
    assert got.d0 == pytest.approx(hold - level)
    assert got.rate == pytest.approx(math.log(0.01 / 0.1) / TP, rel=1e-9)
    # the period from the frequency when no lengths are given
    got = settling(release(hold, [0.41] + [level] * 5, lengths=False), 1e-4)
    assert got.rate == pytest.approx(math.log(0.01 / 0.1) / TP, rel=1e-9)
    # the first period already at the level: the multiplier is the floor's (noise) share of d0
    got = settling(release(hold, [level] * 6), 1e-3)
    assert got.rate == pytest.approx(math.log(1e-3 / 0.1) / TP, rel=1e-9)
    # beyond the hold in its first period: a multiplier of one at most
    got = settling(release(hold, [0.7] + [level] * 5), 1e-4)
    assert got.verdict == "towards" and got.rate == 0.0
    # below: the same by symmetry
    got = settling(release(0.3, [0.39] + [level] * 5), 1e-4)
    assert got.verdict == "towards" and got.rate == pytest.approx(math.log(0.01 / 0.1) / TP, rel=1e-9)


def test_settling_within_the_scatter_of_its_level_decides_nothing():
    a = [0.4, 0.404, 0.396, 0.404, 0.396, 0.404, 0.396]   # scatter 0.004 about 0.4
    got = settling(release(0.41, [0.4] + a), 1e-5)
    assert got.verdict == "within noise" and got.periods == len(a) + 1 and math.isnan(got.rate)
    assert settling(release(0.45, [0.4] + a), 1e-5).verdict == "towards"
    # the noise floor given decides the same way
    assert settling(release(0.4 + 2.9e-3, [0.4] * 6), 1e-3).verdict == "within noise"
    assert settling(release(0.4 + 3.1e-3, [0.4] * 6), 1e-3).verdict == "towards"


def test_settling_that_keeps_drifting_away_from_the_hold_is_away():
    hold = 0.5
    down = [0.49 - 0.02 * k for k in range(6)]               # falls away below the hold
    got = settling(release(hold, down), 1e-5)
    assert got.verdict == "away" and got.periods == 6 and math.isnan(got.rate)
    up = [0.31 + 0.02 * k for k in range(6)]                # held below, rises away
    assert settling(release(0.3, up), 1e-5).verdict == "away"
    back = [0.31 + 0.02 * k for k in range(6)]              # held above it and drifting towards the hold
    assert settling(release(0.5, back), 1e-5).verdict == "within noise"
    # a drift below half the offset is at rest
    slow = [0.40 + 0.004 * k for k in range(6)]             # drift 0.02 over 5, offset 0.5 - 0.41
    assert settling(release(0.5, [0.45] + slow[1:]), 1e-5).verdict == "towards"


def dep(verdict, rate=math.nan, err=math.nan, d0=0.01):
    return Departure(d0, rate, err, verdict)


@pytest.mark.parametrize("below, above, want", [
    (dep("away", 1.0, 0.1), dep("away", 1.4, 0.3), ("unstable", 1.2, max(math.sqrt(0.1**2 + 0.3**2) / 2, 0.2))),
    (dep("towards", -2.0, 0.5), dep("towards", -2.1, 0.4), ("stable", -2.05, math.sqrt(0.41) / 2)),
    (dep("away", 1.0, 0.1), dep("within noise"), ("unstable", 1.0, 0.1)),
    (dep("within noise"), dep("towards", -3.0, 0.2), ("stable", -3.0, 0.2)),
    (dep("towards", -50.0), dep("towards", -3.0, 0.2), ("stable", -3.0, 0.2)),     # a bound does not average
    (dep("away", 7.0), dep("away", 9.0), ("unstable", 9.0, math.nan)),             # bounds only: the larger
    (dep("towards", -7.0), dep("within noise"), ("stable", -7.0, math.nan)),
    (dep("away", 1.0, 0.1), dep("towards", -1.0, 0.1), ("undetermined", math.nan, math.nan)),
    (dep("within noise", 1.0, 0.1), dep("within noise", 1.0, 0.1), ("undetermined", math.nan, math.nan)),
])
def test_stability_from_the_two_sides_truth_table(below, above, want):
    got = stability_from_departures(below, above)
    assert got[0] == want[0]
    for g, w in zip(got[1:], want[1:]):
        assert (math.isnan(g) and math.isnan(w)) or g == pytest.approx(w, rel=1e-12), (got, want)


# ---- records: the interpolated orbit, the point, the files --------------------------------------
def test_an_interpolated_orbit_is_the_weighted_mean_of_every_measure():
    a = EvalResult(True, 0.4, 0.01, 6.0, 0.41, 1e-3, 9.0, 9.0, 2.0, -1.0, 5.0, {"x": 1.0, "y": 2.0}, 3.0, 0.5, 10,
                   R_mean=0.39, top=0.42)
    b = EvalResult(True, 0.6, 0.21, 8.0, 0.61, 3e-3, 9.0, 9.0, -2.0, 3.0, 7.0, {"x": 3.0}, 4.0, 0.7, 12,
                   R_mean=0.59, top=0.62)
    w = 0.25
    m = interpolate_result(a, b, w)
    lin = lambda x, y: (1 - w) * x + w * y  # noqa: E731
    assert m.settled is True
    for name in ("A1", "A0", "omega", "peak", "u_psi", "u_rate", "plant_rms", "R_mean", "top"):
        assert getattr(m, name) == pytest.approx(lin(getattr(a, name), getattr(b, name)), rel=1e-12), name
    assert m.spread == 3e-3 and m.periods == 10  # the worse of the two
    u1 = math.hypot(lin(2.0, -2.0), lin(-1.0, 3.0))
    assert m.u_peak == pytest.approx(u1) and m.u_rms == pytest.approx(u1 / math.sqrt(2))
    assert m.records["x"] == pytest.approx(1.5) and math.isnan(m.records["y"]) and set(m.records) == {"x", "y"}
    assert (m.sim_time, m.wall_time) == (0.0, 0.0)  # costs nothing: no evaluation
    assert interpolate_result(a, b, 0.0).A1 == 0.4 and interpolate_result(a, b, 1.0).A1 == 0.6
    b.settled = False
    assert interpolate_result(a, b, w).settled is False and interpolate_result(b, a, w).settled is False


def test_a_point_names_its_certificate_and_keeps_its_own_copy_of_the_records():
    res = EvalResult(True, 0.5, 0.01, 6.5, 0.6, 1e-6, 0.02, 0.05, 0.01, 0.015, math.nan, {"E": 1.5}, 10.0, 0.1, 8)
    lam = 0.3
    ts = [k * 0.2 for k in range(6)]
    res.release_amplitudes, res.release_times = [0.5 * math.exp(lam * t) for t in ts], ts
    below = EvalResult.failed("", 0, 0)
    below.release_amplitudes, below.release_times = [1.0, 1.0, math.exp(-0.2), math.exp(-0.4)], [0, 1, 2, 3]
    p = make_point("cbc", "bracket", -0.5, 0.52, res, 3, 10.0, 1.0, below=below, above=below, delta=0.0123,
                   note="why", min_rate=0.0)
    assert p.growth_rate == pytest.approx(lam, rel=1e-9)  # released from the point itself
    assert p.stability_method == ("release test on both sides of the orbit (targets A1 -/+ 0.0123): "
                                  "growth rates -0.2 / -0.2 1/s")
    assert p.stability == "undetermined" and p.note == "why" and p.seq == 0
    assert math.isnan(p.u_rms_rel) and math.isnan(p.u_peak_rel)  # no plant torque measured
    assert math.isnan(p.exponent) and math.isnan(p.exponent_err)
    res.records["E"] = 99.0
    assert p.records == {"E": 1.5}
    q = make_point("cbc", "bracket", -0.5, 0.52, res, 3, 10.0, 1.0, below=below, above=below, min_rate=0.25)
    assert q.stability == "undetermined" and "nan" in q.stability_method
    stable_below = EvalResult.failed("", 0, 0)
    stable_below.release_amplitudes, stable_below.release_times = [1.0, 1.0, 1.2, 1.44], [0, 1, 2, 3]
    s = make_point("cbc", "bracket", -0.5, 0.52, res, 3, 10.0, 1.0, below=stable_below, above=below, min_rate=0.1)
    assert s.stability == "stable" and s.growth_below == pytest.approx(math.log(1.44) / 2)


def test_branch_files_hold_every_column_of_every_point(tmp_path):
    def pt(i, recs):
        res = EvalResult(True, 0.5, 0.0, 6.5, 0.6, 0.0, 0.02, 0.05, 0.01, 0.0, 0.4, recs, 10.0, 0.1, 8)
        p = make_point("cbc", "secant", 0.1 * i, 0.5, res, i, 1.0, 1.0, stability="stable", method="m")
        p.seq = i - 1
        return p

    pts = [pt(0, {"a": 1.0}), pt(1, {"b": 2.0}), pt(2, {"a": 3.0, "c": math.nan})]
    csv_path, json_path = write_branch(pts, tmp_path / "x" / "y", "trace", None)
    assert (csv_path, json_path) == (tmp_path / "x" / "y" / "trace.csv", tmp_path / "x" / "y" / "trace.json")
    raw = csv_path.read_bytes()
    assert raw.count(b"\r\n") == 4 and b"\r\r" not in raw  # csv's own line ends, not translated
    import csv

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    head = csv_path.read_text().splitlines()[0].split(",")
    assert head[:2] == ["branch", "corrector"] and head[-3:] == ["rec_a", "rec_b", "rec_c"]
    assert [r["rec_a"] for r in rows] == ["1.0", "", "3.0"] and [r["rec_b"] for r in rows] == ["", "2.0", ""]
    assert rows[2]["rec_c"] == "nan" and [r["seq"] for r in rows] == ["-1", "0", "1"]
    text = json_path.read_text()
    doc = json.loads(text)
    assert doc["meta"] == {} and len(doc["points"]) == 3 and "NaN" in text and text.startswith('{\n "meta"')
    meta, back = read_branch(json_path)
    assert meta == {} and [p.records for p in back][:2] == [{"a": 1.0}, {"b": 2.0}]
    assert [p.seq for p in back] == [-1, 0, 1]
    c2, j2 = write_branch([], tmp_path / "e", meta={"status": "failed"})
    assert c2.name == "branch.csv" and c2.read_text().strip() == ""
    assert read_branch(j2) == ({"status": "failed"}, [])


def test_every_settling_verdict_carries_the_offset_and_the_periods_it_rests_on():
    def check(d, verdict, d0, periods, rate_nan=True):
        assert d.verdict == verdict and d.d0 == pytest.approx(d0, abs=1e-15) and d.periods == periods
        assert math.isnan(d.rate_err) and (math.isnan(d.rate) if rate_nan else math.isfinite(d.rate))

    # within the noise: the floor is three noise levels, the edge included (dyadic values: exact)
    check(settling(release(0.875, [0.5] * 5), 0.125), "within noise", 0.375, 5)
    check(settling(release(0.875 + 2**-20, [0.5] * 5), 0.125), "towards", 0.375 + 2**-20, 5, rate_nan=False)
    # away: still drifting from the hold; d0 is from the mean released level (after the first period)
    down = [0.49 - 0.02 * k for k in range(6)]
    check(settling(release(0.5, down), 1e-5), "away", 0.5 - float(np.mean(down[1:])), 6)
    # drifting towards the hold, not at rest: nothing decided
    up = [0.31 + 0.02 * k for k in range(6)]
    check(settling(release(0.5, up), 1e-5), "within noise", 0.5 - float(np.mean(up[1:])), 6)


def test_settling_without_scatter_or_noise_has_a_relative_floor():
    A = 1000.0
    amps = [A - 1e-9] * 5           # released to rest 1e-9 below the hold: 3e-12 of it is the floor
    assert settling(release(A, amps), 0.0).verdict == "within noise"
    amps = [A - 1e-8] * 5
    assert settling(release(A, amps), 0.0).verdict == "towards"


def test_settling_takes_the_period_from_the_stated_lengths_before_the_frequency():
    r = release(0.5, [0.41] + [0.4] * 5)
    r.release_lengths = [0.8] * 6          # longer than 2 pi / omega = TP
    assert settling(r, 1e-4).rate == pytest.approx(math.log(0.1) / 0.8, rel=1e-9)
    r.release_lengths = []
    assert settling(r, 1e-4).rate == pytest.approx(math.log(0.1) / TP, rel=1e-9)
