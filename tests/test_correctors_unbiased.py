"""Issue 6 on the known-answer plant: unbiased correctors against shooting, and the seed's bias."""
import hopf_reference as ref
import pytest
from conftest import EXAMPLE

from cbc_master.continuation import enter_unstable_branch, open_loop_sweep, trace
from cbc_master.correctors import make_corrector
from cbc_master.journal import Journal
from cbc_master.rig import RigConfig
from cbc_master.service import EvaluationService


@pytest.fixture(scope="module")
def service(hopf_fmu, tmp_path_factory):
    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    s = EvaluationService(cfg, hopf_fmu, Journal(tmp_path_factory.mktemp("j") / "journal.jsonl"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def stable_start(service):
    return open_loop_sweep(service, -0.5, 0.1, -0.5, -0.5, 0.05).points[0]


def run_up(service, stable_start, name, arclength, n, step=0.08):
    corr = make_corrector(name)
    c = service.cfg.continuation
    p0 = enter_unstable_branch(service, stable_start, 0.1, c.dA, c.anchor_time, corr)
    new, _ = trace(service, [p0], +1, step, 0.08, 1.4, c.dV, c.anchor_time, corr, max_points=n,
                   arclength=arclength)
    return [p0, *new]


def rel_error_unstable(p):
    cycles = ref.cycles(p.parameter)
    return abs(p.A1 / cycles[0][0] - 1) if len(cycles) == 2 else float("inf")


@pytest.fixture(scope="module")
def harmonic_branch(service, stable_start):
    return run_up(service, stable_start, "harmonic", True, 16)


def test_harmonic_target_finds_unstable_orbits_within_1_percent_up_to_the_fold(harmonic_branch):
    mu_fold = ref.fold()
    unstable = [p for p in harmonic_branch if len(ref.cycles(p.parameter)) == 2
                and p.A1 < ref.cycles(p.parameter)[0][0] * 1.05]
    assert len(unstable) >= 4
    for p in unstable:
        assert rel_error_unstable(p) < 0.01
    # ... including orbits within 2 % of the fold parameter
    assert any(abs(p.parameter / mu_fold - 1) < 0.02 for p in unstable)


def test_harmonic_branch_passes_the_fold_onto_the_stable_branch(harmonic_branch):
    mu_fold = ref.fold()
    mus = [p.parameter for p in harmonic_branch]
    i = mus.index(min(mus))
    assert abs(mus[i] / mu_fold - 1) < 0.01            # the fold, within 1 %
    beyond = harmonic_branch[i + 1:]
    assert len(beyond) >= 2
    for p in beyond:                                    # on the stable branch, within 1 %
        assert p.A1 == pytest.approx(ref.cycles(p.parameter)[-1][0], rel=0.01)
    assert all(p.corrector == "harmonic-target" for p in harmonic_branch)


def test_seed_corrector_is_visibly_biased_near_the_fold(service, stable_start):
    pts = run_up(service, stable_start, "seed", False, 4)
    near = [p for p in pts if -0.99 < p.parameter < -0.9 and len(ref.cycles(p.parameter)) == 2]
    assert near and max(rel_error_unstable(p) for p in near) > 0.015


def test_release_bisection_finds_unstable_orbits_within_1_percent_near_the_fold(service, stable_start):
    pts = run_up(service, stable_start, "release-bisection", False, 6, step=0.06)
    assert all(p.corrector == "release-bisection" for p in pts)
    unstable = [p for p in pts if len(ref.cycles(p.parameter)) == 2]
    assert len(unstable) >= 4
    for p in unstable:
        assert rel_error_unstable(p) < 0.01
        assert p.stability == "unstable"
    mu_fold = ref.fold()
    assert any(abs(p.parameter / mu_fold - 1) < 0.02 for p in unstable)  # close to the fold, still < 1 %


def test_release_rate_fit_corrector_locates_unstable_orbits(service, stable_start):
    """The rate-fit variant of the release test, measured: within 2.5 % here (less accurate)."""
    pts = run_up(service, stable_start, "release-harmonic", False, 3)
    assert all(p.corrector == "release-test" for p in pts)
    for p in pts:
        assert rel_error_unstable(p) < 0.025
        assert p.stability == "unstable"
