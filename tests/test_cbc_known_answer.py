"""The master on a known-answer plant (subcritical Hopf + fold of cycles) against shooting."""
import math

import hopf_reference as ref
import pytest
from conftest import EXAMPLE, spread

from cbc_master.continuation import enter_unstable_branch, open_loop_sweep, trace
from cbc_master.journal import Journal
from cbc_master.rig import RigConfig
from cbc_master.service import EvaluationService


@pytest.fixture(scope="module")
def cfg():
    return RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")


@pytest.fixture(scope="module")
def service(cfg, hopf_fmu, tmp_path_factory):
    s = EvaluationService(cfg, hopf_fmu, Journal(tmp_path_factory.mktemp("j") / "journal.jsonl"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def sweep(service, cfg):
    ol = cfg.openloop
    return open_loop_sweep(service, ol.start, ol.step, ol.down_to, ol.up_to, ol.alive, bisect=4)


def test_stable_branch_matches_shooting(sweep):
    assert len(sweep.points) >= 10
    for p in sweep.points:
        stable = ref.cycles(p.parameter)[-1]
        assert p.A1 == pytest.approx(stable[0], rel=0.03)
        assert p.omega == pytest.approx(stable[1], rel=0.03)
        assert p.stability == "stable"


def test_each_sweep_point_carries_the_cost_of_its_own_runs(sweep, cfg):
    """A point's cost is what its open-loop runs took: at least one run, each at most the gate's
    longest run (the sweep's points are the first entries of bifurcation.csv's cost columns)."""
    max_time = cfg.openloop.gate[3]
    for p in sweep.points:
        assert p.evaluations >= 1 and isinstance(p.sim_time, float) and isinstance(p.wall_time, float)
        assert 0.0 < p.sim_time <= p.evaluations * max_time * 1.05 and p.wall_time >= 0.0, p


def test_sweep_brackets_the_fold(sweep):
    mu_fold = ref.fold()
    (alive, gone), = sweep.lost_between
    assert gone < mu_fold + 1e-3 and mu_fold - 1e-3 < alive
    assert alive - gone < 0.01


@pytest.fixture(scope="module")
def unstable_points(service, cfg, sweep):
    c = cfg.continuation
    stable = next(p for p in sweep.points if abs(p.parameter - c.start) < 1e-9)
    p0 = enter_unstable_branch(service, stable, 0.1, c.dA, c.anchor_time)
    assert p0 is not None
    new, _ = trace(service, [p0], -1, c.A1_step, c.A1_min, 2.0, c.dV, c.anchor_time, max_points=3)
    return [p0, *new]


def test_unstable_orbits_match_shooting(unstable_points):
    assert len(unstable_points) == 4
    for p in unstable_points:
        small = ref.cycles(p.parameter)[0]
        assert p.A1 == pytest.approx(small[0], rel=0.03)
        assert p.omega == pytest.approx(small[1], rel=0.03)
        assert p.stability == "unstable" and max(p.growth_above, p.growth_below) > 0  # away on a side at least
        assert p.settled and abs(p.residual) < 1e-3
    # the descent moves towards the Hopf point at mu = 0
    mus = [p.parameter for p in unstable_points]
    assert all(b > a for a, b in zip(mus, mus[1:]))


def test_point_records_carry_costs_and_invasiveness(unstable_points):
    for p in unstable_points:
        assert p.evaluations >= 2 and p.sim_time > 0 and p.wall_time > 0  # two held orbits at least
        assert math.isfinite(p.u_rms) and p.u_rms < 0.2 * 2.0 * p.omega * p.A1  # small next to k_d * rate amplitude


def test_shipped_rig_with_default_settings_traces_within_one_percent(hopf_fmu, tmp_path):
    """The example rig names the states the FMI way (outputs x, v with initial="exact") and sets no
    corrector: the default (unbiased) one must give the branches and the fold within 1 % of shooting."""
    import json

    from cbc_master.run import run_trace

    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    assert "corrector" not in (EXAMPLE / "hopf_oscillator.rig.toml").read_text()
    run_trace(cfg, hopf_fmu, tmp_path, progress=lambda m: None)
    doc = json.loads((tmp_path / "branch.json").read_text())
    assert doc["meta"]["status"] == "ok" and doc["meta"]["corrector"] == "bracket"
    for p in spread([q for q in doc["points"] if q["branch"] == "stable-openloop"], 5):
        assert p["A1"] == pytest.approx(ref.cycles(p["parameter"])[-1][0], rel=0.01)
    cbc = sorted((q for q in doc["points"] if q["branch"] == "cbc"), key=lambda q: q["seq"])
    i_fold = min(range(len(cbc)), key=lambda i: cbc[i]["parameter"])
    assert i_fold >= 5
    for p in spread(cbc[:i_fold], 6):
        assert p["A1"] == pytest.approx(ref.cycles(p["parameter"])[0][0], rel=0.01)
    assert cbc[i_fold]["parameter"] == pytest.approx(ref.fold(), rel=0.01)
    (alive, gone), = doc["meta"]["fold_bracket_open_loop"]
    assert gone - 0.01 < ref.fold() < alive + 0.01


def test_every_cbc_point_is_certified_as_shooting_says_with_its_floquet_exponent(hopf_fmu, tmp_path):
    """The certificate decides every point away from the fold, and the measured exponent (where the
    releases' departure is measurable) is within 10 % of the shooting reference's ln|multiplier| / T."""
    import json

    from cbc_master.run import run_trace

    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    run_trace(cfg, hopf_fmu, tmp_path, progress=lambda m: None)
    doc = json.loads((tmp_path / "branch.json").read_text())
    cbc = sorted((q for q in doc["points"] if q["branch"] == "cbc"), key=lambda q: q["seq"])
    i_fold = min(range(len(cbc)), key=lambda i: cbc[i]["parameter"])
    mu_fold = ref.fold()
    assert any(i > i_fold for i in range(len(cbc))), "the trace must reach the stable side of the fold"
    checked = 0
    for i, p in enumerate(cbc):
        cycles = ref.cycles(p["parameter"])
        if not cycles:  # just past the fold's tip (within the measurement's error): no cycle there
            assert abs(p["parameter"] - mu_fold) <= 0.01 * abs(mu_fold)
            continue
        which = min(range(len(cycles)), key=lambda k: abs(cycles[k][0] - p["A1"]))
        truth = "unstable" if which == 0 and len(cycles) > 1 else "stable"
        if abs(p["parameter"] - mu_fold) <= 0.01 * abs(mu_fold):
            assert p["stability"] in (truth, "undetermined")
            continue
        assert p["stability"] == truth, (p["parameter"], p["A1"], p["stability_method"])
        if abs(p["parameter"] - mu_fold) > 0.05 and math.isfinite(p["exponent_err"]):
            lam = ref.floquet_exponent(p["parameter"], which)
            assert p["exponent"] == pytest.approx(lam, rel=0.10), (p["parameter"], p["stability_method"])
            checked += 1
    assert checked >= 8


def test_kicks_on_both_sides_split_the_sweep_into_chains_with_the_same_orbits(service, cfg, sweep):
    """Kicks above and below the start (shorter chains: the unit of parallel work) land on the same
    stable branch: the same grid, each orbit the same within the gate's tolerance, the same fold."""
    ol = cfg.openloop
    split = open_loop_sweep(service, ol.start, ol.step, ol.down_to, ol.up_to, ol.alive, bisect=4,
                            kicks=(-0.8, -0.35))
    assert [round(p.parameter, 9) for p in split.points] == [round(p.parameter, 9) for p in sweep.points]
    for a, b in zip(split.points, sweep.points):
        assert a.A1 == pytest.approx(b.A1, abs=3 * ol.tol_amplitude)
    ((alive, gone),), ((alive0, gone0),) = split.lost_between, sweep.lost_between
    assert (alive, gone) == (pytest.approx(alive0, abs=1e-12), pytest.approx(gone0, abs=1e-12))
