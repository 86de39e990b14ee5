"""Issue 27 item 4, after the audit of a8c68fe: a diagnosis names the setting that caused a failure from
the run's own evidence, and following its advice never gives the same verdict again.

- Gains too weak are told from gains of the wrong sign by how far the held orbit moved from the free
  stable orbit towards its target (the tyre's deliberately negative kp with a tiny kd was "wrong sign",
  and flipping kd gave the same verdict).
- A dt that passes `check` but samples the period so coarsely that the open-loop gate's measures
  scatter more than its tolerances is named as dt, with a dt that works (it was "raise max_time").
- An `[openloop] alive` above the cycle the open loop settled on is named as alive.

Each test runs the command line as a user would and then applies the advice it was given.
"""
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cbc_master.continuation import _scatter_limited
from cbc_master.measure import PeriodStats, steady_state
from cbc_master.rig_file import MeasureSettings

ROOT = Path(__file__).resolve().parents[1]
C_RIG = ROOT / "docs" / "examples" / "c_oscillator" / "c_oscillator.rig.toml"
TYRE_RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cbc_master.cli", *map(str, args)], capture_output=True, text=True)


def error_line(text: str) -> str:
    lines = [x for x in text.splitlines() if x.startswith("error:")]
    assert lines, text
    return lines[0]


def fix_line(text: str) -> str:
    m = re.search(r"^  what to change: (.+)$", text, re.M)
    assert m, text
    return m.group(1)


def edited(text: str, *edits: tuple[str, str]) -> str:
    for old, new in edits:
        assert re.search(old, text, re.M), old
        text = re.sub(old, new, text, count=1, flags=re.M)
    return text


def c_rig(tmp_path: Path, fmu: Path, name: str, *edits: tuple[str, str]) -> Path:
    """The C oscillator's rig with a short trace (two points each way)."""
    text = edited(C_RIG.read_text(), (r'^path = "COscillator.fmu"', f'path = "{fmu}"'),
                  (r"^\[continuation\]", "[continuation]\nmax_points = 2"), *edits)
    p = tmp_path / name
    p.write_text(text)
    return p


def tyre_rig(tmp_path: Path, fmu: Path, name: str, *edits: tuple[str, str]) -> Path:
    """The packaged tyre rig with the audit's short sweep (1.44-1.56, no extra kicks), a short trace."""
    text = edited(TYRE_RIG.read_text(), (r'^path = "\{build\}/TyreCaster.fmu"', f'path = "{fmu}"'),
                  (r"^down_to = .*$", "down_to = 1.44"), (r"^up_to = .*$", "up_to = 1.56"),
                  (r"^kicks = .*$", "kicks = []"), (r"^\[continuation\]", "[continuation]\nmax_points = 2"), *edits)
    p = tmp_path / name
    p.write_text(text)
    return p


def advised_kd(fix: str) -> float:
    m = re.search(r"kd = ([-+\d.e]+)", fix)
    assert m, fix
    return float(m.group(1))


def trace(rig: Path, out: Path) -> subprocess.CompletedProcess:
    return cli("trace", "--rig", rig, "--out", out, "--workers", "2")


# ---- S1: too weak is not the wrong sign ------------------------------------------------------------------
@pytest.mark.parametrize("kd", [0.01, -0.01])
def test_a_tiny_kd_beside_the_tyres_negative_kp_is_too_weak_whatever_its_sign(tyre_fmu, tmp_path, kd):
    """kp = -20 (negative on purpose) with kd = +-0.01: the held orbit stays within a few per cent of the
    free stable orbit, on its far side from the target. That is a control too weak to hold it, not one
    of the wrong sign (was: "wrong sign, change the sign of the gains", and the flipped kd got the
    same verdict). The advice keeps kd's sign and makes it larger."""
    rig = tyre_rig(tmp_path, tyre_fmu, "weak.toml", (r"^kd = 2.0 ", f"kd = {kd} "))
    r = trace(rig, tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err, fix = error_line(r.stderr), fix_line(r.stderr)
    assert "did not follow its target" in err and "too weak" in err and "wrong sign" not in err + fix, err
    moved = re.search(r"moved only ([\d.]+) % of the way", err)
    held = re.search(r"the held orbit had A1=([\d.]+), the free stable orbit's is ([\d.]+)", err)
    target = re.search(r"A1_target=([\d.e-]+) the held orbit", err)
    free, got, aim = float(held.group(2)), float(held.group(1)), float(target.group(1))
    assert float(moved.group(1)) == pytest.approx(100 * abs(free - got) / (free - aim), rel=0.05, abs=0.06)
    new_kd = advised_kd(fix)
    assert math.copysign(1, new_kd) == math.copysign(1, kd) and abs(new_kd) > 5 * abs(kd)  # larger, same sign
    # the advice applied: a different verdict (the orbit is held, or the sign is now told)
    again = trace(tyre_rig(tmp_path, tyre_fmu, "advised.toml", (r"^kd = 2.0 ", f"kd = {new_kd:g} ")),
                  tmp_path / "advised")
    if again.returncode == 0:
        assert kd > 0  # the working rig's kd is positive
    else:
        assert kd < 0 and "too weak" not in again.stderr and "wrong sign" in error_line(again.stderr), again.stderr
        assert advised_kd(fix_line(again.stderr)) == pytest.approx(-new_kd)


def test_a_kd_of_the_wrong_sign_that_pushes_the_orbit_out_is_named_and_its_flip_holds(c_oscillator_fmus, tmp_path):
    """kp = 0, kd = -1 on the C oscillator: the held orbit is pushed out by more than a weak control
    could move it: the wrong sign; the flipped kd traces the branch."""
    rig = c_rig(tmp_path, c_oscillator_fmus["tunable"], "wrong.toml", (r"^kd = 2.0", "kd = -1.0"))
    r = trace(rig, tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err, fix = error_line(r.stderr), fix_line(r.stderr)
    assert "wrong sign" in err and "too weak" not in err and "no unstable orbit" not in err, err
    held = re.search(r"the held orbit had A1=([\d.]+), the free stable orbit's is ([\d.]+)", err)
    assert float(held.group(1)) > float(held.group(2))  # pushed out, beyond the free orbit
    assert advised_kd(fix) == 1.0
    ok = trace(c_rig(tmp_path, c_oscillator_fmus["tunable"], "flipped.toml", (r"^kd = 2.0", "kd = 1.0")),
               tmp_path / "flipped")
    assert ok.returncode == 0, ok.stderr


def test_holds_that_drive_the_plant_out_of_its_range_are_the_gains_not_max_time(c_oscillator_fmus, tmp_path):
    """kd = -10: every hold escapes over the C plant's barrier and the FMU refuses the step. The gate
    never measured a period, but [measure] max_time (60 s, 44 periods) is not the cause (was: "raise
    [measure] max_time to at least 22 s")."""
    rig = c_rig(tmp_path, c_oscillator_fmus["tunable"], "runaway.toml", (r"^kd = 2.0", "kd = -10.0"))
    r = trace(rig, tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err, fix = error_line(r.stderr), fix_line(r.stderr)
    assert "max_time" not in fix and "refusal" in err and "wrong sign" in err, r.stderr
    assert advised_kd(fix) == 10.0


# ---- S2: a dt that check passes but that samples the period too coarsely ---------------------------------
def test_the_gate_tells_a_drift_from_the_scatter_of_settled_periods():
    """The rule behind the dt diagnosis, on made-up periods: a motion still approaching its orbit
    (exponentially, however slowly) is drifting, and a longer run may settle it; per-period values
    that scatter about a fixed orbit (as a coarsely sampled period's do) are not drifting, and no
    max_time settles them."""
    gate = MeasureSettings(window=4, tol_amplitude=1e-5, tol_omega=1e-4, max_time=80.0, skip=2)

    def periods(A1s):
        return [PeriodStats(float(i), 1.36, 0.0, a, a, 0.0, 0.0, 0.0, 0.0, 0.0) for i, a in enumerate(A1s)]

    drift = [1.54 + 0.01 * math.exp(-0.02 * k) for k in range(60)]
    rng = __import__("random").Random(1)
    scatter = [1.54 + 7e-4 * rng.uniform(-1, 1) for _ in range(60)]
    v_drift, v_scatter = steady_state(periods(drift), gate), steady_state(periods(scatter), gate)
    assert not v_drift.settled and not v_scatter.settled
    assert _scatter_limited(v_drift.check) is None
    named = _scatter_limited(v_scatter.check)
    assert named and named[0][0] == "A1"


def test_a_dt_that_passes_check_but_scatters_the_open_loop_gate_is_named_with_a_dt_that_works(c_oscillator_fmus,
                                                                                               tmp_path):
    """dt = 0.1 s (10 x the FMU's default step, the largest check allows): 13.6 steps a period of 1.36 s.
    The open loop's per-period measures scatter more than [openloop] tol_amplitude, so it never settles,
    however long (was: "raise [openloop] max_time or the tolerances; or make the [kick] larger")."""
    fmu = c_oscillator_fmus["tunable"]
    rig = c_rig(tmp_path, fmu, "coarse.toml", (r"^dt = 0.01", "dt = 0.1"), (r"^max_time = 80.0", "max_time = 400.0"))
    assert cli("check", "--rig", rig).returncode == 0  # the period is not known before running
    r = trace(rig, tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err, fix = error_line(r.stderr), fix_line(r.stderr)
    assert "make the [kick] larger" not in fix and "max_time" not in fix, r.stderr
    m = re.search(r"periods of ([\d.]+) s.*a period is only ([\d.]+) communication steps of \[step\] dt = 0.1 s", err)
    assert m and float(m.group(2)) == pytest.approx(float(m.group(1)) / 0.1, rel=0.01), err
    smaller = re.search(r"make \[step\] dt smaller, at most ([\d.e-]+) s", fix)
    assert smaller and float(smaller.group(1)) < 0.1, fix
    ok = trace(c_rig(tmp_path, fmu, "advised.toml", (r"^dt = 0.01", f"dt = {smaller.group(1)}")), tmp_path / "ok")
    assert ok.returncode == 0, ok.stderr


# ---- N2: alive above the cycle -----------------------------------------------------------------------------
def test_an_alive_above_the_settled_cycle_is_named_with_its_amplitude(c_oscillator_fmus, tmp_path):
    fmu = c_oscillator_fmus["tunable"]
    rig = c_rig(tmp_path, fmu, "alive.toml", (r"^alive = 0.05", "alive = 5.0"))
    r = trace(rig, tmp_path / "out")
    assert r.returncode == 3, r.stderr
    err, fix = error_line(r.stderr), fix_line(r.stderr)
    assert "make the [kick] larger, or move [openloop] start" not in fix
    m = re.search(r"settled on a cycle of A1=([\d.]+).*below \[openloop\] alive = 5", err)
    assert m and 0.5 < float(m.group(1)) < 5.0, err  # the cycle's own amplitude (the stable orbit near 1.5)
    lower = re.search(r"lower \[openloop\] alive below [\d.]+, e.g. to ([\d.]+)", fix)
    assert lower and float(lower.group(1)) < float(m.group(1)), fix
    ok = trace(c_rig(tmp_path, fmu, "advised.toml", (r"^alive = 0.05", f"alive = {lower.group(1)}")), tmp_path / "ok")
    assert ok.returncode == 0, ok.stderr
