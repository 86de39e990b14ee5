"""The towed-wheel plant as a stepping object: state, time-indexed delay memory, outputs.

Why an object with ``step(dt, M_ctrl)``: a rig controller (and the FMU wrapper) sees the plant one
communication step at a time, with a zero-order-hold torque. Any dt is allowed: a step is split
into equal internal Heun steps no longer than the converged default, and the delay memory is
indexed by time, so a master that shortens steps gets the same trajectory within integration error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernel as K
from .parameters import ParameterError, TyreParameters

#: output names of :meth:`TyreCasterPlant.outputs`, in the kernel's order
OUTPUT_NAMES = ("F_tyre", "M_tyre", "x_L", "x_R", "x_R2", "full_sliding", "F_k", "M_k", "q_front",
                "q_rear", "n_residuals", "psi", "Omega", "q_L")


class PlantError(RuntimeError):
    """The plant cannot continue (non-finite state, |psi| beyond the model's validity, ...)."""


@dataclass
class PlantState:
    """A complete, self-contained copy of the plant state (bit-exact rollback)."""

    y: np.ndarray
    H: np.ndarray
    n: int
    t_start: float
    mem: np.ndarray
    V: float

    def copy(self) -> "PlantState":
        return PlantState(self.y.copy(), self.H[:, : self.n].copy(), self.n, self.t_start, self.mem.copy(), self.V)

    def to_dict(self) -> dict:
        """JSON-friendly form (lists of floats: Python floats round-trip exactly through JSON)."""
        return {"y": self.y.tolist(), "H": self.H[:, : self.n].tolist(), "n": self.n,
                "t_start": self.t_start, "mem": self.mem.tolist(), "V": self.V}

    @classmethod
    def from_dict(cls, d: dict) -> "PlantState":
        H = np.array(d["H"], dtype=float).reshape(5, -1)
        return cls(np.array(d["y"], float), H, int(d["n"]), float(d["t_start"]), np.array(d["mem"], float),
                   float(d["V"]))


class TyreCasterPlant:
    """Caster wheel with the non-smooth delayed stretched-string tyre (model.md).

    Parameters
    ----------
    params : validated :class:`TyreParameters`.
    psi0, Omega0 : initial yaw angle [rad] and rate [rad/s]; the past is rectilinear (zero history).
    t0 : initial time [s].
    """

    def __init__(self, params: TyreParameters | None = None, psi0: float = 0.0, Omega0: float = 0.0,
                 t0: float = 0.0) -> None:
        self.params = params if params is not None else TyreParameters()
        for name, v in (("psi0", psi0), ("Omega0", Omega0), ("t0", t0)):
            if not math.isfinite(v):
                raise ParameterError(f"parameter {name}={v!r} must be a finite number")
        if abs(psi0) >= 0.5:
            raise ParameterError(f"parameter psi0={psi0!r} out of range: |psi0| < 0.5 rad")
        self._p = self.params.to_array()
        self._W = np.zeros((5, K.max_points(self.params.n_patch)))
        self._out = np.full(K.NOUT, np.nan)
        cap = 8 * self.params.n_patch + 64
        H = np.zeros((5, cap))
        y = np.array([t0, psi0, Omega0, 0.0])
        H[:4, 0] = y
        H[4, 0] = self._q_l_rate(psi0, Omega0, 0.0)
        self._s = PlantState(y, H, 1, float(t0), np.zeros(K.NMEM), self.params.V)
        self._pend = np.zeros(K.NMEM)
        self._invalidate()

    # ---- state ----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self._s.y[0])

    @property
    def psi(self) -> float:
        return float(self._s.y[1])

    @property
    def Omega(self) -> float:
        return float(self._s.y[2])

    @property
    def V(self) -> float:
        return float(self._p[K.P_V])

    def set_speed(self, V: float) -> None:
        """Change the towing speed (a tunable parameter: the belt speed of a rig)."""
        self.params = self.params.with_(V=V)
        self._p[K.P_V] = self.params.V
        self._s.V = self.params.V
        self._invalidate()

    def get_state(self) -> PlantState:
        return self._s.copy()

    def set_state(self, state: PlantState) -> None:
        s = state.copy()
        cap = max(s.n + 8 * self.params.n_patch + 64, self._s.H.shape[1])
        H = np.zeros((5, cap))
        H[:, : s.n] = s.H[:, : s.n]
        s.H = H
        self._s = s
        if s.V != self.V:
            self.set_speed(s.V)
        self._invalidate()

    def _invalidate(self) -> None:
        """The state, history or parameters changed: nothing evaluated before holds."""
        self._ready = False  # out and _pend hold the contact at the state (the next step's first stage)
        self._outputs = None  # the outputs at the state, once read

    # ---- stepping -------------------------------------------------------------------------------
    def step(self, dt: float, M_ctrl: float = 0.0) -> None:
        """Advance by dt [s] with the control torque M_ctrl [N m] held constant.

        Raises PlantError if the state leaves the model's domain; the state is then that of the
        last good internal step.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ParameterError(f"step size dt={dt!r} out of range: must be finite and > 0")
        if not math.isfinite(M_ctrl):
            raise ParameterError(f"input M_ctrl={M_ctrl!r} must be a finite number")
        h_max = self.params.step
        nsub = max(1, math.ceil(dt / h_max * (1.0 - 1e-12)))
        h = dt / nsub
        s = self._s
        done = 0
        while done < nsub:
            self._make_room()
            chunk = min(nsub - done, s.H.shape[1] - s.n)
            n, status, ready = K.advance(s.y, s.H, s.n, s.t_start, self._p, self._W, s.mem, h, chunk,
                                         float(M_ctrl), self._out, self._pend, self._ready)
            s.n = n
            self._invalidate()
            if status != 0:
                raise PlantError(f"plant stopped at t={s.y[0]:.6g} s: {K.STATUS_TEXT.get(status, status)}")
            self._ready = bool(ready)
            done += chunk

    def _make_room(self) -> None:
        """Drop history older than the delay window; grow the buffer if steps are tiny."""
        s = self._s
        free = s.H.shape[1] - s.n
        if free >= 16:
            return
        # 4 transits at the slowest speed seen: the rolling curve reaches back at most ~3.1
        self._V_min = min(getattr(self, "_V_min", self.V), self.V)
        window = 4.0 * 2.0 * self.params.a / self._V_min
        t_keep = s.y[0] - window
        first = int(np.searchsorted(s.H[0, : s.n], t_keep, side="right")) - 1
        first = max(first, 0)
        if first > 0:
            keep = s.n - first
            s.H[:, :keep] = s.H[:, first: s.n]
            s.n = keep
        if s.H.shape[1] - s.n < 16:
            H = np.zeros((5, 2 * s.H.shape[1]))
            H[:, : s.n] = s.H[:, : s.n]
            s.H = H
        self._ready = False  # the history moved: evaluate the next stage afresh

    def outputs(self) -> dict[str, float]:
        """Tyre force, moment, region boundaries (NaN when absent) and full-sliding flag now."""
        if self._outputs is None:
            if not self._ready:  # else the step left the contact at its end in out
                s = self._s
                status = K.contact(s.y, s.H, s.n, s.t_start, self._p, self._W, s.mem, False, self._out)
                if status != 0:
                    raise PlantError(f"contact evaluation failed at t={s.y[0]:.6g} s: {K.STATUS_TEXT[status]}")
            self._outputs = dict(zip(OUTPUT_NAMES, self._out.tolist()))
        return dict(self._outputs)

    def _q_l_rate(self, psi: float, Omega: float, q_L: float) -> float:
        return float(K._q_l_rate(psi, Omega, q_L, self._p))
