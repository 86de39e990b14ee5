"""Steady cornering: the contact evaluated on a constant-psi history (model.md 9.6).

Why: the classical stretched-string stiffnesses and the saturation to mu F_z are known answers
that exercise the same kernel path (rolling curve, sliding searches, forces) as a simulation.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernel as K
from .parameters import TyreParameters
from .plant import PlantState, TyreCasterPlant


def steady_state(params: TyreParameters, psi: float) -> PlantState:
    """Plant state after rolling for a long time at constant yaw angle psi (Omega = 0)."""
    n = K.max_points(params.n_patch) + 8
    h = params.step
    t = np.arange(n) * h
    H = np.zeros((5, n))
    H[0] = t
    H[1] = psi
    H[3] = params.sigma * math.tan(psi)   # dq_L/dt = 0 in (5.1) with Omega = 0
    y = np.array([t[-1], psi, 0.0, H[3, -1]])
    return PlantState(y, H, n, t[0] - 1.0, np.zeros(K.NMEM), params.V)


def steady_cornering(params: TyreParameters, psi: float) -> dict[str, float]:
    """Outputs of the contact (forces, boundaries, full-sliding flag) in steady cornering at psi."""
    plant = TyreCasterPlant(params)
    plant.set_state(steady_state(params, psi))
    return plant.outputs()
