"""The plain-C example plant (docs/examples/c_oscillator) at the FMI level, through fmpy.

Built once per module from the current sources (both variants: tunable and fixed eps). Checks the
dynamics against scipy, the initial values of the outputs, the FMI 2.0 call rules and error
handling (errors return fmi2Error and leave the instance usable), FMU-state round trips, and the
stable cycle against the shooting reference in tests/c_oscillator_reference.py.
"""
from __future__ import annotations

import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import calloc, extract, free, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2DoStepStatus, fmi2Error,
                       fmi2LastSuccessfulTime)
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c_oscillator_reference as ref  # noqa: E402

sys.path.pop(0)

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "c_oscillator"
VR = {"F": 0, "pos": 1, "vel": 2, "eps": 3, "omega0": 4, "c3": 5, "b": 6, "g": 7, "h_int": 8}

# One logger for the module, deliberately without fmpy's native logger proxy: the proxy keeps one
# process-wide pointer that other test modules (the master) set for themselves. The C FMU hands
# the logger a finished message (no format directives), so a plain ctypes thunk sees all of it.
LOGS: dict[str, list[str]] = {}


def _log(env, name, status, category, message):
    LOGS.setdefault(name.decode(), []).append(f"[{status}] {category.decode()}: {message.decode()}")


CALLBACKS = fmi2CallbackFunctions()
CALLBACKS.logger = fmi2CallbackLoggerTYPE(_log)
CALLBACKS.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
CALLBACKS.freeMemory = fmi2CallbackFreeMemoryTYPE(free)


@pytest.fixture(scope="module")
def fmus(c_oscillator_fmus, tmp_path_factory):
    """{'tunable': (fmu path, unzip dir, model description), 'fixed': ...}, built once."""
    out = tmp_path_factory.mktemp("c_oscillator_x")
    res = {}
    for kind, path in c_oscillator_fmus.items():
        unzip = out / f"{path.stem}-x"
        extract(str(path), str(unzip))
        res[kind] = (path, unzip, read_model_description(str(path)))
    return res


_names = iter(range(10**9))


class Slave:
    """An instantiated FMU2Slave with the module's logger; freed on exit."""

    def __init__(self, info, init: dict[str, float] | None = None, pre: dict[str, float] | None = None,
                 initialise: bool = True):
        path, unzip, md = info
        self.name = f"cosc{next(_names)}"
        self.s = FMU2Slave(guid=md.guid, unzipDirectory=str(unzip), modelIdentifier=md.coSimulation.modelIdentifier,
                           instanceName=self.name)
        self.s.instantiate(callbacks=CALLBACKS, loggingOn=True)
        self.t = 0.0
        if pre:
            self.set(pre)
        if initialise:
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
            if init:
                self.set(init)
            self.s.exitInitializationMode()

    @property
    def log(self) -> list[str]:
        return LOGS.get(self.name, [])

    def set(self, values: dict[str, float]) -> None:
        self.s.setReal([VR[k] for k in values], [float(v) for v in values.values()])

    def get(self, *names: str) -> list[float]:
        return self.s.getReal([VR[k] for k in names])

    def step(self, dt: float) -> None:
        self.s.doStep(self.t, dt)
        self.t += dt

    def __enter__(self) -> "Slave":
        return self

    def __exit__(self, *exc) -> None:
        self.s.fmi2FreeInstance(self.s.component)
        self.s.freeLibrary()


def raises_error(fn, *args) -> FMICallException:
    """The call returns fmi2Error (not Fatal, not Discard)."""
    with pytest.raises(FMICallException) as e:
        fn(*args)
    assert e.value.status == fmi2Error, e.value
    return e.value


def ref_trajectory(y0, eps, segments):
    """scipy solution at the communication points: segments = [(t_points, F)], consecutive."""
    out, y = [], np.asarray(y0, float)
    for tp, F in segments:
        r = solve_ivp(ref.rhs, (tp[0], tp[-1]), y, args=(eps, F), t_eval=tp, rtol=1e-12, atol=1e-13, method="DOP853")
        out.append(r.y[:, 1:] if out else r.y)
        y = r.y[:, -1]
    return np.hstack(out)


# ---- model description -----------------------------------------------------------------------------


def test_model_description_matches_reference_and_fmi_rules(fmus):
    for kind, (path, _, md) in fmus.items():
        v = {x.name: x for x in md.modelVariables}
        assert [x.valueReference for x in md.modelVariables] == list(range(len(VR)))
        assert {k: x.valueReference for k, x in v.items()} == VR
        # the reference's constants are the FMU's defaults
        assert (float(v["omega0"].start), float(v["c3"].start), float(v["b"].start), float(v["g"].start)) == (
            ref.OMEGA0, ref.C3, ref.B, ref.G)
        assert (float(v["eps"].min), float(v["eps"].max)) == ref.EPS_RANGE
        assert v["F"].causality == "input" and v["F"].variability == "continuous"
        for out in ("pos", "vel"):
            assert (v[out].causality, v[out].variability, v[out].initial, float(v[out].start)) == (
                "output", "continuous", "exact", 0.0)
        assert v["eps"].variability == ("tunable" if kind == "tunable" else "fixed")
        for p in ("omega0", "c3", "b", "g", "h_int"):
            assert (v[p].causality, v[p].variability) == ("parameter", "fixed")
        # outputs with initial="exact" are not initial unknowns; every output is listed in <Outputs>
        assert [u.variable.name for u in md.outputs] == ["pos", "vel"]
        assert md.initialUnknowns == []
        cs = md.coSimulation
        assert cs.canHandleVariableCommunicationStepSize and cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
        assert not cs.needsExecutionTool
        de = md.defaultExperiment
        assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == (0.0, 20.0, 0.01)
    assert fmus["tunable"][2].guid != fmus["fixed"][2].guid
    assert fmus["tunable"][2].coSimulation.modelIdentifier == "COscillator"
    assert fmus["fixed"][0].name == "COscillatorFixed.fmu"


def test_reference_hopf_and_fold():
    eps_h, om_h = ref.hopf()
    assert abs(eps_h) < 1e-12 and om_h == pytest.approx(ref.OMEGA0)
    # subcritical: a small unstable cycle just below the Hopf point, none just above (only the large stable one)
    a_u, w_u = ref.cycle(-0.1, "unstable")
    assert 0.25 < a_u < 0.35 and w_u == pytest.approx(ref.OMEGA0, rel=0.01)
    assert len(ref.cycles(0.1)) == 1 and ref.cycle(0.1, "stable")[0] > 1.5
    # the fold lies where first-order averaging puts it (c3 only shifts it slightly)
    eps_f, a_f = ref.fold()
    eps_avg, _ = ref.averaged_fold()
    assert eps_f == pytest.approx(eps_avg, abs=0.02) and 1.0 < a_f < 1.25
    with pytest.raises(ValueError):
        ref.cycle(eps_f - 0.02, "stable")


# ---- (1) dynamics -----------------------------------------------------------------------------------


def test_trajectory_matches_scipy_with_force_pulse(fmus):
    """Irregular communication steps, a force pulse on F between two communication points."""
    pattern = [0.01, 0.0037, 0.02, 0.0063, 0.013]
    steps = [pattern[k % len(pattern)] for k in range(700)]
    tpts = np.concatenate([[0.0], np.cumsum(steps)])
    i1, i2 = 150, 190          # pulse on [tpts[i1], tpts[i2])
    F_pulse, eps, y0 = 12.0, -0.3, (0.4, -0.5)
    fmu_y = [y0]
    with Slave(fmus["tunable"], init={"pos": y0[0], "vel": y0[1], "eps": eps}) as s:
        for k, dt in enumerate(steps):
            s.set({"F": F_pulse if i1 <= k < i2 else 0.0})
            s.step(dt)
            fmu_y.append(tuple(s.get("pos", "vel")))
        assert s.s.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(tpts[-1], abs=1e-12)
    fmu_y = np.array(fmu_y).T
    want = ref_trajectory(y0, eps, [(tpts[:i1 + 1], 0.0), (tpts[i1:i2 + 1], F_pulse), (tpts[i2:], 0.0)])
    # the pulse visibly changes the orbit: it kicks the plant from inside the unstable cycle onto the stable one
    assert np.abs(want[0, :i1]).max() < 0.5 and np.abs(want[0, -100:]).max() > 1.4
    err = np.abs(fmu_y - want).max(axis=1)
    assert err[0] < 1e-8 and err[1] < 5e-8, err  # RK4 with h_int = 1 ms: measured 7e-11, 4e-10


# ---- (2) initial values -----------------------------------------------------------------------------


def test_initial_values_of_outputs_take_effect(fmus):
    y0 = (0.7, -1.2)
    # set before fmi2EnterInitializationMode
    with Slave(fmus["tunable"], pre={"pos": y0[0], "vel": y0[1]}) as s:
        assert s.get("pos", "vel") == list(y0)
        s.step(0.05)
        got = s.get("pos", "vel")
    want = ref_trajectory(y0, -0.3, [(np.array([0.0, 0.05]), 0.0)])[:, -1]
    assert np.abs(np.array(got) - want).max() < 1e-9
    # set in initialization mode (readable there), overriding a value set before it
    with Slave(fmus["fixed"], pre={"pos": 5.0}, initialise=False) as s:
        s.s.setupExperiment(startTime=0.0)
        s.s.enterInitializationMode()
        s.set({"pos": y0[0], "vel": y0[1]})
        assert s.get("pos", "vel") == list(y0)
        s.s.exitInitializationMode()
        s.step(0.05)
        assert np.abs(np.array(s.get("pos", "vel")) - want).max() < 1e-9
    # through fmpy's own simulate_fmu (start values of outputs with initial="exact")
    r = simulate_fmu(str(fmus["tunable"][0]), stop_time=0.5, output_interval=0.01,
                     start_values={"pos": y0[0], "vel": y0[1]}, output=["pos", "vel"])
    assert (r["pos"][0], r["vel"][0]) == y0


# ---- (3) FMI call rules and errors ------------------------------------------------------------------


def test_call_sequence_is_enforced(fmus):
    with Slave(fmus["tunable"], initialise=False) as s:
        raises_error(s.s.getReal, [VR["pos"]])            # no getReal before initialization mode
        raises_error(s.s.doStep, 0.0, 0.01)                # no doStep before initialisation
        raises_error(s.s.exitInitializationMode)
        s.s.setupExperiment(startTime=0.0)
        s.s.enterInitializationMode()
        raises_error(s.s.enterInitializationMode)
        raises_error(s.s.setupExperiment, None, 1.0)
        raises_error(s.s.doStep, 0.0, 0.01)
        s.s.exitInitializationMode()
        raises_error(s.s.exitInitializationMode)
        with pytest.raises(FMICallException) as e:     # (fmpy raises on fmi2Discard too)
            s.s.getStatus(fmi2DoStepStatus)
        assert e.value.status == 2  # fmi2Discard: not available for a synchronous slave
        s.step(0.01)
        s.s.terminate()
        raises_error(s.s.doStep, s.t, 0.01)
        raises_error(s.s.setReal, [VR["F"]], [1.0])
        assert s.get("pos") == [0.0]                       # getReal is allowed when terminated
        s.s.reset()                                        # back to instantiated with the start values
        s.set({"pos": 0.3})
        s.s.setupExperiment(startTime=2.0)
        s.s.enterInitializationMode()
        s.s.exitInitializationMode()
        s.t = 2.0
        s.step(0.01)
        assert s.s.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(2.01)
    assert any("illegal call sequence" in m and "logStatusError" in m for m in s.log)


def test_set_rules_after_initialisation(fmus):
    with Slave(fmus["tunable"], init={"pos": 0.5}) as s:
        s.step(0.01)
        before = s.get("pos", "vel", "omega0", "h_int")
        raises_error(s.set, {"pos": 1.0})                  # output
        raises_error(s.set, {"vel": 1.0})
        raises_error(s.set, {"omega0": 4.0})               # fixed parameter
        raises_error(s.set, {"h_int": 1e-4})
        assert s.get("pos", "vel", "omega0", "h_int") == before
        assert any("pos" in m and "output" in m for m in s.log)
        assert any("omega0" in m and "fixed" in m for m in s.log)
        raises_error(s.s.setReal, [99], [0.0])             # unknown value references
        raises_error(s.s.getReal, [9])
        assert any("unknown value reference 99" in m for m in s.log)
        s.set({"F": 0.5})                                  # inputs may be set
        s.step(0.01)


def test_bad_values_are_rejected_and_old_values_kept(fmus):
    with Slave(fmus["tunable"], pre={"h_int": 5e-4}) as s:
        for name, bad in (("eps", math.nan), ("eps", math.inf), ("eps", 1.5), ("eps", -3.01), ("F", math.nan),
                          ("F", -math.inf)):
            old = s.get(name)[0]
            raises_error(s.set, {name: bad})
            assert s.get(name) == [old]
            assert any(name in m and "rejected" in m for m in s.log)
        # a rejected call changes nothing, not even its valid entries
        raises_error(s.s.setReal, [VR["F"], VR["eps"]], [2.0, math.nan])
        assert s.get("F", "eps") == [0.0, -0.3]
        s.step(0.01)                                       # still usable
    with Slave(fmus["tunable"], initialise=False) as s:  # out of range before initialisation
        for name, bad in (("h_int", 0.0), ("omega0", -1.0), ("g", -0.1), ("pos", math.nan)):
            raises_error(s.set, {name: bad})
        s.s.setupExperiment(startTime=0.0)
        s.s.enterInitializationMode()
        s.s.exitInitializationMode()
        assert s.get("h_int", "omega0", "g", "pos") == [1e-3, 5.0, 0.75, 0.0]


def test_bad_steps(fmus):
    with Slave(fmus["tunable"], init={"pos": 0.5}) as s:
        s.step(0.01)
        y = s.get("pos", "vel")
        for h in (0.0, -0.01, math.nan, math.inf):
            raises_error(s.s.doStep, s.t, h)
        raises_error(s.s.doStep, s.t + 0.5, 0.01)           # not the FMU's current communication point
        assert s.get("pos", "vel") == y and s.s.getRealStatus(fmi2LastSuccessfulTime) == s.t
        # a step whose state becomes non-finite is rejected; the last good state is kept and stepping goes on
        s.set({"F": 1e300})
        raises_error(s.s.doStep, s.t, 0.01)
        assert s.get("pos", "vel") == y and s.s.getRealStatus(fmi2LastSuccessfulTime) == s.t
        assert any("non-finite" in m for m in s.log)
        s.set({"F": 0.0})
        s.step(0.01)
        assert all(math.isfinite(x) for x in s.get("pos", "vel"))
    # outside the softening well the orbit escapes: the FMU reports it instead of returning inf
    with Slave(fmus["tunable"], init={"pos": 6.0}) as s:
        with pytest.raises(FMICallException) as e:
            for _ in range(200):
                s.step(0.01)
        assert e.value.status == fmi2Error and all(math.isfinite(x) for x in s.get("pos", "vel"))
    # an inconsistent parameter set fails initialisation into the error state; reset recovers
    with Slave(fmus["tunable"], pre={"omega0": 50.0, "h_int": 0.02}, initialise=False) as s:
        s.s.setupExperiment(startTime=0.0)
        s.s.enterInitializationMode()
        raises_error(s.s.exitInitializationMode)
        raises_error(s.s.doStep, 0.0, 0.01)
        assert s.get("omega0") == [50.0]
        s.s.reset()
        s.s.setupExperiment(startTime=0.0)
        s.s.enterInitializationMode()
        s.s.exitInitializationMode()
        s.step(0.01)


def _run(s: Slave, n: int) -> list[tuple[float, float]]:
    out = []
    for k in range(n):
        s.set({"F": 0.3 * math.sin(0.7 * k)})
        s.step(0.01)
        out.append(tuple(s.get("pos", "vel")))
    return out


def _bits(rows) -> bytes:
    return b"".join(struct.pack("<2d", *r) for r in rows)


def test_fmu_state_round_trips_bit_exactly(fmus):
    with Slave(fmus["tunable"], init={"pos": 1.1}) as s:
        _run(s, 50)
        t0 = s.t
        st = s.s.getFMUstate()
        first = _run(s, 100)
        s.s.setFMUstate(st)
        s.t = t0
        assert s.s.getRealStatus(fmi2LastSuccessfulTime) == t0
        assert _bits(_run(s, 100)) == _bits(first)
        # serialize -> deserialize -> set, and re-serialization gives the same bytes
        blob = s.s.serializeFMUstate(st)
        st2 = s.s.deSerializeFMUstate(blob)
        assert s.s.serializeFMUstate(st2) == blob
        s.s.setFMUstate(st2)
        s.t = t0
        assert _bits(_run(s, 100)) == _bits(first)
        ptr = st2.value
        st3 = s.s.deSerializeFMUstate(blob, st2)           # re-uses the memory of an existing state
        assert st3.value == ptr
        s.s.freeFMUstate(st)
        s.s.freeFMUstate(st2)


def test_deserialize_rejects_garbage(fmus):
    with Slave(fmus["tunable"], init={"pos": 1.1}) as s, Slave(fmus["fixed"]) as other:
        _run(s, 10)
        st = s.s.getFMUstate()
        blob = bytearray(s.s.serializeFMUstate(st))
        s.s.freeFMUstate(st)
        rng = np.random.default_rng(1)
        n_words = 6
        off = {name: 4 * n_words + 8 * (3 + vr) for name, vr in VR.items()}
        bad = [
            bytes(rng.integers(0, 256, len(blob), dtype=np.uint8)),  # noise of the right length
            bytes(blob[:-8]), bytes(blob) + b"\0" * 8, b"", b"\0" * len(blob),
            bytes(blob[:0]) + struct.pack("<I", 0xDEADBEEF) + bytes(blob[4:]),   # magic
            bytes(blob[:4]) + struct.pack("<I", 2) + bytes(blob[8:]),            # version
            bytes(blob[:8]) + struct.pack("<I", len(blob) + 8) + bytes(blob[12:]),  # declared size
            bytes(blob[:16]) + struct.pack("<I", 99) + bytes(blob[20:]),         # state-machine mode
        ]
        for name, value in (("pos", math.nan), ("vel", math.inf), ("eps", 7.0), ("h_int", 0.0)):
            b = bytearray(blob)
            b[off[name]:off[name] + 8] = struct.pack("<d", value)
            bad.append(bytes(b))
        before = s.get("pos", "vel")
        for b in bad:
            raises_error(s.s.deSerializeFMUstate, b)
        assert any("magic" in m for m in s.log) and any("version" in m for m in s.log)
        # the state of the other build (fixed eps) is refused too
        ost = other.s.getFMUstate()
        raises_error(s.s.deSerializeFMUstate, other.s.serializeFMUstate(ost))
        other.s.freeFMUstate(ost)
        assert s.get("pos", "vel") == before
        s.step(0.01)                                       # still usable


# ---- (4) tunable versus fixed -------------------------------------------------------------------------


def test_tunable_build_accepts_eps_after_init_and_fixed_refuses(fmus):
    with Slave(fmus["tunable"], init={"pos": 1.0}) as a, Slave(fmus["fixed"], init={"pos": 1.0}) as b:
        _run(a, 20)
        _run(b, 20)
        assert a.get("pos", "vel") == b.get("pos", "vel")   # same plant, both loaded in one process
        a.set({"eps": 0.8})
        assert a.get("eps") == [0.8]
        raises_error(b.set, {"eps": 0.8})
        assert b.get("eps") == [-0.3]
        assert any("eps" in m and "fixed" in m for m in b.log)
        _run(a, 20)
        _run(b, 20)
        assert a.get("pos", "vel") != b.get("pos", "vel")
    with Slave(fmus["fixed"], pre={"eps": -0.5}) as b:     # the fixed build takes eps before initialisation
        assert b.get("eps") == [-0.5]


# ---- (5) known answer: the stable cycle ---------------------------------------------------------------


def measured_cycle(t: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """(A1, omega) over the last full period of a sampled run (spline of the samples)."""
    sp = CubicSpline(t, x)
    roots = [r for r in sp.roots(extrapolate=False) if sp(r, 1) > 0]
    t0, t1 = roots[-2], roots[-1]
    T = t1 - t0
    tt = t0 + np.linspace(0, T, 4096, endpoint=False)
    return ref.first_harmonic(tt - t0, sp(tt), T), 2 * math.pi / T


@pytest.mark.parametrize("eps", [-0.3, 0.5])
def test_stable_cycle_matches_shooting_reference(fmus, eps):
    r = simulate_fmu(str(fmus["tunable"][0]), stop_time=40.0, output_interval=0.01,
                     start_values={"pos": 2.5, "eps": eps}, output=["pos"])
    t, x = r["time"], r["pos"]
    keep = t > 30.0
    A1, omega = measured_cycle(t[keep], x[keep])
    A1_ref, omega_ref = ref.cycle(eps, "stable")
    assert A1 == pytest.approx(A1_ref, rel=2e-3)
    assert omega == pytest.approx(omega_ref, rel=1e-3)
