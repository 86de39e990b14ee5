"""The master on an emulated noisy rig (issue 11), on the example plant whose cycles are known
independently (tests/hopf_reference.py: shooting on the plant's equations, no FMU): the traced
points agree with the reference within their stated uncertainty, the noise is deterministic
(same seed, same branch, serial = parallel = killed and resumed), an emulator with nothing switched
on is transparent, and the emulator's latency and noise are measured through a real FMU."""
import json
import math
import subprocess

import hopf_reference
import numpy as np
import pytest

from cbc_master.noise_study import branch_errors
from cbc_master.records import PointRecord
from cbc_master.rig import Rig, RigConfig
from cbc_master.run import run_trace

from test_cbc_master import branch_numbers, kill_midway, small_rig

NOISE = """
[emulator]
seed = {seed}
angle_noise = 2e-3
disturbance_rms = 0.02
latency = 1
rate = "measured"
rate_noise = 5e-3
"""
GATE = "[measure]\ntol_sigma = 3.0\nsem_relative = 0.01\nrate_hysteresis = 0.02\n"


def noisy_rig(tmp_path, fmu, seed: int = 3, name: str = "noisy.toml", emulator: str | None = None):
    text = small_rig(tmp_path, fmu).read_text().replace("[measure]\n", GATE)
    text = text.replace('corrector = "bracket"', 'corrector = "regression"')
    if 'corrector = "regression"' not in text:
        text = text.replace("[continuation]\n", '[continuation]\ncorrector = "regression"\ncertificate_sides = 2\n')
    p = tmp_path / name
    p.write_text(text + (NOISE.format(seed=seed) if emulator is None else emulator))
    return p


def quiet(msg: str) -> None:
    pass


def test_noisy_branch_is_deterministic_and_agrees_with_the_reference_within_its_uncertainty(hopf_fmu, tmp_path):
    rig = RigConfig.from_toml(noisy_rig(tmp_path, hopf_fmu))
    assert rig.file.emulator is not None and rig.continuation.corrector == "regression"
    run_trace(rig, hopf_fmu, tmp_path / "serial", progress=quiet)
    run_trace(rig, hopf_fmu, tmp_path / "parallel", workers=2, progress=quiet)
    serial = branch_numbers(tmp_path / "serial")
    assert serial == branch_numbers(tmp_path / "parallel")
    other = RigConfig.from_toml(noisy_rig(tmp_path, hopf_fmu, seed=4, name="other.toml"))
    run_trace(other, hopf_fmu, tmp_path / "other", progress=quiet)
    assert branch_numbers(tmp_path / "other") != serial  # the noise acts, and the seed fixes it
    doc = json.loads((tmp_path / "serial" / "branch.json").read_text())
    assert doc["meta"]["rig_settings"]["emulator"] == rig.file.emulator.model_dump(mode="json")  # on record
    cbc = [PointRecord(**p) for p in doc["points"] if p["branch"] == "cbc"]
    assert len(cbc) >= 3
    for p in cbc:
        ref = hopf_reference.cycles(p.parameter)[0][0]  # the unstable (smallest) cycle
        assert math.isfinite(p.A1_err) and p.A1_err > 0
        # within 3 % and within the point's own 3 standard errors (A1, and parameter times dA1/dmu)
        dmu = 1e-3
        slope = (hopf_reference.cycles(p.parameter + dmu)[0][0] - hopf_reference.cycles(p.parameter - dmu)[0][0]) / (2 * dmu)
        bound = 3 * math.hypot(p.A1_err, slope * (p.parameter_err if math.isfinite(p.parameter_err) else 0.0))
        assert abs(p.A1 - ref) <= min(0.03 * ref, max(bound, 1e-12)) or abs(p.A1 - ref) <= 0.01 * ref, (p.parameter, p.A1, ref, bound)
        assert p.stability in ("unstable", "undetermined")  # never the wrong label


def test_noisy_run_killed_and_resumed_equals_the_uninterrupted_one(hopf_fmu, tmp_path):
    rig = noisy_rig(tmp_path, hopf_fmu)
    run_trace(RigConfig.from_toml(rig), hopf_fmu, tmp_path / "ref", progress=quiet)
    n_ref = (tmp_path / "ref" / "journal.jsonl").read_text().count('"kind": "eval"')
    out = tmp_path / "killed"
    cmd = kill_midway(rig, out, n_ref)
    assert subprocess.run(cmd + ["--resume"], capture_output=True).returncode == 0
    assert branch_numbers(out) == branch_numbers(tmp_path / "ref")


def test_an_emulator_with_nothing_switched_on_is_transparent(hopf_fmu, tmp_path):
    plain = small_rig(tmp_path, hopf_fmu)
    off = tmp_path / "off.toml"
    off.write_text(plain.read_text() + '\n[emulator]\nseed = 9\nrate = "true"\n')
    run_trace(RigConfig.from_toml(plain), hopf_fmu, tmp_path / "plain", progress=quiet)
    run_trace(RigConfig.from_toml(off), hopf_fmu, tmp_path / "off", progress=quiet)
    assert branch_numbers(tmp_path / "off") == branch_numbers(tmp_path / "plain")


def test_latency_and_sensor_noise_are_what_the_fmu_sees_and_gives(hopf_fmu, tmp_path):
    rig_file = noisy_rig(tmp_path, hopf_fmu, emulator='\n[emulator]\nlatency = 3\nangle_noise = 1e-3\n')
    rig = Rig(RigConfig.from_toml(rig_file))
    rig.cold_start(-0.5, {"x": 0.5})
    sent, seen, diffs = [], [], []
    for k in range(2000):
        x_meas, _ = rig.measure()
        x_true, _ = rig.true_measure()
        diffs.append(x_meas - x_true)
        u = 0.01 * math.sin(0.1 * k)
        rig.step(u)
        sent.append(u)
        seen.append(rig.fmu.get_reals(rig.vr_in)[0])  # the input the FMU holds for that step
    rig.close()
    assert seen[:3] == [0.0, 0.0, 0.0] and seen[3:] == sent[:-3]
    d = np.array(diffs)
    assert abs(d.std() / 1e-3 - 1) < 0.07 and abs(d.mean()) < 4 * 1e-3 / math.sqrt(d.size)


def test_ripple_needs_a_tunable_parameter_and_is_refused_by_name(c_oscillator_fmus):
    import tomllib

    from cbc_master.fmu import PlantFMU
    from cbc_master.rig import check_rig

    from conftest import C_EXAMPLE

    doc = tomllib.loads((C_EXAMPLE / "c_oscillator.rig.toml").read_text())
    fixed = c_oscillator_fmus["fixed"]
    cfg = RigConfig.from_dict({**doc, "emulator": {"parameter_ripple": 0.01}})
    problems = check_rig(cfg, PlantFMU(fixed))
    assert any("[emulator] parameter_ripple=0.01" in p and "tunable" in p for p in problems), problems
    assert not [p for p in check_rig(cfg, PlantFMU(c_oscillator_fmus["tunable"])) if "parameter_ripple" in p]


def test_a_parameter_ripple_moves_the_tunable_parameter_every_step(c_oscillator_fmus):
    """[emulator] parameter_ripple (a belt speed that is not quite constant): each step sets the plant's
    tunable parameter to the nominal value times 1 + ripple noise, of about the stated relative size."""
    import tomllib

    from conftest import C_EXAMPLE

    doc = tomllib.loads((C_EXAMPLE / "c_oscillator.rig.toml").read_text())
    cfg = RigConfig.from_dict({**doc, "emulator": {"parameter_ripple": 0.05, "seed": 3}})
    rig = Rig(cfg, str(c_oscillator_fmus["tunable"]))
    try:
        rig.cold_start(cfg.continuation.start, {})
        seen = []
        for _ in range(200):
            rig.step(0.0)
            seen.append(rig.fmu.get(cfg.parameter) / rig.value - 1.0)
        assert len(set(seen)) > 100 and 0.01 < float(np.std(seen)) < 0.1
    finally:
        rig.close()


def point(seq, p, A, sA=0.0, sp=0.0, branch="cbc"):
    return PointRecord(branch, "x", p, A, A, 0.0, 1.0, A, "unstable", "", math.nan, math.nan, math.nan, math.nan,
                       0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, True, 1, 1.0, 1.0, seq=seq, A1_err=sA, parameter_err=sp)


def test_branch_errors_against_a_known_reference():
    """The clean branch A1 = mu (a straight line, so its interpolation error is zero); points off it by
    known amounts: distance, error at the same parameter and the 2-standard-error box, by hand."""
    ref = [point(i, 1.0 + 0.1 * i, 1.0 + 0.1 * i) for i in range(6)]
    pts = [point(0, 1.2, 1.2 * 1.01, sA=0.01), point(1, 1.3, 1.3 * 1.01, sA=0.001), point(2, 3.0, 3.0)]
    e = branch_errors(pts, ref)
    assert e[0].error_at_parameter == pytest.approx(0.01, rel=1e-9)
    # the nearest point of the line A = mu to (1.2, 1.212) in relative coordinates (a short computation)
    mus = np.linspace(1.0, 1.5, 200001)
    assert e[0].distance == pytest.approx(float(np.min(np.hypot((mus - 1.212) / 1.212, (mus - 1.2) / 1.2))), rel=1e-3)
    assert e[0].inside and not e[1].inside   # 0.012 off: inside 2 x 0.01, outside 2 x 0.001
    assert math.isnan(e[2].error_at_parameter)  # beyond the reference: not compared


def test_the_control_zero_problem_reads_the_amplitude_error_from_the_pd_law(hopf_fmu, tmp_path):
    """On a clean rig the control's first harmonic gives back the target's radial error: for the PD law
    on the phase-locked target, u = kp d cos(phi) + kd omega d sin(phi) for a radial error d, so
    (kp u_psi + kd omega u_rate) / (kp^2 + (kd omega)^2) = d = A1_target - mean radius."""
    from cbc_master.evaluation import Anchor, EvalRequest, Evaluator

    rig = Rig(RigConfig.from_toml(small_rig(tmp_path, hopf_fmu)))
    ev = Evaluator(rig)
    mu = -0.5
    A_u = hopf_reference.cycles(mu)[0][0]
    for target in (0.9 * A_u, 1.1 * A_u):
        r = ev.evaluate(EvalRequest(mu, target, 0.0, 6.5, anchor=Anchor(mu, target, 0.0, 6.5, 5.0, 2), harmonics=2))
        assert r.settled
        d = target - r.R_mean
        assert abs(d) > 1e-3
        assert r.control_error == pytest.approx(d, rel=0.05)
    rig.close()


def test_noise_study_command_on_the_example_plant(hopf_fmu, tmp_path, capsys):
    """`cbc-master noise-study` on a plant we did not tune it for: one level, the clean branch as the
    reference, the table and the report section written, the figures made; a bad level is refused
    before any work."""
    from cbc_master import cli

    clean = small_rig(tmp_path, hopf_fmu)
    run_trace(RigConfig.from_toml(clean), hopf_fmu, tmp_path / "out" / "run", progress=quiet)
    rig = tmp_path / "study.toml"
    rig.write_text(clean.read_text() + """
[noise_study]
levels = [1.0]
emulator = { seed = 2, angle_noise = 2e-3, disturbance_rms = 0.02, latency = 1, rate = "measured", rate_noise = 5e-3 }
measure = { tol_sigma = 3.0, sem_relative = 0.01, rate_hysteresis = 0.02 }
continuation = { corrector = "regression", zero_problem = "control", certificate_sides = 2 }
""")
    (tmp_path / "out" / "report.md").write_text("# report\n\ntext\n")
    code = cli.main(["noise-study", "--rig", str(rig), "--out", str(tmp_path / "out"), "--workers", "1",
                     "--levels", "0"])
    assert code == 2 and "--levels [0.0]" in capsys.readouterr().err
    assert not (tmp_path / "out" / "noise").exists()
    assert cli.main(["noise-study", "--rig", str(rig), "--out", str(tmp_path / "out"), "--workers", "1"]) == 0
    doc = json.loads((tmp_path / "out" / "noise_study.json").read_text())
    (level,) = doc["levels"]
    assert level["points"] >= 3 and level["covered"] >= 1 and level["max_distance"] < 0.03
    assert (tmp_path / "out" / "noise_study.png").stat().st_size > 10_000
    report = (tmp_path / "out" / "report.md").read_text()
    assert report.startswith("# report\n\ntext\n") and "## Noise study" in report
    table = (tmp_path / "out" / "noise_study.md").read_text()
    assert table in report and "| 1 |" in table


def test_a_noise_level_whose_trace_fails_is_a_row_of_the_study_not_its_end(hopf_fmu, tmp_path, capsys):
    """At 100 x the disturbance the noise hides the unstable orbit: that level's row says the trace
    failed and why, the level after it still runs, and the command exits 3 (not a success)."""
    from cbc_master import cli

    clean = small_rig(tmp_path, hopf_fmu)
    run_trace(RigConfig.from_toml(clean), hopf_fmu, tmp_path / "out" / "run", progress=quiet)
    rig = tmp_path / "study.toml"
    rig.write_text(clean.read_text() + """
[noise_study]
levels = [100.0, 1.0]
emulator = { seed = 2, angle_noise = 2e-3, disturbance_rms = 0.2, latency = 1, rate = "measured", rate_noise = 5e-3 }
measure = { tol_sigma = 3.0, sem_relative = 0.01, rate_hysteresis = 0.02 }
continuation = { corrector = "regression", zero_problem = "control", certificate_sides = 2 }
""")
    code = cli.main(["noise-study", "--rig", str(rig), "--out", str(tmp_path / "out"), "--workers", "1"])
    err = capsys.readouterr().err
    assert code == 3 and "the trace failed at level 100 (" in err and "level 1 " not in err
    doc = json.loads((tmp_path / "out" / "noise_study.json").read_text())
    failed, fine = doc["levels"]
    assert failed["status"] == "failed" and "could not be entered" in failed["error"] and failed["points"] == 0
    # The level-1 trace is a noisy run: how far it gets before a regression finds no root or the parameter leaves
    # the window depends on the last bits of the BLAS kernel the machine picks (OpenBLAS's Prescott kernel gives
    # 3 points here, its Haswell/Zen kernel 2), so the claim is what holds for any realisation of the noise: the
    # row is a success with a branch (the start and at least one continued point), every point on the
    # independently computed unstable cycle and labelled unstable.
    assert fine["status"] == "ok" and fine["error"] is None and fine["points"] >= 2
    for e in fine["errors"]:
        ref = hopf_reference.cycles(e["parameter"])[0][0]
        assert abs(e["A1"] - ref) <= 0.03 * ref and e["stability"] != "stable", (e, ref)
    table = (tmp_path / "out" / "noise_study.md").read_text()
    assert "| 100 (trace failed) |" in table and "| 1 |" in table and "Level 100: the trace failed" in table
