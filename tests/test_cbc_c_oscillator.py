"""The master on a plain-C plant it was not written for, traced with the shipped rig file and default
settings: states given the FMI way (outputs with initial="exact"), bifurcation parameter tunable in one
build and fixed in the other. Known answer: shooting (tests/c_oscillator_reference.py)."""
import json

import c_oscillator_reference as ref
import pytest

from cbc_master.fmu import PlantFMU
from cbc_master.rig import RigConfig, check_rig
from cbc_master.run import run_trace

from conftest import C_EXAMPLE, spread

RIG = C_EXAMPLE / "c_oscillator.rig.toml"
TOL = 0.005  # the acceptance: branches and fold within 0.5 % of shooting

@pytest.fixture(scope="module", params=["tunable", "fixed", "fixed-no-snapshots"])
def traced(request, c_oscillator_fmus, tmp_path_factory):
    """Each build traced (its name, branch.json, progress lines). The fixed build
    without state snapshots cannot restore an anchor: each evaluation starts a new instance near its
    target orbit, and must still give the same branches."""
    fmu = (c_oscillator_fmus[request.param] if request.param in c_oscillator_fmus
           else request.getfixturevalue("c_oscillator_fixed_without_snapshots"))
    cfg = RigConfig.from_toml(RIG)
    plant = PlantFMU(fmu)
    assert check_rig(cfg, plant) == []
    assert plant.capabilities.can_get_set_state == (request.param != "fixed-no-snapshots")
    out = tmp_path_factory.mktemp(f"cosc-{request.param}")
    said = []
    run_trace(cfg, fmu, out, progress=said.append)
    return request.param, json.loads((out / "branch.json").read_text()), said


def test_the_parameter_path_is_the_one_the_fmu_allows(traced):
    variant, doc, said = traced
    kind = variant.split("-")[0]  # how the parameter moves: 'tunable' or 'fixed'
    meta = doc["meta"]
    assert meta["corrector"] == "bracket"  # the default: unbiased
    assert meta["parameter_path"].startswith(kind)
    assert (meta["restarts"] > 0) == (kind == "fixed")
    # a fixed parameter's run says how many instances it made; a tunable one has nothing to say
    fixed = [m for m in said if m.startswith("fixed parameter: ")]
    assert fixed == ([f"fixed parameter: {meta['restarts']} new FMU instances"] if kind == "fixed" else [])


def test_stable_branch_matches_shooting(traced):
    _, doc, _ = traced
    stable = [p for p in doc["points"] if p["branch"] == "stable-openloop"]
    assert len(stable) >= 10
    for p in spread(stable, 6):
        A1, omega = ref.cycle(p["parameter"], "stable")
        assert p["A1"] == pytest.approx(A1, rel=TOL)
        assert p["omega"] == pytest.approx(omega, rel=TOL)


def test_unstable_branch_and_fold_match_shooting(traced):
    _, doc, _ = traced
    cbc = sorted((p for p in doc["points"] if p["branch"] == "cbc"), key=lambda p: p["seq"])
    i_fold = min(range(len(cbc)), key=lambda i: cbc[i]["parameter"])
    unstable = cbc[: i_fold]  # from the Hopf end up to (not including) the fold point
    assert len(unstable) >= 8 and min(p["A1"] for p in unstable) < 0.2 * ref.fold()[1]
    for p in spread(unstable, 8):
        assert p["A1"] == pytest.approx(ref.cycle(p["parameter"], "unstable")[0], rel=TOL)
    assert any(p["stability"] == "unstable" for p in unstable)
    eps_fold, A_fold = ref.fold()
    assert cbc[i_fold]["parameter"] == pytest.approx(eps_fold, rel=TOL)
    assert cbc[i_fold]["A1"] == pytest.approx(A_fold, rel=0.05)  # flat in A1 at a fold: a loose check
    for p in spread(cbc[i_fold + 1:], 3):  # past the fold: the stable branch
        assert p["A1"] == pytest.approx(ref.cycle(p["parameter"], "stable")[0], rel=TOL)
    (alive, gone), = doc["meta"]["fold_bracket_open_loop"]
    # bisected from a snapshot of the last live state, or without snapshots from fresh starts on its orbit
    assert gone < eps_fold < alive and alive - gone <= TOL * abs(eps_fold) * 2
