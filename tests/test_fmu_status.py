"""FMI status semantics of the tyre FMU through fmpy's FMU2Slave (issue 10 b).

Every refused call must return fmi2Error (not OK, not Fatal), say why in the log, and leave the
instance as it was: the last valid value is kept and later doSteps work. fmi2Error needs the FMU's
C shim (pythonfmu alone cannot return it), so these tests skip when the FMU was built without one.
"""
import ctypes
import json
import math
import os
import subprocess
import sys
import textwrap

import pytest
from fmpy.fmi1 import FMICallException

from tyre_fmu_instance import TyreInstance, low_level

ERROR = 3


@pytest.fixture(scope="module")
def fmu(tyre_fmu):
    return low_level(tyre_fmu)


class Inst(TyreInstance):
    prefix = "status"

    def get(self, name):
        if name in ("n_patch", "damping_option"):
            return self.s.getInteger([self.vr[name]])[0]
        if name in ("split_rear", "full_sliding"):
            return self.s.getBoolean([self.vr[name]])[0]
        return self.s.getReal([self.vr[name]])[0]

    def step(self, n=1, dt=0.005):
        for _ in range(n):
            self.s.doStep(self.t, dt)
            self.t += dt
        return self.get("psi"), self.get("Omega")



def refused(fn, *args):
    """Call fn; it must fail with fmi2Error. Returns the FMI status."""
    with pytest.raises(FMICallException) as e:
        fn(*args)
    assert e.value.status == ERROR, f"status {e.value.status}, expected fmi2Error (3)"
    return e.value.status


def assert_still_works(inst):
    psi, om = inst.step(20)
    assert math.isfinite(psi) and math.isfinite(om)


@pytest.mark.parametrize("bad", [math.nan, -1.0, 0.0, 1e9, 30.5, math.inf])
def test_refused_speed_returns_error_and_keeps_the_last_valid_value(fmu, bad):
    a = Inst(fmu, V=1.6, Omega0=5.0)
    a.step(10)
    refused(a.set, "V", bad)
    assert a.get("V") == 1.6
    assert any("parameter V=" in m and "[3]" in m for m in a.log)
    assert_still_works(a)
    a.set("V", 1.4)  # a valid value afterwards is taken
    assert a.get("V") == 1.4
    a.free()


def start_value(fmu, name):
    v = next(v for v in fmu[0].modelVariables if v.name == name)
    return {"Real": float, "Integer": int}[v.type](v.start)


def enter_initialisation(a):
    """Instantiated -> initialisation mode: FMI 2.0 allows no getter before (tests/test_fmu_state_machine.py)."""
    a.s.setupExperiment(startTime=0.0)
    a.s.enterInitializationMode()


@pytest.mark.parametrize("name, bad", [("a", -1.0), ("k", 0.0), ("b", -0.5), ("mu", math.nan), ("F_z", math.inf),
                                       ("J_A", 0.0), ("sigma", -0.1), ("b_t", -1.0), ("psi0", 0.7),
                                       ("n_patch", 5), ("n_patch", 5000), ("damping_option", 9),
                                       ("damping_option", -1)])
def test_out_of_range_parameter_is_refused_before_initialisation(fmu, name, bad):
    a = Inst(fmu, init=False, Omega0=5.0)
    refused(a.set, name, bad)
    assert any(f"parameter {name}=" in m for m in a.log)
    enter_initialisation(a)
    assert a.get(name) == start_value(fmu, name)
    a.s.exitInitializationMode()  # the instance initialises with the kept value and steps
    assert_still_works(a)
    a.free()


def test_a_refused_call_changes_nothing_even_when_other_values_were_valid(fmu):
    a = Inst(fmu, init=False)
    with pytest.raises(FMICallException) as e:
        a.s.setReal([a.vr["a"], a.vr["k"]], [0.06, -5.0])
    assert e.value.status == ERROR
    enter_initialisation(a)
    assert a.get("a") == 0.054 and a.get("k") == 43766.0
    a.s.exitInitializationMode()
    assert_still_works(a)
    a.free()


@pytest.mark.parametrize("name, value", [("a", 0.05), ("mu_0", 1.6), ("psi0", 0.1), ("n_patch", 80),
                                         ("split_rear", False), ("damping_option", 1)])
def test_setting_a_fixed_parameter_after_initialisation_is_an_error_naming_it(fmu, name, value):
    a = Inst(fmu, V=1.6, Omega0=5.0)
    a.step(5)
    before = a.get(name)
    refused(a.set, name, value)
    assert a.get(name) == before
    assert any(f"parameter {name} is fixed" in m for m in a.log)
    assert_still_works(a)
    a.free()


@pytest.mark.parametrize("name", ["psi", "Omega", "F_tyre", "x_R"])
def test_setting_an_output_is_an_error_naming_it(fmu, name):
    a = Inst(fmu, V=1.6, Omega0=5.0)
    a.step(5)
    before = a.get(name)
    refused(a.set, name, 0.123)
    after = a.get(name)
    assert after == before or (math.isnan(after) and math.isnan(before))
    assert any(f"variable {name} is an output" in m for m in a.log)
    assert_still_works(a)
    a.free()


def test_non_finite_torque_is_refused(fmu):
    a = Inst(fmu, V=1.6, Omega0=5.0)
    a.set("M_ctrl", 0.25)
    refused(a.set, "M_ctrl", math.nan)
    assert a.get("M_ctrl") == 0.25
    assert_still_works(a)
    a.free()


def test_inconsistent_parameters_fail_initialisation_with_error(fmu):
    a = Inst(fmu, init=False, mu_0=0.5)  # each value is valid alone; mu_0 >= mu is checked at initialisation
    a.s.setupExperiment(startTime=0.0)
    a.s.enterInitializationMode()
    refused(a.s.exitInitializationMode)
    assert any("mu_0" in m for m in a.log)
    with pytest.raises(FMICallException):  # still in initialisation mode: doStep is refused (fmi2Error), not a crash
        a.s.doStep(0.0, 0.01)
    a.free()
    b = Inst(fmu, Omega0=5.0)  # the process lives on
    assert_still_works(b)
    b.free()


# ---- FMU states ----------------------------------------------------------------------------------
def _good_bytes(fmu):
    a = Inst(fmu, V=1.3, Omega0=18.0)
    a.step(50)
    st = a.s.getFMUstate()
    data = bytes(a.s.serializeFMUstate(st))
    a.s.freeFMUstate(st)
    a.free()
    return data


def _mutate(data, fn):
    d = json.loads(data)
    fn(d)
    return json.dumps(d).encode()


def _bad_states(good):
    def setp(path, value):
        def f(d):
            obj = d
            for k in path[:-1]:
                obj = obj[k]
            obj[path[-1]] = value
        return f
    return {
        "garbage": b"not a state",
        "non-utf8": b"\xff\xfe\x00\x01",
        "truncated": good[: len(good) // 2],
        "json list": b"[1, 2, 3]",
        "wrong format": _mutate(good, setp(["format"], "other")),
        "wrong version": _mutate(good, setp(["version"], 99)),
        "V out of range": _mutate(good, setp(["V"], 1e9)),
        "plant V NaN": good.replace(b'"V": 1.3}', b'"V": NaN}', 1),
        "NaN in history": _mutate(good, lambda d: d["plant"]["H"][1].__setitem__(0, float("nan"))),
        "history too short": _mutate(good, lambda d: d["plant"]["H"][2].pop()),
        "n too large": _mutate(good, setp(["plant", "n"], 10**9)),
        "y wrong size": _mutate(good, setp(["plant", "y"], [0.0, 0.0])),
        "mem wrong size": _mutate(good, setp(["plant", "mem"], [0.0])),
        "parameter out of range": _mutate(good, setp(["physics", "a"], -1.0)),
        "missing key": _mutate(good, lambda d: d.pop("M_ctrl")),
    }


def test_deserializing_invalid_bytes_returns_error_and_the_instance_lives_on(fmu):
    good = _good_bytes(fmu)
    a = Inst(fmu, V=1.3, Omega0=18.0)
    a.step(10)
    ref = a.s.getFMUstate()
    for label, data in _bad_states(good).items():
        a.log.clear()
        with pytest.raises(FMICallException) as e:
            a.s.deSerializeFMUstate(data)
        assert e.value.status == ERROR, label
        assert any("fmi2DeSerializeFMUstate" in m for m in a.log), label
        assert_still_works(a)
    a.s.setFMUstate(ref)  # states still work
    st = a.s.deSerializeFMUstate(good)
    a.s.setFMUstate(st)
    assert_still_works(a)
    a.free()


def test_empty_bytes_are_refused(fmu):
    a = Inst(fmu, Omega0=5.0)
    buf = (ctypes.c_char * 1)()
    state = ctypes.c_void_p()
    assert a.s.dll.fmi2DeSerializeFMUstate(a.s.component, buf, ctypes.c_size_t(0), ctypes.byref(state)) == ERROR
    assert_still_works(a)
    a.free()


def test_state_of_an_instance_with_other_fixed_parameters_is_refused(fmu):
    a = Inst(fmu, V=1.6, Omega0=5.0, n_patch=80)
    a.step(10)
    st = a.s.getFMUstate()
    b = Inst(fmu, V=1.6, Omega0=5.0)
    b.step(3)
    psi = b.get("psi")
    refused(b.s.setFMUstate, st)
    assert b.get("psi") == psi
    assert any("n_patch" in m for m in b.log)
    assert_still_works(b)
    a.s.freeFMUstate(st)
    a.free()
    b.free()


def test_stale_and_foreign_state_pointers_are_refused_not_dereferenced(fmu):
    a = Inst(fmu, V=1.6, Omega0=5.0)
    a.step(5)
    st = a.s.getFMUstate()
    a.s.freeFMUstate(st)
    refused(a.s.setFMUstate, st)                             # freed
    refused(a.s.setFMUstate, ctypes.c_void_p(0x12345678))   # never handed out
    assert a.s.dll.fmi2FreeFMUstate(a.s.component, ctypes.byref(ctypes.c_void_p(0x12345678))) == ERROR
    assert_still_works(a)
    a.free()


def test_state_restored_after_a_refusal_is_bit_exact(fmu):
    a = Inst(fmu, V=1.3, Omega0=18.0)
    a.step(100)
    st = a.s.getFMUstate()
    ref = [a.step() for _ in range(50)]
    a.s.setFMUstate(st)
    refused(a.set, "V", -1.0)
    refused(a.s.deSerializeFMUstate, b"{}")
    again = [a.step() for _ in range(50)]
    assert ref == again
    a.free()


# ---- memory over many instances ------------------------------------------------------------------
CYCLES = textwrap.dedent("""
    import ctypes, gc, sys
    from fmpy import read_model_description, extract
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
    md = read_model_description(sys.argv[1]); d = extract(sys.argv[1])
    vr = {v.name: v.valueReference for v in md.modelVariables}
    s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="m")
    cb = fmi2CallbackFunctions()  # one set for all cycles; the refused calls below log errors: not printed
    cb.logger = fmi2CallbackLoggerTYPE(lambda *args: None)
    def rss():
        return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1])
    vr_V, bad_V = (ctypes.c_uint * 1)(vr["V"]), (ctypes.c_double * 1)(-1.0)  # (new ctypes array types are
    def cycle():                                                               #  cyclic garbage of the host)
        s.instantiate(callbacks=cb); s.setupExperiment(startTime=0); s.enterInitializationMode()
        s.exitInitializationMode(); s.doStep(0, 0.005)
        assert s.dll.fmi2SetReal(s.component, vr_V, 1, bad_V) == 3
        st = s.getFMUstate(); st2 = s.deSerializeFMUstate(s.serializeFMUstate(st)); s.setFMUstate(st2)
        s.freeFMUstate(st); s.freeFMUstate(st2); s.terminate(); s.fmi2FreeInstance(s.component)
    for _ in range(50):
        cycle()
    marks, p0 = [], len(sys.path)
    for i in range(int(sys.argv[2]) + 1):
        if i % (int(sys.argv[2]) // 2) == 0:
            gc.collect(); marks.append(rss())
        if i < int(sys.argv[2]):
            cycle()
    print(marks[1] - marks[0], marks[2] - marks[1], len(sys.path) - p0)
""")


def test_memory_does_not_grow_over_1000_instantiate_free_cycles(tyre_fmu):
    n = 1000
    out = subprocess.run([sys.executable, "-c", CYCLES, str(tyre_fmu), str(n)], capture_output=True, text=True,
                         timeout=600, env={**os.environ, "PYTHONPATH": ""})
    assert out.returncode == 0, out.stderr[-2000:]
    first_kb, second_kb, path_growth = map(int, out.stdout.split())
    # each cycle: instantiate, initialise, step, a refused set, get/serialize/deserialize/set/free states,
    # free. Measured (docs/fmu-hosts.md 5): 130-170 kB over cycles 50-550 (the same as the slave class
    # alone in plain Python, no FMI: allocator warm-up), 0-35 kB over 550-1050; with pythonfmu's binary
    # (findClass and log-message leaks, slave instances left to the cyclic GC) 1.42-1.46 MB and 0.52-0.55 MB.
    assert first_kb < 0.6 * n / 2, f"RSS grew {first_kb} kB over cycles 50-550"
    assert second_kb < 0.2 * n / 2, f"RSS grew {second_kb} kB over cycles 550-1050"
    assert path_growth == 0
