"""The rig: a plant FMU plus a rig file (TOML) that names its signals, checked before anything runs.

Why a rig file: swapping the plant is configuration, not code. The file names the torque input,
the angle and rate outputs, the bifurcation parameter, extra outputs to record, start values,
the communication step and the control gains; :func:`check_rig` compares every name with the
FMU's model description and reports all mismatches at once.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .fmu import PlantFMU


class RigError(ValueError):
    """The rig file does not fit the FMU (or is malformed); lists every problem found."""

    def __init__(self, problems: list[str]):
        super().__init__("rig file problems:\n  - " + "\n  - ".join(problems))
        self.problems = problems


@dataclass
class MeasureSettings:
    """Steady-state gate and time-outs (see measure.py)."""

    window: int = 4              # periods per averaging window
    tol_amplitude: float = 2e-4  # settled when window means of A1, A0 change less than this
    tol_relative: float = 0.0    # ... plus this fraction of A1 (orbits that never settle exactly)
    tol_omega: float = 1e-3      # ... and omega changes less than this (relative)
    max_time: float = 40.0       # simulated seconds before an evaluation is declared unsettled
    skip: int = 2                # first periods ignored (transient)


@dataclass
class RigConfig:
    """Everything the master needs to know about a plant, by name."""

    input: str
    angle: str
    rate: str
    parameter: str
    dt: float
    kp: float
    kd: float
    record: list[str] = field(default_factory=list)
    plant_torque: dict[str, float] = field(default_factory=dict)
    start: dict[str, float] = field(default_factory=dict)
    kick: dict[str, float] = field(default_factory=dict)
    on_orbit_start: dict[str, str] = field(default_factory=dict)
    parameter_range: tuple[float, float] = (-math.inf, math.inf)
    measure: MeasureSettings = field(default_factory=MeasureSettings)
    continuation: dict = field(default_factory=dict)
    openloop: dict = field(default_factory=dict)
    study: dict = field(default_factory=dict)
    fmu: str | None = None
    source: str = "<dict>"

    @classmethod
    def from_toml(cls, path: str | Path) -> "RigConfig":
        path = Path(path)
        with open(path, "rb") as f:
            doc = tomllib.load(f)
        cfg = cls.from_dict(doc, source=str(path))
        if cfg.fmu and not Path(cfg.fmu).is_absolute():
            cfg.fmu = str((path.parent / cfg.fmu).resolve())
        return cfg

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<dict>") -> "RigConfig":
        problems = []
        sig = doc.get("signals", {})
        ctl = doc.get("control", {})
        for key in ("input", "angle", "rate", "parameter"):
            if not isinstance(sig.get(key), str):
                problems.append(f"[signals] {key}: missing (name of an FMU variable)")
        dt = doc.get("step", {}).get("dt")
        if not (isinstance(dt, (int, float)) and dt > 0):
            problems.append(f"[step] dt={dt!r}: must be a positive number of seconds")
        for key in ("kp", "kd"):
            if not isinstance(ctl.get(key), (int, float)):
                problems.append(f"[control] {key}: missing (number)")
        rng = doc.get("parameter", {}).get("range", [-math.inf, math.inf])
        if not (isinstance(rng, list) and len(rng) == 2 and rng[0] < rng[1]):
            problems.append(f"[parameter] range={rng!r}: must be [min, max] with min < max")
        try:
            measure = MeasureSettings(**doc.get("measure", {}))
        except TypeError as e:
            problems.append(f"[measure]: {e}")
            measure = MeasureSettings()
        if problems:
            raise RigError(problems)
        return cls(input=sig["input"], angle=sig["angle"], rate=sig["rate"], parameter=sig["parameter"],
                   dt=float(dt), kp=float(ctl["kp"]), kd=float(ctl["kd"]), record=list(sig.get("record", [])),
                   plant_torque=dict(sig.get("plant_torque", {})), start=dict(doc.get("start", {})),
                   kick=dict(doc.get("kick", {})), on_orbit_start=dict(doc.get("on_orbit_start", {})),
                   parameter_range=(float(rng[0]), float(rng[1])), measure=measure,
                   continuation=dict(doc.get("continuation", {})), openloop=dict(doc.get("openloop", {})),
                   study=dict(doc.get("study", {})),
                   fmu=doc.get("fmu", {}).get("path"), source=source)


def check_rig(cfg: RigConfig, fmu: PlantFMU) -> list[str]:
    """Every mismatch between the rig file and the FMU's model description, by name."""
    v = fmu.variables
    problems = []

    def need(name: str, role: str, causalities: set[str]) -> None:
        if name not in v:
            problems.append(f"{role} '{name}': unknown variable in {fmu.path.name}")
        elif v[name].causality not in causalities:
            problems.append(f"{role} '{name}': causality is '{v[name].causality}', expected "
                            f"{' or '.join(sorted(causalities))}")

    need(cfg.input, "input", {"input"})
    if cfg.input in v and v[cfg.input].type != "Real":
        problems.append(f"input '{cfg.input}': type {v[cfg.input].type}, expected Real")
    need(cfg.angle, "angle", {"output"})
    need(cfg.rate, "rate", {"output"})
    for name in cfg.record:
        need(name, "record", {"output", "local"})
    for name in cfg.plant_torque:
        need(name, "plant_torque", {"output"})
    need(cfg.parameter, "parameter", {"parameter"})
    if cfg.parameter in v and v[cfg.parameter].variability != "tunable":
        problems.append(f"parameter '{cfg.parameter}': variability is '{v[cfg.parameter].variability}', "
                        "expected tunable (a rig changes it without a restart)")
    for section, values in (("start", cfg.start), ("kick", cfg.kick)):
        for name in values:
            need(name, f"[{section}]", {"parameter", "input"})
    for role, name in cfg.on_orbit_start.items():
        if role not in ("angle", "rate"):
            problems.append(f"[on_orbit_start] {role}: expected keys 'angle' and/or 'rate'")
        need(name, f"[on_orbit_start] {role}", {"parameter"})
    if not fmu.capabilities.can_handle_variable_step:
        problems.append("FMU cannot handle variable communication steps (the master may shorten steps)")
    return problems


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

    def _check_range(self, value: float) -> None:
        lo, hi = self.cfg.parameter_range
        if not lo <= value <= hi:
            raise ValueError(f"parameter {self.cfg.parameter}={value!r} outside the rig range [{lo}, {hi}]")

    def set_parameter(self, value: float) -> None:
        self._check_range(value)
        self.fmu.set({self.cfg.parameter: value})

    def measure(self) -> tuple[float, float]:
        psi, om = self.fmu.get_reals(self.vr_meas)
        return psi, om

    def step(self, torque: float, dt: float | None = None) -> None:
        self.fmu.set_reals(self.vr_in, [torque])
        self.fmu.do_step(self.cfg.dt if dt is None else dt)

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

    def close(self) -> None:
        if self.active:
            self.fmu.close()
            self.active = False
