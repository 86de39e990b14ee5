"""The continuation through a fold and along a strongly attracting branch, on the averaged plant.

The tyre reaches these paths (the fold's turn and tip, the stiff full-sliding side, the corner of a
sharp fold) only in minutes-long traces; `tests/amplitude_plant.py` has the same features in closed
form, with the exact branch and Floquet exponents to test against.
"""
import math
import re
from dataclasses import replace

import pytest

from amplitude_plant import AmplitudePlant, branch_A, branch_mu, corner_mu, exponent, settings
from cbc_master.continuation import enter_unstable_branch, trace
from cbc_master.correctors import make_corrector

MU0, HALF_WIDTH, STEP = -0.1, 0.01, 0.04
FOLD_MU, FOLD_A = -0.25, math.sqrt(0.5)
STIFF_PERIODS = 6.0  # bracket_point's second releases: max(certificate_periods, 6) periods, not ended early


def entered(plant: AmplitudePlant, corrector: str = "bracket", walk_step: float = 0.08, mu: float = MU0):
    return enter_unstable_branch(plant, plant.stable_point(mu), walk_step, 0.02, 10.0, make_corrector(corrector))


def traced(plant: AmplitudePlant, start, direction: int, **kw):
    """The trace, and for each new point the requests it cost (in order)."""
    marks = [len(plant.seen)]
    messages = []
    pts, why = trace(plant, [start], direction, STEP, 0.1, 1.2, HALF_WIDTH, 10.0, make_corrector("bracket"),
                     on_point=lambda p: marks.append(len(plant.seen)), progress=messages.append, **kw)
    requests = [plant.seen[a:b] for a, b in zip(marks, marks[1:])]
    return pts, why, requests, messages


@pytest.fixture(scope="module")
def descent():
    plant = AmplitudePlant()
    start = entered(plant)
    return (start, *traced(plant, start, -1))


@pytest.fixture(scope="module")
def ascent():
    plant = AmplitudePlant()
    start = entered(plant)
    return (start, *traced(plant, start, +1, points_after_fold=5))


def test_the_branch_entry_is_the_unstable_orbit_below_the_stable_one(descent):
    start = descent[0]
    assert start.parameter == MU0
    assert start.A1 == pytest.approx(branch_A(MU0, -1), rel=5e-3)
    assert start.stability == "unstable"
    assert start.exponent == pytest.approx(exponent(start.A1), rel=0.1)


def test_the_descent_follows_the_branch_down_to_A1_min_with_its_exponents(descent):
    _, pts, why, _, _ = descent
    assert why.startswith("target amplitude limit reached")
    assert len(pts) >= 5 and pts[-1].A1 - STEP < 0.1 < pts[-1].A1 + STEP
    assert all(abs(p.parameter - branch_mu(p.A1)) < 5e-4 for p in pts)
    assert [p.stability for p in pts] == ["unstable"] * len(pts)
    for p in pts:
        assert p.exponent == pytest.approx(exponent(p.A1), rel=0.1), p.parameter
    # each record names the branch it is on and the corrector that found it (the bracket's root here)
    assert {(p.branch, p.corrector) for p in pts} == {("cbc", "bracket")}


def test_the_ascent_turns_at_the_fold_once_places_its_tip_and_stops_past_it(ascent):
    _, pts, why, requests, messages = ascent
    # every hold, the fold tip's included, starts warm from the last point's orbit (its anchor)
    assert all(r.anchor is not None for reqs in requests for r in reqs)
    tips = [i for i, p in enumerate(pts) if p.note.startswith("fold tip")]
    assert len(tips) == 1 and sum("the parameter turned" in m for m in messages) == 1
    # named at the point where the parameter was furthest (the last one before the turn and the tip)
    assert f"the parameter turned: fold near mu={pts[tips[0] - 1].parameter:.5g}" in messages
    tip = pts[tips[0]]
    assert tip.parameter == pytest.approx(FOLD_MU, abs=3e-3) and tip.A1 == pytest.approx(FOLD_A, rel=0.06)
    before, after = pts[:tips[0]], pts[tips[0] + 1:]
    assert all(a.parameter > b.parameter for a, b in zip(before, before[1:]))  # down towards the fold
    assert all(a.parameter < b.parameter for a, b in zip(after, after[1:]))    # and back up, stable side
    assert why == "5 points past the fold" and len(after) == 1 + 5  # the point where it turned, then 5
    assert all(abs(p.parameter - branch_mu(p.A1)) < 5e-4 for p in pts)


def test_every_point_away_from_the_fold_has_the_branchs_stability(ascent, descent):
    pts = ascent[1] + descent[1]
    for p in pts:  # undetermined only within 1 % of the fold parameter; never the wrong label
        if abs(p.parameter - FOLD_MU) > 0.01 * abs(FOLD_MU) or p.stability != "undetermined":
            assert p.stability == ("unstable" if p.A1 < FOLD_A else "stable"), (p.parameter, p.A1)


def stiff_requests(pt, requests):
    """Its second releases (a fold tip's requests and those of the point past it are interleaved)."""
    return [r for r in requests if r.release == STIFF_PERIODS and r.release_until == 0.0
            and r.parameter == pt.parameter]


def test_stiff_orbits_are_released_again_from_both_sides_then_from_the_side_that_decided(ascent):
    _, pts, _, requests, _ = ascent
    seen = [r for reqs in requests for r in reqs]
    stiff = [(p, stiff_requests(p, seen)) for p in pts if "stiff orbit" in p.stability_method]
    assert len(stiff) >= 3  # the attracting side past the fold: held orbits within the noise of the branch
    (first, reqs), rest = stiff[0], stiff[1:]
    assert len(reqs) == 2
    lo, hi = sorted(r.A1 for r in reqs)
    assert lo < first.A1_target < hi and hi - first.A1_target == pytest.approx(first.A1_target - lo)
    big = hi - first.A1_target
    assert big == pytest.approx(max(3 * max(0.04 * first.A1, 1e-3), 0.15 * first.A1), rel=1e-3)
    assert f"; stiff orbit, released again from target offsets -/+ {-big:+.3g} {big:+.3g}" in first.stability_method
    side = None
    for p, reqs in rest:  # one release each, on one side throughout
        assert len(reqs) == 1 and p.stability == "stable"
        s = math.copysign(1, reqs[0].A1 - p.A1_target)
        assert f"; stiff orbit, released again from target offset {reqs[0].A1 - p.A1_target:+.3g}" in p.stability_method
        assert side in (None, s)
        side = s


def test_an_exponent_from_a_far_release_claims_no_error(ascent):
    """A stiff orbit's second release averages the return over a nonlinear stretch: an estimate."""
    for p in ascent[1]:
        if "stiff orbit, released again" in p.stability_method and p.stability == "stable":
            assert p.exponent < 0
            assert math.isnan(p.exponent_err) or abs(p.exponent - exponent(p.A1)) <= 3 * p.exponent_err


def test_releases_that_stay_within_the_noise_are_judged_by_the_held_orbits_response():
    """dA_held/dA_target = g / (g - f'): measured from the bracket, decided only 3 s.e. from 1."""
    plant = AmplitudePlant(continuation=settings(certificate_noise=0.05))
    start = entered(plant)
    pts, why, _, _ = traced(plant, start, -1, max_points=4)
    judged = [p for p in pts if "held-orbit response" in p.stability_method]
    assert judged
    for p in judged:
        r, err = map(float, re.search(r"dA1/dtarget = (\S+) \+- (\S+) ", p.stability_method).groups())
        assert abs(r - plant.g / (plant.g - exponent(p.A1))) <= 3 * err + 0.02
        assert p.stability in ("unstable", "undetermined")


def test_fixed_amplitude_steps_centre_each_bracket_on_the_secant_prediction():
    plant = AmplitudePlant()
    start = entered(plant)
    pts, why, requests, _ = traced(plant, start, -1, arclength=False, max_points=4)
    assert why == "max_points reached" and len(pts) == 4
    history = [start, *pts]
    for k in range(2, len(history)):
        a, b, new = history[k - 2], history[k - 1], history[k]
        predicted = b.parameter + (b.parameter - a.parameter) / (b.A1_target - a.A1_target) * (new.A1_target - b.A1_target)
        first_two = requests[k - 1][:2]
        assert [r.A1 for r in first_two] == [new.A1_target] * 2
        assert 0.5 * sum(r.parameter for r in first_two) == pytest.approx(predicted, abs=1e-12)


def test_a_walk_that_brackets_at_once_holds_from_the_middle_of_its_bracket():
    """No second value of Phi to place the root by: the hold starts from the bracket's midpoint."""
    plant = AmplitudePlant()
    stable_A = branch_A(MU0, +1)
    start = entered(plant, walk_step=0.7)
    walk = plant.seen[0]
    assert walk.A1 == pytest.approx(stable_A - 0.7) and walk.A1 < branch_A(MU0, -1)
    later = plant.seen[1:]
    assert [r.anchor.A1 for r in later] == pytest.approx([0.5 * (walk.A1 + stable_A)] * len(later))
    assert {r.anchor.harmonics for r in later} == {make_corrector("bracket").harmonics}
    assert {r.harmonics for r in later} == {make_corrector("bracket").harmonics}  # the target is shape-matched
    assert start.A1 == pytest.approx(branch_A(MU0, -1), rel=5e-3)


def test_a_mesh_corrector_enters_from_the_middle_of_the_walks_bracket():
    plant = AmplitudePlant()
    start = entered(plant, corrector="seed", walk_step=0.1)
    walk = [r for r in plant.seen if r.release == 0.0]
    k = next(i for i, r in enumerate(walk) if r.A1 < branch_A(MU0, -1))  # the walk's step past the orbit
    lo, hi = walk[k].A1, walk[k - 1].A1
    mesh = plant.seen[k + 1:k + 1 + 7]
    assert sum(r.A1 for r in mesh) / len(mesh) == pytest.approx(0.5 * (lo + hi), abs=1e-9)
    assert start.A1 == pytest.approx(branch_A(MU0, -1), rel=5e-3) and start.stability == "unstable"


def test_at_a_corner_the_trace_steps_the_parameter_back_and_solves_for_the_amplitude():
    """A fold with a corner (the tyre's full sliding): the pseudo-arclength steps find no root, so
    the parameter steps back the way it came by the half-width and the amplitude is solved there;
    it lands on the attracting side."""
    A_c, k = 0.6, 3.0
    plant = AmplitudePlant(corner=(A_c, k))
    mu = -0.2
    start = entered(plant, mu=mu)
    assert start.A1 == pytest.approx(math.sqrt(-mu), rel=5e-3)
    n0 = len(plant.seen)
    pts, why, _, messages = traced(plant, start, +1, points_after_fold=2)
    # every hold of the trace, the corner's amplitude problem included, has the corrector's target
    assert {(r.harmonics, r.control) for r in plant.seen[n0:]} == {(6, True)}
    i = next(i for i, m in enumerate(messages) if m.startswith("turning point"))
    assert "retrying" in messages[i - 1]
    at = float(re.search(r"mu=(\S+)$", messages[i]).group(1))
    corner_pt = next(p for p in pts if p.parameter == pytest.approx(at, abs=1e-4))
    before = pts[pts.index(corner_pt) - 1]
    last = before if not before.note.startswith("fold tip") else pts[pts.index(corner_pt) - 2]
    assert at == pytest.approx(last.parameter + HALF_WIDTH, abs=1e-4)  # back up: the parameter was falling
    stable_A = A_c + (corner_pt.parameter + A_c * A_c) / k
    assert corner_pt.A1 == pytest.approx(stable_A, rel=0.01)
    assert corner_pt.parameter == pytest.approx(corner_mu(corner_pt.A1, A_c, k), abs=0.02)


def test_a_release_held_beyond_another_part_of_the_branch_decides_nothing():
    """Held below the stable orbit but across an earlier stretch of the traced branch, the release
    says nothing of this orbit: that side is 'within noise' and the other side decides."""
    from cbc_master.continuation import bracket_point
    from cbc_master.correctors import BracketCorrector, Problem
    from cbc_master.service import Cost

    mu = -0.2
    A = branch_A(mu, +1)
    plant = AmplitudePlant()
    prob = Problem("amplitude", mu, A, 0.02, 0.0, 1.0, None, (0.5, 1.2), 0, offset=0.04 * A, release=4.0)
    sol = BracketCorrector(harmonics=0).solve(plant, prob)
    pt = lambda p, a: replace(plant.stable_point(p), A1=a)  # noqa: E731
    crossing = [pt(mu - 0.01, A - 0.01), pt(mu + 0.01, A - 0.01), pt(mu + 0.02, A), pt(mu + 0.03, A)]
    elsewhere = [pt(mu - 0.01, A - 0.3), pt(mu + 0.01, A - 0.3), pt(mu + 0.02, A), pt(mu + 0.03, A)]
    free, _ = bracket_point(plant, prob, sol, elsewhere, "bracket", Cost(), "")
    held_across, _ = bracket_point(plant, prob, sol, crossing, "bracket", Cost(), "")
    assert free.stability == "stable" and ": towards / towards" in free.stability_method
    assert held_across.stability == "stable" and ": within noise / towards" in held_across.stability_method
    assert held_across.exponent == pytest.approx(free.growth_above)


def test_no_branch_entry_says_whether_phi_kept_its_sign_or_the_corrector_refused_the_root():
    from cbc_master.continuation import branch_entry
    from cbc_master.correctors import BracketCorrector

    beyond_hopf = AmplitudePlant()  # mu > 0: the stable orbit is the only one
    pt, why = branch_entry(beyond_hopf, beyond_hopf.stable_point(0.1), 0.08, 0.02, 10.0, make_corrector("bracket"))
    assert pt is None and why.startswith("Phi kept its sign") and "mu=0.1" in why

    class Refusing(BracketCorrector):
        def solve(self, service, problem):
            return None

    plant = AmplitudePlant()
    pt, why = branch_entry(plant, plant.stable_point(MU0), 0.08, 0.02, 10.0, Refusing())
    assert pt is None and why.startswith("Phi changed sign between") and "bracket corrector found no root" in why
    lo, hi = map(float, re.search(r"A1_target=(\S+) and (\S+),", why).groups())
    assert lo < branch_A(MU0, -1) < hi


def test_each_point_is_reported_once_in_the_progress_with_its_cost_and_no_note_without_a_fallback(descent):
    """One progress line per accepted point: parameter, target, A1, label, exponent, evaluations and
    simulated seconds; the corrector's note only where it fell back (the exception worth reading)."""
    _, pts, _, _, messages = descent
    lines = [m for m in messages if m.startswith("CBC point ")]
    assert len(lines) == len(pts)
    for m, p in zip(lines, pts):
        assert m.startswith(f"CBC point mu={p.parameter:.5g} A1_target={p.A1_target:.5g} A1={p.A1:.5g} {p.stability}")
        assert m.endswith(f"{p.evaluations} evaluations, {p.sim_time:.0f} s simulated)"), m


def test_a_slowly_attracting_stiff_orbit_is_decided_by_where_its_far_release_comes_to_rest():
    """Slow plant (s = 0.05) on a noisy rig: the bracket's releases stay within the noise, and the far
    releases return over several periods, so they end off the interpolated orbit (departure from it:
    not "towards"); where they come to rest says the orbit attracts (records.settling). Every point on
    the stable side clear of the fold is stable by that, not by the held-orbit response."""
    plant = AmplitudePlant(s=0.05, continuation=settings(certificate_noise=0.01))
    pts, _, _, _ = traced(plant, entered(plant), +1, points_after_fold=3)
    clear = [p for p in pts if p.A1 > FOLD_A and p.parameter > FOLD_MU + 0.01]
    assert len(clear) >= 3
    for p in clear:
        assert p.stability == "stable", (p.parameter, p.stability_method)
        assert "stiff orbit, released again" in p.stability_method and "response" not in p.stability_method


def test_a_point_without_a_bracket_is_certified_at_its_root_and_keeps_the_correctors_note():
    """A corrector that leaves no bracket (secant) costs its own evaluations plus the certificate's
    three (the orbit at the root and releases below and above it); the point keeps the corrector's
    note, lies on the branch and has its stability."""
    plant = AmplitudePlant()
    start = entered(plant)
    n0 = len(plant.seen)
    pts, why = trace(plant, [start], -1, STEP, 0.1, 1.2, HALF_WIDTH, 10.0, make_corrector("secant"), max_points=3)
    assert why == "max_points reached" and len(pts) == 3
    # every hold, the certificate's included, starts warm from the last point's orbit (its anchor)
    assert all(r.anchor is not None and r.anchor.duration == 10.0 for r in plant.seen[n0:])
    for p in pts:
        m = re.fullmatch(r"secant, (\d+) evaluations", p.note)
        assert m and p.evaluations == int(m.group(1)) + 3, (p.note, p.evaluations)
        assert (p.branch, p.corrector) == ("cbc", "secant")  # a certified root, not a bracket's
        assert p.stability == "unstable" and p.stability_method.startswith("release test on both sides")
        assert abs(p.parameter - branch_mu(p.A1)) < 5e-4


class Failing:
    """The bracket corrector until `fails(problem, calls)` says the rig stops finding roots: then None
    for that problem (what a corrector returns when Phi keeps its sign or the root is refused)."""

    def __init__(self, fails):
        self.inner, self.fails, self.problems = make_corrector("bracket"), fails, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, service, problem):
        self.problems.append(problem)
        return None if self.fails(problem, len(self.problems)) else self.inner.solve(service, problem)


def test_a_trace_that_stops_finding_roots_halves_its_step_twice_tries_the_corner_then_says_where():
    plant = AmplitudePlant()
    start = entered(plant)
    corr = Failing(lambda prob, n: n > 3)
    messages = []
    pts, why = trace(plant, [start], -1, STEP, 0.1, 1.2, HALF_WIDTH, 10.0, corr, progress=messages.append)
    assert len(pts) == 3 and all(abs(p.parameter - branch_mu(p.A1)) < 5e-4 for p in pts)  # kept, unchanged
    tried = corr.problems[3:]
    assert [p.unknown for p in tried] == ["line", "line", "line", "amplitude"]
    last = pts[-1]  # each line's predicted point lies 1, 1/2, 1/4 of the first one's scaled step from it
    steps = [math.hypot((q[0] - last.parameter) / HALF_WIDTH, (q[1] - last.A1_target) / STEP)
             for q in (p.at(p.centre) for p in tried[:3])]
    assert steps == pytest.approx([steps[0], steps[0] / 2, steps[0] / 4], rel=1e-4)  # (a parabola: not exactly)
    assert [m for m in messages if m.startswith("no root at step")] == [
        "no root at step length 1; retrying at 0.5", "no root at step length 0.5; retrying at 0.25"]
    corner = tried[3]  # the descent's parameter rises: one half-width back down
    assert corner.parameter == pytest.approx(pts[-1].parameter - HALF_WIDTH)
    assert (corner.A0, corner.omega, corner.A1) == (pts[-1].A0, pts[-1].omega, pts[-1].A1_target)  # held from there
    p_pred, A_pred = tried[2].at(tried[2].centre)
    assert why == f"no root near mu={p_pred:.5g}, A1_target={A_pred:.5g}"


def test_a_fold_tip_without_a_root_is_left_out_and_the_trace_goes_on_past_the_fold():
    plant = AmplitudePlant()
    start = entered(plant)
    corr = Failing(lambda prob, n: prob.unknown == "parameter" and n > 1)  # only the fold tip's problem
    messages = []
    pts, why = trace(plant, [start], +1, STEP, 0.1, 1.2, HALF_WIDTH, 10.0, corr, progress=messages.append,
                     points_after_fold=3)
    assert sum(m.startswith("the parameter turned") for m in messages) == 1
    assert "fold tip: no root between the two points where the parameter turned" in messages
    assert not any(p.note.startswith("fold tip") for p in pts)
    turned = next(i for i, p in enumerate(pts) if i >= 2 and (p.parameter - pts[i - 1].parameter)
                  * (pts[i - 1].parameter - pts[i - 2].parameter) < 0)
    assert why == "3 points past the fold" and len(pts) == turned + 1 + 3  # the turned point, then 3
    assert all(abs(p.parameter - branch_mu(p.A1)) < 5e-4 for p in pts)
