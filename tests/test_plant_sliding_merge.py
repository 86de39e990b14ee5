"""The split rear region at the merge into full sliding (model.md 9.3, 9.5 step 3; issue 13).

Near the fold the rear and front sliding regions meet. Physically the merge is a continuous process:
full sliding is entered once the sticking part has shrunk away, so the force is continuous at entry and
a full-sliding interval lasts a finite time. The open-loop fold must not depend on the step or on
whether the rear region may split (the split only redistributes the sign inside the rear region).
"""
import numpy as np
import pytest

from tyre_caster import TyreCasterPlant, TyreParameters
from tyre_caster.fold import fold_bracket, stable_cycle


def _full_sliding_intervals(V: float, T: float = 5.0):
    """(lengths in internal steps, |F_k jump| at entry) of every full-sliding interval on the stable cycle."""
    p = TyreParameters()
    cyc = stable_cycle(p, V, via=(1.5, 1.2) if V < 1.2 else (1.5,), record=0.5)
    pl = TyreCasterPlant(p.with_(V=V))
    pl.set_state(cyc.state)
    h = pl.params.step
    full, Fk = [], []
    for _ in range(int(T / h)):
        pl.step(h)
        o = pl.outputs()
        full.append(o["full_sliding"] > 0.5)
        Fk.append(o["F_k"])
    full, Fk = np.array(full), np.array(Fk)
    d = np.diff(full.astype(int))
    starts, ends = np.nonzero(d == 1)[0] + 1, np.nonzero(d == -1)[0] + 1
    ends = ends[ends > starts[0]][: len(starts)]
    starts = starts[: len(ends)]
    return ends - starts, np.abs(Fk[starts] - Fk[starts - 1]), np.degrees(cyc.amplitude)


@pytest.mark.parametrize("V", [1.18, 1.2])
def test_no_one_step_full_sliding_flickers_near_the_fold(V):
    lengths, jumps, A1 = _full_sliding_intervals(V)
    assert A1 > 30.0                      # on the large cycle, not decayed
    assert len(lengths) >= 4              # full sliding does occur on these cycles
    assert lengths.min() >= 3, f"full-sliding intervals of {sorted(lengths)[:5]} internal steps"
    assert jumps.max() <= 10.0, f"F_k jumps by {jumps.max():.1f} N at entry into full sliding"


def test_fold_is_converged_in_the_step_and_independent_of_the_split():
    brackets = {}
    for n_patch in (60, 120):
        for split in (True, False):
            fb = fold_bracket(TyreParameters(n_patch=n_patch, split_rear=split), V_alive=1.2, V_gone=1.14,
                              tol=1e-3)
            assert fb.gone < fb.alive
            brackets[(n_patch, split)] = fb
    # the brackets overlap within 0.0025 m/s: no bracket lies more than that above another
    gap = max(b.gone for b in brackets.values()) - min(b.alive for b in brackets.values())
    assert gap <= 0.0025, {k: (b.gone, b.alive) for k, b in brackets.items()}
    lo = min(b.gone for b in brackets.values())
    hi = max(b.alive for b in brackets.values())
    # the fold lies well below the linear critical speed (a subcritical Hopf point at ~1.87 m/s)
    assert 1.1 < lo < hi < 1.3


def test_full_sliding_cycle_repeats_from_cycle_to_cycle():
    """The force jumps of full sliding (Coulomb sign reversal, return to partial sliding) are located
    inside the step, so the stable cycle at 1.5 m/s (27 % of it in full sliding) repeats to < 0.05 deg."""
    cyc = stable_cycle(TyreParameters(), 1.5, via=(), settle=10.0, record=7.0)
    assert len(cyc.A1) >= 15
    assert np.degrees(cyc.fluctuation) < 0.05, np.degrees(cyc.A1)
