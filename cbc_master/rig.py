"""The rig: a plant FMU plus a rig file (TOML) that names its signals, checked before anything runs.

Why a rig file: swapping the plant is configuration, not code. The file names the torque input,
the angle and rate outputs, the bifurcation parameter, extra outputs to record, start values,
the communication step and the control gains; :func:`check_rig` compares every name with the
FMU's model description and reports all mismatches at once.
"""
from __future__ import annotations

import difflib
import hashlib
import math
from pathlib import Path

from .fmu import PlantFMU
from .rig_emulator import RigEmulator
from .rig_file import MeasureSettings, RigError, RigFile, expand_placeholders, load_rig_file, parse_rig

__all__ = ["MeasureSettings", "Rig", "RigConfig", "RigError", "check_rig", "settable_before_initialisation"]


def settable_before_initialisation(var) -> bool:
    """FMI 2.0 (section 4.2.4, the state table): before fmi2EnterInitializationMode an importer may set
    inputs and every variable with variability != constant whose initial is exact or approx."""
    if var.causality == "input":
        return True
    return var.variability != "constant" and effective_initial(var) in ("exact", "approx")


def set_between_steps(var) -> bool:
    """A parameter the master changes between steps of one instance: a tunable one. A fixed parameter, and
    an FMI 3.0 structural parameter of any variability (this master uses no Reconfiguration Mode), is
    set before initialisation of a new instance at each value."""
    return var.variability == "tunable" and var.causality == "parameter"


def effective_initial(var) -> str | None:
    """``initial`` as declared, else the standard's default for the causality/variability pair."""
    if var.initial:
        return var.initial
    if var.causality in ("parameter", "structuralParameter"):
        return "exact"
    if var.causality in ("calculatedParameter",):
        return "calculated"
    if var.causality in ("input", "independent"):
        return None
    return "exact" if var.variability == "constant" else "calculated"


START_RULE = ("FMI 2.0 lets an importer set before initialisation only inputs and variables with "
              "variability != constant and initial = exact or approx")


class RigConfig:
    """A validated rig file (:class:`~cbc_master.rig_file.RigFile`) with the names the master uses.

    Why a wrapper: the sections stay typed objects (``cfg.continuation.A1_step``), and the few
    values every module needs (the signal names, the step, the gains) read as plain attributes.
    """

    def __init__(self, file: RigFile, source: str = "<dict>", base: Path | None = None):
        self.file = file
        self.source = source
        path = file.fmu.path
        if path:  # placeholders ({build}, ...; docs/rig-file.md "Paths"), then relative to the rig file
            path = expand_placeholders(path, base)
        if path and base is not None and not Path(path).is_absolute():
            path = str((base / path).resolve())
        self.fmu: str | None = path

    @classmethod
    def from_toml(cls, path: str | Path) -> "RigConfig":
        path = Path(path)
        return cls(load_rig_file(path), source=str(path), base=path.parent)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<dict>") -> "RigConfig":
        return cls(parse_rig(doc, source), source=source)

    def with_quick(self) -> "RigConfig":
        out = RigConfig(self.file.with_quick(), self.source)
        out.fmu = self.fmu
        return out

    def fingerprint(self) -> str:
        """Hash of the settings by content (not by the file's path or spelling)."""
        return hashlib.sha1(self.file.model_dump_json().encode()).hexdigest()

    def __repr__(self) -> str:
        return f"RigConfig({self.source!r}, {self.fingerprint()[:12]})"

    # the names every module uses
    input = property(lambda self: self.file.signals.input)
    angle = property(lambda self: self.file.signals.angle)
    rate = property(lambda self: self.file.signals.rate)
    parameter = property(lambda self: self.file.signals.parameter)
    record = property(lambda self: list(self.file.signals.record))
    plant_torque = property(lambda self: dict(self.file.signals.plant_torque))
    dt = property(lambda self: self.file.step.dt)
    kp = property(lambda self: self.file.control.kp)
    kd = property(lambda self: self.file.control.kd)
    parameter_range = property(lambda self: self.file.parameter.range)
    start = property(lambda self: dict(self.file.start))
    kick = property(lambda self: self.file.kick)
    on_orbit_start = property(lambda self: self.file.on_orbit_start)
    measure = property(lambda self: self.file.measure)
    openloop = property(lambda self: self.file.openloop)
    continuation = property(lambda self: self.file.continuation)
    study = property(lambda self: self.file.study)


def check_rig(cfg: RigConfig, fmu: PlantFMU) -> list[str]:
    """Every mismatch between the rig file and the FMU's model description, by name."""
    v = fmu.variables
    problems = []

    def need(name: str, role: str, causalities: set[str]) -> bool:
        if name not in v:
            hint = difflib.get_close_matches(name, list(v), n=1)
            problems.append(f"{role} '{name}': unknown variable in {fmu.path.name}"
                            + (f" (did you mean '{hint[0]}'?)" if hint else ""))
            return False
        if v[name].causality not in causalities:
            problems.append(f"{role} '{name}': causality is '{v[name].causality}', expected "
                            f"{' or '.join(sorted(causalities))}")
            return False
        return True

    def settable(name: str, role: str, value: float | None = None) -> None:
        if name not in v:
            need(name, role, set())
            return
        var = v[name]
        if not settable_before_initialisation(var):
            problems.append(f"{role} '{name}': causality '{var.causality}', variability '{var.variability}', "
                            f"initial '{effective_initial(var)}': {START_RULE}")
        elif var.type not in ("Real", "Integer", "Enumeration", "Boolean"):
            problems.append(f"{role} '{name}': type {var.type} cannot take a number")
        elif value is not None:
            in_range(name, role, value)

    def in_range(name: str, role: str, value: float) -> None:
        var = v[name]
        lo = float(var.min) if var.min is not None else -math.inf
        hi = float(var.max) if var.max is not None else math.inf
        if not lo <= value <= hi:
            problems.append(f"{role} '{name}'={value!r}: outside the FMU's declared range [{lo}, {hi}]")

    if need(cfg.input, "input", {"input"}) and v[cfg.input].type != "Real":
        problems.append(f"input '{cfg.input}': type {v[cfg.input].type}, expected Real")
    for name, role in ((cfg.angle, "angle"), (cfg.rate, "rate")):
        if need(name, role, {"output"}) and v[name].type != "Real":
            problems.append(f"{role} '{name}': type {v[name].type}, expected Real")
    for name in cfg.record:
        if need(name, "record", {"output", "local"}) and v[name].type not in ("Real", "Integer", "Enumeration",
                                                                                "Boolean"):
            problems.append(f"record '{name}': type {v[name].type} cannot be recorded")
    for name in cfg.plant_torque:
        if need(name, "plant_torque", {"output", "local"}) and v[name].type != "Real":
            problems.append(f"plant_torque '{name}': type {v[name].type}, expected Real")
    # (FMI 3.0's structuralParameter: set before initialisation only, so re-instantiated at each value)
    structural = cfg.parameter in v and v[cfg.parameter].causality == "structuralParameter"
    if need(cfg.parameter, "parameter", {"parameter", "structuralParameter"} if structural else {"parameter"}):
        var = v[cfg.parameter]
        if var.variability not in ("tunable", "fixed"):
            problems.append(f"parameter '{cfg.parameter}': variability is '{var.variability}', expected tunable "
                            "(set between steps) or fixed (re-instantiated at each value)")
        if var.type != "Real":
            problems.append(f"parameter '{cfg.parameter}': type {var.type}, expected Real")
        emu = cfg.file.emulator
        if emu is not None and emu.parameter_ripple > 0 and not set_between_steps(var):
            problems.append(f"[emulator] parameter_ripple={emu.parameter_ripple}: the parameter '{cfg.parameter}' is "
                            f"{var.variability}, a ripple needs a tunable one (set parameter_ripple = 0)")
        for end in cfg.parameter_range:
            in_range(cfg.parameter, "[parameter] range", end)
    for name, value in cfg.start.items():
        settable(name, "[start]", value)
    for name, value in cfg.kick.start.items():
        settable(name, "[kick] start", value)
    for role in ("angle", "rate"):
        name = getattr(cfg.on_orbit_start, role)
        if name is not None:
            settable(name, f"[on_orbit_start] {role}")
    if cfg.parameter in cfg.start or cfg.parameter in cfg.kick.start:
        problems.append(f"[start]/[kick] start: '{cfg.parameter}' is the bifurcation parameter; the master sets it")
    if not cfg.kick.given:
        problems.append("[kick]: give start values, a pulse or a drive (the open-loop sweep starts from a kick)")
    st = cfg.study
    if st is not None and st.separatrix_start is not None:
        settable(st.separatrix_start, "[study] separatrix_start")
    if not fmu.capabilities.can_handle_variable_step:
        problems.append("FMU cannot handle variable communication steps (the master may shorten steps)")
    problems += timing_problems(cfg, fmu)
    return problems


#: communication steps a period needs at least to be measured (first harmonics, zero crossings of the rate)
STEPS_PER_PERIOD = 10
#: the longest communication step, as a multiple of the FMU's default step, a rig may ask for
DEFAULT_STEP_FACTOR = 10.0


def default_step(fmu: PlantFMU) -> float | None:
    """The FMU's DefaultExperiment stepSize (None when it declares none)."""
    md = getattr(fmu, "md", None)  # (a stand-in for an FMU may carry only its variables)
    de = getattr(md, "defaultExperiment", None)
    try:
        h = float(de.stepSize) if de is not None and de.stepSize is not None else None
    except (TypeError, ValueError):
        return None
    return h if h is not None and math.isfinite(h) and h > 0 else None


def timing_problems(cfg: RigConfig, fmu: PlantFMU) -> list[str]:
    """What the step and the time-outs make impossible, known before anything runs: a communication
    step far beyond the FMU's default step, and a max_time too short for the steady-state gate's
    periods (skip + 2 windows) even if each period were only STEPS_PER_PERIOD steps long."""
    problems = []
    h = default_step(fmu)
    if h is not None and cfg.dt > DEFAULT_STEP_FACTOR * h * (1 + 1e-9):
        problems.append(f"[step] dt={cfg.dt:g} s: more than {DEFAULT_STEP_FACTOR:g} x the FMU's default step "
                        f"({h:g} s, DefaultExperiment stepSize): orbits are not resolved at that step; "
                        f"use dt <= {DEFAULT_STEP_FACTOR * h:g} s (the FMU's own {h:g} s is safe)")
    m, ol = cfg.measure, cfg.openloop
    for section, window, max_time in (("[measure]", m.window, m.max_time), ("[openloop]", ol.window, ol.max_time)):
        need = m.skip + 2 * window
        shortest = need * STEPS_PER_PERIOD * cfg.dt
        if max_time < shortest:
            problems.append(f"{section} max_time={max_time:g} s: shorter than the steady-state gate's {need} periods "
                            f"([measure] skip + 2 x {section} window) could ever take ({shortest:g} s even at "
                            f"{STEPS_PER_PERIOD} steps of dt = {cfg.dt:g} s a period); use max_time >= {shortest:g} s, "
                            f"or a smaller window")
    return problems


def trial_values(cfg: RigConfig) -> dict[str, float]:
    """The start values of the trial instance: the kick's cold start at [openloop] start."""
    return {**cfg.start, **cfg.kick.start, cfg.parameter: cfg.openloop.start}


def trial_run(cfg: RigConfig, fmu: PlantFMU) -> None:
    """Bring the FMU up once as the open-loop sweep's kick does (:meth:`PlantFMU.trial`): instantiate,
    the [start] and [kick] start values at [openloop] start, initialise, one step of dt with the kick's
    input (its pulse torque, else 0), a state snapshot where declared, terminate. A refusal raises
    :class:`~cbc_master.fmu.FMURefused` naming the call, with the FMU's own log lines."""
    from .fmu import FMURefused, FMUStepError

    torque = cfg.kick.pulse.torque if cfg.kick.pulse is not None else 0.0
    try:
        fmu.trial(trial_values(cfg), fmu.vr(cfg.input), torque, cfg.dt)
    except FMUStepError as e:
        where = (f"the trial instance ({cfg.parameter}={cfg.openloop.start:g} with the [start] and [kick] start "
                 f"values, one step of dt = {cfg.dt:g} s)")
        fix = e.fix or ("the FMU refused a call a run makes at its start: its log says why (a step the FMU cannot "
                        "take: change [step] dt)")
        raise FMURefused(f"{where}: {e.call}", e.log, fix=fix) from None


class Rig:
    """A checked rig: opens the FMU, (re)starts it, moves values by name."""

    def __init__(self, cfg: RigConfig, fmu_path: str | Path | None = None, unzip_dir: str | Path | None = None,
                 instance_name: str = "rig"):
        path = fmu_path or cfg.fmu
        if path is None:
            raise RigError(["no FMU given (rig file [fmu] path or --fmu)"])
        self.cfg = cfg
        self.fmu = PlantFMU(Path(path), unzip_dir=unzip_dir, instance_name=instance_name)
        problems = check_rig(cfg, self.fmu)
        if problems:
            raise RigError(problems)
        f = self.fmu
        self.vr_in = [f.vr(cfg.input)]
        self.vr_meas = [f.vr(cfg.angle), f.vr(cfg.rate)]
        self.torque_names = list(cfg.plant_torque)
        self.torque_weights = [cfg.plant_torque[n] for n in self.torque_names]
        self.record_names = list(cfg.record)
        self.vr_record = [f.vr(n) for n in self.record_names]
        types = [f.variables[n].type for n in self.record_names]
        self._rec_real = [i for i, t in enumerate(types) if t == "Real"]
        self._rec_other = [i for i, t in enumerate(types) if t != "Real"]
        self.vr_torque = [f.vr(n) for n in self.torque_names]
        self.active = False
        self.steps = 0        # communication steps of length dt this rig made (cost accounting: exact, so
        self.odd_time = 0.0   # an evaluation's cost does not depend on what ran before it); other steps' time
        #: a tunable parameter is set between steps; a fixed one needs a new instance per value
        self.tunable = set_between_steps(f.variables[cfg.parameter])
        self.value: float | None = None  # the parameter value of the running instance
        #: (A1, A0, omega, top) of the last orbit measured on the running instance (restarts start there)
        self.orbit: tuple[float, float, float, float] = (0.0, 0.0, 1.0, math.nan)
        #: the emulated test rig between master and plant (None: the FMU's own signals)
        self.emulator = RigEmulator(cfg.file.emulator, cfg.dt) if cfg.file.emulator is not None else None
        self.vr_parameter = f.vr(cfg.parameter)
        self._ripple = self.emulator is not None and self.tunable and cfg.file.emulator.parameter_ripple > 0

    # ---- snapshots: the FMU state with what the master knows about it ---------------------------
    def snapshot(self):
        return (self.fmu.get_state(), self.value, self.orbit, self.emulator.state() if self.emulator else None)

    def restore(self, snap) -> None:
        self.fmu.set_state(snap[0])
        self.value, self.orbit = snap[1], snap[2]
        if self.emulator is not None:
            self.emulator.set_state(snap[3])

    def reseed(self, *keys: str) -> None:
        """Fix the emulated rig's noise from here on by these keys (no-op without an emulator)."""
        if self.emulator is not None:
            self.emulator.reseed(*keys)

    def free(self, snap) -> None:
        self.fmu.free_state(snap[0])

    @property
    def supports_snapshots(self) -> bool:
        return self.fmu.capabilities.can_get_set_state

    def cold_start(self, parameter: float, extra: dict[str, float] | None = None) -> None:
        """Fresh instance with the rig's start values (plus extra ones) at the given parameter."""
        self._check_range(parameter)
        self.close()
        values = dict(self.cfg.start)
        values.update(extra or {})
        values[self.cfg.parameter] = parameter
        self.fmu.instantiate(values)
        self.active = True
        self.value = parameter
        if self.emulator is not None:
            self.emulator.reset()

    def _check_range(self, value: float) -> None:
        lo, hi = self.cfg.parameter_range
        if not lo <= value <= hi:
            raise ValueError(f"parameter {self.cfg.parameter}={value!r} outside the rig range [{lo}, {hi}]")

    def set_parameter(self, value: float) -> None:
        """Change a tunable parameter of the running instance (FMI 2.0 allows nothing else after
        initialisation); a fixed one is refused here: the caller restarts (Evaluator)."""
        self._check_range(value)
        if not self.tunable:
            raise RuntimeError(f"parameter {self.cfg.parameter} is fixed: restart the FMU to change it")
        self.fmu.set({self.cfg.parameter: value})
        self.value = value

    def measure(self) -> tuple[float, float]:
        """(angle, rate) as the master sees them: through the emulated rig's sensors, if any (call once
        per communication step: the sensors' filters advance with each call)."""
        psi, om = self.true_measure()
        if self.emulator is not None:
            return self.emulator.sense(psi, om)
        return psi, om

    def true_measure(self) -> tuple[float, float]:
        """The plant's own angle and rate (what no lab sensor gives; for tests and studies)."""
        psi, om = self.fmu.get_reals(self.vr_meas)
        return psi, om

    def step(self, torque: float, dt: float | None = None) -> None:
        """One communication step with the commanded input (through the emulated actuator, if any)."""
        dt = self.cfg.dt if dt is None else dt
        if self.emulator is not None:
            torque = self.emulator.actuate(torque)
            if self._ripple:
                self.fmu.set_reals([self.vr_parameter], [self.value * self.emulator.parameter_factor()])
        self.fmu.set_reals(self.vr_in, [torque])
        self.fmu.do_step(dt)
        if dt == self.cfg.dt:
            self.steps += 1
        else:
            self.odd_time += dt

    def record(self) -> list[float]:
        """Values of the record outputs (Booleans as 0/1)."""
        out = [0.0] * len(self.record_names)
        if self._rec_real:
            vals = self.fmu.get_reals([self.vr_record[i] for i in self._rec_real])
            for i, v in zip(self._rec_real, vals):
                out[i] = v
        for i in self._rec_other:
            out[i] = float(self.fmu.get(self.record_names[i]))
        return out

    def plant_torque(self) -> float:
        if not self.vr_torque:
            return math.nan
        vals = self.fmu.get_reals(self.vr_torque)
        return float(sum(w * x for w, x in zip(self.torque_weights, vals)))

    @property
    def sim_time(self) -> float:
        """Simulated seconds of every step this rig made."""
        return self.steps * self.cfg.dt + self.odd_time

    def close(self) -> None:
        if self.active:
            self.fmu.close()
            self.active = False
