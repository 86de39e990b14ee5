"""The rig file's typed format: one pydantic model per TOML section, validated once at the edge.

Why pydantic: every key's type, unit, default and allowed range is declared in one place (here), unknown
keys are refused, and a setting that passes validation cannot fail later. ``docs/rig-file.md`` is rendered
from these models (:func:`reference_markdown`; a test keeps it in step). Checks that need the FMU's model
description (names, causality, variability) are in :mod:`cbc_master.rig`.
"""
from __future__ import annotations

import difflib
import hashlib
import importlib.util
import math
import os
import re
import sys
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

from annotated_types import Ge, Gt, Le, Lt
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

#: every corrector, with its one-line description (the CLI help lists these)
CORRECTOR_HELP: dict[str, str] = {
    "bracket": "shape-matched target, two held and released orbits either side of the prediction (one parallel "
               "batch), root interpolated, the releases certify stability (default; ~2 evaluations per point)",
    "regression": "for noisy rigs: the bracket, then more held orbits around its root until a weighted line "
                  "through them places A1 to uncertainty_target (a regression surrogate, as the seed's Sect. 5)",
    "secant": "shape-matched target, secant steps on the zero problem, mesh fallback near folds (unbiased)",
    "harmonic": "shape-matched target, the seed's 7-node mesh and cubic fit (unbiased, ~2x the cost of secant)",
    "release": "hold, release and fit the open-loop growth rate on a mesh (unbiased, slow)",
    "release-harmonic": "release test from a shape-matched hold (unbiased, slow)",
    "release-bisection": "release test by classification (grows/decays), bisection in the parameter",
    "seed": "the seed's corrector: one-harmonic target, 7-node mesh (biased where orbits are not sinusoidal)",
}
CorrectorName = Literal["bracket", "regression", "secant", "harmonic", "release", "release-harmonic", "release-bisection", "seed"]
DEFAULT_CORRECTOR = "bracket"


class RigError(ValueError):
    """The rig file does not fit the FMU (or is malformed); lists every problem found under `heading`."""

    heading = "rig file problems"

    def __init__(self, problems: list[str]):
        super().__init__(f"{self.heading}:\n  - " + "\n  - ".join(problems))
        self.problems = problems


class UsageProblems(RigError):
    """Options of the command that do not go together or do not fit the output folder (exit 2, as a
    rig file problem, under its own heading)."""

    heading = "usage problems"


class FMUProblems(RigError):
    """The FMU path does not lead to a usable FMU (missing, a folder, not a zip, no model description)."""

    heading = "FMU problems"


# ---- paths and placeholders ---------------------------------------------------------------------------
#: the placeholders a path or command argument of the rig file may hold (docs/rig-file.md "Paths")
PLACEHOLDERS: dict[str, str] = {
    "{python}": "the Python interpreter running the master",
    "{build}": "the build folder: `build/` of the source tree the rig file is in (the nearest folder above it "
               "with a `pyproject.toml`); for a rig file inside an installed package (a `site-packages` or "
               "`dist-packages` folder) or outside any project, a per-user cache folder "
               "`<cache>/build/<hash of the rig file's folder>` (`<cache>`: `$SHIMMY_CBC_CACHE`, else "
               "`$XDG_CACHE_HOME/shimmy-cbc`, else `~/.cache/shimmy-cbc`)",
    "{package:NAME}": "the folder of the installed Python package NAME (found without importing it)",
}
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)(?::([^{}]*))?\}")


def _check_placeholders(value: str) -> str:
    for m in _PLACEHOLDER.finditer(value):
        name, arg = m.group(1), m.group(2)
        if name not in ("python", "build", "package") or (name == "package") != bool(arg):
            raise ValueError(f"unknown placeholder {m.group(0)} (known: {', '.join(PLACEHOLDERS)})")
    return value


def cache_root() -> Path:
    """The project's per-user cache folder (the same rule as the FMU's plant cache, docs/fmu-hosts.md)."""
    env = os.environ.get("SHIMMY_CBC_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "shimmy-cbc"


def build_folder(rig_dir: str | Path | None = None) -> Path:
    """What ``{build}`` stands for, for a rig file in ``rig_dir`` (None: the current folder)."""
    rig_dir = Path(rig_dir if rig_dir is not None else Path.cwd()).resolve()
    installed = any(part in ("site-packages", "dist-packages") for part in rig_dir.parts)
    if not installed:
        for folder in (rig_dir, *rig_dir.parents):
            if (folder / "pyproject.toml").is_file():
                return folder / "build"
    return cache_root() / "build" / hashlib.sha256(str(rig_dir).encode()).hexdigest()[:16]


def package_folder(name: str) -> Path:
    """What ``{package:NAME}`` stands for: the folder of an installed package."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise RigError([f"{{package:{name}}}: no installed Python package {name!r}"])
    return Path(list(spec.submodule_search_locations)[0])


def expand_placeholders(value: str, rig_dir: str | Path | None = None) -> str:
    """``value`` with every placeholder of :data:`PLACEHOLDERS` replaced (rig_dir: the rig file's folder)."""
    def one(m: re.Match) -> str:
        name, arg = m.group(1), m.group(2)
        if name == "python":
            return sys.executable
        if name == "build":
            return str(build_folder(rig_dir))
        if name == "package" and arg:
            return str(package_folder(arg))
        raise RigError([f"unknown placeholder {m.group(0)} (known: {', '.join(PLACEHOLDERS)})"])
    return _PLACEHOLDER.sub(one, value)


def _unit(unit: str, description: str, **kw: Any) -> Any:
    return Field(description=description, json_schema_extra={"unit": unit}, **kw)


Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Positive = Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0)]
NonNegative = Annotated[float, Strict(), Field(allow_inf_nan=False), Ge(0)]
Label = Annotated[str, Strict()]
Kind = Literal["stable", "unstable"]


class Section(BaseModel):
    """Strict: no unknown keys, no coercion ("4" is not 4, true is not 1.0), no NaN or infinity."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class FmuSection(Section):
    path: str | None = _unit("", "plant FMU, relative to the rig file, may start with a placeholder such as "
                                 "`{build}` (or give --fmu)", default=None)

    @field_validator("path")
    @classmethod
    def _known_placeholders(cls, v: str | None) -> str | None:
        return v if v is None else _check_placeholders(v)


class Signals(Section):
    input: str = _unit("", "input the controller drives (causality input, Real)")
    angle: str = _unit("", "measured displacement (output)")
    rate: str = _unit("", "measured rate of the displacement (output)")
    parameter: str = _unit("", "bifurcation parameter (causality parameter; tunable, or fixed: re-instantiated)")
    record: list[str] = _unit("", "extra outputs or locals recorded per period (means in branch files)",
                              default_factory=list)
    plant_torque: dict[str, Finite] = _unit("", "weights of outputs whose sum is the plant's own torque "
                                                "(non-invasiveness ratio); empty: not reported",
                                            default_factory=dict)


class StepSection(Section):
    dt: Annotated[float, Field(allow_inf_nan=False), Gt(0), Le(10.0)] = _unit("s", "communication step")


class Control(Section):
    kp: Finite = _unit("input/angle", "proportional gain on the angle error")
    kd: Finite = _unit("input s/angle", "derivative gain on the rate error")


class ParameterSection(Section):
    range: tuple[Finite, Finite] = _unit("parameter", "[min, max] the master may set; min < max", strict=False)

    @model_validator(mode="after")
    def _ordered(self) -> "ParameterSection":
        if not self.range[0] < self.range[1]:
            raise ValueError(f"range={list(self.range)}: must be [min, max] with min < max")
        return self


class Pulse(Section):
    torque: Finite = _unit("input", "amplitude of the pulse on the input")
    duration: Positive = _unit("s", "length of the pulse; then the plant is released")


class Drive(Section):
    amplitude: Positive = _unit("angle", "first-harmonic amplitude the closed loop drives the plant to")
    omega: Positive = _unit("rad/s", "angular frequency guess of the driven orbit (then tracked)")
    duration: Positive = _unit("s", "length of the closed-loop drive; then the plant is released")


class Kick(Section):
    """A large excitation that reaches the stable cycle: start values, a torque pulse, or a drive."""

    start: dict[str, Finite] = _unit("", "start values of the kicked cold start (FMI-settable before "
                                         "initialisation: parameters, inputs, outputs/locals with initial "
                                         "exact or approx)", default_factory=dict)
    pulse: Pulse | None = _unit("", "torque pulse through the input after the cold start", default=None)
    drive: Drive | None = _unit("", "closed-loop drive to an amplitude after the cold start", default=None)

    @model_validator(mode="after")
    def _one_way(self) -> "Kick":
        if self.pulse is not None and self.drive is not None:
            raise ValueError("give either pulse or drive, not both")
        return self

    @property
    def given(self) -> bool:
        return bool(self.start) or self.pulse is not None or self.drive is not None


class OnOrbitStart(Section):
    angle: str | None = _unit("", "start value set to the target's mean angle A0", default=None)
    rate: str | None = _unit("", "start value set to the target's rate amplitude omega*A1", default=None)


class MeasureSettings(Section):
    """Steady-state gate and time-outs of closed-loop evaluations (see measure.py)."""

    def floor_scale(self, A1: float) -> float:
        """Factor on the absolute amplitude floors at amplitude A1: min(1, A1 / small_amplitude), 1 when off."""
        if not self.small_amplitude or not math.isfinite(A1):
            return 1.0
        return min(1.0, abs(A1) / self.small_amplitude)

    window: Annotated[int, Ge(2), Le(100)] = _unit("periods", "periods per averaging window", default=4)
    tol_amplitude: Positive = _unit("angle", "settled when window means of A1, A0 change less than this",
                                    default=2e-4)
    tol_relative: NonNegative = _unit("1", "... plus this fraction of A1 (orbits that never settle exactly)",
                                      default=0.0)
    tol_omega: Positive = _unit("1", "... and omega changes less than this (relative)", default=1e-3)
    max_time: Positive = _unit("s", "simulated time before an evaluation is declared unsettled", default=40.0)
    skip: Annotated[int, Ge(0), Le(1000)] = _unit("periods", "first periods ignored (transient)", default=2)
    tol_sigma: Annotated[float, Strict(), Field(allow_inf_nan=False), Ge(0), Le(10)] = _unit(
        "1", "noisy rigs: the gate also tolerates this many standard errors of the difference of the two window "
             "means, so that it waits for drift to end, not for noise to vanish (0: off)", default=0.0)
    sem_relative: Annotated[float, Strict(), Field(allow_inf_nan=False), Ge(0), Le(1)] = _unit(
        "1", "noisy rigs: once settled, measure on until the standard error of the mean A1 is below this "
             "fraction of A1 (or max_time); 0: the gate's window only", default=0.0)
    small_amplitude: NonNegative = _unit(
        "angle", "below this A1 the gate's tolerance (tol_amplitude + tol_relative A1), [continuation] "
                 "certificate_delta_min and bracket_floor scale with A1 (x A1 / small_amplitude), so a small orbit near "
                 "a Hopf point is held and certified as closely, relative to its size, as one of this amplitude (0: "
                 "off; a noisy rig keeps its floors above the noise)", default=0.0)
    rate_hysteresis: NonNegative = _unit("rate", "noisy rigs: a period starts at an upward zero crossing of the "
                                         "measured rate only after the rate has been below minus this since the "
                                         "last one (noise crosses zero many times)", default=0.0)


class Emulator(Section):
    """An emulated test rig between the master and the plant FMU (rig_emulator.py): process noise,
    sensor noise and quantisation, actuator limits and latency; off unless the section is given."""

    seed: Annotated[int, Strict(), Ge(0), Lt(2**63)] = _unit("", "random seed; with the request, it fixes every "
                                                            "noise sample (journal, resume, workers stay exact)",
                                                            default=0)
    disturbance_rms: NonNegative = _unit("input", "RMS of a random torque added to the plant's input",
                                         default=0.0)
    disturbance_bandwidth: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1e4)] = _unit(
        "Hz", "corner frequency of the disturbance (first-order band limit of white noise)", default=10.0)
    parameter_ripple: Annotated[float, Strict(), Field(allow_inf_nan=False), Ge(0), Le(0.5)] = _unit(
        "1", "RMS of a random ripple of the parameter, fraction of its value (a tunable parameter only: the belt "
             "speed)", default=0.0)
    parameter_ripple_bandwidth: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1e4)] = _unit(
        "Hz", "corner frequency of the parameter ripple", default=1.0)
    angle_noise: NonNegative = _unit("angle", "RMS of white sensor noise on the angle", default=0.0)
    counts_per_revolution: Annotated[int, Strict(), Ge(0), Le(2**40)] = _unit(
        "", "encoder resolution: the angle is quantised to angle_per_revolution / counts (0: not quantised)",
        default=0)
    angle_per_revolution: Positive = _unit("angle", "one revolution in the angle's unit (2 pi for rad)",
                                           default=6.283185307179586)
    rate: Literal["true", "measured", "derived"] = _unit(
        "", "`true`: the plant's rate; `measured`: plus white noise rate_noise; `derived`: a rig's estimate, "
            "the difference of the measured angle over a step, low-pass filtered at rate_filter", default="true")
    rate_noise: NonNegative = _unit("rate", "RMS of white sensor noise on the rate (rate = measured)", default=0.0)
    rate_filter: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1e5)] = _unit(
        "Hz", "corner frequency of the first-order filter of the derived rate", default=30.0)
    sample_steps: Annotated[int, Strict(), Ge(1), Le(1000)] = _unit(
        "steps", "the sensors are sampled every this many communication steps and held between", default=1)
    torque_limit: Positive | None = _unit("input", "actuator saturation |input| <= this (none: no limit)",
                                          default=None)
    lag: NonNegative = _unit("s", "time constant of the actuator's first-order lag", default=0.0)
    latency: Annotated[int, Strict(), Ge(0), Le(1000)] = _unit(
        "steps", "the commanded input reaches the actuator this many communication steps later", default=0)

    @property
    def quantum(self) -> float:
        """Angle quantisation step (0: none)."""
        return self.angle_per_revolution / self.counts_per_revolution if self.counts_per_revolution else 0.0


class OpenLoop(Section):
    """The stable branch: kick at ``start``, then run on while stepping the parameter down and up."""

    start: Finite = _unit("parameter", "parameter of the first (kicked) open-loop run")
    step: Positive = _unit("parameter", "parameter step of the sweep")
    down_to: Finite = _unit("parameter", "lowest parameter of the sweep")
    up_to: Finite = _unit("parameter", "highest parameter of the sweep")
    alive: NonNegative = _unit("angle", "below this amplitude the cycle has disappeared", default=0.0)
    bisect: Annotated[int, Ge(0), Le(30)] = _unit("", "bisections of the bracket where the cycle is lost",
                                                  default=3)
    kicks: list[Finite] = _unit("parameter", "where the sweep starts again from a kick (put on the sweep's grid; "
                                "above start it goes up from there, below start down); the chains between run at "
                                "once with workers. Each must be a parameter where the kick lands on the branch "
                                "being swept", default_factory=list)
    window: Annotated[int, Ge(2), Le(100)] = _unit("periods", "gate window of open-loop runs", default=8)
    tol_amplitude: Positive = _unit("angle", "gate tolerance on A1 of open-loop runs", default=2e-3)
    tol_omega: Positive = _unit("1", "gate tolerance on omega (relative) of open-loop runs", default=5e-3)
    max_time: Positive = _unit("s", "longest open-loop run", default=60.0)

    @model_validator(mode="after")
    def _ordered(self) -> "OpenLoop":
        if not self.down_to <= self.start <= self.up_to:
            raise ValueError(f"start={self.start} must lie in [down_to, up_to] = [{self.down_to}, {self.up_to}]")
        bad = [k for k in self.kicks if not (self.down_to <= k <= self.up_to and k != self.start)]
        if bad:
            raise ValueError(f"kicks={bad} must lie in [down_to, up_to] = [{self.down_to}, {self.up_to}] "
                             f"and differ from start={self.start}")
        return self

    @property
    def gate(self) -> tuple[int, float, float, float]:
        return (self.window, self.tol_amplitude, self.tol_omega, self.max_time)


class Plot(Section):
    scale: Positive = _unit("", "factor from the angle's unit to the plot's", default=1.0)
    unit: str = _unit("", "unit label of the plot's amplitude axis", default="")


class Continuation(Section):
    """The unstable branch by CBC, entered from the stable orbit at ``start``."""

    start: Finite = _unit("parameter", "where the unstable branch is entered (a point of the open-loop sweep)")
    A1_step: Positive = _unit("angle", "target-amplitude step")
    A1_min: Positive = _unit("angle", "stop the descent towards the Hopf point here (its steps at most halve A1 and "
                             "end on A1_min; it also ends where the exponent is too small for a release of 10 x "
                             "certificate_periods to certify the next point)")
    A1_max: Positive | None = _unit("angle", "stop the ascent here (default 1.1 x largest stable A1 of the open-loop sweep, so the trace then waits for the sweep instead of running beside it)", default=None)
    dV: Positive = _unit("parameter", "half-width of the parameter mesh")
    dA: Positive = _unit("angle", "half-width of the amplitude mesh (branch entry)")
    anchor_time: Positive = _unit("s", "closed-loop run that makes the warm start of each step")
    walk_step: Positive | None = _unit("angle", "amplitude step entering the branch (default 2 x A1_step)",
                                       default=None)
    points_after_fold: Annotated[int, Ge(0)] | None = _unit("", "stop this many points past the fold", default=None)
    max_points: Annotated[int, Ge(1), Le(10000)] = _unit("", "most CBC points per direction", default=60)
    arclength: bool = _unit("", "pseudo-arclength steps (else fixed amplitude steps)", default=True)
    corrector: CorrectorName = _unit("", "corrector: " + "; ".join(f"{k}: {v}" for k, v in CORRECTOR_HELP.items()),
                                     default=DEFAULT_CORRECTOR)
    certificate_delta: Positive = _unit("1", "release offsets of the stability certificate, fraction of A1",
                                        default=0.03)
    certificate_delta_min: Positive = _unit("angle", "smallest release offset", default=1e-3)
    certificate_periods: Positive = _unit("periods", "open-loop periods of each certificate release", default=12.0)
    certificate_noise: NonNegative = _unit("1", "period-to-period scatter of open-loop orbit amplitudes, fraction "
                                           "of A1 (what a release cannot be told apart from)", default=1e-4)
    certificate_stiff: Positive = _unit("1", "target offset, fraction of A1, of the second release of an orbit "
                                        "whose held orbits stayed within the noise of the branch", default=0.15)
    certificate_min_rate: NonNegative = _unit("1/s", "net release growth rates below this are noise", default=0.0)
    certificate_sides: Literal[1, 2] = _unit("", "releases that must agree for a verdict: 1 (the other side may be "
                                             "within the noise) or 2 (noisy rigs: both sides)", default=1)
    bracket_floor: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1)] = _unit(
        "1", "smallest half-width of a pseudo-arclength step's bracket, fraction of the step: smaller puts "
             "the chord's root closer where A1 is small next to the step (near a Hopf point), larger keeps "
             "the held orbits out of a noisy rig's noise", default=0.05)
    refine_below: NonNegative = _unit(
        "angle", "corrector bracket: below this A1 a third hold at the chord's root places each point (one more "
                 "evaluation there): near a Hopf point Phi bends on the orbit's own scale and the chord's root lies "
                 "about 0.2 % low (0: two holds everywhere)", default=0.0)
    target_harmonics: Annotated[int, Strict(), Ge(0), Le(20)] = _unit(
        "", "corrector regression: harmonics of the shape-matched target (more follow non-circular orbits "
            "better; on a noisy rig the high ones are noise)", default=2)
    zero_problem: Literal["amplitude", "control"] = _unit(
        "", "corrector regression: `amplitude` (Phi = target - mean radius of the held orbit) or `control` (the "
            "radial error read from the control's first harmonic: linear in the measurement, so unbiased by "
            "sensor noise)", default="amplitude")
    uncertainty_target: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1)] = _unit(
        "1", "corrector regression: add held orbits until a point's A1 has this standard error, fraction of A1",
        default=0.005)
    plot: Plot = _unit("", "amplitude axis of bifurcation.png", default_factory=Plot)

    @model_validator(mode="after")
    def _amplitudes(self) -> "Continuation":
        if self.A1_max is not None and not self.A1_min < self.A1_max:
            raise ValueError(f"A1_min={self.A1_min} must be < A1_max={self.A1_max}")
        return self


class OrbitSpec(Section):
    label: str
    parameter: Finite
    kind: Literal["stable", "unstable"]


class RegionMap(Section):
    front: str
    rear: str
    split: str
    full: str
    half_length: Positive


class QuickOverrides(Section):
    """Coarser settings for ``reproduce --quick``; each key replaces the one of the full study."""

    separatrix_parameters: list[Finite] | None = None
    separatrix_bisections: Annotated[int, Ge(0), Le(30)] | None = None
    separatrix_time: Positive | None = None
    openloop: dict[str, Any] = Field(default_factory=dict)
    continuation: dict[str, Any] = Field(default_factory=dict)


class Study(Section):
    """``cbc-master reproduce``: how to build the FMU, the linear boundary, the figures and the report."""

    title: str = _unit("", "report title", default="Study")
    build_command: list[str] = _unit("", "command that builds the FMU at `[fmu] path`; run in the rig file's "
                                         "folder, placeholders expanded (`{python}`, `{build}`, ...)",
                                     default_factory=list)
    build_inputs: list[str] = _unit("", "files/folders whose change triggers a rebuild (a folder: its .py, .c "
                                        "and .h files); placeholders expanded", default_factory=list)
    critical_command: list[str] = _unit("", "command printing JSON `{\"V_cr\": .., \"omega\": ..}`: the linear "
                                            "boundary; placeholders expanded")
    angle_scale: Positive = _unit("", "factor from the angle's unit to the report's", default=1.0)
    angle_unit: str = _unit("", "unit label of the report's amplitudes", default="")
    separatrix_parameters: list[Finite] = _unit("parameter", "where the separatrix is bisected",
                                                default_factory=list)
    separatrix_start: str | None = _unit("", "start value bisected (FMI-settable before initialisation)",
                                         default=None)
    separatrix_range: tuple[Finite, Finite] = _unit("", "[decays, grows] bracket of the start value",
                                                    default=(0.0, 1.0), strict=False)
    separatrix_bisections: Annotated[int, Ge(0), Le(30)] = _unit("", "bisections", default=8)
    separatrix_time: Positive = _unit("s", "length of each separatrix run", default=15.0)
    orbits: list[Annotated[tuple[Label, Finite, Kind], Strict(False)]] = _unit(
        "", "orbit figures: [label, parameter, \"stable\" or \"unstable\"]", default_factory=list, strict=False)
    map: RegionMap | None = _unit("", "outputs that bound the sliding regions (sliding-map figure)", default=None)
    notes: list[str] = _unit("", "notes at the end of the report", default_factory=list)
    seed: dict[str, str] = _unit("", "the seed's statements the report compares with", default_factory=dict)
    quick: QuickOverrides | None = _unit("", "coarse settings for --quick", default=None)

    @field_validator("build_command", "build_inputs", "critical_command")
    @classmethod
    def _known_placeholders(cls, v: list[str]) -> list[str]:
        return [_check_placeholders(a) for a in v]

    @model_validator(mode="after")
    def _separatrix(self) -> "Study":
        if self.separatrix_parameters and self.separatrix_start is None:
            raise ValueError("separatrix_parameters given without separatrix_start")
        return self


class NoiseStudy(Section):
    """``cbc-master noise-study``: the branch traced on the emulated rig at several noise levels."""

    levels: list[Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(100)]] = _unit(
        "", "noise levels, multiples of `emulator` (its noise RMS values and the measure's rate_hysteresis "
            "scale; resolution, latency and filters do not)", default_factory=lambda: [1.0])
    emulator: Emulator = _unit("", "the emulated rig at level 1 (its disturbance_rms is replaced when "
                                   "disturbance_relative is given)", default_factory=Emulator)
    disturbance_relative: NonNegative | None = _unit(
        "1", "disturbance RMS at level 1 as a fraction of the plant torque's RMS on the clean unstable orbit at "
             "[continuation] start", default=None)
    measure: dict[str, Any] = _unit("", "[measure] keys replaced on the noisy rig", default_factory=dict)
    continuation: dict[str, Any] = _unit("", "[continuation] keys replaced on the noisy rig", default_factory=dict)
    separatrix: bool = _unit("", "also run the [study] separatrix experiment open loop on each noisy rig",
                             default=True)
    quick_levels: list[Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(100)]] = _unit(
        "", "levels of `noise-study --quick`", default_factory=lambda: [1.0])


class Chart(Section):
    """``cbc-master chart``: the stability chart over a second parameter, slice by slice (chart.py)."""

    parameter: str = _unit("", "the second parameter: an FMU parameter (fixed or tunable), set as a start value of "
                               "every cold start of a slice")
    values: list[Finite] = _unit("second parameter", "the slices: at least 3 values, increasing")
    start_value: Finite = _unit("second parameter", "the slice traced in full first (the rig file's own settings "
                                "must trace there); one of values")
    quick_values: list[Finite] = _unit("second parameter", "the slices of `chart --quick` (start_value among them); "
                                       "empty: values", default_factory=list)
    hopf_amplitude: Positive = _unit("angle", "amplitude of the small held-then-released oscillation whose growth "
                                     "rate locates the Hopf point: small enough for the linear regime (the Hopf "
                                     "point found moves with it as the branch does at this amplitude)")
    hopf_periods: Annotated[float, Strict(), Field(allow_inf_nan=False), Ge(4), Le(1000)] = _unit(
        "periods", "released periods of each growth-rate measurement", default=20.0)
    hopf_tolerance: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(0.1)] = _unit(
        "1", "the Hopf search ends when its bracket is this fraction of the parameter wide", default=1e-4)
    hopf_width: Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Le(1)] = _unit(
        "1", "half-width of the first Hopf bracket around the predicted point, fraction of the parameter",
        default=0.03)
    fold_offsets: list[Annotated[float, Strict(), Field(allow_inf_nan=False), Gt(0), Lt(1)]] = _unit(
        "1", "fold tracking: the CBC points that start a slice's fold, below the predicted fold amplitude by these "
             "fractions of it (then a short trace through the fold): far enough below for the unstable branch to stand apart "
             "from the stable one", default_factory=lambda: [0.16, 0.08])
    fold_points: Annotated[int, Strict(), Ge(2), Le(100)] = _unit(
        "", "fold tracking: most CBC points of the short trace through the fold", default=12)
    robustness: bool = _unit("", "trace every slice's unstable branch from its fold down to [continuation] A1_min "
                                 "(the robustness map); false: Hopf and fold curves only", default=True)
    critical_command: list[str] = _unit("", "optional independent check: a command printing JSON `{\"V_cr\": ..}` for "
                                            "one slice, `{value}` replaced by the slice's value; or, with `{values}` "
                                            "(the values joined by commas), a JSON list of those, one per value in "
                                            "order, for all slices in one run (placeholders expanded)",
                                        default_factory=list)

    @field_validator("critical_command")
    @classmethod
    def _known_placeholders(cls, v: list[str]) -> list[str]:
        for a in v:
            _check_placeholders(a.replace("{values}", "").replace("{value}", ""))
        return v

    @model_validator(mode="after")
    def _slices(self) -> "Chart":
        problems = []
        for name, vals in (("values", self.values), ("quick_values", self.quick_values)):
            if name == "quick_values" and not vals:
                continue
            if len(vals) < 3:
                problems.append(f"{name}={vals}: at least 3 slices")
            if any(b <= a for a, b in zip(vals, vals[1:])):
                problems.append(f"{name}={vals}: must be increasing")
            if self.start_value not in vals:
                problems.append(f"start_value={self.start_value} must be one of {name}")
        if problems:
            raise ValueError("; ".join(problems))
        return self


class RigFile(Section):
    """The whole rig file."""

    fmu: FmuSection = Field(default_factory=FmuSection)
    signals: Signals
    step: StepSection
    control: Control
    parameter: ParameterSection
    start: dict[str, Finite] = _unit("", "start values of every cold start (FMI-settable before initialisation)",
                                     default_factory=dict)
    kick: Kick = Field(default_factory=Kick)
    on_orbit_start: OnOrbitStart = Field(default_factory=OnOrbitStart)
    measure: MeasureSettings = Field(default_factory=MeasureSettings)
    emulator: Emulator | None = _unit("", "an emulated noisy rig between the master and the FMU (none: the FMU "
                                          "as it is)", default=None)
    openloop: OpenLoop
    continuation: Continuation
    study: Study | None = None
    noise_study: NoiseStudy | None = _unit("", "settings of `cbc-master noise-study`", default=None)
    chart: Chart | None = _unit("", "settings of `cbc-master chart`", default=None)

    @model_validator(mode="after")
    def _cross(self) -> "RigFile":
        lo, hi = self.parameter.range
        ol, c = self.openloop, self.continuation
        problems = []
        for name, v in (("openloop.start", ol.start), ("openloop.down_to", ol.down_to),
                        ("openloop.up_to", ol.up_to), ("continuation.start", c.start)):
            if not lo <= v <= hi:
                problems.append(f"{name}={v} outside [parameter] range [{lo}, {hi}]")
        k = (c.start - ol.start) / ol.step
        if abs(k - round(k)) > 1e-6 or not ol.down_to - 1e-12 <= c.start <= ol.up_to + 1e-12:
            problems.append(f"continuation.start={c.start} is not a point of the open-loop sweep "
                            f"(openloop.start + k*step within [down_to, up_to])")
        if self.study is not None:
            for v in self.study.separatrix_parameters:
                if not lo <= v <= hi:
                    problems.append(f"study.separatrix_parameters: {v} outside [parameter] range [{lo}, {hi}]")
            for label, v, _ in self.study.orbits:
                if not lo <= v <= hi:
                    problems.append(f"study.orbits {label}: {v} outside [parameter] range [{lo}, {hi}]")
        if self.chart is not None:
            if self.chart.parameter == self.signals.parameter:
                problems.append(f"chart.parameter={self.chart.parameter!r} is the bifurcation parameter ([signals] "
                                "parameter): the chart's second parameter must be another one")
        ns = self.noise_study
        if ns is not None:
            for part, model in (("measure", MeasureSettings), ("continuation", Continuation)):
                unknown = sorted(set(getattr(ns, part)) - set(model.model_fields))
                if unknown:
                    problems.append(f"noise_study.{part}: unknown key(s) {unknown}; allowed: "
                                    f"{', '.join(model.model_fields)}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def with_quick(self) -> "RigFile":
        """The study's --quick variant (validated like the full one)."""
        if self.study is None or self.study.quick is None:
            return self
        q = self.study.quick
        doc = self.model_dump(mode="python")
        doc["openloop"].update(q.openloop)
        doc["continuation"].update(q.continuation)
        for key in ("separatrix_parameters", "separatrix_bisections", "separatrix_time"):
            if getattr(q, key) is not None:
                doc["study"][key] = getattr(q, key)
        doc["study"]["quick"] = None
        return parse_rig(doc, "[study.quick] variant")


# ---- parsing with messages that name the key ------------------------------------------------------------
def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The section model a location points into (for 'did you mean')."""
    model: Any = RigFile
    for part in loc[:-1]:
        if isinstance(part, int) or model is None:
            return None
        f = model.model_fields.get(part)
        if f is None:
            return None
        ann = f.annotation
        args = getattr(ann, "__args__", ())
        cand = [a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)]
        model = cand[0] if cand else None
    return model


def _messages(err: ValidationError, source: str) -> list[str]:
    out = []
    for e in err.errors():
        loc = tuple(e["loc"])
        where = _where(loc)
        if e["type"] == "extra_forbidden":
            model = _model_at(loc)
            known = list(model.model_fields) if model else []
            hint = difflib.get_close_matches(str(loc[-1]), known, n=1)
            out.append(f"{where}: unknown key" + (f" (did you mean '{hint[0]}'?)" if hint else
                                                  (f" (known: {', '.join(known)})" if known else "")))
        elif e["type"] == "missing":
            out.append(f"{where}: missing")
        else:
            msg = e["msg"].removeprefix("Value error, ")
            out.append(f"{where}={e.get('input')!r}: {msg}" if e["type"] != "value_error" or len(loc) > 1
                       else f"{where}: {msg}")
    return [f"{source}: {m}" for m in out]


def _where(loc: tuple) -> str:
    if not loc:
        return "rig file"
    head, rest = str(loc[0]), [str(x) for x in loc[1:]]
    return f"[{head}] {'.'.join(rest)}" if rest else f"[{head}]"


def parse_rig(doc: dict, source: str = "<dict>") -> RigFile:
    """Validate a parsed rig file; every problem is reported at once, by key."""
    if not isinstance(doc, dict):
        raise RigError([f"{source}: not a table of sections"])
    try:
        rig = RigFile.model_validate(doc)
    except ValidationError as e:
        raise RigError(_messages(e, source)) from None
    try:
        rig.with_quick()  # the --quick variant must be valid too
    except RigError as e:  # named by the file it is in, like every other problem of that file
        raise RigError([f"{source}: {p}" for p in e.problems]) from None
    return rig


def load_rig_file(path: str | Path) -> RigFile:
    path = Path(path)
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
        doc = tomllib.loads(text)
    except FileNotFoundError:
        raise RigError([f"rig file {path} not found"]) from None
    except IsADirectoryError:
        raise RigError([f"rig file {path} is a folder"]) from None
    except UnicodeDecodeError as e:  # TOML is UTF-8 (a Latin-1 degree sign, or not a text file at all)
        line = data.count(b"\n", 0, e.start) + 1
        raise RigError([f"{path}: not UTF-8 text (byte {e.start}, line {line}: {data[e.start:e.start + 1]!r} "
                        f"cannot be decoded; a rig file is TOML, which is UTF-8): save it as UTF-8 (or give the "
                        "rig file, not another file)"]) from None
    except tomllib.TOMLDecodeError as e:
        raise RigError([f"{path}: not valid TOML: {e}"]) from None
    return parse_rig(doc, str(path))


# ---- the reference page ----------------------------------------------------------------------------------
def _bounds_of(items) -> list[str]:
    parts = []
    for m in items:
        for cls, sym, attr in ((Gt, ">", "gt"), (Ge, ">=", "ge"), (Lt, "<", "lt"), (Le, "<=", "le")):
            if isinstance(m, cls):
                parts.append(f"{sym} {getattr(m, attr)}")
    return parts


def _bounds(info) -> str:
    parts = _bounds_of(info.metadata)
    for arg in typing.get_args(info.annotation):  # an optional bounded value
        if typing.get_origin(arg) is Annotated:
            parts += _bounds_of(typing.get_args(arg)[1:])
    return ", ".join(parts)


def _type_name(ann: Any) -> str:
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is Annotated:
        return _type_name(args[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(f"`{a}`" for a in args)
    if origin in (list, tuple, dict):
        inner = ", ".join(_type_name(a) for a in args)
        return f"{origin.__name__}[{inner}]"
    if ann is type(None):
        return "none"
    return getattr(ann, "__name__", str(ann))


def _default(info) -> str:
    if info.is_required():
        return "required"
    if info.default_factory is not None:
        v = info.default_factory()
        return "{}" if v == {} else ("[]" if v == [] else "see section")
    v = info.default
    return "none" if v is None else (f"`{v!r}`" if not isinstance(v, float) or math.isfinite(v) else str(v))


def reference_markdown() -> str:
    """The key reference of docs/rig-file.md, rendered from the models (kept in step by a test)."""
    sections = [("fmu", FmuSection), ("signals", Signals), ("step", StepSection), ("control", Control),
                ("parameter", ParameterSection), ("kick", Kick), ("kick.pulse", Pulse), ("kick.drive", Drive),
                ("on_orbit_start", OnOrbitStart), ("measure", MeasureSettings), ("emulator", Emulator),
                ("openloop", OpenLoop),
                ("continuation", Continuation), ("continuation.plot", Plot), ("study", Study),
                ("study.map", RegionMap), ("study.quick", QuickOverrides), ("noise_study", NoiseStudy),
                ("chart", Chart)]
    lines = ["<!-- generated by cbc_master.rig_file.reference_markdown(); edit the models, not this table -->", ""]
    for name, model in sections:
        lines += [f"### [{name}]", ""]
        doc = (model.__doc__ or "").strip()
        if doc and model not in (Section,):
            lines += [doc.splitlines()[0], ""]
        lines += ["| key | type | unit | default | allowed | meaning |", "|---|---|---|---|---|---|"]
        for key, info in model.model_fields.items():
            extra = info.json_schema_extra or {}
            ann = info.annotation
            lines.append(f"| `{key}` | {_type_name(ann)} | {extra.get('unit', '')} | {_default(info)} | "
                         f"{_bounds(info) or '-'} | {info.description or ''} |")
        lines.append("")
    lines += ["### [start]", "", "A table of start values, `name = number`: "
              + RigFile.model_fields["start"].description + ".", ""]
    return "\n".join(lines)


def placeholders_markdown() -> str:
    """The placeholder table of docs/rig-file.md (kept in step by a test, like the key reference)."""
    lines = ["| placeholder | stands for |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in PLACEHOLDERS.items()]
    return "\n".join(lines) + "\n"


__all__ = ["CORRECTOR_HELP", "DEFAULT_CORRECTOR", "PLACEHOLDERS", "Emulator", "RigError", "RigFile", "MeasureSettings",
           "build_folder", "cache_root", "expand_placeholders", "package_folder", "parse_rig", "load_rig_file",
           "placeholders_markdown", "reference_markdown"]
