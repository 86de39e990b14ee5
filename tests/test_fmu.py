"""The tyre FMU through fmpy against the in-process plant (the bundled copy is a separate module)."""
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from cbc_master.fmu import FMUStepError, PlantFMU
from tyre_caster import TyreCasterPlant, TyreParameters


def open_fmu(path, name="plant", **params):
    f = PlantFMU(path, instance_name=name)
    f.instantiate(params)
    return f


def test_validate_fmu_reports_no_problems(tyre_fmu):
    assert validate_fmu(str(tyre_fmu)) == []


def test_capabilities_declared(tyre_fmu):
    f = PlantFMU(tyre_fmu)
    assert f.capabilities.can_get_set_state and f.capabilities.can_serialize_state
    assert f.variables["V"].variability == "tunable"
    assert f.variables["M_ctrl"].causality == "input"
    for name in ("psi", "Omega", "F_tyre", "M_tyre", "q_L", "x_L", "x_R", "x_R2", "full_sliding"):
        assert f.variables[name].causality == "output"
    assert f.variables["psi"].unit == "rad" and f.variables["M_ctrl"].unit == "N.m"


def test_default_experiment_and_declared_speed_range(tyre_fmu):
    md = read_model_description(str(tyre_fmu))
    ex = md.defaultExperiment
    assert (float(ex.startTime), float(ex.stopTime), float(ex.stepSize)) == (0.0, 10.0, 0.005)
    v = {x.name: x for x in md.modelVariables}
    assert (float(v["V"].min), float(v["V"].max)) == (0.01, 30.0)
    assert (int(v["n_patch"].min), int(v["n_patch"].max)) == (8, 2000)


def test_fmu_reproduces_in_process_plant_with_control_input(tyre_fmu):
    dt = 0.004
    plant = TyreCasterPlant(TyreParameters(V=1.6), Omega0=18.0)
    with open_fmu(tyre_fmu, V=1.6, Omega0=18.0) as f:
        for i in range(400):
            m = 0.5 * np.sin(0.1 * i)
            plant.step(dt, m)
            f.set({"M_ctrl": m})
            f.do_step(dt)
            o = plant.outputs()
            for name in ("psi", "Omega", "F_tyre", "M_tyre", "q_L"):
                assert f.get(name) == pytest.approx(o[name], abs=1e-12, rel=1e-12)
            for name in ("x_L", "x_R", "x_R2"):
                a, b = f.get(name), o[name]
                assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, abs=1e-12)
            assert bool(f.get("full_sliding")) == bool(o["full_sliding"])


def _run(f, n, dt=0.005):
    out = []
    for _ in range(n):
        f.do_step(dt)
        out.append((f.get("psi"), f.get("Omega"), f.get("x_R"), f.get("x_R2")))
    return out


def test_state_rollback_and_serialization_are_bit_exact(tyre_fmu):
    with open_fmu(tyre_fmu, V=1.3, Omega0=18.0) as f:
        run_in = _run(f, 300)  # on a large orbit: sliding, split rear, full sliding
        assert any(np.isnan(r[2]) for r in run_in) and any(np.isfinite(r[3]) for r in run_in)
        s = f.get_state()
        a = _run(f, 200)
        f.set_state(s)
        b = _run(f, 200)
        data = f.serialize_state(s)
        f.set_state(f.deserialize_state(data, s[1]))
        c = _run(f, 200)
    assert np.array_equal(np.array(a), np.array(b), equal_nan=True)
    assert np.array_equal(np.array(a), np.array(c), equal_nan=True)


def test_two_instances_at_different_speeds_are_independent(tyre_fmu):
    with open_fmu(tyre_fmu, "A", V=1.6, Omega0=18.0) as f:
        alone_a = _run(f, 150)
    with open_fmu(tyre_fmu, "B", V=2.2, Omega0=1.0) as g:
        alone_b = _run(g, 150)
    f = open_fmu(tyre_fmu, "A2", V=1.6, Omega0=18.0)
    g = open_fmu(tyre_fmu, "B2", V=2.2, Omega0=1.0)
    inter_a, inter_b = [], []
    for _ in range(150):
        inter_a += _run(f, 1)
        inter_b += _run(g, 1)
    f.close()
    g.close()
    assert np.array_equal(np.array(alone_a), np.array(inter_a), equal_nan=True)
    assert np.array_equal(np.array(alone_b), np.array(inter_b), equal_nan=True)
    assert not np.allclose(np.array(inter_a)[:, 0], np.array(inter_b)[:, 0])


def test_tunable_speed_changes_the_dynamics_mid_run(tyre_fmu):
    with open_fmu(tyre_fmu, V=1.6, Omega0=18.0) as f:
        _run(f, 100)
        s = f.get_state()
        ref = _run(f, 50)
        f.set_state(s)
        f.set({"V": 1.4})
        assert f.get("V") == 1.4
        changed = _run(f, 50)
    assert not np.allclose(np.array(ref)[:, 0], np.array(changed)[:, 0])


@pytest.mark.parametrize("params, word", [({"a": -1.0}, "a=-1.0"), ({"mu_0": 0.5}, "mu_0"),
                                          ({"damping_option": 9}, "damping_option")])
def test_bad_parameter_is_logged_and_not_fatal(tyre_fmu, params, word):
    f = PlantFMU(tyre_fmu, instance_name="bad")
    with pytest.raises(FMUStepError) as e:
        f.instantiate(params)
    assert any(word in m for m in e.value.log)
    with pytest.raises(FMUStepError, match="doStep"):
        f.do_step(0.01)  # non-OK status, not a crash
    f.close()
    with open_fmu(tyre_fmu, "after", V=1.6, Omega0=1.0) as g:  # the process lives on
        g.do_step(0.01)
        assert np.isfinite(g.get("psi"))


def test_bad_tunable_value_mid_run_is_refused_and_the_run_goes_on(tyre_fmu):
    with open_fmu(tyre_fmu, V=1.6, Omega0=1.0) as f:
        f.do_step(0.01)
        with pytest.raises(FMUStepError, match="setReal") as e:
            f.set({"V": -2.0})
        assert any("V=-2.0" in m for m in e.value.log)
        assert f.get("V") == 1.6  # the last valid value is kept
        f.do_step(0.01)
        assert np.isfinite(f.get("psi"))


def test_mixed_communication_steps_match_constant_steps(tyre_fmu):
    T = 0.8
    with open_fmu(tyre_fmu, V=1.6, Omega0=18.0) as f:
        t_c, p_c = [], []
        for _ in range(int(round(T / 0.004))):
            f.do_step(0.004)
            t_c.append(f.time)
            p_c.append(f.get("psi"))
    with open_fmu(tyre_fmu, V=1.6, Omega0=18.0, n_patch=240) as f:
        t_r, p_r = [], []
        for _ in range(int(round(T / 0.001))):
            f.do_step(0.001)
            t_r.append(f.time)
            p_r.append(f.get("psi"))
    with open_fmu(tyre_fmu, V=1.6, Omega0=18.0) as f:
        t_m, p_m = [], []
        steps = [0.0013, 0.0041, 0.0007, 0.0029]
        i = 0
        while f.time < T - 0.005:
            f.do_step(steps[i % 4])
            i += 1
            t_m.append(f.time)
            p_m.append(f.get("psi"))
    ref_c = np.interp(t_c, t_r, p_r)
    ref_m = np.interp(t_m, t_r, p_r)
    err_c = np.max(np.abs(np.array(p_c) - ref_c))
    err_m = np.max(np.abs(np.array(p_m) - ref_m))
    assert err_m < 3 * err_c + 1e-6
