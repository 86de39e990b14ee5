"""The plant against known answers: classical stiffnesses, Coulomb saturation, kinematics, scaling laws."""
import math

import numpy as np
import pytest

from tyre_caster import TyreCasterPlant, TyreParameters
from tyre_caster import kernel as K
from tyre_caster.cornering import steady_cornering

P0 = TyreParameters(b=0.0)  # stiffness part only: material damping adds a steady moment (see docs)


def classical_stiffnesses(p: TyreParameters) -> tuple[float, float]:
    """Stretched-string cornering and aligning stiffness (Pacejka), independent of the kernel."""
    a, s, k = p.a, p.sigma, p.k
    return 2 * k * (s + a) ** 2, -2 * k * a * (a**2 / 3 + s * (a + s))


def test_classical_values_are_the_seed_numbers():
    CF, CM = classical_stiffnesses(P0)
    assert CF == pytest.approx(2650.12, abs=0.01)
    assert CM == pytest.approx(-103.29, abs=0.01)


@pytest.mark.parametrize("psi", [1e-8, 1e-9])
def test_small_angle_cornering_and_aligning_stiffness(psi):
    CF, CM = classical_stiffnesses(P0)
    o = steady_cornering(P0, psi)
    assert o["F_k"] / psi == pytest.approx(CF, rel=5e-3)
    assert o["M_k"] / psi == pytest.approx(CM, rel=5e-3)
    assert o["full_sliding"] == 0.0


def test_stiffness_deficit_vanishes_like_sqrt_psi():
    """The rear region is O(sqrt psi) long, so the deficit from the linear value shrinks as sqrt psi."""
    CF, _ = classical_stiffnesses(P0)
    d = [1 - steady_cornering(P0, psi)["F_k"] / psi / CF for psi in (1e-6, 1e-8)]
    assert d[0] > 0 and d[1] > 0
    assert d[0] / d[1] == pytest.approx(10.0, rel=0.15)


@pytest.mark.parametrize("deg", [30.0, -40.0])
def test_full_sliding_saturates_at_mu_Fz_with_zero_moment(deg):
    psi = math.radians(deg)
    o = steady_cornering(P0, psi)
    assert o["full_sliding"] == 1.0
    assert o["F_k"] == pytest.approx(math.copysign(P0.mu * P0.F_z, psi), rel=1e-12)
    assert abs(o["M_k"]) < 1e-9


def test_aligning_moment_peaks_at_a_few_degrees_then_falls():
    degs = np.array([0.5, 2, 4, 6, 8, 10, 12, 15, 20])
    M = np.array([steady_cornering(P0, math.radians(d))["M_k"] for d in degs])
    i = int(np.argmin(M))
    assert 2 <= degs[i] <= 12
    assert M[-1] > M[i] * 0.5


def test_force_saturates_monotonically():
    degs = [1, 5, 10, 15, 20, 25]
    F = [steady_cornering(P0, math.radians(d))["F_k"] for d in degs]
    assert all(f2 >= f1 for f1, f2 in zip(F, F[1:]))
    assert F[0] < F[2] < F[3] < P0.mu * P0.F_z
    assert F[-1] == pytest.approx(P0.mu * P0.F_z, rel=1e-12)


@pytest.mark.parametrize("deg", [0.001, 0.01, 0.1])
def test_region_sizes_scale_front_linear_rear_sqrt(deg):
    """model.md 9.4: front length ~ |psi|, rear ~ sqrt|psi|; no false full sliding at 0.001 deg."""
    p = P0
    o1 = steady_cornering(p, math.radians(deg))
    o10 = steady_cornering(p, math.radians(10 * deg))
    for o in (o1, o10):
        assert o["full_sliding"] == 0.0 and math.isfinite(o["x_L"]) and math.isfinite(o["x_R"])
        assert math.isnan(o["x_R2"])  # steady cornering never splits the rear region
    front = (p.a - o10["x_L"]) / (p.a - o1["x_L"])
    rear = (o10["x_R"] + p.a) / (o1["x_R"] + p.a)
    assert front == pytest.approx(10.0, rel=0.02)
    assert rear == pytest.approx(math.sqrt(10.0), rel=0.05)


def test_front_no_kink_condition_holds_on_a_sliding_trajectory():
    """q_r'(a) = -q_L/sigma follows from (5.1) and the delayed formulas (model.md 6)."""
    p = TyreParameters(V=1.6)
    plant = TyreCasterPlant(p, Omega0=18.0)
    for _ in range(300):
        plant.step(0.002)
    st = plant.get_state()
    W = np.zeros((5, K.max_points(p.n_patch)))
    m, status = K.rolling_curve(st.y, st.H, st.n, st.t_start, p.to_array(), W)
    assert status == 0 and m > p.n_patch // 2
    assert W[0, 0] == pytest.approx(p.a, abs=1e-15)
    assert W[0, m - 1] == pytest.approx(-p.a, abs=1e-15)
    assert W[2, 0] == pytest.approx(-st.y[3] / p.sigma, rel=1e-12)
    assert np.all(np.diff(W[0, :m]) < 0)


def test_material_damping_gives_known_steady_moment_and_no_steady_force():
    """Relaxation-zone particles relax while moving: steady moment 2 b V (a + sigma)^2 psi, net force 0."""
    p = TyreParameters(V=1.6)
    psi = 1e-7
    o = steady_cornering(p, psi)
    assert abs(o["F_tyre"] - o["F_k"]) < 1e-9 * abs(o["F_k"])
    assert (o["M_tyre"] - o["M_k"]) / psi == pytest.approx(2 * p.b * p.V * (p.a + p.sigma) ** 2, rel=1e-6)
