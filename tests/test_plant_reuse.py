"""The plant reuses evaluations (the contact at a step's end serves outputs() and the next step's first
stage): reuse must change nothing, to the bit, and must never outlive a change of state or speed."""
from __future__ import annotations

import numpy as np
import pytest

from tyre_caster import TyreCasterPlant, TyreParameters
from tyre_caster import kernel as K


def _fresh_contact(plant: TyreCasterPlant) -> np.ndarray:
    """The contact at the plant's state evaluated from scratch, its memory untouched."""
    s = plant.get_state()
    W = np.zeros_like(plant._W)
    out = np.full(K.NOUT, np.nan)
    p = plant.params.to_array()
    assert K.contact(s.y, s.H, s.n, s.t_start, p, W, s.mem.copy(), False, out) == 0
    return out


def _as_array(outputs: dict) -> np.ndarray:
    from tyre_caster import OUTPUT_NAMES

    return np.array([outputs[k] for k in OUTPUT_NAMES])


@pytest.fixture(scope="module")
def sliding_cycle() -> TyreCasterPlant:
    """On the stable cycle at 1.5 m/s, which slides fully over part of its period (event sub-steps)."""
    pl = TyreCasterPlant(TyreParameters(V=1.5), Omega0=18.0)
    pl.step(6.0)
    return pl


def test_the_outputs_after_a_step_are_the_contact_evaluated_afresh(sliding_cycle):
    pl = TyreCasterPlant(sliding_cycle.params)
    pl.set_state(sliding_cycle.get_state())
    seen_full = seen_partial = False
    for _ in range(120):
        pl.step(0.005, 0.3)
        got = _as_array(pl.outputs())
        want = _fresh_contact(pl)
        np.testing.assert_array_equal(got, want)  # NaN where a region is absent, on both sides
        seen_full |= got[5] > 0.5
        seen_partial |= got[5] < 0.5
    assert seen_full and seen_partial, "the window must cross full and partial sliding"


def test_reading_outputs_or_restoring_the_state_between_steps_changes_no_bit_of_the_trajectory(sliding_cycle):
    """Three runs over the same 0.6 s: outputs never read; read every step; the state taken and set back
    every step (which drops every kept evaluation, so each step starts from a fresh one)."""
    start = sliding_cycle.get_state()

    def run(mode: str) -> np.ndarray:
        pl = TyreCasterPlant(sliding_cycle.params)
        pl.set_state(start)
        traj = []
        for i in range(120):
            pl.step(0.005, 0.5 * np.sin(0.1 * i))
            if mode == "read":
                pl.outputs()
            elif mode == "restore":
                pl.set_state(pl.get_state())
            traj.append((pl.psi, pl.Omega, pl.get_state().y[3]))
        return np.array(traj)

    silent = run("silent")
    np.testing.assert_array_equal(run("read"), silent)
    np.testing.assert_array_equal(run("restore"), silent)


def test_a_speed_change_is_seen_by_the_next_outputs_not_hidden_by_a_kept_evaluation(sliding_cycle):
    pl = TyreCasterPlant(sliding_cycle.params)
    pl.set_state(sliding_cycle.get_state())
    pl.step(0.005)
    before = _as_array(pl.outputs())
    pl.set_speed(1.4)
    after = _as_array(pl.outputs())
    np.testing.assert_array_equal(after, _fresh_contact(pl))
    assert after[0] != before[0]  # the tyre force depends on V (slip V sin psi)
