"""FMI 2.0 co-simulation slave for the towed-wheel plant: a thin pythonfmu wrapper.

Why this file is thin: all physics lives in the bundled plant package (a copy of ``tyre_caster``
shipped as ``shimmy_tyre_caster_plant``, a name no host imports, so a Python host can never hand the
FMU its own copy). This module only declares variables, moves values across the FMI boundary and
turns every failure into a logged message plus a non-OK status: no exception may escape, because
pythonfmu reports it as fmi2Fatal, which poisons every FMU instance in the process.
The module name is distinctive on purpose: two pythonfmu FMUs whose scripts share a name cannot
live in one process.
"""
from __future__ import annotations

import math
import traceback
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status

from shimmy_tyre_caster_plant import DAMPING_OPTIONS, PlantState, TyreCasterPlant, TyreParameters

# unit name -> SI base-unit exponents (FMI 2.0 BaseUnit attributes)
UNITS = {
    "rad": {"rad": "1"}, "rad/s": {"s": "-1", "rad": "1"}, "m": {"m": "1"}, "m/s": {"m": "1", "s": "-1"},
    "N": {"kg": "1", "m": "1", "s": "-2"}, "N.m": {"kg": "1", "m": "2", "s": "-2"},
    "kg.m2": {"kg": "1", "m": "2"}, "N/m2": {"kg": "1", "m": "-1", "s": "-2"},
    "N.s/m2": {"kg": "1", "m": "-1", "s": "-1"}, "N.m.s/rad": {"kg": "1", "m": "2", "s": "-1", "rad": "-1"},
    "1": {},
}

PARAMETERS = (  # name, unit, description (seed Table 1, corrected names)
    ("a", "m", "half contact length"),
    ("l", "m", "caster length, king pin to contact centre"),
    ("J_A", "kg.m2", "yaw inertia about the king-pin axis"),
    ("k", "N/m2", "distributed lateral tyre stiffness (Table 1: s)"),
    ("b", "N.s/m2", "distributed lateral tyre damping"),
    ("sigma", "m", "relaxation length"),
    ("F_z", "N", "vertical tyre load"),
    ("mu_0", "1", "adhesion friction coefficient"),
    ("mu", "1", "sliding friction coefficient"),
    ("b_t", "N.m.s/rad", "king-pin torsional damping"),
)

OUTPUTS = (  # FMU name, plant output key, unit, description
    ("psi", "psi", "rad", "yaw (deflection) angle"),
    ("Omega", "Omega", "rad/s", "yaw rate"),
    ("F_tyre", "F_tyre", "N", "lateral tyre force at the contact centre"),
    ("M_tyre", "M_tyre", "N.m", "aligning moment about the contact centre"),
    ("q_L", "q_L", "m", "deformation at the leading point (rolling solution)"),
    ("x_L", "x_L", "m", "front sliding boundary (NaN when there is no front region)"),
    ("x_R", "x_R", "m", "rear sliding boundary (NaN when absent or in full sliding)"),
    ("x_R2", "x_R2", "m", "direction change inside a split rear region (NaN when not split)"),
)


class UnitReal(Real):
    """pythonfmu 0.7 Real with a unit attribute."""

    def __init__(self, name: str, unit: str, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        node.find("Real").set("unit", self.unit)
        return node


class TyreCaster(Fmi2Slave):
    """Caster wheel with the non-smooth delayed stretched-string tyre; input M_ctrl, tunable V."""

    author = "shimmy-cbc"
    description = ("Towed wheel (shimmy) with the non-smooth, time-delayed stretched-string tyre "
                   "(Beregi 2022); control torque input at the king pin")
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        d = TyreParameters()
        for name, _, _ in PARAMETERS:
            setattr(self, name, getattr(d, name))
        self._V = d.V
        self.damping_option = DAMPING_OPTIONS.index(d.damping)
        self.split_rear = d.split_rear
        self.n_patch = d.n_patch
        self.psi0 = 0.0
        self.Omega0 = 0.0
        self.M_ctrl = 0.0
        self.full_sliding = False
        self._plant: TyreCasterPlant | None = None
        self._error: str | None = None
        for name, _, _, _ in OUTPUTS:
            setattr(self, name, 0.0)
        calc = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                    initial=Fmi2Initial.calculated)
        self.register_variable(UnitReal("M_ctrl", "N.m", causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous,
                                        description="control torque at the king pin (zero-order hold)"))
        for name, _, unit, desc in OUTPUTS:
            self.register_variable(UnitReal(name, unit, description=desc, **calc))
        self.register_variable(Boolean("full_sliding", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete, initial=Fmi2Initial.calculated,
                                       description="whole contact patch sliding"))
        fixed = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        for name, unit, desc in PARAMETERS:
            self.register_variable(UnitReal(name, unit, description=desc, **fixed))
        self.register_variable(UnitReal("V", "m/s", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable,
                                        description="towing (belt) speed; tunable between steps",
                                        getter=lambda: self._V, setter=self._set_V))
        self.register_variable(Integer("damping_option", description="relaxation-zone damping: " + ", ".join(
            f"{i}={n}" for i, n in enumerate(DAMPING_OPTIONS)) + " (model.md 8)", **fixed))
        self.register_variable(Boolean("split_rear", description="allow the split rear sliding region", **fixed))
        self.register_variable(Integer("n_patch", description="internal steps per patch transit 2a/V", **fixed))
        self.register_variable(UnitReal("psi0", "rad", description="initial yaw angle (zero history)", **fixed))
        self.register_variable(UnitReal("Omega0", "rad/s", description="initial yaw rate (zero history)", **fixed))

    # ---- model description ----------------------------------------------------------------------
    def to_xml(self, model_options: dict | None = None) -> Element:
        root = super().to_xml(model_options or {})
        units = Element("UnitDefinitions")
        for name, exps in UNITS.items():
            u = SubElement(units, "Unit", name=name)
            SubElement(u, "BaseUnit", exps)
        children = list(root)
        pos = next(i for i, c in enumerate(children) if c.tag == "CoSimulation") + 1
        root.insert(pos, units)
        structure = root.find("ModelStructure")
        init = SubElement(structure, "InitialUnknowns")
        for i, v in enumerate(self.vars.values()):
            if v.causality == Fmi2Causality.output:
                SubElement(init, "Unknown", index=str(i + 1))
        return root

    # ---- life cycle -----------------------------------------------------------------------------
    def _fail(self, where: str, exc: BaseException) -> None:
        self._error = f"{where}: {exc}"
        self.log(self._error, Fmi2Status.error)
        self.log(traceback.format_exc(), Fmi2Status.error, category="logAll")

    def _params(self) -> TyreParameters:
        damping = int(self.damping_option)
        if not 0 <= damping < len(DAMPING_OPTIONS):
            raise ValueError(f"parameter damping_option={damping} out of range 0..{len(DAMPING_OPTIONS) - 1}")
        return TyreParameters(**{name: float(getattr(self, name)) for name, _, _ in PARAMETERS}, V=float(self._V),
                              damping=DAMPING_OPTIONS[damping], split_rear=bool(self.split_rear),
                              n_patch=int(self.n_patch))

    def exit_initialization_mode(self):
        try:
            self._plant = TyreCasterPlant(self._params(), psi0=float(self.psi0), Omega0=float(self.Omega0))
            self._error = None
            self._publish()
        except Exception as e:  # noqa: BLE001 - must not escape into the FMI wrapper
            self._plant = None
            self._fail("initialisation failed", e)

    def _set_V(self, value: float) -> None:
        try:
            value = float(value)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"parameter V={value!r} out of range: must be finite and > 0")
            self._V = value
            if self._plant is not None:
                self._plant.set_speed(value)
                self._publish()
        except Exception as e:  # noqa: BLE001
            self._fail("set V rejected", e)

    def _publish(self) -> None:
        out = self._plant.outputs()
        for name, key, _, _ in OUTPUTS:
            setattr(self, name, out[key])
        self.full_sliding = bool(out["full_sliding"] > 0)

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._plant is None or self._error is not None:
            self.log(f"doStep refused: {self._error or 'not initialised'}", Fmi2Status.error)
            return False
        try:
            self._plant.step(float(step_size), float(self.M_ctrl))
            self._publish()
            return True
        except Exception as e:  # noqa: BLE001
            self._fail(f"doStep at t={current_time:.9g} s failed", e)
            return False

    # ---- FMU state: the whole delay history, integrator and boundary memory ---------------------
    def _get_fmu_state(self) -> dict:
        return {"plant": None if self._plant is None else self._plant.get_state().to_dict(),
                "M_ctrl": self.M_ctrl, "V": self._V, "error": self._error}

    def _set_fmu_state(self, state: dict) -> None:
        try:
            self.M_ctrl = state["M_ctrl"]
            self._V = state["V"]
            self._error = state["error"]
            if state["plant"] is not None:
                if self._plant is None:
                    self._plant = TyreCasterPlant(self._params())
                self._plant.set_state(PlantState.from_dict(state["plant"]))
                self._publish()
        except Exception as e:  # noqa: BLE001
            self._fail("setFMUstate failed", e)
