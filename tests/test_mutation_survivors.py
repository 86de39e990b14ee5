"""Tests written against the survivors of the mutation run (benchmarks/mutation.py, issue 14).

Each checks real behaviour: the example plant's orbits against an independent shooting
computation (tests/hopf_reference.py), closed forms on a fake service, or an exact contract stated
in the code's docstrings (exit codes, truth tables, what a failed evaluation carries). No expected
number here was copied from the code's own output.
"""
import json
import math
import zipfile
from pathlib import Path

import hopf_reference
import numpy as np
import pytest
from scipy.optimize import brentq

from cbc_master import cli
from cbc_master.correctors import Problem, ReleaseBisectionCorrector, SeedSurrogateCorrector, poly_root
from cbc_master.evaluation import EvalResult
from cbc_master.records import (growth_rate, make_point, net_growth_rate, read_branch,
                                stability_from_certificate, write_branch)
from cbc_master.rig import RigConfig, RigError
from cbc_master.run import run_trace

from test_cbc_master import branch_numbers, small_rig
from test_correctors_fake import A_STAR, P_STAR, FakeService


# ---- the command line, in-process: exit codes and named errors --------------------------------
def run_cli(capsys, *args) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_check_accepts_the_example_rig_and_names_what_is_wrong_with_a_bad_fmu_path(hopf_fmu, tmp_path, capsys):
    rig = small_rig(tmp_path, hopf_fmu)
    code, out, err = run_cli(capsys, "check", "--rig", rig)
    assert code == 0 and "fits" in out and str(hopf_fmu) in out and err == ""
    bad_rig = tmp_path / "bad.toml"
    bad_rig.write_text(rig.read_text().replace('angle = "x"', 'angle = "nope"', 1))
    code, out, err = run_cli(capsys, "check", "--rig", bad_rig)
    assert code == 2 and "angle 'nope': unknown variable" in err and out == ""
    (tmp_path / "text.fmu").write_text("not a zip")
    with zipfile.ZipFile(tmp_path / "empty.fmu", "w") as z:
        z.writestr("other.txt", "x")
    cases = {tmp_path / "missing.fmu": "not found", tmp_path: "is a folder, expected an .fmu file",
             tmp_path / "text.fmu": "not a zip archive (an FMU is one)",
             tmp_path / "empty.fmu": "has no modelDescription.xml"}
    for fmu, why in cases.items():
        code, out, err = run_cli(capsys, "check", "--rig", rig, "--fmu", fmu)
        assert code == 2 and err.startswith("error: ") and err.endswith(f"FMU {fmu}: {why}\n"), (fmu, err)
        assert out == ""
    no_fmu = tmp_path / "no_fmu.toml"
    no_fmu.write_text("\n".join(l for l in rig.read_text().splitlines() if not l.startswith("path = ")))
    code, out, err = run_cli(capsys, "check", "--rig", no_fmu)
    assert code == 2 and err.endswith("no FMU given: pass --fmu or set [fmu] path in the rig file\n"), err


def test_trace_hands_its_options_to_run_trace_and_reports_the_cost(hopf_fmu, monkeypatch, tmp_path, capsys):
    import shutil

    import cbc_master.run

    seen = {}

    def fake_run_trace(cfg, fmu, out, **kw):
        seen.update(kw, fmu=fmu, out=out, cfg=cfg)
        return {"evaluations": 17, "sim_time": 123.4, "wall_time": 5.6}

    monkeypatch.setattr(cbc_master.run, "run_trace", fake_run_trace)
    rig = small_rig(tmp_path, shutil.copy(hopf_fmu, tmp_path / "HopfOscillator.fmu"))  # checked before run_trace
    code, out, err = run_cli(capsys, "trace", "--rig", rig, "--out", tmp_path / "o", "--corrector", "seed",
                             "--workers", "3", "--resume", "--scheduler", "tcp://127.0.0.1:1")
    assert code == 0 and err == ""
    assert "17 plant evaluations" in out and "123 s simulated" in out and str(tmp_path / "o") in out
    assert type(seen["corrector"]).__name__ == "SeedSurrogateCorrector"
    assert (seen["resume"], seen["overwrite"], seen["workers"]) == (True, False, 3)
    assert seen["scheduler"] == "tcp://127.0.0.1:1"
    assert str(seen["out"]) == str(tmp_path / "o") and Path(seen["fmu"]) == tmp_path / "HopfOscillator.fmu"
    code, out, err = run_cli(capsys, "trace", "--rig", rig, "--out", tmp_path / "o")
    assert code == 0 and seen["corrector"] is None  # the rig file's corrector (run_trace picks it)


def test_cli_defaults(monkeypatch):
    seen = {}
    monkeypatch.setattr(cli, "_trace", lambda args: seen.setdefault("trace", vars(args)) and 0)
    monkeypatch.setattr(cli, "_reproduce", lambda args: seen.setdefault("reproduce", vars(args)) and 0)
    cli.main(["trace", "--rig", "r.toml", "--out", "o"])
    cli.main(["reproduce"])
    t, r = seen["trace"], seen["reproduce"]
    assert (t["workers"], t["resume"], t["overwrite"], t["fmu"], t["scheduler"], t["corrector"]) == \
        (1, False, False, None, None, None)
    assert (r["out"], r["workers"], r["quick"], r["resume"], r["overwrite"]) == ("results", 2, False, False, False)
    # the tyre rig file of the installed shimmy_fmu (in the checkout fmu_src/), relative to the current
    # folder when below it (so also where the package resolves to another checkout than this one)
    import importlib.util

    packaged = (Path(importlib.util.find_spec("shimmy_fmu").submodule_search_locations[0])
                / "tyre_caster.rig.toml").resolve()
    assert packaged.is_file() and (Path.cwd() / r["rig"]).resolve() == packaged
    assert Path(r["rig"]).is_absolute() == (Path.cwd().resolve() not in packaged.parents)
    for argv in ([], ["trace", "--out", "o"], ["trace", "--rig", "r.toml"], ["check"], ["trace", "--rig", "r",
                 "--out", "o", "--workers", "two"], ["trace", "--rig", "r", "--out", "o", "--corrector", "nope"]):
        with pytest.raises(SystemExit):  # a command, --rig and --out are required; workers an int; known correctors
            cli.main(argv)
    assert seen["trace"]["rig"] == "r.toml" and seen["trace"]["out"] == "o"


# ---- what a failed evaluation carries ----------------------------------------------------------
def test_a_failed_evaluation_is_never_a_measurement():
    r = EvalResult.failed("doStep failed at t=1", sim_time=2.5, wall_time=0.25)
    assert r.settled is False and r.error == "doStep failed at t=1" and r.periods == 0
    assert (r.sim_time, r.wall_time) == (2.5, 0.25) and r.records == {}
    for name in ("A1", "A0", "omega", "peak", "spread", "u_rms", "u_peak", "u_psi", "u_rate", "plant_rms"):
        assert math.isnan(getattr(r, name)), name
    back = EvalResult.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back.error == r.error and back.sim_time == 2.5 and not back.settled



def test_a_cost_difference_is_fieldwise_and_a_copy_is_independent():
    from cbc_master.service import Cost

    a, b = Cost(10, 50.0, 3.0, 4, 2), Cost(3, 20.0, 1.0, 1, 1)
    assert a - b == Cost(7, 30.0, 2.0, 3, 1)
    c = a.copy()
    c.evaluations += 1
    assert c == Cost(11, 50.0, 3.0, 4, 2) and a == Cost(10, 50.0, 3.0, 4, 2)

# ---- growth rates and the stability certificate (closed forms) ---------------------------------
def released(rate: float, n: int = 8, A0: float = 0.3, dt: float = 0.7, first: float | None = None) -> EvalResult:
    ts = [dt * i for i in range(n)]
    A = [A0 * math.exp(rate * t) for t in ts]
    if first is not None:
        A[0] = first  # the switch-off transient sits in the first period
    r = EvalResult.failed("", 0.0, 0.0)
    r.release_amplitudes, r.release_times = A, ts
    return r


def test_growth_rates_of_an_exponential_release_are_its_rate():
    for lam in (-0.8, -0.05, 0.0, 0.3):
        assert growth_rate(released(lam, first=5.0)) == pytest.approx(lam, abs=1e-9)
        assert net_growth_rate(released(lam, first=5.0)) == pytest.approx(lam, abs=1e-12)
        assert growth_rate(released(lam), skip=0) == pytest.approx(lam, abs=1e-9)
        assert net_growth_rate(released(lam), skip=0) == pytest.approx(lam, abs=1e-12)
    # NaN: no release, fewer than skip + 3 periods, or a non-positive amplitude
    assert math.isnan(growth_rate(None)) and math.isnan(net_growth_rate(None))
    assert math.isnan(growth_rate(released(0.1, n=3))) and math.isnan(net_growth_rate(released(0.1, n=3)))
    assert not math.isnan(growth_rate(released(0.1, n=4))) and not math.isnan(net_growth_rate(released(0.1, n=4)))
    bad = released(0.1)
    bad.release_amplitudes[-1] = 0.0
    assert math.isnan(growth_rate(bad)) and math.isnan(net_growth_rate(bad))
    bad = released(0.1)
    bad.release_amplitudes[1] = -1.0
    assert math.isnan(growth_rate(bad)) and math.isnan(net_growth_rate(bad))


def test_stability_certificate_truth_table():
    assert stability_from_certificate(-0.1, +0.1) == "unstable"   # departs on both sides
    assert stability_from_certificate(+0.1, -0.1) == "stable"     # returns from both sides
    assert stability_from_certificate(+0.1, +0.1) == "undetermined"
    assert stability_from_certificate(-0.1, -0.1) == "undetermined"
    assert stability_from_certificate(-0.1, math.nan) == "undetermined"
    assert stability_from_certificate(math.inf, -0.1) == "undetermined"
    assert stability_from_certificate(-0.1, 0.0) == "undetermined"
    assert stability_from_certificate(-0.1, +0.05, min_rate=0.05) == "undetermined"  # at the noise floor
    assert stability_from_certificate(-0.1, +0.06, min_rate=0.05) == "unstable"


def test_a_point_record_carries_the_measurement_its_certificate_and_relative_control():
    res = EvalResult(True, 0.5, 0.01, 6.5, 0.6, 1e-6, 0.02, 0.05, 0.01, 0.015, 0.4, {"E": 1.5}, 10.0, 0.1, 8)
    p = make_point("cbc", "secant", -0.5, 0.52, res, 7, 100.0, 1.0, below=released(-0.2), above=released(0.3),
                   delta=0.01)
    assert (p.branch, p.corrector, p.parameter, p.A1_target, p.A1, p.A0, p.omega, p.peak) == \
        ("cbc", "secant", -0.5, 0.52, 0.5, 0.01, 6.5, 0.6)
    assert p.stability == "unstable" and "release test" in p.stability_method and "0.01" in p.stability_method
    assert p.growth_below == pytest.approx(-0.2) and p.growth_above == pytest.approx(0.3)
    assert p.certificate_delta == 0.01 and p.residual == pytest.approx(0.02)
    assert p.u_rms_rel == pytest.approx(0.02 / 0.4) and p.u_peak_rel == pytest.approx(0.05 / 0.4)
    assert (p.u_rms, p.u_peak, p.plant_rms, p.u_psi, p.u_rate) == (0.02, 0.05, 0.4, 0.01, 0.015)
    assert (p.settled, p.evaluations, p.sim_time, p.wall_time, p.records) == (True, 7, 100.0, 1.0, {"E": 1.5})
    assert math.isnan(p.growth_rate)  # no release from the point itself
    given = make_point("stable-openloop", "", -0.5, math.nan, res, 1, 1.0, 1.0, stability="stable", method="sweep")
    assert (given.stability, given.stability_method) == ("stable", "sweep") and math.isnan(given.residual)
    res.plant_rms = 0.0
    assert math.isnan(make_point("cbc", "x", 0, 0.5, res, 1, 1, 1).u_rms_rel)


def test_branch_files_round_trip(tmp_path):
    res = EvalResult(True, 0.5, 0.0, 6.5, 0.6, 0.0, 0.02, 0.05, 0.01, 0.0, 0.4, {"E": 1.5}, 10.0, 0.1, 8)
    pts = [make_point("cbc", "secant", -0.5 + 0.1 * i, 0.5, res, i, 1.0, 1.0, stability="unstable")
           for i in range(3)]
    csv_path, json_path = write_branch(pts, tmp_path / "o", "b", {"status": "ok"})
    meta, back = read_branch(json_path)
    assert meta == {"status": "ok"} and [p.parameter for p in back] == [p.parameter for p in pts]
    assert repr(back[0]) == repr(pts[0])  # (repr: NaN fields compare unequal)
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 4 and "rec_E" in lines[0].split(",") and "records" not in lines[0].split(",")
    assert not list((tmp_path / "o").glob(".*.tmp"))  # atomic writes leave no temporary files
    (tmp_path / "bare.json").write_text(json.dumps({"points": []}))
    assert read_branch(tmp_path / "bare.json") == ({}, [])  # a file without meta reads as empty meta


# ---- correctors on the fake service (closed-form root) ------------------------------------------
def test_poly_root_is_the_real_root_nearest_the_centre_inside_the_interval():
    xs = np.linspace(-1.0, 1.0, 9)
    ys = (xs - 0.3) * (xs + 0.7) * (xs - 3.0)
    assert poly_root(xs, ys, 0.0, -1.0, 1.0) == pytest.approx(0.3, abs=1e-9)
    assert poly_root(xs, ys, -0.6, -1.0, 1.0) == pytest.approx(-0.7, abs=1e-9)
    assert poly_root(xs, ys, 0.0, -0.5, 0.2) is None                      # no root inside
    assert poly_root(xs[:3], ys[:3], 0.0, -1.0, 1.0) is None              # fewer points than degree + 1
    xs2 = 5.0 + 1e-3 * np.linspace(-1, 1, 7)                             # a narrow mesh far from 0
    assert poly_root(xs2, xs2 - 5.0002, 5.0, 5.0 - 1e-3, 5.0 + 1e-3, 1) == pytest.approx(5.0002, abs=1e-12)
    assert poly_root(xs, xs**2 + 1.0, 0.0, -1.0, 1.0, 2) is None          # complex roots only


def test_a_root_outside_the_first_mesh_is_found_by_widening_then_resolved_at_the_original_width():
    svc = FakeService()
    prob = Problem("parameter", P_STAR + 0.17, A_STAR, 0.05, 0.0, 6.0, None, (-10.0, 10.0))
    sol = SeedSurrogateCorrector().solve(svc, prob)
    assert sol is not None and sol.value == pytest.approx(P_STAR, abs=1e-9)
    lo, hi = map(float, sol.note.removeprefix("mesh [").removesuffix("]").split(", "))
    assert hi - lo == pytest.approx(0.1, rel=1e-5) and lo < P_STAR < hi  # the original width, around the root
    assert svc.cost.evaluations == 7 * 3 + 7                             # 0.05, 0.1, 0.2, then the polish
    # the polish's problem says it is one, so that its own solve never polishes again (recursion)
    again = prob.recentred(0.3)
    assert again.polished is True and again.at(0.3) == prob.at(0.3) and not prob.polished
    assert sol.corrector == "seed-surrogate" and sol.unsettled == 0
    assert len(sol.samples) == 28 and all(np.isfinite(y) for _, y in sol.samples)
    # on a line (pseudo-arclength) the unknown is the distance along the direction from the centre
    line = Problem("line", P_STAR + 0.17, A_STAR, 0.05, 0.0, 6.0, None, (-10.0, 10.0), direction=(1.0, 0.0))
    sol = SeedSurrogateCorrector().solve(FakeService(), line)
    assert sol is not None and sol.value == pytest.approx(-0.17, abs=1e-9)

    # the same for the target amplitude as the unknown (the recentred problem moves its target)
    amp = Problem("amplitude", P_STAR, A_STAR + 0.17, 0.05, 0.0, 6.0, None, (-10.0, 10.0))
    sol = SeedSurrogateCorrector().solve(FakeService(), amp)
    assert sol is not None and sol.value == pytest.approx(A_STAR, abs=1e-9)
    lo, hi = map(float, sol.note.removeprefix("mesh [").removesuffix("]").split(", "))
    assert hi - lo == pytest.approx(0.1, rel=1e-5) and lo < A_STAR < hi
    # a line's bounds move with its recentred origin: the polish mesh is clipped at the same place
    line_b = Problem("line", P_STAR + 0.17, A_STAR, 0.05, 0.0, 6.0, None, (-0.2, 10.0), direction=(1.0, 0.0))
    sol = SeedSurrogateCorrector().solve(FakeService(), line_b)
    assert sol is not None and sol.value == pytest.approx(-0.17, abs=1e-9)
    lo, hi = map(float, sol.note.removeprefix("mesh [").removesuffix("]").split(", "))
    assert lo == pytest.approx(-0.2 + 0.17, abs=1e-6) and hi == pytest.approx(0.05, abs=1e-6)  # (relative to it)

    # a mesh clipped at one bound still widens towards the other (seed 11: `lo <= lo_b or hi >= hi_b`
    # stopped as soon as either side reached its bound, and the root above was never found)
    clipped = Problem("parameter", P_STAR - 0.17, A_STAR, 0.05, 0.0, 6.0, None, (P_STAR - 0.2, 10.0))
    svc = FakeService()
    sol = SeedSurrogateCorrector().solve(svc, clipped)
    assert sol is not None and sol.value == pytest.approx(P_STAR, abs=1e-9)
    first = [r.parameter for r in svc.seen[:7]]
    assert min(first) == pytest.approx(P_STAR - 0.2) and max(first) == pytest.approx(P_STAR - 0.12)
    # and one spanning both bounds is not widened again: 7 evaluations, then None
    svc = FakeService()
    assert SeedSurrogateCorrector().solve(svc, Problem("parameter", P_STAR - 0.17, A_STAR, 0.05, 0.0, 6.0, None,
                                                      (P_STAR - 0.2, P_STAR - 0.13))) is None
    assert svc.cost.evaluations == 7

    # unsettled evaluations are counted, not used
    class Flaky(FakeService):
        def evaluate(self, requests):
            out = super().evaluate(requests)
            for i, r in enumerate(out):
                if i == 1:
                    r.settled = False
            return out

    svc = Flaky()
    sol = SeedSurrogateCorrector().solve(svc, prob)
    assert sol is not None and sol.value == pytest.approx(P_STAR, abs=1e-9)
    assert sol.unsettled == 4 and len(sol.samples) == svc.cost.evaluations - 4  # one per mesh
    # bounds clip the mesh; a root outside the bounds is not reported
    bounded = Problem("parameter", P_STAR + 0.17, A_STAR, 0.05, 0.0, 6.0, None, (P_STAR + 0.01, 10.0))
    assert SeedSurrogateCorrector().solve(FakeService(), bounded) is None


def test_release_bisection_widens_to_a_bracket_and_halves_it():
    svc = FakeService()
    prob = Problem("parameter", P_STAR + 0.15, A_STAR, 0.05, 0.0, 6.0, None, (-10.0, 10.0))
    c = ReleaseBisectionCorrector()
    sol = c.solve(svc, prob)
    assert sol is not None
    lo, hi = map(float, sol.note.split("[")[1].rstrip("]").split(", "))  # (printed to 6 digits)
    assert hi - lo == pytest.approx(0.4 / 2**9, abs=2e-6)  # half-width 0.2 after two widenings, 9 halvings
    assert abs(sol.value - P_STAR) <= 0.2 / 2**9 and sol.value == pytest.approx(0.5 * (lo + hi), abs=1e-6)
    assert svc.cost.evaluations == 2 * 3 + 9 and len(sol.samples) == 2 + 9
    assert [s for _, s in sol.samples[:2]] == [-1.0, 1.0]  # below the root decays, above it grows
    assert all(P_STAR - 0.05 <= x <= P_STAR + 0.35 and s == (1.0 if x > P_STAR else -1.0 if x < P_STAR else 0.0)
               for x, s in sol.samples)
    # at most max_widen = 3 doublings of the half-width: a root 0.35 away is found, one 0.7 away is not
    for c in (ReleaseBisectionCorrector(), SeedSurrogateCorrector()):
        gentle = FakeService(k=0.1, c=0.0)  # (amplitudes stay positive far from the root)
        assert c.solve(gentle, Problem("parameter", P_STAR + 0.35, A_STAR, 0.05, 0.0, 6.0, None, (-10, 10))) \
            is not None
        gentle = FakeService(k=0.1, c=0.0)
        assert c.solve(gentle, Problem("parameter", P_STAR + 0.7, A_STAR, 0.05, 0.0, 6.0, None, (-10, 10))) is None
        assert gentle.cost.evaluations == 4 * (2 if isinstance(c, ReleaseBisectionCorrector) else 7)
    assert c.solve(FakeService(), Problem("parameter", 5.0, A_STAR, 0.05, 0.0, 6.0, None, (-10, 10))) is None


# ---- FMU messages in errors ---------------------------------------------------------------------
def test_fmu_log_lines_are_routed_by_instance_and_the_last_five_quoted_in_errors():
    from cbc_master import fmu

    fmu._route_log(None, b"inst-a", 3, b"logError", b"step size too large")
    fmu._route_log(None, b"inst-a", 1, None, None)
    fmu._route_log(None, None, 2, b"cat", b"m")                # no instance name
    fmu._route_log(None, b"i\xfe", 4, b"c\xfe", b"m\xff")       # bytes that are not UTF-8 are replaced
    assert fmu._LOGS.pop("inst-a") == ["[3] logError: step size too large", "[1] : "]
    assert fmu._LOGS.pop("") == ["[2] cat: m"]
    assert fmu._LOGS.pop("i\ufffd") == ["[4] c\ufffd: m\ufffd"]
    log = [f"line {i}" for i in range(7)]
    e = fmu.FMUStepError("doStep failed", log)
    assert str(e) == "doStep failed" + "".join(f"\n  FMU log: line {i}" for i in range(2, 7))
    assert e.log == log and e.log is not log
    assert str(fmu.FMUStepError("doStep failed", [])) == "doStep failed"


def test_release_bisection_reads_the_sign_of_the_net_growth_after_the_switch_off_period():
    def res(A, settled=True):
        r = EvalResult.failed("", 0.0, 0.0)
        r.settled, r.release_amplitudes, r.release_times = settled, list(A), [0.3 * i for i in range(len(A))]
        return r

    cases = [(res([10, 1, 1.1, 1.2, 1.3]), 1.0),    # the first period is the switch-off transient: ignored
             (res([0.1, 1, 0.9, 0.8, 0.7]), -1.0),
             (res([1, 1, 0.5, 1.2]), 1.0),           # end over start, not the periods between
             (res([1, 2, 1.5, 1.8]), -1.0),
             (res([1, 1, 2, 3], settled=False), math.nan),
             (res([1, 1, 2]), math.nan),             # too short a release
             (res([1, 0, 2, 3]), math.nan), (res([1, 1, 2, 0]), math.nan)]

    class Stub:
        def evaluate(self, requests):
            assert [r.release for r in requests] == [15.0] * len(cases) and all(r.harmonics == 6 for r in requests)
            return [r for r, _ in cases]

    prob = Problem("parameter", 1.0, 0.4, 0.1, 0.0, 6.0, None, (-10.0, 10.0), harmonics=6)
    got = ReleaseBisectionCorrector()._sign(Stub(), prob, [1.0] * len(cases))
    for g, (_, want) in zip(got, cases):
        assert (math.isnan(g) and math.isnan(want)) or g == want, (got, [w for _, w in cases])
    sol = ReleaseBisectionCorrector().solve(FakeService(), Problem("parameter", 1.32, A_STAR, 0.05, 0.0, 6.0, None,
                                                                   (-10.0, 10.0)))
    assert sol.corrector == "release-bisection" and sol.unsettled == 0 and len(sol.samples) == 11


# ---- rig file messages ----------------------------------------------------------------------------
def test_an_unknown_key_without_a_close_match_lists_the_known_keys_of_its_section():
    import tomllib

    from cbc_master.rig_file import RigFile
    from conftest import ROOT

    doc = tomllib.loads((ROOT / "fmu_src" / "tyre_caster.rig.toml").read_text())
    doc["control"]["qqqq"] = 1.0
    doc["measure"]["windw"] = 4
    with pytest.raises(RigError) as e:
        RigConfig.from_dict(doc, "rig.toml")
    known = list(RigFile.model_fields["control"].annotation.model_fields)
    assert len(known) > 1 and f"rig.toml: [control] qqqq: unknown key (known: {', '.join(known)})" in e.value.problems
    assert "rig.toml: [measure] windw: unknown key (did you mean 'window'?)" in e.value.problems
    assert len(e.value.problems) == 2


# ---- the example plant against shooting (one small trace, kept last: it is the slow part) ----
def shooting(mu: float, stable: bool) -> tuple[float, float]:
    """(A1, omega) of the example plant's stable (large) or unstable (small) cycle at mu, by
    shooting: the return map's fixed point on x = 0, v > 0, bracketed between the two cycles
    (v0 = 6 lies between them for every mu in [-0.7, -0.3])."""
    lo, hi = (6.0, 11.0) if stable else (2.0, 6.0)
    v0 = brentq(hopf_reference.return_gap, lo, hi, args=(mu,), xtol=1e-7)
    return hopf_reference._first_harmonic(v0, mu)


@pytest.fixture(scope="module")
def traced(hopf_fmu, tmp_path_factory):
    """One test-sized trace of the example plant (sweep -0.6 .. -0.45, at most two CBC points each way)."""
    tmp = tmp_path_factory.mktemp("trace")
    rig = small_rig(tmp, hopf_fmu)
    meta = run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp / "out", progress=lambda m: None)
    return rig, tmp / "out", meta


def test_a_small_trace_finds_both_branches_where_shooting_puts_them(traced):
    rig, out, meta = traced
    assert meta["status"] == "ok" and meta["error"] is None
    doc = json.loads((out / "branch.json").read_text())
    assert doc["meta"]["status"] == "ok"
    pts = doc["points"]
    stable = [p for p in pts if p["branch"] == "stable-openloop"]
    cbc = [p for p in pts if p["branch"] == "cbc"]
    # the sweep visits start +- k * step inside [down_to, up_to] of the rig: -0.6 ... -0.45
    assert sorted(round(p["parameter"], 9) for p in stable) == [-0.6, -0.55, -0.5, -0.45]
    for p in stable:
        A1, omega = shooting(p["parameter"], stable=True)
        assert p["stability"] == "stable"
        assert p["A1"] == pytest.approx(A1, rel=0.01) and p["omega"] == pytest.approx(omega, rel=0.01)
    assert len(cbc) >= 2
    for p in cbc:
        A1, omega = shooting(p["parameter"], stable=False)
        assert p["stability"] == "unstable" and p["growth_above"] > 0 and p["growth_below"] > 0  # away on both sides
        assert p["A1"] == pytest.approx(A1, rel=0.01) and p["omega"] == pytest.approx(omega, rel=0.01)
        assert p["residual"] == pytest.approx(p["A1_target"] - p["A1"], abs=1e-12)
        assert p["evaluations"] >= 1 and p["sim_time"] > 0
    # the branch start is numbered 0, the descent (towards the Hopf point, mu up) < 0, the ascent > 0
    seqs = {p["seq"]: p["parameter"] for p in cbc}
    assert 0 in seqs and any(s < 0 for s in seqs) and any(s > 0 for s in seqs)
    assert all(seqs[s] > seqs[0] for s in seqs if s < 0) and all(seqs[s] < seqs[0] for s in seqs if s > 0)
    # CSV and JSON hold the same points; the JSON round-trips into records
    meta2, recs = read_branch(out / "branch.json")
    assert meta2["status"] == "ok" and [r.parameter for r in recs] == [p["parameter"] for p in pts]
    assert (out / "branch.csv").read_text().count("\n") == len(pts) + 1
    assert set(meta["stop_reasons"]) == {"down", "up"}
    assert meta["evaluations"] > 0 and meta["sim_time"] > 0 and meta["restarts"] == 0


def test_resuming_a_finished_trace_replays_it_with_the_same_numbers_and_costs(traced, tmp_path):
    import shutil

    rig, out, meta = traced
    work = tmp_path / "again"
    shutil.copytree(out, work)
    n_evals = (work / "journal.jsonl").read_text().count('"kind": "eval"')
    said = []
    again = run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, work, resume=True,
                      progress=said.append)
    assert branch_numbers(work) == branch_numbers(out)
    assert "open-loop sweep: taken from the journal" in said  # the finished sweep's journal entry, not a re-run
    for k in ("status", "evaluations", "sim_time", "restarts", "stop_reasons", "corrector"):
        assert again[k] == meta[k], k
    assert (work / "journal.jsonl").read_text().count('"kind": "eval"') == n_evals  # nothing recomputed
    assert again["replayed"] > meta["replayed"]


def test_resume_refuses_another_rig_and_names_the_difference(traced, tmp_path):
    rig, out, _ = traced
    changed = tmp_path / "changed.toml"
    changed.write_text(Path(rig).read_text().replace("A1_step = 0.08", "A1_step = 0.07"))
    with pytest.raises(RigError) as e:
        run_trace(RigConfig.from_toml(changed), RigConfig.from_toml(changed).fmu, out, resume=True,
                  progress=lambda m: None)
    text = str(e.value)
    assert "rig setting continuation.A1_step: journal 0.08, now 0.07" in text and "--overwrite" in text
    assert "plant FMU" not in text and "corrector:" not in text and text.count("rig setting ") == 1  # only it
    from cbc_master.correctors import make_corrector

    with pytest.raises(RigError) as e:
        run_trace(RigConfig.from_toml(rig), RigConfig.from_toml(rig).fmu, out, resume=True,
                  corrector=make_corrector("seed"), progress=lambda m: None)
    assert "corrector: journal 'bracket', now 'seed-surrogate'" in str(e.value) and "rig setting" not in str(e.value)


def test_trace_exit_codes(traced, hopf_fmu, tmp_path, capsys):
    rig, out, _ = traced
    last = lambda err: err.rstrip("\n").splitlines()[-1]  # noqa: E731 (the error line, after any progress)
    code, _, err = run_cli(capsys, "trace", "--rig", rig, "--out", out)     # a folder with a journal: 4
    assert code == 4 and "--resume" in err and "--overwrite" in err and last(err).startswith("error: ")
    code, _, err = run_cli(capsys, "trace", "--rig", rig, "--out", tmp_path / "x", "--resume", "--overwrite")
    assert code == 2 and "exclude each other" in err and err.startswith("error: ")  # refused: 2
    weak = tmp_path / "weak.toml"
    weak.write_text(Path(rig).read_text().replace("start = { x = 2.0 }", "start = { x = 0.01 }"))
    code, _, err = run_cli(capsys, "trace", "--rig", weak, "--out", tmp_path / "o")
    lines = err.rstrip("\n").splitlines()  # nothing found: 3, after the progress the error, then what to change
    error = [i for i, x in enumerate(lines) if x.startswith("error: ")]
    assert code == 3 and len(error) == 1 and "no stable cycle" in lines[error[0]]
    assert lines[error[0] + 1:] == [last(err)] and last(err).startswith("  what to change: ")
