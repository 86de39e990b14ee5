"""Open-loop runs of the plant and per-period amplitude/frequency of psi.

Why per period: a non-smooth cycle is not a sinusoid, so amplitude is (max - min)/2 of psi between
consecutive upward zero crossings of Omega (psi minima), and frequency is 2 pi / period.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .parameters import ParameterError, TyreParameters
from .plant import OUTPUT_NAMES, TyreCasterPlant


@dataclass
class Periods:
    """Per-period measures of a psi(t) record."""

    t_start: np.ndarray
    amplitude: np.ndarray      # [rad]
    offset: np.ndarray         # [rad]
    omega: np.ndarray          # [rad/s]

    @property
    def last_amplitude(self) -> float:
        return float(self.amplitude[-1]) if self.amplitude.size else 0.0


def per_period(t: np.ndarray, psi: np.ndarray, Omega: np.ndarray) -> Periods:
    """Split the record at upward zero crossings of Omega and measure each whole period."""
    up = np.nonzero((Omega[:-1] < 0) & (Omega[1:] >= 0))[0]
    tc = t[up] - Omega[up] * (t[up + 1] - t[up]) / (Omega[up + 1] - Omega[up])
    amp, off, om, ts = [], [], [], []
    for i0, i1, ta, tb in zip(up[:-1], up[1:], tc[:-1], tc[1:]):
        seg = psi[i0: i1 + 2]
        amp.append(0.5 * (seg.max() - seg.min()))
        off.append(0.5 * (seg.max() + seg.min()))
        om.append(2 * np.pi / (tb - ta))
        ts.append(ta)
    return Periods(np.array(ts), np.array(amp), np.array(off), np.array(om))


@dataclass
class OpenLoopRun:
    """Time series of one open-loop run and its per-period measures."""

    params: TyreParameters
    t: np.ndarray
    data: dict[str, np.ndarray] = field(default_factory=dict)
    periods: Periods | None = None

    def to_csv(self, path: str) -> None:
        names = ["t", *self.data]
        cols = np.column_stack([self.t, *self.data.values()])
        np.savetxt(path, cols, delimiter=",", header=",".join(names), comments="")


def simulate(params: TyreParameters, T: float, psi0: float = 0.0, Omega0: float = 0.0, dt: float = 0.002,
             plant: TyreCasterPlant | None = None) -> OpenLoopRun:
    """Run open loop for T seconds from (psi0, Omega0) with zero history, sampling every dt.

    Pass ``plant`` to continue from an existing state instead (psi0, Omega0 are then ignored).
    """
    if not T > 0:
        raise ParameterError(f"parameter T={T!r} out of range: must be > 0")
    if not 0 < dt <= T:
        raise ParameterError(f"parameter dt={dt!r} out of range: 0 < dt <= T")
    pl = plant if plant is not None else TyreCasterPlant(params, psi0=psi0, Omega0=Omega0)
    n = int(round(T / dt))
    rec = np.empty((n + 1, len(OUTPUT_NAMES)))
    t = np.empty(n + 1)
    t[0] = pl.time
    rec[0] = list(pl.outputs().values())
    for i in range(1, n + 1):
        pl.step(dt)
        t[i] = pl.time
        rec[i] = list(pl.outputs().values())
    data = {name: rec[:, j] for j, name in enumerate(OUTPUT_NAMES) if name != "n_residuals"}
    return OpenLoopRun(pl.params, t, data, per_period(t, data["psi"], data["Omega"]))
