"""FMI 2.0 co-simulation slave for the towed-wheel plant: a thin pythonfmu wrapper.

Why this file is thin: all physics lives in the bundled plant package (a copy of ``tyre_caster``
shipped as ``shimmy_tyre_caster_plant``, a name no host imports, so a Python host can never hand the
FMU its own copy). This module only declares variables, checks what crosses the FMI boundary and
turns every failure into a logged message plus a non-OK status.

Error contract (docs/fmu-hosts.md):

* No exception may escape a callback: pythonfmu 0.7 turns any Python exception into fmi2Fatal and
  releases the instance's Python objects (later calls on it use freed memory). Every callback here
  catches its own exceptions.
* A refused call (a value out of range, a variable that may not be set now, an invalid FMU state)
  logs its reason with status *error* and changes nothing. pythonfmu itself cannot return fmi2Error
  for such a call (it only knows OK, Discard for ``do_step() == False`` and Fatal); the FMU's own C
  shim (``fmu_src/fmu_shim/``) turns "an error was logged during this call" into fmi2Error.
* ``do_step`` that cannot continue returns False (fmi2Discard, terminated flag), with the reason logged.
* FMI 2.0's co-simulation state machine is kept here (``self._mode``, the standard's state names): a
  call the standard does not allow in the current state is refused like a bad value (logged with
  status error, nothing changed). A refused ``do_step`` also returns False; the shim tells a refusal
  (the state is still stepComplete: fmi2Error) from a failed step (stepFailed: fmi2Discard).

The module name is distinctive on purpose: two pythonfmu FMUs whose scripts share a name cannot
live in one process. pythonfmu re-executes its entry script once per instance, so the FMU's entry
script is a two-line stub that imports this module (build_fmu.py); this module runs once per process.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import traceback
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

PLANT_PACKAGE = "shimmy_tyre_caster_plant"
STATE_FORMAT = "shimmy-tyrecaster-state"
STATE_VERSION = 1
V_MIN, V_MAX = 0.01, 30.0    # m/s: declared range of the towing speed (bounds the cost of a step)
MAX_HISTORY = 2_000_000      # columns of delay history accepted from a foreign FMU state
# One fmi2DoStep takes at most this many internal Heun steps of TyreParameters.step = (2a/V)/n_patch
# (a longer communication step is refused with fmi2Error, nothing changed): it bounds the wall time of
# a call (a step at the limit: 0.7 s at rest, 6 s on a large partly sliding orbit) and, at the defaults
# (V = 1.6 m/s, n_patch = 60: 1.125 ms), allows communication steps up to 112.5 s (docs/fmu.md).
MAX_INTERNAL_STEPS = 100_000

# FMI 2.0 co-simulation states (the standard's names; stepInProgress/stepCanceled never occur: doStep
# is synchronous). What each allows is the standard's table (FMI 2.0 section 4.2.4).
INSTANTIATED, INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED = (
    "instantiated", "initializationMode", "stepComplete", "stepFailed", "terminated")
MODES = (INSTANTIATED, INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED)
BEFORE_INIT = (INSTANTIATED, INIT_MODE)        # no plant yet
SET_MODES = (INSTANTIATED, INIT_MODE, STEP_COMPLETE)                # fmi2Set*
GET_MODES = (INIT_MODE, STEP_COMPLETE, STEP_FAILED, TERMINATED)     # fmi2Get*
WHAT_NOW = {  # what a caller can do in each state, for the refusal messages
    INSTANTIATED: "initialise first (fmi2EnterInitializationMode, fmi2ExitInitializationMode)",
    INIT_MODE: "leave initialisation mode first (fmi2ExitInitializationMode)",
    STEP_COMPLETE: "the instance is already initialised (fmi2Reset starts again)",
    STEP_FAILED: "the last fmi2DoStep failed: restore an FMU state (fmi2SetFMUstate) or call fmi2Reset",
    TERMINATED: "after fmi2Terminate only getters, FMU-state functions, fmi2Reset and fmi2FreeInstance are "
                "allowed",
}


# ---- the plant package, imported from a stable per-user folder (numba's cache is keyed on the path) ---
def _cache_root() -> Path:
    env = os.environ.get("SHIMMY_CBC_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "shimmy-cbc"


def _package_files(pkg: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(pkg.glob("*.py"))}


def _stable_plant_dir(resources: Path) -> tuple[Path, str]:
    """Folder holding an exact copy of the bundled plant package, created once per content.

    Every host unpacks an FMU into a new temporary folder, and numba keys its on-disk cache on the
    source file's path (and modification time), so a plant imported from the unpacked FMU is
    compiled again in every process (~10 s). A copy under ~/.cache/shimmy-cbc/plant/<digest>/ keeps
    one path per plant version: compiled once per machine. Created atomically (copy to a private
    folder, then rename); an existing copy is used only if it is byte-identical to the bundle.
    Returns (folder to put on sys.path, note for the log).
    """
    bundle = resources / PLANT_PACKAGE
    files = _package_files(bundle)
    h = hashlib.sha256()
    for name, data in files.items():
        h.update(name.encode() + b"\0" + data)
    key = h.hexdigest()[:32]
    try:
        root = _cache_root() / "plant"
        target = root / key
        if not (target / PLANT_PACKAGE).is_dir():
            root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=root))
            shutil.copytree(bundle, tmp / PLANT_PACKAGE, ignore=shutil.ignore_patterns("__pycache__"))
            try:
                os.rename(tmp, target)
            except OSError:  # another process won the race: use its copy
                shutil.rmtree(tmp, ignore_errors=True)
        if _package_files(target / PLANT_PACKAGE) != files:
            return resources, f"plant imported from {bundle} (cached copy {target} differs from the bundle)"
        return target, f"plant imported from {target / PLANT_PACKAGE} (numba cache kept there)"
    except OSError as e:
        return resources, f"plant imported from {bundle} (no stable cache folder: {e}); numba compiles per process"


def _import_plant():
    resources = Path(__file__).resolve().parent
    if PLANT_PACKAGE in sys.modules or not (resources / PLANT_PACKAGE).is_dir():
        import importlib
        return importlib.import_module(PLANT_PACKAGE), f"plant {PLANT_PACKAGE} from the host's sys.path"
    where, note = _stable_plant_dir(resources)
    sys.path.insert(0, str(where))
    try:
        import importlib
        return importlib.import_module(PLANT_PACKAGE), note
    finally:
        sys.path.remove(str(where))


_plant_module, PLANT_NOTE = _import_plant()
DAMPING_OPTIONS = _plant_module.DAMPING_OPTIONS
PlantState = _plant_module.PlantState
TyreCasterPlant = _plant_module.TyreCasterPlant
TyreParameters = _plant_module.TyreParameters
NMEM = _plant_module.plant.K.NMEM

def hold_namespace(namespace: dict) -> None:
    """Add one reference to the entry script's module dict; the entry script calls this each time it runs.

    pythonfmu 0.7's findClass() runs the entry script again at every instantiation and then calls
    Py_DECREF on the module dict it got as a *borrowed* reference from PyModule_GetDict: one
    reference too few per instance. A script whose body leaks objects referring to its globals (a
    class per instance, as a full slave script does) hides this at the price of a memory leak; a
    stub that defines nothing would have its dict freed under it after a few instances.
    """
    import ctypes
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(namespace))


# unit name -> SI base-unit exponents (FMI 2.0 BaseUnit attributes)
UNITS = {
    "rad": {"rad": "1"}, "rad/s": {"s": "-1", "rad": "1"}, "m": {"m": "1"}, "m/s": {"m": "1", "s": "-1"},
    "N": {"kg": "1", "m": "1", "s": "-2"}, "N.m": {"kg": "1", "m": "2", "s": "-2"},
    "kg.m2": {"kg": "1", "m": "2"}, "N/m2": {"kg": "1", "m": "-1", "s": "-2"},
    "N.s/m2": {"kg": "1", "m": "-1", "s": "-1"}, "N.m.s/rad": {"kg": "1", "m": "2", "s": "-1", "rad": "-1"},
    "1": {},
}

# the checks a single value must pass when it is set (cross-parameter rules: at initialisation)
POSITIVE, NON_NEGATIVE, FINITE = "> 0", ">= 0", "finite"
PARAMETERS = (  # name, unit, description (seed Table 1, corrected names), rule
    ("a", "m", "half contact length", POSITIVE),
    ("l", "m", "caster length, king pin to contact centre", FINITE),
    ("J_A", "kg.m2", "yaw inertia about the king-pin axis", POSITIVE),
    ("k", "N/m2", "distributed lateral tyre stiffness (Table 1: s)", POSITIVE),
    ("b", "N.s/m2", "distributed lateral tyre damping", NON_NEGATIVE),
    ("sigma", "m", "relaxation length", POSITIVE),
    ("F_z", "N", "vertical tyre load", POSITIVE),
    ("mu_0", "1", "adhesion friction coefficient (>= mu)", POSITIVE),
    ("mu", "1", "sliding friction coefficient", POSITIVE),
    ("b_t", "N.m.s/rad", "king-pin torsional damping", NON_NEGATIVE),
)
PHYSICS = tuple(p[0] for p in PARAMETERS) + ("damping_option", "split_rear", "n_patch")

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

N_PATCH_RANGE = (8, 2000)
PSI0_LIMIT = 0.5


class Refused(ValueError):
    """A value or call the FMU refuses; the message names the variable."""


class UnitReal(Real):
    """pythonfmu 0.7 Real with unit, min and max attributes."""

    def __init__(self, name: str, unit: str, min: float | None = None, max: float | None = None, **kwargs):
        super().__init__(name, **kwargs)
        self.unit, self.min, self.max = unit, min, max

    def to_xml(self) -> Element:
        node = super().to_xml()
        real = node.find("Real")
        real.set("unit", self.unit)
        for attr in ("min", "max"):
            if getattr(self, attr) is not None:
                real.set(attr, repr(float(getattr(self, attr))))
        return node


class RangedInteger(Integer):
    def __init__(self, name: str, min: int, max: int, **kwargs):
        super().__init__(name, **kwargs)
        self.min, self.max = min, max

    def to_xml(self) -> Element:
        node = super().to_xml()
        node.find("Integer").set("min", str(self.min))
        node.find("Integer").set("max", str(self.max))
        return node


def _check_value(name: str, value, rule: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Refused(f"parameter {name}={value!r} must be a real number")
    value = float(value)
    if not math.isfinite(value):
        raise Refused(f"parameter {name}={value!r} out of range: must be a finite number")
    if rule == POSITIVE and not value > 0.0:
        raise Refused(f"parameter {name}={value!r} out of range: must be > 0")
    if rule == NON_NEGATIVE and not value >= 0.0:
        raise Refused(f"parameter {name}={value!r} out of range: damping must be >= 0")
    return value


class TyreCaster(Fmi2Slave):
    """Caster wheel with the non-smooth delayed stretched-string tyre; input M_ctrl, tunable V."""

    author = "shimmy-cbc"
    description = ("Towed wheel (shimmy) with the non-smooth, time-delayed stretched-string tyre "
                   "(Beregi 2022); control torque input at the king pin")
    license = "MIT"
    version = "0.1.0"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=0.005)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._mode = INSTANTIATED     # FMI 2.0 state (MODES); the shim reads it too
        # pythonfmu 0.7 inserts the resources folder into sys.path at every instantiation: keep one
        res = kwargs.get("resources")
        while res and sys.path.count(res) > 1:
            sys.path.reverse()
            sys.path.remove(res)
            sys.path.reverse()
        d = TyreParameters()
        for name, _, _, _ in PARAMETERS:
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
        for name, unit, desc, rule in PARAMETERS:
            self.register_variable(UnitReal(name, unit, description=desc,
                                            min=0.0 if rule in (POSITIVE, NON_NEGATIVE) else None, **fixed))
        self.register_variable(UnitReal("V", "m/s", causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable, min=V_MIN, max=V_MAX,
                                        description=f"towing (belt) speed in [{V_MIN}, {V_MAX}] m/s; "
                                                    "tunable between steps",
                                        getter=lambda: self._V, setter=self._set_V))
        self.register_variable(RangedInteger("damping_option", 0, len(DAMPING_OPTIONS) - 1,
                                             description="relaxation-zone damping: " + ", ".join(
            f"{i}={n}" for i, n in enumerate(DAMPING_OPTIONS)) + " (model.md 8)", **fixed))
        self.register_variable(Boolean("split_rear", description="allow the split rear sliding region", **fixed))
        self.register_variable(RangedInteger("n_patch", *N_PATCH_RANGE,
                                             description="internal steps per patch transit 2a/V", **fixed))
        self.register_variable(UnitReal("psi0", "rad", min=-PSI0_LIMIT, max=PSI0_LIMIT,
                                        description="initial yaw angle (zero history), |psi0| < 0.5", **fixed))
        self.register_variable(UnitReal("Omega0", "rad/s", description="initial yaw rate (zero history)", **fixed))
        self._by_name = {v.name: v for v in self.vars.values()}

    # ---- model description ----------------------------------------------------------------------
    def to_xml(self, model_options: dict | None = None) -> Element:
        # pythonfmu's builder reads the start values through the getters, which FMI 2.0 does not allow an
        # importer before initialisation: the build reads them as from initialisation mode
        mode, self._mode = self._mode, INIT_MODE
        try:
            root = super().to_xml(model_options or {})
        finally:
            self._mode = mode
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

    # ---- messages -------------------------------------------------------------------------------
    def _refuse(self, message: str) -> None:
        """A refused call: the reason goes to the importer with status error (the shim -> fmi2Error)."""
        self.log(message, Fmi2Status.error)

    def _fail(self, where: str, exc: BaseException) -> None:
        self._error = f"{where}: {exc}"
        self.log(self._error, Fmi2Status.error)
        self.log(traceback.format_exc(), Fmi2Status.error, category="logAll")

    # ---- life cycle -----------------------------------------------------------------------------
    def _params(self) -> TyreParameters:
        damping = int(self.damping_option)
        if not 0 <= damping < len(DAMPING_OPTIONS):
            raise ValueError(f"parameter damping_option={damping} out of range 0..{len(DAMPING_OPTIONS) - 1}")
        return TyreParameters(**{name: float(getattr(self, name)) for name, _, _, _ in PARAMETERS}, V=float(self._V),
                              damping=DAMPING_OPTIONS[damping], split_rear=bool(self.split_rear),
                              n_patch=int(self.n_patch))

    def _allowed(self, fn: str, modes: tuple[str, ...]) -> bool:
        """True if FMI 2.0 allows fn in the current state; else the refusal is logged (nothing changes)."""
        if self._mode in modes:
            return True
        self._refuse(f"{fn} is not allowed in state {self._mode} (FMI 2.0 allows it in {', '.join(modes)}): "
                     f"{WHAT_NOW[self._mode]}; nothing changed")
        return False

    def setup_experiment(self, start_time, stop_time, tolerance):
        if self._allowed("fmi2SetupExperiment", (INSTANTIATED,)):
            self.log(PLANT_NOTE, Fmi2Status.ok, category="logAll")

    def enter_initialization_mode(self):
        if self._allowed("fmi2EnterInitializationMode", (INSTANTIATED,)):
            self._mode = INIT_MODE

    def exit_initialization_mode(self):
        if not self._allowed("fmi2ExitInitializationMode", (INIT_MODE,)):
            return
        try:
            self._plant = TyreCasterPlant(self._params(), psi0=float(self.psi0), Omega0=float(self.Omega0))
            self._error = None
            self._mode = STEP_COMPLETE
            self._publish()
        except Exception as e:  # noqa: BLE001 - must not escape into the FMI wrapper
            self._plant = None  # refused: the instance stays in initialisation mode (correct and exit again)
            self._mode = INIT_MODE
            self.log(f"initialisation failed: {e} (the instance stays in initialisation mode: correct the "
                     f"parameters and call fmi2ExitInitializationMode again)", Fmi2Status.error)
            self.log(traceback.format_exc(), Fmi2Status.error, category="logAll")

    def terminate(self):
        if self._allowed("fmi2Terminate", (STEP_COMPLETE, STEP_FAILED)):
            self._mode = TERMINATED

    def _publish(self) -> None:
        out = self._plant.outputs()
        for name, key, _, _ in OUTPUTS:
            setattr(self, name, out[key])
        self.full_sliding = bool(out["full_sliding"] > 0)

    def do_step(self, current_time: float, step_size: float) -> bool:
        """One communication step. False: refused (the state is unchanged, still stepComplete; the shim
        returns fmi2Error) or failed (the state is stepFailed; fmi2Discard)."""
        if not self._allowed("fmi2DoStep", (STEP_COMPLETE,)):
            return False
        try:
            h = float(step_size)
            if not (math.isfinite(h) and h > 0.0):
                self._refuse(f"fmi2DoStep refused: communicationStepSize={step_size!r} must be finite and > 0; "
                             "nothing changed")
                return False
            h_max = self._plant.params.step
            need = h / h_max * (1.0 - 1e-12)  # the plant takes max(1, ceil(need)) internal steps
            if not need <= MAX_INTERNAL_STEPS:
                self._refuse(f"fmi2DoStep refused: communicationStepSize={h!r} s would need "
                             f"{need:.6g} internal steps of {h_max:.6g} s ((2a/V)/n_patch), more than the limit "
                             f"of {MAX_INTERNAL_STEPS} internal steps per fmi2DoStep (at most "
                             f"{MAX_INTERNAL_STEPS * h_max:.6g} s now); split it into shorter steps; nothing changed")
                return False
        except Exception as e:  # noqa: BLE001
            self._refuse(f"fmi2DoStep refused: {e!r}; nothing changed")
            return False
        try:
            self._plant.step(h, float(self.M_ctrl))
            self._publish()
            return True
        except Exception as e:  # noqa: BLE001
            self._mode = STEP_FAILED
            self._fail(f"doStep at t={current_time:.9g} s failed", e)
            return False

    # ---- setting values: every value is checked before anything changes --------------------------
    def _check_settable(self, var) -> None:
        if var.causality == Fmi2Causality.output:
            raise Refused(f"variable {var.name} is an output (calculated by the FMU): it cannot be set")
        if var.variability == Fmi2Variability.fixed and self._mode not in BEFORE_INIT:
            raise Refused(f"parameter {var.name} is fixed: it can only be set before fmi2ExitInitializationMode "
                          f"(instantiate a new FMU to change it)")

    def _checked(self, var, value):
        """The value to store for var, or Refused naming the variable."""
        name = var.name
        if name == "V":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not V_MIN <= value <= V_MAX:
                raise Refused(f"parameter V={value!r} out of range: must be finite, in [{V_MIN}, {V_MAX}] m/s")
            return float(value)
        if name == "M_ctrl":
            if not math.isfinite(value):
                raise Refused(f"input M_ctrl={value!r} must be a finite number")
            return float(value)
        if name in ("psi0", "Omega0"):
            value = _check_value(name, value, FINITE)
            if name == "psi0" and not abs(value) < PSI0_LIMIT:
                raise Refused(f"parameter psi0={value!r} out of range: |psi0| < {PSI0_LIMIT} rad")
            return value
        if name == "damping_option":
            if not 0 <= int(value) < len(DAMPING_OPTIONS):
                raise Refused(f"parameter damping_option={value!r} out of range 0..{len(DAMPING_OPTIONS) - 1} "
                              f"({', '.join(DAMPING_OPTIONS)})")
            return int(value)
        if name == "n_patch":
            lo, hi = N_PATCH_RANGE
            if not lo <= int(value) <= hi:
                raise Refused(f"parameter n_patch={value!r} out of range: integer in [{lo}, {hi}]")
            return int(value)
        if name == "split_rear":
            return bool(value)
        rule = next(r for n, _, _, r in PARAMETERS if n == name)
        return _check_value(name, value, rule)

    def _set_values(self, kind, vrs, values) -> None:
        if not self._allowed(f"fmi2Set{kind.__name__}", SET_MODES):
            return
        try:
            plan, problems = [], []
            for vr, value in zip(vrs, values):
                var = self.vars.get(vr)
                if var is None or not isinstance(var, kind):
                    problems.append(f"valueReference {vr} is not a {kind.__name__} variable of this FMU")
                    continue
                try:
                    self._check_settable(var)
                    plan.append((var, self._checked(var, value)))
                except Refused as e:
                    problems.append(str(e))
            if problems:  # all or nothing: a refused call leaves the instance as it was
                for p in problems:
                    self._refuse(p)
                return
            for var, value in plan:
                var.setter(value)
        except Exception as e:  # noqa: BLE001
            self._refuse(f"set{kind.__name__} failed: {e!r}")

    def _set_V(self, value: float) -> None:
        self._V = value
        if self._plant is not None:
            self._plant.set_speed(value)
            self._publish()

    def set_real(self, vrs, values):
        self._set_values(Real, vrs, values)

    def set_integer(self, vrs, values):
        self._set_values(Integer, vrs, values)

    def set_boolean(self, vrs, values):
        self._set_values(Boolean, vrs, values)

    def set_string(self, vrs, values):
        if self._allowed("fmi2SetString", SET_MODES):
            self._refuse("this FMU has no String variables")

    def _get_values(self, kind, convert, vrs, fill):
        if not self._allowed(f"fmi2Get{kind.__name__}", GET_MODES):
            return [fill] * len(vrs)
        try:
            out = []
            for vr in vrs:
                var = self.vars.get(vr)
                if var is None or not isinstance(var, kind):
                    self._refuse(f"valueReference {vr} is not a {kind.__name__} variable of this FMU")
                    out.append(fill)
                else:
                    out.append(convert(var.getter()))
            return out
        except Exception as e:  # noqa: BLE001
            self._refuse(f"get{kind.__name__} failed: {e!r}")
            return [fill] * len(vrs)

    def get_real(self, vrs):
        return self._get_values(Real, float, vrs, math.nan)

    def get_integer(self, vrs):
        return self._get_values(Integer, int, vrs, 0)

    def get_boolean(self, vrs):
        return self._get_values(Boolean, bool, vrs, False)

    def get_string(self, vrs):
        if self._allowed("fmi2GetString", GET_MODES):
            self._refuse("this FMU has no String variables")
        return [""] * len(vrs)

    # ---- FMU state: the whole delay history, integrator and boundary memory ---------------------
    def _physics(self) -> dict:
        return {name: getattr(self, name) if name != "split_rear" else bool(self.split_rear) for name in PHYSICS}

    def _get_fmu_state(self) -> dict:
        try:
            return {"format": STATE_FORMAT, "version": STATE_VERSION,
                    "plant": None if self._plant is None else self._plant.get_state().to_dict(),
                    "M_ctrl": self.M_ctrl, "V": self._V, "error": self._error, "physics": self._physics(),
                    "mode": self._mode, "start": {"psi0": float(self.psi0), "Omega0": float(self.Omega0)}}
        except Exception as e:  # noqa: BLE001
            self._refuse(f"getFMUstate failed: {e!r}")
            return {"__invalid__": f"getFMUstate failed: {e!r}"}

    def _set_fmu_state(self, state) -> None:
        try:
            problem = state_problem(state)
            if problem is None and state["physics"] != self._physics():
                diff = [f"{k}={state['physics'].get(k)!r} (this instance: {v!r})"
                        for k, v in self._physics().items() if state["physics"].get(k) != v]
                problem = "FMU state was taken with other fixed parameters: " + ", ".join(diff)
            if problem is not None:
                self._refuse(f"setFMUstate refused: {problem}")
                return
        except Exception as e:  # noqa: BLE001
            self._refuse(f"setFMUstate refused: {e!r}")
            return
        # the whole instance goes back to the state's: its FMI state too (a state taken before
        # initialisation makes the instance instantiated again, without a plant: docs/fmu.md)
        outputs = [name for name, _, _, _ in OUTPUTS] + ["full_sliding"]
        before = (self._plant, None if self._plant is None else self._plant.get_state(), self.M_ctrl, self._V,
                  self._error, self._mode, self.psi0, self.Omega0, {n: getattr(self, n) for n in outputs})
        try:
            mode = state_mode(state)
            if state["plant"] is not None:
                plant = self._plant if self._plant is not None else TyreCasterPlant(self._params())
                plant.set_state(PlantState.from_dict(state["plant"]))
                self._plant = plant
            else:
                self._plant = None
                for name in outputs:  # as at instantiation: nothing has been calculated yet
                    setattr(self, name, False if name == "full_sliding" else 0.0)
            self.M_ctrl = float(state["M_ctrl"])
            self._V = float(state["V"])
            self._error = state["error"]
            self._mode = mode
            if "start" in state:
                self.psi0, self.Omega0 = float(state["start"]["psi0"]), float(state["start"]["Omega0"])
            if self._plant is not None:
                self._publish()
        except Exception as e:  # noqa: BLE001 - put everything back: a refused state changes nothing
            self._plant, saved, self.M_ctrl, self._V, self._error, self._mode, self.psi0, self.Omega0, outs = before
            try:
                for name, value in outs.items():
                    setattr(self, name, value)
                if saved is not None:
                    self._plant.set_state(saved)
                    self._publish()
            except Exception:  # noqa: BLE001
                pass
            self._refuse(f"setFMUstate refused: the plant cannot start from this state ({e})")
            self.log(traceback.format_exc(), Fmi2Status.error, category="logAll")

    @staticmethod
    def _fmu_state_to_bytes(state) -> bytes:
        try:
            return json.dumps(state, allow_nan=True).encode("utf-8")
        except Exception as e:  # noqa: BLE001 - never escape (pythonfmu: Fatal)
            return json.dumps({"__invalid__": f"serialization failed: {e!r}"}).encode("utf-8")

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict:
        """Parse and check serialized bytes; never raises. An invalid input gives {"__invalid__": reason},
        which the C shim reports as fmi2Error from fmi2DeSerializeFMUstate (and which any later
        fmi2SetFMUstate refuses)."""
        try:
            state = json.loads(bytes(data).decode("utf-8"))
        except Exception as e:  # noqa: BLE001
            return {"__invalid__": f"not a serialized FMU state of this FMU ({type(e).__name__}: {e})"}
        problem = state_problem(state)
        return state if problem is None else {"__invalid__": problem}


def _finite_list(x, length: int | None = None) -> bool:
    return (isinstance(x, list) and (length is None or len(x) == length)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in x))


def state_mode(state: dict) -> str:
    """The FMI state a (checked) FMU state was taken in; states written before the mode was recorded:
    inferred from the plant record (none: instantiated) and the error field (set: stepFailed)."""
    if "mode" in state:
        return state["mode"]
    if state["plant"] is None:
        return INSTANTIATED
    return STEP_FAILED if state["error"] is not None else STEP_COMPLETE


def state_problem(state) -> str | None:
    """Why a (deserialized) FMU state cannot be restored, or None: format, version, sizes, values, ranges."""
    try:
        if not isinstance(state, dict):
            return "FMU state is not a mapping"
        if "__invalid__" in state:
            return str(state["__invalid__"])
        if state.get("format") != STATE_FORMAT:
            return f"FMU state format {state.get('format')!r}, expected {STATE_FORMAT!r}"
        if state.get("version") != STATE_VERSION:
            return f"FMU state version {state.get('version')!r}, this FMU reads version {STATE_VERSION}"
        missing = {"plant", "M_ctrl", "V", "error", "physics"} - set(state)
        if missing:
            return f"FMU state lacks {sorted(missing)}"
        V, M = state["V"], state["M_ctrl"]
        if isinstance(V, bool) or not isinstance(V, (int, float)) or not (math.isfinite(V) and V_MIN <= V <= V_MAX):
            return f"FMU state has V={V!r}, outside [{V_MIN}, {V_MAX}] m/s"
        if isinstance(M, bool) or not isinstance(M, (int, float)) or not math.isfinite(M):
            return f"FMU state has M_ctrl={M!r}, not a finite number"
        if state["error"] is not None and not isinstance(state["error"], str):
            return "FMU state has a malformed error field"
        phys = state["physics"]
        if not isinstance(phys, dict) or set(phys) != set(PHYSICS):
            return "FMU state has a malformed parameter record"
        for name, _, _, rule in PARAMETERS:
            try:
                _check_value(name, phys[name], rule)
            except Refused as e:
                return f"FMU state: {e}"
        lo, hi = N_PATCH_RANGE
        if not (type(phys["n_patch"]) is int and lo <= phys["n_patch"] <= hi):
            return f"FMU state has n_patch={phys['n_patch']!r}, outside [{lo}, {hi}]"
        if not (type(phys["damping_option"]) is int and 0 <= phys["damping_option"] < len(DAMPING_OPTIONS)):
            return f"FMU state has damping_option={phys['damping_option']!r}, outside 0..{len(DAMPING_OPTIONS) - 1}"
        if not isinstance(phys["split_rear"], bool):
            return "FMU state has a malformed split_rear"
        if "mode" in state:
            if state["mode"] not in MODES:
                return f"FMU state has mode={state['mode']!r}, not one of {', '.join(MODES)}"
            if (state["plant"] is None) != (state["mode"] in BEFORE_INIT):
                return (f"FMU state in mode {state['mode']} " + ("lacks the plant record" if state["plant"] is None
                        else "has a plant record (none exists before initialisation)"))
        if "start" in state:
            s0 = state["start"]
            if not (isinstance(s0, dict) and set(s0) == {"psi0", "Omega0"} and _finite_list([s0["psi0"], s0["Omega0"]])
                    and abs(s0["psi0"]) < PSI0_LIMIT):
                return f"FMU state has malformed start values (psi0, Omega0 finite, |psi0| < {PSI0_LIMIT})"
        p = state["plant"]
        if p is None:
            return None
        if not isinstance(p, dict) or set(p) != {"y", "H", "n", "t_start", "mem", "V"}:
            return "FMU state has a malformed plant record"
        n = p["n"]
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_HISTORY:
            return f"FMU state has history length n={n!r}, outside [1, {MAX_HISTORY}]"
        if not _finite_list(p["y"], 4):
            return "FMU state: plant state y must be 4 finite numbers"
        H = p["H"]
        if not (isinstance(H, list) and len(H) == 5 and all(_finite_list(row, n) for row in H)):
            return f"FMU state: delay history must be 5 rows of {n} finite numbers"
        t = H[0]
        if any(b < a for a, b in zip(t, t[1:])) or t[-1] > p["y"][0]:
            return "FMU state: delay history times are not ordered up to the current time"
        if not (_finite_list([p["t_start"]]) and isinstance(p["mem"], list) and len(p["mem"]) == NMEM
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p["mem"])):
            return f"FMU state: t_start must be finite and the boundary memory {NMEM} numbers"
        pv = p["V"]
        if isinstance(pv, bool) or not isinstance(pv, (int, float)) or not (math.isfinite(pv) and V_MIN <= pv <= V_MAX):
            return f"FMU state has plant speed V={pv!r}, outside [{V_MIN}, {V_MAX}] m/s"
        return None
    except Exception as e:  # noqa: BLE001
        return f"FMU state could not be checked: {e!r}"
