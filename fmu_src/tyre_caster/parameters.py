"""Plant parameters: seed Table 1 with corrected names, SI units, validated on construction.

Why a frozen dataclass: every downstream piece (kernel, linear analysis, FMU wrapper) reads the
same validated numbers, and a bad value is rejected once, with the parameter's name and range.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

#: Highest towing speed accepted [m/s]: bounds the work per simulated second (steps scale with V).
MAX_SPEED = 30.0

#: Relaxation-zone damping options of model.md section 8 (the patch part is always eq. 11).
DAMPING_OPTIONS: tuple[str, ...] = ("material", "edge", "contact", "partial", "none")


class ParameterError(ValueError):
    """A plant parameter is outside its allowed range; the message names it."""


@dataclass(frozen=True)
class TyreParameters:
    """Caster wheel with the delayed stretched-string tyre (seed Table 1, corrected).

    ``k`` is Table 1's "s"; ``k_d`` is Table 1's second "k_p". Lengths in m, forces in N.
    """

    a: float = 0.054          # half contact length [m]
    l: float = 0.075          # caster length, king pin -> contact centre [m]
    J_A: float = 0.1796       # yaw inertia about the king pin [kg m^2]
    k: float = 43766.0        # distributed lateral stiffness [N/m^2]
    b: float = 22.91          # distributed lateral damping [N s/m^2]
    sigma: float = 0.12       # relaxation length [m]
    F_z: float = 600.0        # vertical load [N]
    mu_0: float = 1.5         # adhesion friction coefficient [-]
    mu: float = 1.0           # sliding friction coefficient [-]
    b_t: float = 1.3          # king-pin torsional damping [N m s/rad]
    V: float = 1.6            # towing speed [m/s]
    damping: str = "material"  # relaxation-zone damping option (model.md section 8)
    split_rear: bool = True   # allow the rear sliding region to split (model.md 9.3)
    n_patch: int = 60         # integration steps (and tau nodes) per patch transit 2a/V

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "float":
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ParameterError(f"parameter {f.name}={v!r} must be a real number")
                v = float(v)
                object.__setattr__(self, f.name, v)
            if isinstance(v, float) and not math.isfinite(v):
                raise ParameterError(f"parameter {f.name}={v!r} must be a finite number")
        positive = ("a", "k", "sigma", "J_A", "F_z", "mu", "V")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ParameterError(f"parameter {name}={getattr(self, name)!r} out of range: must be > 0")
        for name in ("b", "b_t"):
            if not getattr(self, name) >= 0.0:
                raise ParameterError(f"parameter {name}={getattr(self, name)!r} out of range: damping must be >= 0")
        if not self.mu_0 >= self.mu:
            raise ParameterError(f"parameter mu_0={self.mu_0!r} out of range: must be >= mu={self.mu!r}")
        if self.damping not in DAMPING_OPTIONS:
            raise ParameterError(f"parameter damping={self.damping!r} not one of {DAMPING_OPTIONS}")
        if not self.V <= MAX_SPEED:
            raise ParameterError(f"parameter V={self.V!r} out of range: 0 < V <= {MAX_SPEED} m/s")
        if not isinstance(self.split_rear, bool):
            raise ParameterError(f"parameter split_rear={self.split_rear!r} must be True or False")
        if not (isinstance(self.n_patch, int) and not isinstance(self.n_patch, bool) and 8 <= self.n_patch <= 2000):
            raise ParameterError(f"parameter n_patch={self.n_patch!r} out of range: integer in [8, 2000]")

    # ---- derived constants -------------------------------------------------------------------
    @property
    def c_s(self) -> float:
        """Sliding-parabola coefficient 3 F_z mu / (4 a^3) [N/m^3]."""
        return 3.0 * self.F_z * self.mu / (4.0 * self.a**3)

    @property
    def c_0(self) -> float:
        """Adhesion-parabola coefficient 3 F_z mu_0 / (4 a^3) [N/m^3]."""
        return 3.0 * self.F_z * self.mu_0 / (4.0 * self.a**3)

    @property
    def transit_time(self) -> float:
        """Patch transit time 2a/V [s]."""
        return 2.0 * self.a / self.V

    @property
    def step(self) -> float:
        """Default internal step h = (2a/V)/n_patch [s]."""
        return self.transit_time / self.n_patch

    def with_(self, **changes: object) -> "TyreParameters":
        """A validated copy with some fields changed."""
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return asdict(self)

    def to_array(self) -> np.ndarray:
        """Pack for the compiled kernel (layout in :mod:`tyre_caster.kernel`)."""
        from . import kernel as K

        p = np.zeros(K.NPAR)
        p[K.P_A], p[K.P_L], p[K.P_J], p[K.P_K], p[K.P_B] = self.a, self.l, self.J_A, self.k, self.b
        p[K.P_SIG], p[K.P_FZ], p[K.P_MU0], p[K.P_MU] = self.sigma, self.F_z, self.mu_0, self.mu
        p[K.P_BT], p[K.P_V], p[K.P_CS], p[K.P_C0] = self.b_t, self.V, self.c_s, self.c_0
        p[K.P_DAMP] = float(DAMPING_OPTIONS.index(self.damping))
        p[K.P_SPLIT] = 1.0 if self.split_rear else 0.0
        p[K.P_NTAU] = float(self.n_patch)
        K.prepare(p)
        return p
