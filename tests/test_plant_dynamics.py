"""Dynamics: linear stability by two methods, nonlinear decay/growth, bistability, convergence, steps."""
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from tyre_caster import ParameterError, PlantError, TyreCasterPlant, TyreParameters
from tyre_caster.parameters import DAMPING_OPTIONS
from tyre_caster.linear import characteristic_function, critical_speed, spectral_abscissa
from tyre_caster.simulate import simulate

P = TyreParameters()


@pytest.fixture(scope="module")
def v_cr():
    return critical_speed(P)


@pytest.mark.parametrize("damping", ["material", "edge", "none"])
def test_critical_speed_two_independent_methods_agree(damping):
    p = P.with_(damping=damping)
    a = critical_speed(p, method="characteristic")
    b = critical_speed(p, method="spectral")
    assert a.V_cr == pytest.approx(b.V_cr, rel=1e-3)
    assert a.omega == pytest.approx(b.omega, rel=1e-3)
    assert 1.7 < a.V_cr < 2.1  # the seed: "V ~ 1.9 m/s"


def test_an_unknown_method_of_the_linear_analysis_is_refused_by_name():
    for bad in (None, "Spectral", ""):
        with pytest.raises(ValueError, match="method="):
            critical_speed(P, method=bad)


def test_spectral_discretisation_is_converged_and_matches_characteristic_roots(v_cr):
    p = P.with_(V=1.5)
    lam = spectral_abscissa(p, 40)
    assert spectral_abscissa(p, 60) == pytest.approx(lam, rel=1e-8)
    assert abs(characteristic_function(lam, p)) < 1e-6 * abs(p.J_A * lam**2)


@pytest.mark.parametrize("factor, grows", [(0.97, False), (1.03, True)])
def test_nonlinear_model_decays_below_and_grows_above_v_cr(v_cr, factor, grows):
    run = simulate(P.with_(V=factor * v_cr.V_cr), T=6.0, psi0=1e-4)
    early = np.abs(run.data["psi"][:500]).max()
    late = np.abs(run.data["psi"][-500:]).max()
    assert (late > early) == grows
    assert not np.any(run.data["full_sliding"])


@pytest.mark.parametrize("damping", DAMPING_OPTIONS)
def test_nonlinear_growth_rate_matches_linear_rate(damping):
    """Small-amplitude envelope growth at 1.03 V_cr equals Re(lambda) of the linear model, for every
    relaxation-zone damping option (the nonlinear kernel implements each one on its own)."""
    p = P.with_(damping=damping)
    p = p.with_(V=1.03 * critical_speed(p).V_cr)
    lam = spectral_abscissa(p)
    run = simulate(p, T=6.0, psi0=1e-5)
    per = run.periods
    sel = per.t_start > 2.0
    rate = np.polyfit(per.t_start[sel], np.log(per.amplitude[sel]), 1)[0]
    assert rate == pytest.approx(lam.real, rel=0.1)
    assert np.mean(per.omega[sel]) == pytest.approx(abs(lam.imag), rel=0.01)


def _settled_amplitude(p, T=25.0, Omega0=18.0):
    run = simulate(p, T=T, Omega0=Omega0)
    return float(np.mean(run.periods.amplitude[-15:])), run


def test_bistability_below_v_cr_and_fold():
    V = 1.5
    small = simulate(P.with_(V=V), T=8.0, Omega0=0.5)
    assert np.abs(small.data["psi"][-500:]).max() < 0.2 * np.abs(small.data["psi"]).max()
    A, run = _settled_amplitude(P.with_(V=V))
    assert math.radians(10) < A < math.radians(60)
    # the same large excitation decays well below the fold
    A_low, _ = _settled_amplitude(P.with_(V=1.0), T=10.0)
    assert A_low < math.radians(0.5)


def test_stable_amplitude_converged_when_step_halved():
    p = P.with_(V=1.5)
    A1, _ = _settled_amplitude(p)
    A2, _ = _settled_amplitude(p.with_(n_patch=2 * p.n_patch))
    assert A1 == pytest.approx(A2, rel=0.01)


def test_small_cycle_never_declares_full_sliding(v_cr):
    """0.01 deg oscillation near V_cr: sliding regions exist but are tiny; no false full sliding."""
    run = simulate(P.with_(V=0.99 * v_cr.V_cr), T=3.0, psi0=math.radians(0.01))
    assert not np.any(run.data["full_sliding"])
    moving = np.abs(run.data["psi"]) > 1e-7
    assert np.all(np.isfinite(run.data["x_R"][moving]))


def test_variable_steps_match_constant_steps_within_integration_error():
    p = P.with_(V=1.6)
    h = p.step
    T = 0.6

    def run(steps, params=p):
        pl = TyreCasterPlant(params, Omega0=18.0)
        ts, ps = [], []
        for dt in steps:
            pl.step(dt)
            ts.append(pl.time)
            ps.append(pl.psi)
        return np.array(ts), np.array(ps)

    n = int(T / h)
    t_c, psi_c = run([h] * n)
    t_f, psi_f = run([h / 2] * (2 * n), p.with_(n_patch=2 * p.n_patch))
    mixed = [0.37 * h, 1.0 * h, 0.63 * h] * n
    t_m, psi_m = run(mixed[: int(np.searchsorted(np.cumsum(mixed), T))])
    psi_m_i = np.interp(t_c, t_m, psi_m)
    psi_f_i = np.interp(t_c, t_f, psi_f)
    sel = t_c < t_m[-1]
    err_const = np.max(np.abs(psi_c - psi_f_i)[sel])
    err_mixed = np.max(np.abs(psi_m_i - psi_f_i)[sel])
    assert err_const > 0
    assert err_mixed < 3 * err_const + 1e-6


def test_communication_steps_far_below_the_internal_step_keep_the_delay_history():
    """Steps of a quarter of the internal step need more history nodes over the delay window than
    the buffer first holds, so it grows: the run is the same as with whole internal steps, within
    their integration error (not a crash, not a truncated delay)."""
    p = P.with_(V=1.6)
    h, T = p.step, 0.6

    def run(dt):
        pl = TyreCasterPlant(p, Omega0=18.0)
        cap = pl._s.H.shape[1]
        ts, ps = [], []
        while pl.time < T - 1e-12:
            pl.step(dt)
            ts.append(pl.time)
            ps.append(pl.psi)
        return np.array(ts), np.array(ps), cap, pl._s.H.shape[1]

    t_c, psi_c, _, _ = run(h)
    t_q, psi_q, cap, grown = run(h / 4)
    assert grown > cap                        # the growth path was taken
    err = np.max(np.abs(np.interp(t_c, t_q, psi_q) - psi_c))
    assert err < 0.02 * np.max(np.abs(psi_c))  # h is the integration step the model is converged at


@pytest.mark.parametrize("name, value", [("V", 0.0), ("V", -1.0), ("a", 0.0), ("k", -1.0), ("sigma", 0.0),
                                         ("J_A", 0.0), ("F_z", -600.0), ("mu", 0.0), ("mu_0", 0.5),
                                         ("b", -0.1), ("b_t", -1.0), ("V", float("nan")),
                                         ("l", float("inf")), ("damping", "viscous"), ("V", 30.5),
                                         ("split_rear", "no"), ("split_rear", 1), ("n_patch", True),
                                         ("n_patch", 7), ("n_patch", 2001), ("n_patch", 60.0), ("a", "0.05")])
def test_bad_parameters_name_the_parameter(name, value):
    with pytest.raises(ParameterError, match=name):
        TyreParameters(**{name: value})


@pytest.mark.parametrize("args, option", [
    (["simulate", "--V", "1e6", "--T", "1", "--out", "x.csv"], "--V"),
    (["simulate", "--V", "1.5", "--T", "inf", "--out", "x.csv"], "--T"),
    (["simulate", "--V", "1.5", "--T", "1e12", "--out", "x.csv"], "--T"),
    (["simulate", "--V", "1.5", "--T", "1", "--dt", "1e-300", "--out", "x.csv"], "--dt"),
    (["simulate", "--V", "1.5", "--T", "1", "--out", "missing/x.csv"], "--out"),
    (["simulate", "--V", "1.5", "--T", "1", "--out", "/proc/x.csv"], "--out"),  # unwritable even for root
    (["critical-speed", "--V-min", "0"], "--V-min"),
    (["critical-speed", "--V-min", "3", "--V-max", "1"], "--V-max")])
def test_cli_options_are_checked_before_any_work(args, option, tmp_path, monkeypatch, capsys):
    from tyre_caster.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    assert f"option {option}=" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_cli_out_check_leaves_an_existing_file_as_it_was_and_makes_none(tmp_path):
    from tyre_caster.cli import _can_write

    kept = tmp_path / "kept.csv"
    kept.write_text("old run\n")
    assert _can_write(kept) and kept.read_text() == "old run\n"  # probed by appending nothing
    assert _can_write(tmp_path / "new.csv") and not (tmp_path / "new.csv").exists()
    assert not _can_write(Path("/proc/new.csv"))


def test_cli_range_messages_say_whether_the_lower_bound_is_allowed(tmp_path, monkeypatch, capsys):
    from tyre_caster.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["critical-speed", "--V-min", "0"]) == 2
    assert "option --V-min=0.0 out of range: (0, 30]" in capsys.readouterr().err      # open: V > 0
    assert main(["simulate", "--V", "1.5", "--T", "1", "--dt", "1e-7", "--out", "x.csv"]) == 2
    assert "option --dt=1e-07 out of range: [1e-06, 1]" in capsys.readouterr().err     # closed: dt >= 1e-6


def test_cli_critical_speed_is_the_linear_analysis(capsys):
    """`tyre-caster critical-speed --json` (the study's critical_command) prints the first loss of
    stability of the linear analysis with its frequency; text output names every boundary; a range
    without one is exit status 1 with a message, not an empty answer."""
    from tyre_caster.cli import main
    from tyre_caster.linear import critical_speeds

    assert main(["critical-speed", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    first = next(c for c in critical_speeds(P, V_min=0.2, V_max=12.0) if c.loses_stability)
    assert doc["V_cr"] == pytest.approx(first.V_cr, rel=1e-12) and doc["omega"] == pytest.approx(first.omega, rel=1e-12)
    assert doc["frequency_Hz"] == pytest.approx(first.omega / (2 * math.pi), rel=1e-12)
    assert doc["damping_option"] == "material" and doc["boundaries"][0]["V_cr"] == pytest.approx(first.V_cr)
    assert main(["--damping", "edge", "critical-speed"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("damping option: edge\n") and "rectilinear motion loses stability" in text
    assert main(["critical-speed", "--V-min", "0.2", "--V-max", "0.5"]) == 1
    assert "no loss of stability in [0.2, 0.5] m/s" in capsys.readouterr().err


def test_cli_critical_speed_set_overrides_a_parameter(capsys):
    """`critical-speed --set l=0.06` is the linear analysis of TyreParameters(l=0.06); repeatable."""
    from tyre_caster.cli import SETTABLE, main
    from tyre_caster.linear import critical_speeds

    assert main(["critical-speed", "--json", "--set", "l=0.06"]) == 0
    doc = json.loads(capsys.readouterr().out)
    first = next(c for c in critical_speeds(TyreParameters(l=0.06)) if c.loses_stability)
    assert doc["V_cr"] == pytest.approx(first.V_cr, rel=1e-12) and doc["omega"] == pytest.approx(first.omega, rel=1e-12)
    assert doc["set"] == {"l": 0.06} and abs(doc["V_cr"] - critical_speed(P).V_cr) > 0.1  # it did change
    assert main(["critical-speed", "--set", "l=0.06", "--set", "b_t=1.0"]) == 0
    text = capsys.readouterr().out
    assert "parameters set: l=0.06, b_t=1.0" in text
    assert f"{next(c for c in critical_speeds(TyreParameters(l=0.06, b_t=1.0)) if c.loses_stability).V_cr:.6f}" in text
    assert set(SETTABLE) == {"a", "l", "J_A", "k", "b", "sigma", "F_z", "mu_0", "mu", "b_t"}


@pytest.mark.parametrize("item, needles", [
    ("ll=0.06", ["--set ll", "unknown parameter", "known: a, l, J_A"]),   # unknown: the known ones listed
    ("l=abc", ["--set l='abc'", "must be a number"]),
    ("l", ["--set 'l'", "NAME=VALUE"]),
    ("a=-0.01", ["parameter a=-0.01", "must be > 0"]),                   # range: TyreParameters' own check
    ("sigma=nan", ["parameter sigma=nan", "finite"]),
    ("mu=2", ["mu_0=1.5", "must be >= mu=2.0"]),
    ("V=2", ["--set V", "--V-min"])])
def test_cli_critical_speed_set_refuses_bad_input_before_any_work(item, needles, capsys, monkeypatch):
    import tyre_caster.cli as cli

    monkeypatch.setattr(cli, "critical_speeds", lambda *a, **k: pytest.fail("work started before the check"))
    assert cli.main(["critical-speed", "--set", item]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and all(n in err for n in needles), err
    assert cli.main(["critical-speed", "--set", "l=0.06", "--set", "l=0.07"]) == 2
    assert "--set l: given twice" in capsys.readouterr().err


def test_cli_simulate_writes_the_run_and_reports_its_last_period(tmp_path, capsys):
    """The initial angle reaches the plant as a number, the CSV holds the run, and the summary's
    frequency is the last period's omega / 2 pi."""
    from tyre_caster.cli import main

    out = tmp_path / "run.csv"
    assert main(["simulate", "--V", "2.2", "--T", "3", "--psi0", "0.02", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    run = simulate(P.with_(V=2.2), 3.0, psi0=0.02)
    f = re.search(r"frequency (\S+) Hz", said).group(1)
    assert float(f) == pytest.approx(run.periods.omega[-1] / (2 * math.pi), abs=1e-4)
    data = np.genfromtxt(out, delimiter=",", names=True)
    assert data["psi"][0] == pytest.approx(0.02, rel=1e-6) and data["t"][-1] == pytest.approx(run.t[-1])


def test_bad_step_and_input_are_rejected():
    pl = TyreCasterPlant(P)
    with pytest.raises(ParameterError, match="dt"):
        pl.step(0.0)
    with pytest.raises(ParameterError, match="M_ctrl"):
        pl.step(0.01, M_ctrl=float("nan"))
    with pytest.raises(ParameterError, match="psi0"):
        TyreCasterPlant(P, psi0=float("nan"))
    for dt in (0.0, -0.1, 2.0):   # an output interval in (0, T]
        with pytest.raises(ParameterError, match="dt"):
            simulate(P, 1.0, dt=dt)


def test_a_plant_state_through_json_continues_exactly_where_it_was_taken():
    """PlantState.to_dict / from_dict (the FMU's serialised state): the state taken mid-run, written as
    JSON and read back into a new plant, continues bit for bit like the uninterrupted run."""
    from tyre_caster.plant import PlantState

    def steps(pl, n):
        return [(pl.step(0.01, M_ctrl=0.2 * (k % 3)), pl.psi, pl.Omega)[1:] for k in range(n)]

    a = TyreCasterPlant(P.with_(V=1.5), Omega0=8.0)
    steps(a, 37)
    text = json.dumps(a.get_state().to_dict())
    rest = steps(a, 40)
    b = TyreCasterPlant(P.with_(V=1.5))
    b.set_state(PlantState.from_dict(json.loads(text)))
    assert steps(b, 40) == rest and b.time == a.time


def test_a_plant_that_leaves_its_domain_stops_with_the_reason_in_words():
    pl = TyreCasterPlant(P.with_(V=1.5))
    with pytest.raises(PlantError, match=r"plant stopped at t=\S+ s: material flow through the patch is not monotone"):
        for _ in range(200):
            pl.step(0.01, M_ctrl=2000.0)   # a torque no tyre holds: |psi| grows past the model's domain
    with pytest.raises(ParameterError, match=r"^parameter t0=inf must be a finite number"):
        TyreCasterPlant(P, t0=math.inf)


def test_cli_help_names_the_program_and_its_commands(capsys):
    from tyre_caster.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: tyre-caster ") and "linear stability boundary of the rectilinear motion" in text
    assert "open-loop run from an initial yaw angle/rate" in text


def test_periods_start_at_the_rates_upward_zero_crossings_interpolated_between_samples():
    """psi = off + A sin(w t + ph), sampled coarsely: each period starts where Omega = dpsi/dt
    crosses zero upwards (w t + ph = 3 pi / 2 mod 2 pi, interpolated between the samples), lasts
    2 pi / w, and has the sine's amplitude and offset (within the sampling of its extremes)."""
    from tyre_caster.simulate import per_period

    A, off, w, ph, dt = 0.3, 0.05, 7.0, 0.4, 0.01
    t = np.arange(0.0, 5.0, dt)
    per = per_period(t, off + A * np.sin(w * t + ph), A * w * np.cos(w * t + ph))
    k = np.arange(len(per.t_start))
    first = (1.5 * np.pi - ph) / w
    assert len(k) >= 4
    assert per.t_start == pytest.approx(first + k * 2 * np.pi / w, abs=(w * dt) ** 2 * dt)  # linear interpolation
    assert per.omega == pytest.approx(w, rel=1e-4)
    assert per.amplitude == pytest.approx(A, rel=(w * dt) ** 2) and per.offset == pytest.approx(off, abs=A * (w * dt) ** 2)
