"""The emulated rig (cbc_master/rig_emulator.py): its statistics measured from its own output and
compared with what the settings say (RMS, quantisation step, latency, lag, band limit, the derived
rate's filter), and its determinism. The expected values are closed forms of the settings, not
numbers taken from the emulator."""
import math

import numpy as np
import pytest
from pydantic import ValidationError

from cbc_master.rig_emulator import Emulator, RigEmulator, ar1_coefficient

DT = 0.005


def emulator(**kw) -> RigEmulator:
    return RigEmulator(Emulator(**kw), DT)


def test_angle_noise_has_the_stated_rms_and_no_bias():
    e = emulator(angle_noise=1e-3, seed=3)
    x = np.array([e.sense(0.25, 0.0)[0] for _ in range(40000)]) - 0.25
    assert abs(x.std() / 1e-3 - 1) < 0.02          # RMS within 2 % (sampling error ~0.35 %)
    assert abs(x.mean()) < 4 * 1e-3 / math.sqrt(x.size)
    assert abs(np.corrcoef(x[1:], x[:-1])[0, 1]) < 0.03  # white


def test_quantisation_step_is_one_encoder_count():
    counts = 4096
    e = emulator(counts_per_revolution=counts)
    q = 2 * math.pi / counts
    assert e.s.quantum == pytest.approx(q, rel=1e-15)
    true = np.linspace(-0.3, 0.3, 20011)
    meas = np.array([e.sense(x, 0.0)[0] for x in true])
    assert np.max(np.abs(meas - true)) <= 0.5 * q * (1 + 1e-9)
    steps = np.diff(np.unique(meas))
    assert np.allclose(steps, q, rtol=1e-9)
    assert np.allclose(meas / q, np.round(meas / q), atol=1e-9)  # whole counts only
    deg = emulator(counts_per_revolution=360, angle_per_revolution=360.0)
    assert deg.sense(10.4, 0.0)[0] == 10.0 and deg.sense(10.6, 0.0)[0] == 11.0


@pytest.mark.parametrize("k", [1, 3])
def test_latency_delays_the_command_by_k_steps(k):
    e = emulator(latency=k)
    cmds = [float(i + 1) for i in range(10)]
    out = [e.actuate(c) for c in cmds]
    assert out == [0.0] * k + cmds[:-k]


def test_lag_is_a_first_order_step_response_and_saturation_clips():
    tau = 0.02
    e = emulator(lag=tau, torque_limit=2.0)
    out = np.array([e.actuate(5.0) for _ in range(40)])  # clipped to 2, then lagged
    t = DT * np.arange(1, 41)
    assert np.allclose(out, 2.0 * (1 - np.exp(-t / tau)), rtol=1e-12, atol=1e-15)
    e = emulator(torque_limit=2.0)
    assert [e.actuate(u) for u in (-3.0, -1.5, 0.5, 9.0)] == [-2.0, -1.5, 0.5, 2.0]


def test_disturbance_has_the_stated_rms_and_band_limit():
    sigma, fc = 0.16, 10.0
    e = emulator(disturbance_rms=sigma, disturbance_bandwidth=fc, seed=11)
    d = np.array([e.actuate(0.0) for _ in range(200000)])
    a = ar1_coefficient(fc, DT)
    # the effective number of independent samples of an AR(1) series: n (1 - a) / (1 + a)
    n_eff = d.size * (1 - a) / (1 + a)
    assert abs(d.std() / sigma - 1) < 4 / math.sqrt(2 * n_eff)
    assert abs(np.corrcoef(d[1:], d[:-1])[0, 1] - a) < 0.01
    assert a == pytest.approx(math.exp(-2 * math.pi * fc * DT))


def test_derived_rate_follows_a_first_order_filter_of_the_difference():
    """For a sine angle the derived rate's steady amplitude and phase are those of the backward
    difference followed by the sampled first-order low-pass (a transfer function, computed here)."""
    fc, f = 30.0, 3.5
    e = emulator(rate="derived", rate_filter=fc)
    n = 4000
    t = DT * np.arange(n)
    w = 2 * math.pi * f
    v = np.array([e.sense(math.sin(w * ti), 0.0)[1] for ti in t])
    a = ar1_coefficient(fc, DT)
    z = np.exp(1j * w * DT)
    H = (1 - 1 / z) / DT * (1 - a) / (1 - a / z)
    expected = np.imag(H * np.exp(1j * w * t))
    assert np.max(np.abs(v[2000:] - expected[2000:])) < 1e-9


def test_measured_rate_noise_and_sample_and_hold():
    e = emulator(rate="measured", rate_noise=0.05, seed=2)
    r = np.array([e.sense(0.0, 1.0)[1] for _ in range(40000)]) - 1.0
    assert abs(r.std() / 0.05 - 1) < 0.02
    e = emulator(sample_steps=4)
    seen = [e.sense(float(i), float(-i)) for i in range(12)]
    assert seen == [(float(4 * (i // 4)), float(-4 * (i // 4))) for i in range(12)]


def test_same_seed_and_key_give_the_same_noise_and_the_state_round_trips():
    kw = dict(angle_noise=1e-3, disturbance_rms=0.1, counts_per_revolution=4096, rate="derived", latency=2, seed=5)

    def run(e, n=200):
        return [(e.sense(0.1 * math.sin(0.1 * i), 0.0), e.actuate(float(i))) for i in range(n)]

    a, b = emulator(**kw), emulator(**kw)
    a.reseed("request", "k1")
    b.reseed("request", "k1")
    assert run(a) == run(b)
    c = emulator(**kw)
    c.reseed("request", "k2")
    assert run(c) != run(emulator(**kw))
    d = emulator(**{**kw, "seed": 6})
    d.reseed("request", "k1")
    a.reseed("request", "k1")
    assert run(d) != run(a)
    # a snapshot of the state continues the same stream
    a.reseed("x")
    run(a, 50)
    st = a.state()
    first = run(a)
    a.set_state(st)
    assert run(a) == first


def test_bad_settings_name_the_key_and_range():
    for kw, key in ((dict(angle_noise=-1.0), "angle_noise"), (dict(latency=-1), "latency"),
                    (dict(rate="filtered"), "rate"), (dict(parameter_ripple=0.9), "parameter_ripple"),
                    (dict(torque_limit=0.0), "torque_limit"), (dict(disturbance_bandwidth=math.inf),
                                                               "disturbance_bandwidth")):
        with pytest.raises(ValidationError) as err:
            Emulator(**kw)
        assert key in str(err.value)
