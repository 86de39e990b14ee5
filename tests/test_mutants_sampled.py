"""Tests written against the survivors and untested mutants of the sampled mutation run (issue 14):
the held-orbit response of the stiff-orbit certificate, the rig's record and plant-torque outputs,
and the worker's evaluation entry point.

The response is checked on synthetic held orbits whose response dA_held/dA_target is known
exactly (the formula of its docstring, worked by hand here); the rig's outputs against the FMU's
own values read by name, an independent path to the same variables.
"""
import json
import math
import re
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from cbc_master.continuation import _noise, _response
from cbc_master.correctors import Problem, Solution
from cbc_master.evaluation import EvalRequest, Evaluator
from cbc_master.fmu import extract_cached
from cbc_master.rig import Rig, RigConfig
from cbc_master.service import _evaluate_in_worker

ROOT = Path(__file__).resolve().parents[1]
TYRE_RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"
HOPF_RIG = ROOT / "docs" / "examples" / "hopf_oscillator" / "hopf_oscillator.rig.toml"


# ---- the held-orbit response (continuation._response) ------------------------------------------
def fake_service(noise: float):
    return SimpleNamespace(cfg=SimpleNamespace(continuation=SimpleNamespace(certificate_noise=noise)))


def held(A1: float, spread: float = 0.0):
    return SimpleNamespace(A1=A1, spread=spread)


def response_case(r_true: float, noise: float, unknown: str = "amplitude", slope: float = 0.0):
    """Two held orbits either side of a root at (p0, A1t) = (1.2, 1.0), each held amplitude
    following its target by r_true about the branch of slope `slope`; returns _response's verdict,
    note and the error the docstring's formula gives (noise: the rig's scatter, a fraction of A1)."""
    p0, A1t, h = 1.2, 1.0, 0.01
    orbit = held(A1t)
    if unknown == "amplitude":  # held at p0, targets A1t -+ h
        prob = Problem("amplitude", p0, A1t, 0.05, 0.0, 5.0, None, (0.0, 2.0))
        xa, xb = A1t - h, A1t + h
        taus, ps = (-h, h), (p0, p0)
    else:  # held at the target A1t, parameters p0 -+ h: the branch there is at A1t + slope (p - p0)
        prob = Problem("parameter", p0, A1t, 0.05, 0.0, 5.0, None, (0.0, 2.0))
        xa, xb = p0 - h, p0 + h
        taus, ps = (slope * h, -slope * h), (p0 - h, p0 + h)
    ra, rb = (held(A1t + slope * (p - p0) + r_true * tau) for p, tau in zip(ps, taus))
    sol = Solution(value=p0 if unknown == "parameter" else A1t, corrector="bracket",
                   bracket=((xa, ra), (xb, rb), 0.5))
    verdict, note = _response(fake_service(noise), prob, sol, orbit, A1t, slope)
    err = math.hypot(noise * abs(ra.A1), noise * abs(rb.A1)) / abs(taus[1] - taus[0])
    return verdict, note, err


def note_value(note: str) -> tuple[float, float]:
    m = re.search(r"dA1/dtarget = ([-+0-9.e]+) \+- ([-+0-9.e]+)", note)
    assert m, note
    return float(m.group(1)), float(m.group(2))


@pytest.mark.parametrize("r_true, verdict", [(0.3, "stable"), (1.8, "unstable"), (1.0, "undetermined")])
def test_the_held_orbit_response_decides_by_whether_it_is_below_or_above_one(r_true, verdict):
    got, note, err = response_case(r_true, noise=1e-5)
    assert got == verdict
    r, e = note_value(note)
    assert r == pytest.approx(r_true, rel=2e-3) and e == pytest.approx(err, rel=0.05)
    assert "< 1 attracts, > 1 repels" in note


def test_the_response_is_decided_only_three_standard_errors_from_one():
    _, _, err = response_case(0.8, noise=1e-3)
    # 1 - r = 3.5 err: decided; 1 - r = 2.5 err: not (err barely changes with r)
    assert response_case(1 - 3.5 * err, noise=1e-3)[0] == "stable"
    assert response_case(1 - 2.5 * err, noise=1e-3)[0] == "undetermined"
    assert response_case(1 + 3.5 * err, noise=1e-3)[0] == "unstable"
    assert response_case(1 + 2.5 * err, noise=1e-3)[0] == "undetermined"


def test_the_response_is_measured_about_the_branch_through_the_new_point():
    """Held at one target on either side in the parameter, on a sloped branch: the offsets are taken
    from the branch at each hold's own parameter (a slope ignored would read the branch as response)."""
    for r_true, verdict in ((0.4, "stable"), (1.6, "unstable")):
        got, note, _ = response_case(r_true, noise=1e-6, unknown="parameter", slope=-3.0)
        assert got == verdict
        assert note_value(note)[0] == pytest.approx(r_true, rel=2e-3)


def test_the_held_amplitudes_own_scatter_widens_the_error():
    prob = Problem("amplitude", 1.2, 1.0, 0.05, 0.0, 5.0, None, (0.0, 2.0))
    sol = Solution(1.0, "bracket", bracket=((0.99, held(0.997, spread=0.01)), (1.01, held(1.003, spread=0.01)), 0.5))
    verdict, note = _response(fake_service(1e-6), prob, sol, held(1.0), 1.0, 0.0)
    assert verdict == "undetermined"
    assert note_value(note)[1] == pytest.approx(math.hypot(0.01, 0.01) / 0.02, rel=0.02)


def test_holds_at_one_target_give_no_response():
    prob = Problem("amplitude", 1.2, 1.0, 0.05, 0.0, 5.0, None, (0.0, 2.0))
    sol = Solution(1.0, "bracket", bracket=((1.0, held(1.0)), (1.0, held(1.1)), 0.5))
    assert _response(fake_service(1e-4), prob, sol, held(1.0), 1.0, 0.0) == ("undetermined", "")


def test_the_noise_a_release_is_judged_against_is_the_holds_spread_at_least_the_rigs_scatter():
    """continuation._noise: the hold's own spread, never below certificate_noise x A1; a hold that did
    not settle has no spread (NaN), and then the rig's scatter alone counts (seed 11: the NaN was
    passed on, and such a release decided nothing)."""
    svc = fake_service(0.01)
    assert _noise(svc, held(0.5, spread=0.02)) == 0.02
    assert _noise(svc, held(0.5, spread=0.001)) == pytest.approx(0.005)
    assert _noise(svc, held(-0.5, spread=0.0)) == pytest.approx(0.005)
    assert _noise(svc, held(0.5, spread=math.nan)) == pytest.approx(0.005)


# ---- the rig's record and plant-torque outputs (tyre: a Boolean and real outputs) ----------------
@pytest.fixture(scope="module")
def tyre_rig(tyre_fmu):
    cfg = RigConfig.from_toml(TYRE_RIG)
    rig = Rig(cfg, str(tyre_fmu), str(extract_cached(tyre_fmu)))
    rig.cold_start(1.3, {"Omega0": 8.0})
    for _ in range(400):  # 2 s: the wheel swings, the contact slides
        rig.step(0.0)
    yield rig
    rig.close()


def test_record_outputs_are_the_fmus_values_in_the_rig_files_order(tyre_rig):
    names = tyre_rig.record_names
    assert names == ["full_sliding", "x_L", "x_R", "x_R2", "F_tyre", "M_tyre"]
    got = tyre_rig.record()
    expected = [float(tyre_rig.fmu.get(n)) for n in names]
    assert got == pytest.approx(expected, rel=0, abs=0, nan_ok=True)
    assert all(isinstance(v, float) for v in got)
    assert got[0] in (0.0, 1.0)  # a Boolean as 0/1
    reals = [v for v in got[1:] if math.isfinite(v)]  # x_R2 is NaN without a second sliding region
    assert len(reals) >= 4 and len(set(reals)) == len(reals)  # distinct: none copied into another's place


def test_plant_torque_is_the_rig_files_weighted_sum(tyre_rig):
    fmu = tyre_rig.fmu
    expected = 1.0 * float(fmu.get("M_tyre")) - 0.075 * float(fmu.get("F_tyre"))
    assert tyre_rig.plant_torque() == pytest.approx(expected, rel=1e-12)
    assert abs(expected) > 1e-3  # a case where the weights matter


def test_plant_torque_without_signals_is_nan(hopf_fmu):
    cfg = RigConfig.from_toml(HOPF_RIG)
    rig = Rig(cfg, str(hopf_fmu), str(extract_cached(hopf_fmu)))
    assert math.isnan(rig.plant_torque())
    assert rig.record() == []
    rig.close()


# ---- the worker's entry point ------------------------------------------------------------------
def test_a_workers_evaluation_is_the_local_one(hopf_fmu):
    cfg = RigConfig.from_toml(HOPF_RIG)
    req = EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True, gate=cfg.openloop.gate)
    unzip = str(extract_cached(hopf_fmu))
    got = _evaluate_in_worker(cfg, str(hopf_fmu), unzip, req)
    local = Evaluator(Rig(cfg, str(hopf_fmu), unzip)).evaluate(req).to_dict()
    strip = lambda d: json.dumps({k: v for k, v in d.items() if k != "wall_time"}, sort_keys=True)  # noqa: E731
    assert isinstance(got, dict) and strip(got) == strip(local)
    assert got["settled"] and got["A1"] > 0.1


# ---- other survivors of the sample -------------------------------------------------------------
def test_the_cli_corrector_option_keeps_the_rig_files_corrector_settings(monkeypatch, tmp_path, hopf_fmu):
    """`trace --corrector NAME` changes the corrector, not its settings from the rig file."""
    from cbc_master import cli, run

    text = HOPF_RIG.read_text().replace('path = "HopfOscillator.fmu"', f'path = "{hopf_fmu}"')
    text = text.replace("[continuation]", "[continuation]\ntarget_harmonics = 5\nuncertainty_target = 0.004")
    rig = tmp_path / "r.toml"
    rig.write_text(text)
    seen = {}

    def fake_run_trace(cfg, fmu, out, corrector=None, **kw):
        seen["corrector"] = corrector
        return {"evaluations": 0, "sim_time": 0.0, "wall_time": 0.0}

    monkeypatch.setattr(run, "run_trace", fake_run_trace)
    assert cli.main(["trace", "--rig", str(rig), "--out", str(tmp_path / "o"), "--corrector", "regression"]) == 0
    c = seen["corrector"]
    assert c.name == "regression" and c.harmonics == 5 and c.uncertainty_target == 0.004


def test_a_location_through_a_plain_field_is_in_no_section_model():
    from cbc_master.rig_file import Continuation, RigFile, _model_at

    assert _model_at(("continuation", "A1_step", "x")) is None  # A1_step is a float, not a section
    assert _model_at(("continuation", "x")) is Continuation
    assert _model_at(("x",)) is RigFile


def test_the_regression_corrector_keeps_each_setting_in_its_place():
    from cbc_master.correctors import RegressionCorrector

    c = RegressionCorrector(harmonics=3, release_until=0.25, max_evals=9, max_nodes=7, uncertainty_target=0.01,
                            zero_problem="control")
    assert (c.harmonics, c.release_until, c.max_evals, c.max_nodes, c.uncertainty_target, c.zero_problem) == \
        (3, 0.25, 9, 7, 0.01, "control")


def test_the_regression_correctors_noise_is_that_of_its_zero_problem():
    from cbc_master.correctors import RegressionCorrector

    r = SimpleNamespace(A1_sem=1e-3, R_sem=2e-3, control_error_sem=3e-3)
    assert RegressionCorrector(zero_problem="control").sem(r) == 3e-3
    assert RegressionCorrector(harmonics=2, zero_problem="amplitude").sem(r) == 2e-3   # R_mean with harmonics
    assert RegressionCorrector(harmonics=0, zero_problem="amplitude").sem(r) == 1e-3


def test_progress_lines_carry_a_clock_time(capsys):
    from cbc_master.run import stderr_progress

    stderr_progress("a message")
    assert re.fullmatch(r"\[\d\d:\d\d:\d\d\] a message\n", capsys.readouterr().err)


def test_the_default_rig_is_the_packaged_one_relative_to_a_folder_above_it(monkeypatch, tmp_path):
    import importlib.util

    from cbc_master.cli import default_rig

    spec = importlib.util.find_spec("shimmy_fmu")
    package = Path(list(spec.submodule_search_locations)[0]).resolve()
    rig = package / "tyre_caster.rig.toml"
    assert rig.is_file()
    monkeypatch.chdir(package.parent)
    assert default_rig() == f"{package.name}/tyre_caster.rig.toml"
    monkeypatch.chdir(tmp_path)  # not above it: the absolute path
    assert default_rig() == str(rig)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)  # not installed: the checkout's path
    assert default_rig() == "fmu_src/tyre_caster.rig.toml"


def test_a_chain_in_a_worker_runs_on_that_workers_rig_with_the_rig_files_settings(hopf_fmu):
    from cbc_master.service import _chain_in_worker

    cfg = RigConfig.from_toml(HOPF_RIG)
    unzip = str(extract_cached(hopf_fmu))

    def chain(runner, mu):
        r = runner.evaluate([EvalRequest(mu, 0.0, 0.0, 1.0, control=False, kick=True, gate=runner.cfg.openloop.gate)])
        return runner.cfg.parameter, r[0].A1

    (name, A1), cost = _chain_in_worker(cfg, str(hopf_fmu), unzip, chain, (-0.5,))
    assert name == cfg.parameter and A1 > 0.1 and cost.evaluations == 1 and cost.sim_time > 0


def test_a_workers_rig_opens_the_fmu_in_the_folder_the_master_unpacked_it_to(hopf_fmu, tmp_path, monkeypatch):
    """The master unpacks the FMU once and hands the folder to its workers (none unpacks its own)."""
    import shutil

    from cbc_master import service

    monkeypatch.setattr(service, "_WORKER", {})  # a fresh worker: no evaluator of an earlier test
    cfg = RigConfig.from_toml(HOPF_RIG)
    unzip = shutil.copytree(extract_cached(hopf_fmu), tmp_path / "unpacked")

    def chain(runner):
        return str(runner.rig.fmu.unzip_dir)

    used, _ = service._chain_in_worker(cfg, str(hopf_fmu), str(unzip), chain, ())
    assert used == str(unzip)


C_RIG = ROOT / "docs" / "examples" / "c_oscillator" / "c_oscillator.rig.toml"


def test_every_restart_of_a_fixed_parameter_is_counted_where_it_happens(c_oscillator_fmus):
    """A fixed parameter changes only by a new instance: each evaluation reports the restarts it made
    (the anchor run's at a new value, one each), whatever ran before."""
    from cbc_master.evaluation import Anchor

    fmu = c_oscillator_fmus["fixed"]
    cfg = RigConfig.from_toml(C_RIG)
    ev = Evaluator(Rig(cfg, str(fmu), str(extract_cached(fmu))))
    assert not ev.rig.tunable
    got = []
    for mu in (-0.5, -0.45, -0.4):
        a = Anchor(mu, 0.5, 0.0, 6.0, 0.5, 0)
        got.append(ev.evaluate(EvalRequest(mu, 0.5, 0.0, 6.0, anchor=a)).restarts)
    assert got == [1, 1, 1] and ev.restarts == 3
    # running on at another value of a fixed parameter is a restart too, in range or refused by name
    r = ev.evaluate(EvalRequest(-0.42, 0.5, 0.0, 6.0, start="continue"))
    assert r.restarts == 1 and r.error is None
    bad = ev.evaluate(EvalRequest(5.0, 0.5, 0.0, 6.0, start="continue"))
    assert bad.error and "outside the rig range [-1.0, 0.3]" in bad.error


def test_a_run_is_decided_only_when_both_periods_are_strictly_outside_the_band():
    from cbc_master.evaluation import _outside

    P = lambda a: SimpleNamespace(A1=a)  # noqa: E731
    assert _outside([P(0.09), P(0.05)], (0.1, 0.5)) and _outside([P(0.6), P(0.51)], (0.1, 0.5))
    assert not _outside([P(0.5), P(0.6)], (0.1, 0.5))   # on the edge: not outside
    assert not _outside([P(0.1), P(0.05)], (0.1, 0.5))
    assert not _outside([P(0.05), P(0.6)], (0.1, 0.5))  # one each side: a transient


def test_coloured_noise_of_unit_rms_is_noise_and_of_zero_rms_is_silence():
    import numpy as np

    from cbc_master.rig_emulator import _ColouredNoise

    rng = np.random.default_rng(3)
    unit = _ColouredNoise(1.0, 20.0, 0.005)
    xs = np.array([unit.next(rng) for _ in range(20000)])
    assert 0.9 < float(np.sqrt(np.mean(xs ** 2))) < 1.1
    silent = _ColouredNoise(0.0, 20.0, 0.005)
    state = rng.bit_generator.state
    assert [silent.next(rng) for _ in range(5)] == [0.0] * 5
    assert rng.bit_generator.state == state  # silence draws nothing (other channels' streams unchanged)


def test_a_location_below_a_plain_field_is_in_no_section_model_either():
    from cbc_master.rig_file import _model_at

    assert _model_at(("continuation", "A1_step", "x", "y")) is None


def test_a_release_is_held_beyond_another_part_of_the_branch_only_if_one_lies_between():
    """_crosses_branch: does the branch, except its last two segments, pass the parameter p strictly
    between the two amplitudes? Here a branch that turns (a fold): its lower part passes p = 1.0 at
    A1 = 0.3 (segment 0.9-1.1), its upper part comes back over p = 1.0 at A1 = 0.7."""
    from cbc_master.continuation import _crosses_branch

    pt = lambda p, a: SimpleNamespace(parameter=p, A1=a)  # noqa: E731
    history = [pt(0.9, 0.2), pt(1.1, 0.4), pt(1.2, 0.5), pt(1.1, 0.6), pt(1.0, 0.7), pt(0.95, 0.75)]
    assert _crosses_branch(history, 1.0, 0.6, 0.25)      # 0.3 lies between 0.25 and 0.6
    assert _crosses_branch(history, 1.0, 0.25, 0.6)      # either order
    assert not _crosses_branch(history, 1.0, 0.6, 0.35)  # 0.3 is outside [0.35, 0.6]
    assert not _crosses_branch(history, 1.3, 0.0, 1.0)   # nothing of the branch at p = 1.3
    # the last two segments (the new point's own neighbourhood) do not count: the upper part is there
    assert not _crosses_branch(history, 0.97, 0.65, 0.8)
    assert not _crosses_branch(history[:3], 1.0, 0.0, 1.0)  # too short to have an earlier part


# ---- survivors of the third sample (seed 3) -------------------------------------------------------
def test_the_command_reference_has_a_section_and_every_option_of_each_command():
    import argparse

    from cbc_master.cli import build_parser, reference_markdown

    text = reference_markdown()
    sub = next(a for a in build_parser(rig_default="x")._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        section = text.split(f"### `cbc-master {name}`")[1].split("### ")[0]
        for a in parser._actions:
            if a.option_strings and "-h" not in a.option_strings:
                assert f"| `{a.option_strings[0]}" in section, (name, a.option_strings)
    assert text.count("### `cbc-master ") == len(sub.choices) == 5
    # and `cbc-master --help` says what the program is before it lists the commands
    assert build_parser(rig_default="x").format_help().split("\n\n")[1] == \
        "Control-based continuation of periodic orbits of a plant FMU"


@pytest.mark.parametrize("call, slave_function", [("serialize_state", "serializeFMUstate"),
                                                  ("free_state", "freeFMUstate"), ("set_reals", "setReal"),
                                                  ("set_state", "setFMUstate"), ("get_state", "getFMUstate")])
def test_a_failing_fmi_call_is_a_named_fmu_error(hopf_fmu, monkeypatch, call, slave_function):
    from fmpy.fmi1 import FMICallException

    from cbc_master.fmu import FMUStepError, PlantFMU

    with PlantFMU(hopf_fmu) as p:
        p.instantiate()
        args = {"set_reals": ([0], [1.0]), "get_state": ()}[call] if call in ("set_reals", "get_state") \
            else (p.get_state(),)

        def refuse(*a):
            raise FMICallException(f"fmi2{slave_function}", 3)

        monkeypatch.setattr(p._slave, slave_function, refuse)
        with pytest.raises(FMUStepError, match=rf"^{slave_function} failed at t=0 s"):
            getattr(p, call)(*args)


def test_the_parabola_root_is_the_one_nearest_the_linear_root_or_the_linear_root_itself():
    from cbc_master.correctors import _parabola_root

    # Phi = (x - 0.2)(x - 0.8) sampled at 0, 1 and 0.5: both roots lie in (0, 1); the one nearest the
    # linear guess is taken, whichever is smaller
    f = lambda x: (x - 0.2) * (x - 0.8)  # noqa: E731
    a, b, c = (0.0, None, f(0.0)), (1.0, None, f(1.0)), (0.5, None, f(0.5))
    assert _parabola_root([a, b, c], a, b, 0.7) == pytest.approx(0.8)
    assert _parabola_root([a, b, c], a, b, 0.3) == pytest.approx(0.2)
    # a parabola with no root between a and b: the linear root
    g = lambda x: x * x + 1.0  # noqa: E731
    a, b, c = (0.0, None, g(0.0)), (1.0, None, g(1.0)), (0.5, None, g(0.5))
    assert _parabola_root([a, b, c], a, b, 0.4) == 0.4
    # no third sample: the linear root (a parabola needs three)
    a, b = (0.0, None, f(0.0)), (1.0, None, f(1.0))
    assert _parabola_root([a, b], a, b, 0.65) == 0.65


def test_the_branch_slope_through_three_points_is_the_parabolas_tangent():
    from cbc_master.continuation import _branch_slope

    pt = lambda p: SimpleNamespace(parameter=p, A1=p * p)  # noqa: E731  on the branch A = p^2
    slope, err = _branch_slope([pt(1.0), pt(1.5)], 2.0, 4.0)
    assert slope == pytest.approx(4.0) and err == pytest.approx(abs(4.0 - 3.5))  # tangent 2p; secant 3.5
    slope, err = _branch_slope([pt(1.5)], 2.0, 4.0)
    assert slope == pytest.approx(3.5) and err == pytest.approx(0.25 * 3.5)
    # no history: flat, of unknown error; a vertical step (same parameter): infinite both
    assert _branch_slope([], 2.0, 4.0) == (0.0, math.inf)
    assert _branch_slope([pt(2.0)], 2.0, 4.5) == (math.inf, math.inf)
    # two earlier points at one parameter (a vertical piece): no parabola, the secant with its own size as error
    assert _branch_slope([pt(1.5), pt(1.5)], 2.0, 4.0) == pytest.approx((3.5, 3.5))
    assert _branch_slope([SimpleNamespace(parameter=2.0, A1=4.0), pt(1.5)], 2.0, 4.0) == pytest.approx((3.5, 3.5))


def test_a_point_certified_at_its_root_names_its_corrector():
    """Mesh correctors have no bracket: their point is certified by three evaluations at the root."""
    import math

    from amplitude_plant import AmplitudePlant, branch_A

    from cbc_master.continuation import enter_unstable_branch
    from cbc_master.correctors import make_corrector

    plant = AmplitudePlant()
    stable = plant.stable_point(-0.1)
    seed = make_corrector("seed")
    p = enter_unstable_branch(plant, stable, 0.1, 0.02, 10.0, seed)
    assert p.corrector == seed.name == "seed-surrogate" and p.A1 == pytest.approx(branch_A(-0.1, -1), rel=5e-3)
    walk = plant.seen[0]
    assert walk.anchor.omega == stable.omega and walk.anchor.duration == 10.0 and walk.anchor.A1 == stable.A1
    assert math.isfinite(p.growth_below) and p.stability == "unstable"
    # its cost is the service's, counted from the walk's start: evaluations, simulated and wall seconds
    assert p.evaluations == len(plant.seen) and p.sim_time > 0 and math.isfinite(p.wall_time) and p.wall_time >= 0


def period(A1, u_psi, u_rate, omega=2.0, **kw):
    base = dict(A1=A1, A0=0.0, omega=omega, peak=A1, u_rms=0.1, u_peak=0.2, u_psi=u_psi, u_rate=u_rate,
                plant_rms=1.0, R_mean=A1, top=A1, records=[])
    return SimpleNamespace(**{**base, **kw})


def test_a_window_gives_the_control_error_and_its_standard_error_period_by_period():
    """control_error = (kp u_psi + kd omega u_rate) / (kp^2 + (kd omega)^2) per period, then mean and s.e."""
    from cbc_master.evaluation import _result
    from cbc_master.measure import mean_sem

    rig = SimpleNamespace(cfg=SimpleNamespace(kp=3.0, kd=0.5), record_names=[])
    window = [period(0.5 + 0.01 * k, 0.1 * k, 0.05 * (-1) ** k) for k in range(6)]
    delta = [(3.0 * p.u_psi + 0.5 * p.omega * p.u_rate) / (9.0 + (0.5 * p.omega) ** 2) for p in window]
    verdict = SimpleNamespace(window=window, settled=True, A1=0.52, A0=0.0, omega=2.0, spread=0.01)
    r = _result(rig, SimpleNamespace(periods=window), verdict)
    assert r.control_error == pytest.approx(sum(delta) / 6)
    assert r.control_error_sem == pytest.approx(mean_sem(delta)) and math.isfinite(r.control_error_sem)
    assert r.A1_sem == pytest.approx(mean_sem([p.A1 for p in window]))
    # a proportional-only or derivative-only controller still reads the error; without gains there is none
    for kp, kd in ((3.0, 0.0), (0.0, 0.5)):
        rig.cfg.kp, rig.cfg.kd = kp, kd
        one = [(kp * p.u_psi + kd * p.omega * p.u_rate) / (kp * kp + (kd * p.omega) ** 2) for p in window]
        assert _result(rig, SimpleNamespace(periods=window), verdict).control_error == pytest.approx(sum(one) / 6)
    rig.cfg.kp = rig.cfg.kd = 0.0
    assert math.isnan(_result(rig, SimpleNamespace(periods=window), verdict).control_error)


def test_a_run_without_a_whole_period_gives_numbers_not_none():
    from cbc_master.evaluation import _result

    rig = SimpleNamespace(cfg=SimpleNamespace(kp=3.0, kd=0.5), record_names=["a"])
    r = _result(rig, SimpleNamespace(periods=[]), None)
    assert not r.settled and r.error == "no whole period measured" and r.periods == 0
    for name in ("A1", "A0", "omega", "peak", "spread", "u_rms", "u_peak", "u_psi", "u_rate", "plant_rms"):
        assert isinstance(getattr(r, name), float), name
    assert (r.A1, r.u_rms, r.u_peak) == (0.0, 0.0, 0.0) and math.isnan(r.omega) and math.isnan(r.records["a"])


def test_a_shape_matched_hold_reports_the_shape_it_ended_with(hopf_fmu):
    cfg = RigConfig.from_toml(HOPF_RIG)
    ev = Evaluator(Rig(cfg, str(hopf_fmu), str(extract_cached(hopf_fmu))))
    r = ev.evaluate(EvalRequest(-0.5, 0.5, 0.0, 1.0, harmonics=2))
    assert r.settled and isinstance(r.shape, list) and len(r.shape) == 4 and all(map(math.isfinite, r.shape))
    assert ev.evaluate(EvalRequest(-0.5, 0.5, 0.0, 1.0)).shape == []


def test_an_enumeration_is_set_and_read_as_an_integer():
    """FMI 2.0 (2.2.7): Enumeration variables go through fmi2SetInteger / fmi2GetInteger."""
    from cbc_master.fmu import PlantFMU

    calls = []
    record = lambda kind: lambda refs, vals=None: calls.append((kind, refs, vals)) or [5]  # noqa: E731
    p = PlantFMU.__new__(PlantFMU)
    p._slave = SimpleNamespace(setInteger=record("setInt"), setReal=record("setReal"), setBoolean=record("setBool"),
                               getInteger=record("getInt"), getReal=record("getReal"), getBoolean=record("getBool"))
    p.time = 0.0
    p.variables = {"mode": SimpleNamespace(type="Enumeration", valueReference=7, name="mode"),
                   "n": SimpleNamespace(type="Integer", valueReference=8, name="n")}
    p.set({"mode": 2.0, "n": 3.0})
    assert p.get("mode") == 5
    assert calls == [("setInt", [7], [2]), ("setInt", [8], [3]), ("getInt", [7], None)]


def test_the_parameter_range_includes_both_ends():
    from cbc_master.rig import Rig

    rig = Rig.__new__(Rig)
    rig.cfg = SimpleNamespace(parameter="mu", parameter_range=(-1.0, 0.5))
    rig._check_range(-1.0)
    rig._check_range(0.5)
    with pytest.raises(ValueError, match=r"parameter mu=0.5000001 outside the rig range \[-1.0, 0.5\]"):
        rig._check_range(0.5000001)


def test_a_journal_makes_the_folders_it_is_in(tmp_path):
    from cbc_master.journal import Journal

    j = Journal(tmp_path / "a" / "b" / "journal.jsonl")
    j.close()
    assert (tmp_path / "a" / "b" / "journal.jsonl").parent.is_dir()


def test_the_sweep_runs_one_chain_per_kick_on_each_side():
    from cbc_master.continuation import open_loop_sweep

    seen = []

    def run_chains(fn, arglist, cost=None, capacity=None):
        seen.extend(a[0] for a in arglist)
        return [([], [], None, [])] * len(arglist)

    svc = SimpleNamespace(cfg=SimpleNamespace(openloop=SimpleNamespace(gate=None)), run_chains=run_chains)
    open_loop_sweep(svc, 1.5, 0.1, 1.0, 2.0, 0.01, kicks=(1.2, 1.8))
    assert [(round(c.kick_at, 9), c.direction) for c in seen] == [(1.5, -1), (1.2, -1), (1.5, 1), (1.8, 1)]


def test_a_step_of_another_length_counts_its_own_simulated_time(hopf_fmu):
    cfg = RigConfig.from_toml(HOPF_RIG)
    rig = Rig(cfg, str(hopf_fmu), str(extract_cached(hopf_fmu)))
    rig.cold_start(-0.5)
    rig.step(0.0)
    rig.step(0.0, dt=0.3 * cfg.dt)
    rig.step(0.0, dt=0.2 * cfg.dt)
    assert rig.steps == 1 and rig.sim_time == pytest.approx(1.5 * cfg.dt)
    rig.close()


def test_a_release_ends_once_the_motion_has_left_the_held_orbit_by_the_stated_fraction(hopf_fmu):
    import hopf_reference

    cfg = RigConfig.from_toml(HOPF_RIG)
    ev = Evaluator(Rig(cfg, str(hopf_fmu), str(extract_cached(hopf_fmu))))
    A_u = hopf_reference.cycles(-0.5)[0][0]
    full = ev.evaluate(EvalRequest(-0.5, 1.01 * A_u, 0.0, 1.0, release=12))
    short = ev.evaluate(EvalRequest(-0.5, 1.01 * A_u, 0.0, 1.0, release=12, release_until=0.05))
    assert len(full.release_amplitudes) >= 10
    n = len(short.release_amplitudes)
    assert short.release_amplitudes == pytest.approx(full.release_amplitudes[:n])  # the same motion, cut short
    # cut at the first period that left the held orbit by more than 5 % (held just off the unstable
    # orbit, the motion takes a few periods for that)
    first_out = next(k for k, a in enumerate(full.release_amplitudes) if abs(a - short.A1) > 0.05 * short.A1)
    assert first_out >= 2 and n == first_out + 1
    # but never before two periods (one period's amplitude is no departure to judge by), however
    # small the fraction (seed 11: cut after three)
    at_once = ev.evaluate(EvalRequest(-0.5, 1.01 * A_u, 0.0, 1.0, release=12, release_until=1e-9))
    assert at_once.release_amplitudes == pytest.approx(full.release_amplitudes[:2])


def test_a_requests_own_gate_decides_when_it_has_settled_each_tolerance_its_own(hopf_fmu):
    """EvalRequest.gate = (window, tol_amplitude, tol_omega, max_time) replaces the rig's [measure]
    gate for that run (the open-loop runs' gate): an omega tolerance no period estimate can meet keeps
    the run going to max_time whatever the amplitude tolerance (seed 11: the request's tol_omega was
    dropped for the rig's, and the run settled)."""
    cfg = RigConfig.from_toml(HOPF_RIG)
    ev = Evaluator(Rig(cfg, str(hopf_fmu), str(extract_cached(hopf_fmu))))
    kick = dict(control=False, kick=True)
    loose = ev.evaluate(EvalRequest(-0.5, 0.0, 0.0, 1.0, gate=(4, 1.0, 1.0, 40.0), **kick))
    strict_omega = ev.evaluate(EvalRequest(-0.5, 0.0, 0.0, 1.0, gate=(4, 1.0, 1e-9, 40.0), **kick))
    strict_amplitude = ev.evaluate(EvalRequest(-0.5, 0.0, 0.0, 1.0, gate=(4, 1e-12, 1.0, 40.0), **kick))
    assert loose.settled and loose.sim_time < 20.0
    assert cfg.measure.tol_omega >= 1e-4  # the rig's own omega tolerance would let the run settle
    assert not strict_omega.settled and strict_omega.sim_time == pytest.approx(40.0)
    assert not strict_amplitude.settled and strict_amplitude.sim_time == pytest.approx(40.0)


# ---- survivors of the seed-5 sample (session 7) ------------------------------------------------
class ScriptedRig:
    """A rig whose measurements follow a script, whatever the torque: what the evaluator commands
    from given measurements can be read off exactly. Records cold starts and torques."""

    def __init__(self, cfg, states):
        self.cfg, self.states, self.k = cfg, list(states), 0
        self.fmu = SimpleNamespace(time=0.0)
        self.torques, self.starts = [], []

    def measure(self):
        return self.states[min(self.k, len(self.states) - 1)]

    def step(self, u):
        self.torques.append(u)
        self.k += 1
        self.fmu.time += self.cfg.dt

    def cold_start(self, parameter, values):
        self.starts.append((parameter, dict(values)))


def test_a_drive_from_rest_is_pd_control_towards_a_target_running_with_time():
    """Until the plant moves (1 % of the amplitude), the target's phase runs with time,
    phi = -omega t, and the torque is kp (A cos phi - x) + kd (omega A sin phi - v): the derivative
    term damps the measured rate (a sign error there pumps energy in instead)."""
    cfg = RigConfig.from_toml(HOPF_RIG)
    d = SimpleNamespace(amplitude=2.0, omega=5.0, duration=4 * cfg.dt)
    states = [(0.0, 0.0), (1e-3, 0.05), (-2e-3, -0.08), (4e-3, 0.02)]  # all below 1 % of the amplitude
    rig = ScriptedRig(cfg, states)
    ev = Evaluator.__new__(Evaluator)
    ev.rig = rig
    ev._drive(d)
    assert len(rig.torques) == 4
    for k, ((x, v), u) in enumerate(zip(states, rig.torques)):
        phi = -d.omega * k * cfg.dt
        expect = cfg.kp * (d.amplitude * math.cos(phi) - x) + cfg.kd * (d.omega * d.amplitude * math.sin(phi) - v)
        assert u == pytest.approx(expect, rel=1e-12, abs=1e-12), k


def test_once_the_plant_moves_the_drive_locks_onto_its_phase_and_stays_locked():
    """From the first measurement at 1 % of the amplitude on, the torque is the phase-locked PD law
    (control.PhaseLockedPD fed the measurements from then on), also when the motion later dips
    below 1 % again: the time-running phase is only for the start from rest."""
    from cbc_master.control import PhaseLockedPD

    cfg = RigConfig.from_toml(HOPF_RIG)
    d = SimpleNamespace(amplitude=2.0, omega=5.0, duration=5 * cfg.dt)
    states = [(0.0, 0.0), (1e-3, 0.05), (0.5, 1.0), (1e-3, 0.0), (0.3, -2.0)]  # moves at k = 2 (0.5 > 0.02)
    rig = ScriptedRig(cfg, states)
    ev = Evaluator.__new__(Evaluator)
    ev.rig = rig
    ev._drive(d)
    locked = PhaseLockedPD(cfg.kp, cfg.kd, d.amplitude, 0.0, d.omega)
    for k, ((x, v), u) in enumerate(zip(states, rig.torques)):
        if k < 2:
            phi = -d.omega * k * cfg.dt
            expect = cfg.kp * (d.amplitude * math.cos(phi) - x) + cfg.kd * (d.omega * d.amplitude * math.sin(phi) - v)
        else:
            expect = locked.torque(x, v)[0]
        assert u == pytest.approx(expect, rel=1e-12, abs=1e-12), k


def test_a_restart_near_an_orbit_of_zero_amplitude_kicks_instead_of_starting_at_rest():
    """An orbit of amplitude 0 is the equilibrium: its on-orbit start values are the rest state, from
    which an autonomous plant never leaves; only a positive amplitude starts on the orbit."""
    cfg = RigConfig.from_toml(HOPF_RIG)
    assert cfg.on_orbit_start.rate or cfg.on_orbit_start.angle
    for A1, kicked in ((0.0, True), (0.3, False)):
        rig = ScriptedRig(cfg, [(0.0, 0.0)])
        ev = Evaluator.__new__(Evaluator)
        ev.rig, ev.restarts = rig, 0
        ev._restart_near(0.1, A1, 0.0, 6.0)
        (_, values), = rig.starts[:1]
        assert (values == {**cfg.kick.start}) == kicked, values
        assert ev.restarts == 1


def _pts(coords):
    return [SimpleNamespace(parameter=p, A1_target=a, A0=0.0, omega=6.0) for p, a in coords]


def test_a_three_point_prediction_is_computed_without_a_zero_division():
    """The secant of the last two points is the tangent of a two-point step; with three the parabola's
    tangent replaces it, and neither divides by a zero length (no numpy warning)."""
    import warnings
    from cbc_master.continuation import _line_problem

    hist = _pts([(1.0, 0.1), (1.1, 0.2), (1.15, 0.3)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        prob = _line_problem(hist, 1.0, 0.1, 0.1, None, 0, 0.1, 0.05)
    assert all(math.isfinite(v) for v in (prob.parameter, prob.A1, *prob.direction))


def test_a_step_is_cut_where_the_tangent_would_turn_by_more_than_035_rad_over_it():
    """The cut is on the turn over the step, curvature x length (not curvature / length): a step of
    half length on a branch whose tangent would turn by 0.3 rad over a whole step is not cut."""
    from cbc_master.continuation import _line_problem

    # points on a circle of radius 1/kappa in scaled coordinates (sp = sA = 1), equal arcs of 0.1
    kappa = 0.3
    th = [0.0, 0.1 * kappa, 0.2 * kappa]
    hist = _pts([(math.sin(t) / kappa, (1 - math.cos(t)) / kappa) for t in th])
    last = (hist[-1].parameter, hist[-1].A1_target)
    for ds, cut in ((0.5, False), (1.0, False), (2.0, True)):
        prob = _line_problem(hist, ds, 1.0, 1.0, None, 0, 0.1, 0.05)
        step = math.hypot(prob.parameter - last[0], prob.A1 - last[1])
        assert (step < 0.97 * ds) == cut, (ds, step)
        if cut:
            assert step == pytest.approx(0.35 / kappa, rel=0.05)


def test_the_noise_study_command_says_how_long_it_took_and_where_its_table_is(monkeypatch, tmp_path, capsys):
    """The study itself is minutes (tests/test_noisy_rig.py runs it); here its command's contract: the
    options reach the study unchanged, and the last line names the wall time and the table's path."""
    import cbc_master.noise_study
    from cbc_master.cli import main

    seen = {}

    def study(rig, out, **kw):
        seen.update(rig=rig, out=out, **kw)
        return {"wall_time": 12.4}

    monkeypatch.setattr(cbc_master.noise_study, "noise_study", study)
    assert main(["noise-study", "--rig", str(TYRE_RIG), "--out", str(tmp_path), "--levels", "0.5", "2",
                 "--workers", "1"]) == 0
    assert callable(seen.pop("progress"))  # the live display's callback (cbc_master.live_progress)
    assert seen == dict(rig=str(TYRE_RIG), out=str(tmp_path), reference=None, levels=[0.5, 2.0], quick=False,
                        workers=1, resume=False, overwrite=False)
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"noise study done in 12 s; table: {tmp_path}/noise_study.md"


def test_the_regression_correctors_control_zero_problem_is_the_controls_radial_error():
    """zero_problem = "control" (noisy rigs): Phi is the radial error the control's first harmonic
    says the target has, with its standard error; "amplitude" is target minus the mean radius."""
    from cbc_master.correctors import RegressionCorrector

    r = SimpleNamespace(control_error=0.0123, control_error_sem=0.0004, R_mean=0.3, R_sem=0.002, A1=0.31, A1_sem=0.003)
    ctl = RegressionCorrector(zero_problem="control")
    assert ctl.phi(0.5, r) == 0.0123 and ctl.sem(r) == 0.0004
    amp = RegressionCorrector(zero_problem="amplitude")
    assert amp.phi(0.5, r) == pytest.approx(0.2) and amp.sem(r) == 0.002


def test_the_regression_fits_only_nodes_within_three_half_widths_of_the_bracket():
    """After a wide bracket was narrowed, the nodes of the wide one lie far off the root; on a bending
    Phi a line through them would move the root, so the fit keeps the nodes within 3 x the final
    bracket's half-width: here the narrow pair alone, so the fit is its chord."""
    from dataclasses import replace as dreplace

    from test_mutants_correctors import ROOT_P, LinearService, prob

    from cbc_master.correctors import BracketCorrector, RegressionCorrector

    class Bent(LinearService):
        def f(self, p):
            d = p - ROOT_P
            return 0.5 * d + 8.0 * d**3

    pr = dreplace(prob(1.0, 0.5), offset=0.03125)
    svc = Bent()
    chord = BracketCorrector(harmonics=6).solve(svc, pr)
    (xa, _), (xb, _), _ = chord.bracket
    h = 0.5 * (xb - xa)
    xs = [r.parameter for r in svc.seen]
    assert len(xs) == 5 and sum(abs(x - chord.value) <= 3 * h for x in xs) == 2  # the rest lie farther off
    assert any(3 * h < abs(x - chord.value) <= 9 * h for x in xs)  # one within 3 x a wider half-width
    sol = RegressionCorrector(harmonics=6).solve(Bent(), pr)
    assert sol.note.startswith("regression over 2 nodes (5 evaluations)"), sol.note
    assert sol.value == pytest.approx(chord.value, abs=1e-9)


def test_the_bracket_offset_on_a_line_uses_the_last_two_points_of_the_history():
    """delta |t_p| / |t| / s_A of the tangent through the last two points (scaled), whatever came before."""
    from cbc_master.continuation import _geometric_offset

    hist = _pts([(0.0, 0.0), (1.0, 0.1), (1.3, 0.5)])
    tp, tA = (1.3 - 1.0) / 0.03, (0.5 - 0.1) / 0.02
    assert _geometric_offset(hist, 0.03, 0.02, 0.004) == pytest.approx(0.004 * abs(tp) / math.hypot(tp, tA) / 0.02)


def test_a_line_root_found_on_a_widened_mesh_is_refined_about_it_and_kept_on_the_line():
    """A mesh corrector on a pseudo-arclength line whose root lies beyond its first mesh widens it,
    then solves again on a mesh of the first width around the coarse root; the refined value is
    measured from that root along the line, so the answer is the root itself (Phi not a cubic, so the
    coarse fit alone would miss it)."""
    from test_correctors_fake import A_STAR, P_STAR, FakeService

    from cbc_master.correctors import Problem, make_corrector

    class Sinh(FakeService):
        def phi(self, p, a):
            return math.sinh(4.0 * (p - P_STAR + (a - A_STAR)))

    line = Problem("line", P_STAR - 0.12, A_STAR, 0.05, 0.0, 6.0, None, (-1.0, 1.0), direction=(1.0, 0.0))
    sol = make_corrector("harmonic").solve(Sinh(), line)
    assert sol is not None
    assert line.at(sol.value)[0] == pytest.approx(P_STAR, abs=1e-6)


def test_the_default_rig_falls_back_to_the_checkout_path_when_shimmy_fmu_cannot_be_looked_up(monkeypatch):
    """find_spec raises for a broken or half-installed package (ValueError, ImportError): then, as when
    shimmy_fmu is not installed, the checkout's relative path, not a traceback."""
    import importlib.util

    from cbc_master.cli import default_rig

    for exc in (ValueError("shimmy_fmu.__spec__ is None"), ImportError("broken")):
        def find_spec(name, package=None, _exc=exc):
            raise _exc
        monkeypatch.setattr(importlib.util, "find_spec", find_spec)
        assert default_rig() == "fmu_src/tyre_caster.rig.toml"
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, package=None: None)
    assert default_rig() == "fmu_src/tyre_caster.rig.toml"


def test_a_line_brackets_half_width_is_the_offset_within_the_rigs_floor_and_one_step():
    """The bracket's half-width on a pseudo-arclength line is the certificate's offset, but at least
    bracket_floor x the step (the rig's setting) and at most the step."""
    from cbc_master.continuation import _line_problem

    hist = _pts([(1.0, 0.1), (1.1, 0.2)])
    for offset, floor, ds, h in ((1e-4, 0.05, 0.5, 0.025), (1e-4, 0.025, 0.5, 0.0125), (0.2, 0.025, 0.5, 0.2),
                                 (3.0, 0.05, 0.5, 0.5)):
        assert _line_problem(hist, ds, 0.1, 0.1, None, 0, offset, floor).offset == pytest.approx(h)
    from cbc_master.rig import RigConfig as RC
    assert RC.from_toml(TYRE_RIG).continuation.bracket_floor == 0.025


def test_the_weighted_root_of_a_line_of_unit_slope_is_found_and_a_flat_line_has_none():
    from cbc_master.correctors import fit_root

    res = lambda a: SimpleNamespace(settled=True, A1=a, A1_sem=0.01, R_sem=0.01)  # noqa: E731
    nodes = [(0.25, res(1.0)), (0.5, res(1.5)), (1.0, res(2.5))]   # A1 = 0.5 + 2 x
    fit = fit_root(nodes, lambda x, r: x - 0.625, lambda r: 0.01)  # Phi = x - 0.625: slope exactly 1
    assert fit is not None and fit.x == pytest.approx(0.625) and fit.A1 == pytest.approx(1.75) and fit.nodes == 3
    assert fit_root(nodes, lambda x, r: 0.3, lambda r: 0.01) is None  # Phi flat: no root


def test_a_sweep_chain_kicks_then_runs_on_with_the_sweeps_gate_to_its_end_and_says_so():
    """A chain (continuation._run_chain) on a fake runner: one kick, then open-loop runs that continue
    from the instance's state, every one with the sweep's own gate, up to and including `until`; its
    messages name the kicked orbit and each point."""
    from cbc_master.continuation import SweepChain, _run_chain
    from cbc_master.evaluation import EvalResult
    from cbc_master.service import Cost

    class Runner:
        def __init__(self):
            self.cfg = SimpleNamespace(parameter="mu")
            self.rig = SimpleNamespace(supports_snapshots=False, free=lambda s: None)
            self.cost, self.seen = Cost(), []

        def evaluate(self, reqs):
            self.seen += reqs
            self.cost.evaluations += len(reqs)
            return [EvalResult(True, 0.5, 0.0, 6.0, 0.52, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, {}, 1.0, 0.0, 10)
                    for _ in reqs]

    gate = (8, 2e-3, 5e-3, 60.0)
    run = Runner()
    pts, lost, why, msgs = _run_chain(run, SweepChain(-0.5, +1, -0.2), 0.1, 0.02, 3, gate)
    assert why is None and lost == []
    assert [r.parameter for r in run.seen] == pytest.approx([-0.5, -0.4, -0.3, -0.2])  # the end included
    assert run.seen[0].kick and not any(r.kick for r in run.seen[1:])
    assert all(r.gate == gate and r.start == "continue" and not r.control for r in run.seen)
    assert [p.parameter for p in pts] == pytest.approx([-0.5, -0.4, -0.3, -0.2])
    assert msgs[0] == "open loop mu=-0.5 (kick): A1=0.5 peak=0.52 omega=6"
    assert msgs[1] == "open loop mu=-0.4: A1=0.5 peak=0.52 omega=6 settled=True" and len(msgs) == 4


def test_a_journaled_sweep_is_taken_with_its_cost_and_one_from_before_costs_were_journaled_with_none(tmp_path):
    """A resume takes the finished sweep from the journal without running the plant; its cost is the
    one journaled with it (a journal written before costs were journaled has none: zero, no crash)."""
    from cbc_master.journal import Journal
    from cbc_master.records import make_point
    from cbc_master.run import run_sweep
    from cbc_master.service import Cost

    class NoPlant:
        cfg = None

        def evaluate(self, requests):
            raise AssertionError("the sweep was in the journal: nothing to evaluate")

    from dataclasses import asdict

    from cbc_master.evaluation import EvalResult

    res = EvalResult(True, 0.3, 0.0, 6.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, {}, 1.0, 0.0, 10)
    pt = make_point("open-loop", "sweep", 1.5, math.nan, res, 1, 1.0, 0.0, stability="stable")
    for i, cost in enumerate([{"evaluations": 7, "sim_time": 42.5, "restarts": 2}, None]):
        path = tmp_path / f"r{i}" / "journal.jsonl"
        entry = {"kind": "sweep", "points": [asdict(pt)], "lost": [[1.4, 1.5]], "failure": None}
        if cost is not None:
            entry["cost"] = cost
        Journal(path).append(entry)
        j = Journal(path, "resume")
        said = []
        points, lost, failure, got = run_sweep(NoPlant(), j, said.append)
        j.close()
        assert [p.parameter for p in points] == [1.5] and lost == [(1.4, 1.5)] and failure is None
        assert said == ["open-loop sweep: taken from the journal"]
        assert got == (Cost(7, 42.5, restarts=2) if cost else Cost())


def test_closing_a_sweep_beside_the_trace_waits_for_its_thread(monkeypatch):
    """The sweep's thread uses the service; the service may close only once the thread has ended, so
    close() returns after it (and the sweep sees that the trace is over: all workers are its own)."""
    import threading
    import time

    from cbc_master import run

    seen = {}

    def slow_sweep(service, journal, progress, capacity):
        time.sleep(0.3)
        seen["ended"], seen["after"] = True, capacity()
        return [], [], None, None

    monkeypatch.setattr(run, "run_sweep", slow_sweep)
    beside = run._SweepBeside(SimpleNamespace(pool_workers=2), None, lambda m: None)
    beside.close()
    assert seen == {"ended": True, "after": 2}
    assert not any(t.name.startswith("open-loop-sweep") for t in threading.enumerate())


def test_kicks_at_the_ends_of_the_sweep_start_chains_despite_rounding_of_the_grid():
    """A kick at down_to or up_to is put on the grid start + k step, which rounding can put just
    outside [down_to, up_to] (0.3 - 0.1 = 0.19999999999999998): it still starts a chain there."""
    from cbc_master.continuation import sweep_chains

    assert 0.3 - 1 * 0.1 < 0.2 and 0.1 + 2 * 0.1 > 0.3   # the rounding this is about
    down = sweep_chains(0.3, 0.1, 0.2, 0.5, kicks=(0.2,))
    up = sweep_chains(0.1, 0.1, 0.0, 0.3, kicks=(0.3,))
    assert sorted((c.direction, round(c.kick_at, 9)) for c in down) == [(-1, 0.2), (-1, 0.3), (1, 0.3)]
    assert sorted((c.direction, round(c.kick_at, 9)) for c in up) == [(-1, 0.1), (1, 0.1), (1, 0.3)]


def test_a_broken_worker_pool_is_replaced_for_the_next_service(monkeypatch):
    """A pool whose worker died is broken for good (every submit raises): the next service gets a new
    pool of the same size, a healthy one is shared."""
    from cbc_master import service

    broken = SimpleNamespace(_broken="A process in the process pool was terminated abruptly")
    monkeypatch.setattr(service, "_POOLS", {2: broken})
    fresh = service._shared_pool(2)
    try:
        assert fresh is not broken and service._POOLS[2] is fresh and not fresh._broken
        assert service._shared_pool(2) is fresh
    finally:
        fresh.shutdown(wait=True)


def test_start_workers_warms_the_pool_the_service_will_use_once(monkeypatch, hopf_fmu):
    """The pre-start submits one warm-up per worker to the shared pool of the run's size (the one the
    service then takes), once per pool, rig and FMU; serial runs (workers <= 1) start nothing."""
    from cbc_master import service

    asked, submitted = [], []
    pool = SimpleNamespace(submit=lambda fn, *a: submitted.append((fn, a)))
    monkeypatch.setattr(service, "_shared_pool", lambda n: asked.append(n) or pool)
    monkeypatch.setattr(service, "_WARMED", set())
    cfg = RigConfig.from_toml(HOPF_RIG)
    service.start_workers(cfg, hopf_fmu, 1)
    assert asked == [] and submitted == []
    service.start_workers(cfg, hopf_fmu, 2)
    service.start_workers(cfg, hopf_fmu, 2)   # again (reproduce, then its trace): nothing more
    assert asked == [2, 2] and [fn for fn, _ in submitted] == [service._warm_worker] * 2
    assert all(a[0] is cfg and a[1] == str(hopf_fmu) for _, a in submitted)


def test_a_boolean_record_reads_its_value_while_it_is_true(tyre_fmu):
    """The record's Booleans are read apart from its Reals: checked at a moment of full sliding (the
    flag is 1), where a Boolean left out of the reading would show as 0."""
    cfg = RigConfig.from_toml(TYRE_RIG)
    rig = Rig(cfg, str(tyre_fmu), str(extract_cached(tyre_fmu)))
    try:
        rig.cold_start(1.3, {"Omega0": 18.0})   # the seed's large kick: full sliding within the first swings
        for _ in range(2000):
            rig.step(0.0)
            if rig.fmu.get("full_sliding"):
                break
        assert rig.fmu.get("full_sliding")
        got = dict(zip(rig.record_names, rig.record()))
        assert got["full_sliding"] == 1.0
        assert got["F_tyre"] == float(rig.fmu.get("F_tyre"))
    finally:
        rig.close()


# ---- seed 9's survivors (each checked by applying the mutant by hand: the test fails) ---------------
def test_the_line_is_orthogonal_to_the_parabolas_tangent_at_the_predicted_point_for_any_step():
    """On a circle (scaled coordinates, equal arcs) the line through the prediction is orthogonal to
    the tangent of the parabola through the three points at the step's arclength, for a short step
    (a retried one) as for a whole one; the parabola here is numpy's fit of each coordinate against
    arclength, an independent path to the same curve."""
    import numpy as np
    from cbc_master.continuation import _line_problem

    kappa = 0.3
    th = [0.0, 0.1 * kappa, 0.2 * kappa]
    hist = _pts([(math.sin(t) / kappa, (1 - math.cos(t)) / kappa) for t in th])
    q = np.array([(p.parameter, p.A1_target) for p in hist])
    s = np.array([-np.linalg.norm(q[1] - q[0]) - np.linalg.norm(q[2] - q[1]), -np.linalg.norm(q[2] - q[1]), 0.0])
    fits = [np.polyfit(s, q[:, j], 2) for j in range(2)]
    for ds in (0.25, 0.5, 1.0):
        prob = _line_problem(hist, ds, 1.0, 1.0, None, 0, 0.1, 0.05)
        tangent = np.array([np.polyval(np.polyder(f), ds) for f in fits])
        assert (prob.parameter, prob.A1) == pytest.approx(tuple(np.polyval(f, ds) for f in fits), rel=1e-9)
        d = np.array(prob.direction)
        assert abs(float(d @ tangent)) < 1e-9 * np.linalg.norm(d) * np.linalg.norm(tangent), ds
        assert np.linalg.norm(d) == pytest.approx(1.0)


def test_a_kick_past_the_fold_ends_only_its_own_chain(hopf_fmu):
    """Sweep kicks are extra chains: one placed past the fold (mu = -1.2; the example plant's fold
    is at -0.99916 by shooting) finds no cycle and says so, and the sweep keeps the other chains'
    points and fold bracket; only the first chain's failure (the sweep's own kick) fails the sweep."""
    import hopf_reference
    from cbc_master.continuation import open_loop_sweep
    from cbc_master.service import EvaluationService

    service = EvaluationService(RigConfig.from_toml(HOPF_RIG), hopf_fmu, None)
    said = []
    try:
        res = open_loop_sweep(service, -0.5, 0.05, -1.3, -0.45, 0.05, kicks=(-1.2,), progress=said.append)
    finally:
        service.close()
    assert res.failure is None
    assert "open loop: no stable cycle at mu=-1.2 from the kick: A1=" in "\n".join(said)
    (alive, gone), = res.lost_between
    assert gone < hopf_reference.fold() < alive
    assert min(p.parameter for p in res.points) == alive and max(p.parameter for p in res.points) == pytest.approx(-0.45)


def test_the_regression_orbit_is_interpolated_at_the_roots_own_weight():
    from test_correctors_fake import NoisyService, problem
    from cbc_master.correctors import RegressionCorrector
    import numpy as np

    for seed in range(5):
        sol = RegressionCorrector(uncertainty_target=1e-9).solve(NoisyService(rng=np.random.default_rng(seed)),
                                                                 problem("parameter", 1.31))
        (xa, _), (xb, _), w = sol.bracket
        assert w == pytest.approx((sol.value - xa) / (xb - xa), rel=1e-12)


def test_the_bifurcation_plot_marks_the_open_loop_fold(hopf_fmu, tmp_path, monkeypatch):
    import cbc_master.run
    from test_cbc_master import small_rig

    text = small_rig(tmp_path, hopf_fmu).read_text().replace("down_to = -0.6", "down_to = -1.2")
    rig = tmp_path / "fold.toml"
    rig.write_text(text)
    seen = {}
    def plot(points, path, *a, marks, **kw):
        seen.update(marks)
        Path(path).write_bytes(b"")  # a plot is a file the run then renames into place

    monkeypatch.setattr(cbc_master.run, "bifurcation_plot", plot)
    meta = cbc_master.run.run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "o", progress=lambda m: None)
    (alive, _), = meta["fold_bracket_open_loop"]
    assert seen == {"fold (open loop)": alive}


class _FakeSweepService:
    def __init__(self, workers: int):
        self.pool_workers = workers


def test_the_sweep_runs_beside_the_trace_only_with_a_pool_and_leaves_it_a_worker(monkeypatch):
    """With a pool (2 workers) the sweep runs in a thread, with capacity 1 while the trace runs and 2
    once the trace waits for it; serially it has run before the constructor returns."""
    import threading

    import cbc_master.run

    go, capacities = threading.Event(), []

    def fake_sweep(service, journal, progress, capacity=None):
        if capacity is not None:
            capacities.append(capacity())
            go.wait(5)
            capacities.append(capacity())
        return ("points", "lost", None, "cost")

    monkeypatch.setattr(cbc_master.run, "run_sweep", fake_sweep)
    serial = cbc_master.run._SweepBeside(_FakeSweepService(1), None, print)
    assert serial.finished == ("points", "lost", None, "cost") and serial._thread is None
    beside = cbc_master.run._SweepBeside(_FakeSweepService(2), None, print)
    try:
        assert beside.finished is None  # still running
        deadline = time.time() + 5
        while not capacities and time.time() < deadline:
            time.sleep(0.01)
        assert capacities == [1]  # one worker kept for the trace
        threading.Timer(0.2, go.set).start()
        assert beside.result() == ("points", "lost", None, "cost") and capacities == [1, 2]
        assert beside.finished == beside.result()
    finally:
        go.set()
        beside.close()
