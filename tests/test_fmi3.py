"""Issue 31: FMI 3.0 co-simulation plants beside FMI 2.0 ones. The plain-C example plant built as an
FMI 3.0 FMU from the same model code (docs/examples/c_oscillator: build.py --fmi3, c_oscillator_fmi3.c),
traced with the shipped rig file and default settings: the same branch as its FMI 2.0 build (same
equations, same RK4 steps: equal to 1e-9), within 0.5 % of shooting, serially and with a pool of 2
workers, killed with -9 and resumed; FMI 3.0 FMUs the master cannot drive refused by name before any work."""
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import c_oscillator_reference as ref
import pytest

from cbc_master import cli as cli_module
from cbc_master.fmu import FMUStepError, PlantFMU, UnusableFMUError
from cbc_master.rig import Rig, RigConfig, check_rig
from cbc_master.run import run_trace

from conftest import C_EXAMPLE, spread

RIG = C_EXAMPLE / "c_oscillator.rig.toml"
TOL = 0.005     # the acceptance: branches and fold within 0.5 % of shooting
SAME = 1e-9     # the FMI 3.0 build against the FMI 2.0 build: the same model code and steps
COMPARED = ("parameter", "A1", "A0", "omega", "A1_target", "growth_rate", "u_rms", "residual")


def _trace(fmu: Path, out: Path, workers: int = 1) -> dict:
    cfg = RigConfig.from_toml(RIG)
    run_trace(cfg, fmu, out, progress=lambda m: None, workers=workers)
    return json.loads((out / "branch.json").read_text())


class _Runs(dict):
    """Run folders by name, each traced when first asked for (a test process traces only what its tests
    read): the FMI 2.0 and FMI 3.0 builds serially (tunable and fixed eps), and the FMI 3.0 tunable build
    with a pool of 2 workers."""

    def __init__(self, fmi2: dict[str, Path], fmi3: dict[str, Path], tmp: Path):
        super().__init__()
        self.runs = {"fmi2": (fmi2["tunable"], 1), "fmi3": (fmi3["tunable"], 1), "fmi3-pool": (fmi3["tunable"], 2),
                     "fmi2-fixed": (fmi2["fixed"], 1), "fmi3-fixed": (fmi3["fixed"], 1)}
        self.tmp = tmp

    def __missing__(self, name: str) -> Path:
        fmu, workers = self.runs[name]
        _trace(fmu, self.tmp / name, workers)
        self[name] = self.tmp / name
        return self[name]


class _Docs(dict):
    def __init__(self, dirs: _Runs):
        super().__init__()
        self.dirs = dirs

    def __missing__(self, name: str) -> dict:
        self[name] = json.loads((self.dirs[name] / "branch.json").read_text())
        return self[name]


@pytest.fixture(scope="module")
def trace_dirs(c_oscillator_fmus, c_oscillator_fmi3_fmus, tmp_path_factory) -> _Runs:
    return _Runs(c_oscillator_fmus, c_oscillator_fmi3_fmus, tmp_path_factory.mktemp("fmi3-traces"))


@pytest.fixture(scope="module")
def traces(trace_dirs) -> _Docs:
    """branch.json of the runs of trace_dirs, by name."""
    return _Docs(trace_dirs)


def _same(a: dict, b: dict) -> float:
    """Largest relative difference between two traces' points (same branches, same order), over COMPARED."""
    assert [(p["branch"], p["seq"], p["stability"]) for p in a["points"]] == \
           [(p["branch"], p["seq"], p["stability"]) for p in b["points"]]
    worst = 0.0
    for p, q in zip(a["points"], b["points"]):
        for k in COMPARED:
            x, y = p.get(k), q.get(k)
            if isinstance(x, float) and isinstance(y, float):
                worst = max(worst, abs(x - y) / max(1.0, abs(x)))
            else:
                assert x == y, (k, x, y)
    return worst


# ---- the FMU itself ------------------------------------------------------------------------------------
def test_the_fmi3_build_is_a_valid_fmi3_co_simulation_fmu(c_oscillator_fmi3_fmus):
    from fmpy.validation import validate_fmu

    for variant, fmu in c_oscillator_fmi3_fmus.items():
        assert validate_fmu(str(fmu)) == [], variant
        plant = PlantFMU(fmu)
        assert plant.md.fmiVersion == "3.0" and plant.md.coSimulation is not None
        assert plant.md.modelExchange is None and not plant.md.coSimulation.hasEventMode
        assert plant.capabilities.can_get_set_state and plant.capabilities.can_serialize_state
        v = plant.variables
        assert {n: v[n].type for n in ("F", "pos", "vel", "eps")} == dict.fromkeys(("F", "pos", "vel", "eps"), "Real")
        assert v["pos"].initial == v["vel"].initial == "exact" and v["pos"].causality == "output"
        assert v["eps"].variability == ("tunable" if variant == "tunable" else "fixed")
        assert check_rig(RigConfig.from_toml(RIG), plant) == []
        with zipfile.ZipFile(fmu) as z:
            assert f"binaries/x86_64-linux/{plant.md.coSimulation.modelIdentifier}.so" in z.namelist()


def test_the_access_layer_drives_both_standards_alike(c_oscillator_fmus, c_oscillator_fmi3_fmus):
    """The same calls on both builds give bit-identical outputs, state snapshots restore and
    serialise, and a refused call is an FMUStepError carrying the FMU's log."""
    runs = {}
    for std, fmu in (("2.0", c_oscillator_fmus["tunable"]), ("3.0", c_oscillator_fmi3_fmus["tunable"])):
        with PlantFMU(fmu) as p:
            p.instantiate({"pos": 1.0, "eps": -0.2})
            vr = [p.vr("pos"), p.vr("vel")]
            for k in range(50):
                p.set_reals([p.vr("F")], [0.1 * (k % 3)])
                p.do_step(0.01)
            st = p.get_state()
            mid = p.get_reals(vr)
            p.set({"eps": 0.1})  # tunable: allowed in step mode
            for _ in range(30):
                p.do_step(0.01)
            end = p.get_reals(vr)
            again = p.deserialize_state(p.serialize_state(st), st[1])
            p.set_state(again)
            assert p.get_reals(vr) == mid and p.time == st[1]
            p.free_state(again)
            p.free_state(st)
            with pytest.raises(FMUStepError, match="omega0") as e:
                p.set({"omega0": 3.0})  # fixed: refused after initialisation, with the FMU's reason
            assert any("a fixed parameter cannot be set after initialisation" in m for m in e.value.log)
            runs[std] = (mid, end, p.get("pos"))
    assert runs["2.0"] == runs["3.0"]


def test_fmi3_step_outputs_that_are_not_a_completed_step_fail_by_name(c_oscillator_fmi3_fmus):
    """fmi3DoStep's eventHandlingNeeded, terminateSimulation and earlyReturn: the master asks for no event
    mode and no early return, so a step that reports one did not take the step asked for."""
    with PlantFMU(c_oscillator_fmi3_fmus["tunable"]) as p:
        p.instantiate()
        p.do_step(0.01)
        slave = p._slave
        real = type(slave).doStep
        for flags, name in (((True, False, False), "eventHandlingNeeded"), ((False, True, False), "terminateSimulation"),
                            ((False, False, True), "earlyReturn")):
            slave.doStep = lambda t, dt, no_set, flags=flags: (*flags, t + dt / 2)
            with pytest.raises(FMUStepError, match=f"fmi3DoStep returned {name}=true"):
                p.do_step(0.01)
        slave.doStep = real.__get__(slave)


# ---- traced with the shipped rig file ------------------------------------------------------------------
def test_the_fmi3_trace_equals_the_fmi2_trace(traces):
    worst = _same(traces["fmi2"], traces["fmi3"])
    assert worst <= SAME, worst
    assert traces["fmi2"]["meta"]["parameter_path"] == traces["fmi3"]["meta"]["parameter_path"]


def test_the_fmi3_trace_with_a_pool_of_two_equals_the_serial_one(traces):
    worst = _same(traces["fmi2"], traces["fmi3-pool"])
    assert worst <= SAME, worst


def test_the_fixed_fmi3_trace_equals_the_fixed_fmi2_trace(traces):
    """A fixed eps: a new FMI 3.0 instance at each value, as many as the FMI 2.0 build makes."""
    a, b = traces["fmi2-fixed"], traces["fmi3-fixed"]
    assert _same(a, b) <= SAME
    assert b["meta"]["parameter_path"].startswith("fixed") and b["meta"]["restarts"] == a["meta"]["restarts"] > 0


def test_a_killed_fmi3_run_resumes_to_the_same_branch(c_oscillator_fmi3_fmus, trace_dirs, tmp_path):
    """kill -9 in the middle of the CBC trace of the FMI 3.0 build, then --resume: the same branch as
    the uninterrupted run, nothing evaluated twice."""
    from test_cbc_master import branch_numbers

    ref_out = trace_dirs["fmi3"]
    n_ref = (ref_out / "journal.jsonl").read_text().count('"kind": "eval"')
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(RIG), "--fmu",
           str(c_oscillator_fmi3_fmus["tunable"]), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / "journal.jsonl"
    deadline = time.time() + 180
    while time.time() < deadline:
        if journal.exists() and journal.read_text().count('"kind": "eval"') >= n_ref // 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "branch.json").exists()
    n_before = journal.read_text().count('"kind": "eval"')
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert branch_numbers(out) == branch_numbers(ref_out)
    keys = [e["key"] for e in map(json.loads, journal.read_text().splitlines()) if e["kind"] == "eval"]
    assert len(keys) == len(set(keys)) and len(keys) > n_before


@pytest.mark.parametrize("which", ["fmi3", "fmi3-pool", "fmi3-fixed"])
def test_the_fmi3_branches_and_fold_match_shooting(traces, which):
    doc = traces[which]
    stable = [p for p in doc["points"] if p["branch"] == "stable-openloop"]
    assert len(stable) >= 10
    for p in spread(stable, 6):
        A1, omega = ref.cycle(p["parameter"], "stable")
        assert p["A1"] == pytest.approx(A1, rel=TOL)
        assert p["omega"] == pytest.approx(omega, rel=TOL)
    cbc = sorted((p for p in doc["points"] if p["branch"] == "cbc"), key=lambda p: p["seq"])
    i_fold = min(range(len(cbc)), key=lambda i: cbc[i]["parameter"])
    unstable = cbc[:i_fold]
    assert len(unstable) >= 8 and any(p["stability"] == "unstable" for p in unstable)
    for p in spread(unstable, 6):
        assert p["A1"] == pytest.approx(ref.cycle(p["parameter"], "unstable")[0], rel=TOL)
    eps_fold, A_fold = ref.fold()
    assert cbc[i_fold]["parameter"] == pytest.approx(eps_fold, rel=TOL)
    assert cbc[i_fold]["A1"] == pytest.approx(A_fold, rel=0.05)  # flat in A1 at a fold: a loose check


# ---- FMI 3.0 FMUs refused before any work, by name ----------------------------------------------------
def _edited(fmu: Path, out: Path, *subs: tuple[str, str]) -> Path:
    """The FMU with its model description edited (regex substitutions), its binary unchanged."""
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "modelDescription.xml":
                text = data.decode()
                for pattern, repl in subs:
                    text, n = re.subn(pattern, repl, text)
                    assert n >= 1, pattern
                data = text.encode()
            dst.writestr(name, data)
    return out


def _refused_by_cli(fmu: Path, words: str, tmp_path: Path, capsys) -> None:
    for args in (["check", "--rig", str(RIG), "--fmu", str(fmu)],
                 ["trace", "--rig", str(RIG), "--fmu", str(fmu), "--out", str(tmp_path / "o")]):
        assert cli_module.main(args) == 2, args
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, err
    out = tmp_path / "o"
    assert not out.exists() or not any(out.iterdir())  # (a rig file mismatch: the folder is made, nothing in it)


def test_an_fmi3_fmu_with_model_exchange_only_is_refused(c_oscillator_fmi3_fmus, tmp_path, capsys):
    fmu = _edited(c_oscillator_fmi3_fmus["tunable"], tmp_path / "me.fmu",
                  (r"<CoSimulation modelIdentifier=\"(\w+)\"[^>]*/>", r'<ModelExchange modelIdentifier="\1"/>'))
    words = "model exchange only (no <CoSimulation>); this master drives FMI 2.0 and 3.0 co-simulation FMUs"
    with pytest.raises(UnusableFMUError, match=re.escape(words)):
        PlantFMU(fmu)
    _refused_by_cli(fmu, words, tmp_path, capsys)


def test_an_fmi3_fmu_that_needs_event_mode_is_refused(c_oscillator_fmi3_fmus, tmp_path, capsys):
    """Clock variables are activated in event mode, which this master never requests."""
    fmu = _edited(c_oscillator_fmi3_fmus["tunable"], tmp_path / "clock.fmu",
                  (r'hasEventMode="false"', 'hasEventMode="true"'),
                  (r"  </ModelVariables>", '    <Clock name="tick" valueReference="20" causality="input" '
                                           'variability="discrete" intervalVariability="triggered"/>\n  </ModelVariables>'))
    words = "Clock variables (tick): it requires event mode"
    with pytest.raises(UnusableFMUError, match=re.escape(words)):
        PlantFMU(fmu)
    _refused_by_cli(fmu, words, tmp_path, capsys)


@pytest.mark.parametrize("name,role", [("F", "input"), ("vel", "rate"), ("eps", "parameter")])
def test_an_fmi3_signal_that_is_not_float64_is_refused_naming_its_type(c_oscillator_fmi3_fmus, tmp_path, capsys,
                                                                        name, role):
    fmu = _edited(c_oscillator_fmi3_fmus["tunable"], tmp_path / f"f32-{name}.fmu",
                  (rf'<Float64 name="{name}"', f'<Float32 name="{name}"'))
    words = f"{role} '{name}': type Float32 (FMI 3.0: only Float64 variables can be signals)"
    assert any(words in m for m in check_rig(RigConfig.from_toml(RIG), PlantFMU(fmu)))
    _refused_by_cli(fmu, words, tmp_path, capsys)


def test_an_fmi3_structural_parameter_is_re_instantiated_not_tuned(c_oscillator_fmi3_fmus, tmp_path):
    """A structural parameter (FMI 3.0) is set only before initialisation here (no Reconfiguration Mode):
    accepted as the bifurcation parameter and re-instantiated at each value, even when declared tunable."""
    fmu = _edited(c_oscillator_fmi3_fmus["tunable"], tmp_path / "structural.fmu",
                  (r'(<Float64 name="eps"[^>]*)causality="parameter"', r'\1causality="structuralParameter"'))
    plant = PlantFMU(fmu)
    assert plant.variables["eps"].causality == "structuralParameter"
    assert plant.variables["eps"].variability == "tunable"
    assert check_rig(RigConfig.from_toml(RIG), plant) == []
    rig = Rig(RigConfig.from_toml(RIG), fmu)
    try:
        assert not rig.tunable
    finally:
        rig.fmu.close()
