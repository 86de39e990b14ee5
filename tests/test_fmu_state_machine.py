"""FMI 2.0's co-simulation state machine, kept by the tyre FMU (issue 27 item 7; docs/fmu.md, "Call order").

Through fmpy's low-level FMU2Slave on the real FMU the test session builds: every call the standard does
not allow in the current state returns fmi2Error, logs why and changes nothing (the serialized FMU state is
byte-identical before and after); a refused step size (0, negative, NaN, inf, or more internal steps than
the stated limit) is an fmi2Error that leaves the instance as it was, so the next valid doStep continues
the run bit for bit; a failed step leaves the instance in stepFailed until a state is restored; a state
taken before initialisation makes an initialised instance instantiated again. fmi2Error needs the FMU's C
shim (pythonfmu alone cannot return it): the tests skip when the FMU was built without one.
"""
import ctypes
import math
import subprocess
import sys
import textwrap

import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2LastSuccessfulTime, fmi2Terminated

from tyre_fmu_instance import TyreInstance, low_level

OK, DISCARD, ERROR = 0, 2, 3
MAX_INTERNAL_STEPS = 100_000  # the limit docs/fmu.md states (shimmy_tyrecaster_slave.MAX_INTERNAL_STEPS)
DT = 0.005

INSTANTIATED, INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED = (
    "instantiated", "initializationMode", "stepComplete", "stepFailed", "terminated")
STATES = (INSTANTIATED, INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED)


@pytest.fixture(scope="module")
def fmu(tyre_fmu):
    return low_level(tyre_fmu)


def status(fn, *args):
    """The FMI status of fn(*args): fmpy raises for anything worse than fmi2Warning."""
    try:
        fn(*args)
    except FMICallException as e:
        return e.status
    return OK


class Inst(TyreInstance):
    """With its own clock and the outputs a step records."""

    prefix = "fsm"

    def real(self, *names):
        return self.s.getReal([self.vr[n] for n in names])

    def outputs(self):
        return tuple(self.real("psi", "Omega", "F_tyre", "M_tyre", "q_L", "x_L", "x_R", "x_R2"))

    def step(self, n=1, dt=DT):
        rows = []
        for _ in range(n):
            self.s.doStep(self.t, dt)
            self.t += dt
            rows.append(self.outputs())
        return rows

    def state_bytes(self):
        """The serialized FMU state: everything the instance is (FMI state, plant, values)."""
        st = self.s.getFMUstate()
        data = bytes(self.s.serializeFMUstate(st))
        self.s.freeFMUstate(st)
        return data

    def terminated_flag(self):
        return self.s.getBooleanStatus(fmi2Terminated)



def same(a, b):
    """Rows of outputs equal bit for bit (NaN where a region is absent equals NaN)."""
    return len(a) == len(b) and all(
        len(x) == len(y) and all(u == v or (math.isnan(u) and math.isnan(v)) for u, v in zip(x, y))
        for x, y in zip(a, b))


def in_state(fmu, state):
    """A fresh instance (V = 1.3, Omega0 = 18: a large orbit) brought into one FMI 2.0 state."""
    a = Inst(fmu, init=False, V=1.3, Omega0=18.0)
    if state == INSTANTIATED:
        return a
    a.s.setupExperiment(startTime=0.0)
    a.s.enterInitializationMode()
    if state == INIT_MODE:
        return a
    a.s.exitInitializationMode()
    a.step(3)
    if state == TERMINATED:
        a.s.terminate()
    elif state == STEP_FAILED:
        a.s.setReal([a.vr["M_ctrl"]], [1000.0])  # a torque that turns the wheel out of the model's domain
        for _ in range(50):
            st = status(a.s.doStep, a.t, DT)
            if st != OK:
                break
            a.t += DT
        assert st == DISCARD, f"the plant did not fail (status {st})"
        assert any("failed" in m for m in a.log)
    return a


def restore_own_state(a):
    """fmi2SetFMUstate of a state taken just now: allowed in every state (and it stays in that state)."""
    st = a.s.getFMUstate()
    try:
        a.s.setFMUstate(st)
    finally:
        a.s.freeFMUstate(st)


# FMI 2.0 co-simulation, section 4.2.4: the states in which each call is allowed (and, for fmi2Set*, the
# causality/variability rules: a fixed parameter before initialisation only, inputs and tunable parameters
# also in stepComplete, outputs never)
TABLE = {
    "fmi2SetupExperiment": ({INSTANTIATED}, lambda a: a.s.setupExperiment(startTime=0.0)),
    "fmi2EnterInitializationMode": ({INSTANTIATED}, lambda a: a.s.enterInitializationMode()),
    "fmi2ExitInitializationMode": ({INIT_MODE}, lambda a: a.s.exitInitializationMode()),
    "fmi2DoStep": ({STEP_COMPLETE}, lambda a: a.s.doStep(a.t, DT)),
    "fmi2Terminate": ({STEP_COMPLETE, STEP_FAILED}, lambda a: a.s.terminate()),
    "fmi2GetReal": ({INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED}, lambda a: a.real("psi", "V")),
    "fmi2GetInteger": ({INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED},
                       lambda a: a.s.getInteger([a.vr["n_patch"]])),
    "fmi2GetBoolean": ({INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED},
                       lambda a: a.s.getBoolean([a.vr["full_sliding"]])),
    "fmi2SetReal(input M_ctrl)": ({INSTANTIATED, INIT_MODE, STEP_COMPLETE},
                                  lambda a: a.s.setReal([a.vr["M_ctrl"]], [0.1])),
    "fmi2SetReal(tunable V)": ({INSTANTIATED, INIT_MODE, STEP_COMPLETE}, lambda a: a.s.setReal([a.vr["V"]], [1.3])),
    "fmi2SetReal(fixed a)": ({INSTANTIATED, INIT_MODE}, lambda a: a.s.setReal([a.vr["a"]], [0.054])),
    "fmi2SetInteger(fixed n_patch)": ({INSTANTIATED, INIT_MODE}, lambda a: a.s.setInteger([a.vr["n_patch"]], [60])),
    "fmi2SetBoolean(fixed split_rear)": ({INSTANTIATED, INIT_MODE},
                                         lambda a: a.s.setBoolean([a.vr["split_rear"]], [True])),
    "fmi2SetReal(output psi)": (set(), lambda a: a.s.setReal([a.vr["psi"]], [0.0])),
    "fmi2GetFMUstate": (set(STATES), lambda a: a.s.freeFMUstate(a.s.getFMUstate())),
    "fmi2SetFMUstate": (set(STATES), lambda a: restore_own_state(a)),
    "fmi2SetDebugLogging": (set(STATES), lambda a: a.s.setDebugLogging(True, [])),
    "fmi2Reset": (set(STATES), lambda a: a.s.reset()),
    "fmi2GetRealStatus": ({STEP_COMPLETE, STEP_FAILED, TERMINATED},
                          lambda a: a.s.getRealStatus(fmi2LastSuccessfulTime)),
    "fmi2GetBooleanStatus": ({STEP_COMPLETE, STEP_FAILED, TERMINATED}, lambda a: a.terminated_flag()),
}


def test_every_call_is_allowed_exactly_in_the_states_fmi_2_allows_and_a_refusal_changes_nothing(fmu):
    wrong = []
    for state in STATES:
        for name, (allowed, call) in TABLE.items():
            a = in_state(fmu, state)
            before = a.state_bytes()
            a.log.clear()
            got = status(call, a)
            if state in allowed:
                if got != OK:
                    wrong.append(f"{name} in {state}: status {got}, expected fmi2OK; log {a.log[-2:]}")
            else:
                if got != ERROR:
                    wrong.append(f"{name} in {state}: status {got}, expected fmi2Error")
                elif not any("[3]" in m and (f"not allowed in state {state}" in m or "is fixed" in m
                                             or "is an output" in m) for m in a.log):
                    wrong.append(f"{name} in {state}: fmi2Error without a message naming the state: {a.log}")
                if a.state_bytes() != before:
                    wrong.append(f"{name} in {state}: refused, but the FMU state changed")
            a.free()
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("h", [0.0, -0.005, math.nan, math.inf])
def test_a_refused_step_size_is_an_error_and_the_next_valid_step_continues_the_run(fmu, h):
    a, ref = Inst(fmu, V=1.3, Omega0=18.0), Inst(fmu, V=1.3, Omega0=18.0)
    assert same(a.step(20), ref.step(20))
    before, out = a.state_bytes(), a.outputs()
    assert status(a.s.doStep, a.t, h) == ERROR
    assert any("[3]" in m and "communicationStepSize" in m for m in a.log)
    assert a.state_bytes() == before and same([a.outputs()], [out])
    assert a.terminated_flag() is False
    assert same(a.step(40), ref.step(40))  # every later valid step works, bit for bit as without the refusal
    a.free()
    ref.free()


def test_a_step_needing_more_internal_steps_than_the_limit_is_refused_naming_the_limit(fmu):
    a = Inst(fmu, V=1.6)  # at rest (psi0 = Omega0 = 0): rolling, the cheapest internal step
    a.step(2)
    h_int = 2 * 0.054 / 1.6 / 60  # TyreParameters.step = (2a/V)/n_patch at the defaults
    before = a.state_bytes()
    assert status(a.s.doStep, a.t, (MAX_INTERNAL_STEPS + 1) * h_int) == ERROR
    assert any("[3]" in m and f"limit of {MAX_INTERNAL_STEPS} internal steps" in m for m in a.log), a.log
    assert a.state_bytes() == before
    assert status(a.s.doStep, a.t, MAX_INTERNAL_STEPS * h_int) == OK  # exactly the limit is taken
    assert a.s.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(a.t + MAX_INTERNAL_STEPS * h_int)
    a.free()


HUGE_STEP = textwrap.dedent("""
    import sys, time
    from fmpy import read_model_description, extract
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave
    md = read_model_description(sys.argv[1])
    s = FMU2Slave(guid=md.guid, unzipDirectory=extract(sys.argv[1]),
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="huge")
    s.instantiate(); s.setupExperiment(startTime=0.0); s.enterInitializationMode(); s.exitInitializationMode()
    t = time.perf_counter()
    try:
        s.doStep(0.0, 1e9); st = 0
    except FMICallException as e:
        st = e.status
    print(st, time.perf_counter() - t)
    s.doStep(0.0, 0.005)  # the instance goes on
    print("next ok")
""")


def test_a_huge_step_returns_at_once_with_error(tyre_fmu, fmu):
    try:
        out = subprocess.run([sys.executable, "-c", HUGE_STEP, str(tyre_fmu)], capture_output=True, text=True,
                             timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("doStep(0, 1e9) did not return within 120 s")
    assert out.returncode == 0, out.stderr[-3000:]
    first, second = out.stdout.splitlines()[-2:]
    st, seconds = first.split()
    assert int(st) == ERROR and float(seconds) < 1.0
    assert second == "next ok"


def test_after_terminate_only_getters_states_reset_and_free_are_allowed(fmu):
    a, ref = Inst(fmu, V=1.3, Omega0=18.0), Inst(fmu, V=1.3, Omega0=18.0)
    a.step(10)
    psi = a.real("psi")
    a.s.terminate()
    for call in (lambda: a.s.doStep(a.t, DT), lambda: a.s.setReal([a.vr["M_ctrl"]], [0.2]),
                 lambda: a.s.setReal([a.vr["V"]], [1.4]), a.s.terminate, a.s.enterInitializationMode,
                 a.s.exitInitializationMode, lambda: a.s.setupExperiment(startTime=0.0)):
        assert status(call) == ERROR
    assert a.real("psi") == psi and a.real("V") == [1.3]  # getters are allowed, nothing changed
    a.s.reset()  # back to instantiated: a new run from the start values
    a.set_start()
    a.init()
    assert same(a.step(30), ref.step(30))
    a.free()
    ref.free()


def test_a_failed_step_leaves_the_instance_failed_until_a_state_is_restored(fmu):
    a = Inst(fmu, V=1.3, Omega0=18.0)
    a.step(5)
    good, t_good = a.s.getFMUstate(), a.t
    ref = a.step(20)
    a.s.setFMUstate(good)
    a.t = t_good
    a.s.setReal([a.vr["M_ctrl"]], [1000.0])
    sts = [status(a.s.doStep, t_good + i * DT, DT) for i in range(50)]
    assert DISCARD in sts and a.terminated_flag() is True
    assert status(a.s.doStep, a.t, DT) == ERROR  # stepFailed: doStep is out of order
    assert status(a.s.setReal, [a.vr["M_ctrl"]], [0.0]) == ERROR
    assert any("not allowed in state stepFailed" in m for m in a.log)
    a.s.setFMUstate(good)  # the rollback continues the run
    assert a.terminated_flag() is False
    assert same(a.step(20), ref)
    a.s.freeFMUstate(good)
    a.free()


def test_a_state_taken_before_initialisation_makes_a_running_instance_instantiated_again(fmu):
    ref = Inst(fmu, V=1.3, Omega0=18.0)
    rows = ref.step(40)
    a = Inst(fmu, init=False, V=1.3, Omega0=18.0)
    pre = a.s.getFMUstate()
    data = bytes(a.s.serializeFMUstate(pre))
    a.init()
    a.step(25)
    a.s.setFMUstate(pre)
    assert status(a.s.doStep, a.t, DT) == ERROR  # instantiated again: not initialised
    assert status(a.real, "psi") == ERROR
    a.init()
    assert same(a.step(40), rows)  # the run starts again from the state's start values
    b = Inst(fmu, V=1.3, Omega0=2.0)  # the serialized form carries the FMI state and start values too
    b.step(10)
    b.s.setFMUstate(b.s.deSerializeFMUstate(data))
    assert status(b.s.doStep, b.t, DT) == ERROR
    b.init()
    assert same(b.step(40), rows)
    a.s.freeFMUstate(pre)
    for x in (a, b, ref):
        x.free()


def test_a_state_taken_in_initialisation_mode_is_restored_in_initialisation_mode(fmu):
    a = Inst(fmu, init=False, V=1.3, Omega0=18.0)
    a.s.setupExperiment(startTime=0.0)
    a.s.enterInitializationMode()
    st = a.s.getFMUstate()
    a.s.exitInitializationMode()
    rows = a.step(20)
    a.s.setFMUstate(st)
    assert status(a.s.enterInitializationMode) == ERROR  # already in initialisation mode
    a.s.exitInitializationMode()
    a.t = 0.0
    assert same(a.step(20), rows)
    a.s.freeFMUstate(st)
    a.free()


def test_a_refused_initialisation_stays_in_initialisation_mode_and_can_be_corrected(fmu):
    ref = Inst(fmu, V=1.3, Omega0=18.0)
    a = Inst(fmu, init=False, V=1.3, Omega0=18.0, mu_0=0.5)  # valid alone; mu_0 >= mu is checked at exit
    a.s.setupExperiment(startTime=0.0)
    a.s.enterInitializationMode()
    assert status(a.s.exitInitializationMode) == ERROR
    assert any("mu_0" in m and "initialisation mode" in m for m in a.log)
    assert status(a.s.doStep, 0.0, DT) == ERROR
    a.s.setReal([a.vr["mu_0"]], [1.5])  # a parameter may still be set in initialisation mode
    a.s.exitInitializationMode()
    assert same(a.step(30), ref.step(30))
    a.free()
    ref.free()


def test_status_functions_are_refused_before_initialisation(fmu):
    a = Inst(fmu, init=False)
    value = ctypes.c_double(0.0)
    assert a.s.dll.fmi2GetRealStatus(a.s.component, fmi2LastSuccessfulTime, ctypes.byref(value)) == ERROR
    flag = ctypes.c_int(0)
    assert a.s.dll.fmi2GetBooleanStatus(a.s.component, fmi2Terminated, ctypes.byref(flag)) == ERROR
    assert any("fmi2GetRealStatus is not allowed in state instantiated" in m for m in a.log)
    a.free()
