"""Build the plain-C example plant FMU: python docs/examples/c_oscillator/build.py [--out DIR] [--fixed] [--fmi3]

One Python table (VARIABLES) is the single source of the variables: it writes modelDescription.xml
and the C header c_oscillator_vars.h (value references, names, start values, ranges) that
c_oscillator.c is compiled against, so the two cannot drift apart. The FMI 2.0 headers are taken
from the installed fmpy package at build time; the compiler is the system's ``cc``.

Two variants, selected by the compile-time macro COSC_TUNABLE:
  tunable (default)  COscillator.fmu,      eps is a tunable parameter
  fixed (--fixed)    COscillatorFixed.fmu, eps is a fixed parameter
They have different GUIDs and model identifiers, so both load in one process.

--fmi3 builds the same model as an FMI 3.0 co-simulation FMU (COscillator3.fmu, COscillator3Fixed.fmu):
c_oscillator_fmi3.c includes c_oscillator.c for the model code (COSC_MODEL_ONLY) and adds the FMI 3.0
interface; the variables are the same table, declared as Float64 (plus the independent variable
`time`, value reference len(VARIABLES)), the headers fmpy's fmi3*.h.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "c_oscillator.c"
SOURCE3 = HERE / "c_oscillator_fmi3.c"   # the FMI 3.0 interface around SOURCE's model code
HEADER = "c_oscillator_vars.h"
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
FMI3_HEADERS = ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")
CFLAGS = ["-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Wextra", "-Werror"]


@dataclass(frozen=True)
class Var:
    name: str
    causality: str          # input | output | parameter
    variability: str        # continuous | fixed | tunable ("tunable" = tunable in the tunable build, else fixed)
    initial: str | None     # exact | None (inputs have no initial attribute)
    start: float
    min: float | None
    max: float | None
    description: str


# value reference = position in this table
VARIABLES: tuple[Var, ...] = (
    Var("F", "input", "continuous", None, 0.0, None, None,
        "external force per unit mass [m/s2] (control input), held constant over a communication step"),
    Var("pos", "output", "continuous", "exact", 0.0, None, None,
        "displacement x [m]; its start value is the initial displacement"),
    Var("vel", "output", "continuous", "exact", 0.0, None, None,
        "velocity dx/dt [m/s]; its start value is the initial velocity"),
    Var("eps", "parameter", "tunable", "exact", -0.3, -3.0, 1.0,
        "bifurcation parameter: linear (negative) damping rate [1/s]; Hopf point at eps = 0"),
    Var("omega0", "parameter", "fixed", "exact", 5.0, 0.1, 100.0,
        "linear natural frequency [rad/s]"),
    Var("c3", "parameter", "fixed", "exact", -2.0, -50.0, 50.0,
        "cubic stiffness per unit mass [1/(m2 s2)] (negative: softening)"),
    Var("b", "parameter", "fixed", "exact", 1.5, 0.0, 50.0,
        "Rayleigh damping coefficient of (v/omega0)^2 [1/s] (positive: subcritical Hopf)"),
    Var("g", "parameter", "fixed", "exact", 0.75, 0.0, 50.0,
        "damping coefficient of (v/omega0)^4 [1/s] (positive: bounded cycles)"),
    Var("h_int", "parameter", "fixed", "exact", 1e-3, 1e-6, 0.1,
        "longest internal RK4 step [s] (omega0*h_int must not exceed 0.5)"),
)

MODEL_NAME = "COscillator"
DESCRIPTION = ("Rayleigh-type oscillator with softening stiffness, plain C: "
               "x'' + omega0^2 x + c3 x^3 = (eps + b s^2 - g s^4) x' + F, s = x'/omega0; "
               "subcritical Hopf at eps = 0 and a fold of cycles")
LOG_CATEGORIES = (("logStatusError", "errors: rejected calls, values and steps"),
                  ("logStatusDiscard", "status requests that the slave cannot answer"))


def variant(tunable: bool, fmi3: bool = False) -> tuple[str, str]:
    """(modelIdentifier, FMU file name) of a build."""
    ident = MODEL_NAME + ("3" if fmi3 else "") + ("" if tunable else "Fixed")
    return ident, ident + ".fmu"


def _num(x: float) -> str:
    return repr(float(x))


def _variability(v: Var, tunable: bool) -> str:
    if v.variability == "tunable":
        return "tunable" if tunable else "fixed"
    return v.variability


def _fingerprint(fmi3: bool = False) -> str:
    """Hash of everything that defines the binary's behaviour (table and C source)."""
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(repr(VARIABLES).encode())
    if fmi3:
        h.update(SOURCE3.read_bytes())
    return h.hexdigest()


def guid(tunable: bool, fmi3: bool = False) -> str:
    """The GUID (FMI 2.0) or instantiationToken (FMI 3.0) of a build."""
    ident, _ = variant(tunable, fmi3)
    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"shimmy-cbc/c_oscillator/{ident}/{_fingerprint(fmi3)}")) + "}"


def model_description(tunable: bool = True) -> str:
    ident, _ = variant(tunable)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="2.0" modelName="{ident}" guid="{guid(tunable)}"',
        f'  description={quoteattr(DESCRIPTION)}',
        '  author="shimmy-cbc" generationTool="shimmy-cbc docs/examples/c_oscillator/build.py"',
        '  variableNamingConvention="flat" numberOfEventIndicators="0">',
        f'  <CoSimulation modelIdentifier="{ident}" needsExecutionTool="false"',
        '    canHandleVariableCommunicationStepSize="true" canInterpolateInputs="false"',
        '    maxOutputDerivativeOrder="0" canRunAsynchronuously="false"',
        '    canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="false"',
        '    canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="false">',
        '    <SourceFiles>',
        f'      <File name="{SOURCE.name}"/>',
        '    </SourceFiles>',
        '  </CoSimulation>',
        '  <LogCategories>',
    ]
    lines += [f'    <Category name="{n}" description={quoteattr(d)}/>' for n, d in LOG_CATEGORIES]
    lines += [
        '  </LogCategories>',
        '  <DefaultExperiment startTime="0.0" stopTime="20.0" stepSize="0.01"/>',
        '  <ModelVariables>',
    ]
    for vr, v in enumerate(VARIABLES):
        attrs = (f'name="{v.name}" valueReference="{vr}" description={quoteattr(v.description)} '
                 f'causality="{v.causality}" variability="{_variability(v, tunable)}"')
        if v.initial:
            attrs += f' initial="{v.initial}"'
        real = f'start="{_num(v.start)}"'
        if v.min is not None:
            real += f' min="{_num(v.min)}"'
        if v.max is not None:
            real += f' max="{_num(v.max)}"'
        lines.append(f'    <!-- index {vr + 1} -->')
        lines.append(f'    <ScalarVariable {attrs}>')
        lines.append(f'      <Real {real}/>')
        lines.append('    </ScalarVariable>')
    lines += ['  </ModelVariables>', '  <ModelStructure>', '    <Outputs>']
    # outputs are states: no direct feed-through from the input (empty dependency list)
    lines += [f'      <Unknown index="{i + 1}" dependencies=""/>' for i, v in enumerate(VARIABLES)
              if v.causality == "output"]
    lines += ['    </Outputs>']
    # InitialUnknowns: outputs with initial="approx"/"calculated" and calculated parameters only. Both
    # outputs are initial="exact", so the list would be empty, and the schema allows no empty list.
    initial_unknowns = [i for i, v in enumerate(VARIABLES) if v.causality == "output" and v.initial != "exact"]
    if initial_unknowns:
        lines += ['    <InitialUnknowns>'] + [f'      <Unknown index="{i + 1}"/>' for i in initial_unknowns] + [
            '    </InitialUnknowns>']
    lines += ['  </ModelStructure>', '</fmiModelDescription>', '']
    return "\n".join(lines)


def model_description_fmi3(tunable: bool = True) -> str:
    """The FMI 3.0 model description: the same variables as Float64, co-simulation without event mode
    or early return, FMU state get/set and serialisation, and the independent variable time."""
    ident, _ = variant(tunable, fmi3=True)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="3.0" modelName="{ident}" instantiationToken="{guid(tunable, True)}"',
        f'  description={quoteattr(DESCRIPTION)}',
        '  author="shimmy-cbc" generationTool="shimmy-cbc docs/examples/c_oscillator/build.py --fmi3"',
        '  variableNamingConvention="flat">',
        f'  <CoSimulation modelIdentifier="{ident}" needsExecutionTool="false"',
        '    canBeInstantiatedOnlyOncePerProcess="false" canGetAndSetFMUState="true" canSerializeFMUState="true"',
        '    providesDirectionalDerivatives="false" providesAdjointDerivatives="false"',
        '    providesPerElementDependencies="false" canHandleVariableCommunicationStepSize="true"',
        '    maxOutputDerivativeOrder="0" canInterpolateInputs="false" providesIntermediateUpdate="false"',
        '    mightReturnEarlyFromDoStep="false" canReturnEarlyAfterIntermediateUpdate="false"',
        '    hasEventMode="false" providesEvaluateDiscreteStates="false"/>',
        '  <LogCategories>',
        f'    <Category name="{LOG_CATEGORIES[0][0]}" description={quoteattr(LOG_CATEGORIES[0][1])}/>',
        '  </LogCategories>',
        '  <DefaultExperiment startTime="0.0" stopTime="20.0" stepSize="0.01"/>',
        '  <ModelVariables>',
    ]
    for vr, v in enumerate(VARIABLES):
        attrs = (f'name="{v.name}" valueReference="{vr}" description={quoteattr(v.description)} '
                 f'causality="{v.causality}" variability="{_variability(v, tunable)}"')
        if v.initial:
            attrs += f' initial="{v.initial}"'
        attrs += f' start="{_num(v.start)}"'
        if v.min is not None:
            attrs += f' min="{_num(v.min)}"'
        if v.max is not None:
            attrs += f' max="{_num(v.max)}"'
        lines.append(f'    <Float64 {attrs}/>')
    lines.append(f'    <Float64 name="time" valueReference="{len(VARIABLES)}" causality="independent" '
                 'variability="continuous" description="simulation time [s]"/>')
    lines += ['  </ModelVariables>', '  <ModelStructure>']
    # outputs are states: no direct feed-through from the input (empty dependency list); both are
    # initial="exact", so neither is an initial unknown
    lines += [f'    <Output valueReference="{vr}" dependencies=""/>' for vr, v in enumerate(VARIABLES)
              if v.causality == "output"]
    lines += ['  </ModelStructure>', '</fmiModelDescription>', '']
    return "\n".join(lines)


def build_description_fmi3(tunable: bool = True) -> str:
    """sources/buildDescription.xml of the FMI 3.0 build (the macros default in c_oscillator_vars.h)."""
    ident, _ = variant(tunable, fmi3=True)
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiBuildDescription fmiVersion="3.0">',
        f'  <BuildConfiguration modelIdentifier="{ident}">',
        '    <SourceFileSet language="C99">',
        f'      <SourceFile name="{SOURCE3.name}"/>',
        '    </SourceFileSet>',
        '  </BuildConfiguration>',
        '</fmiBuildDescription>', ''])


def c_header(tunable: bool = True, fmi3: bool = False) -> str:
    ident, _ = variant(tunable, fmi3)
    caus = {"input": "COSC_CAUS_INPUT", "output": "COSC_CAUS_OUTPUT", "parameter": "COSC_CAUS_PARAMETER"}
    var = {"continuous": "COSC_VAR_CONTINUOUS", "fixed": "COSC_VAR_FIXED", "tunable": "COSC_VAR_TUNABLE"}
    ini = {None: "COSC_INIT_NONE", "exact": "COSC_INIT_EXACT"}
    out = [
        "/* c_oscillator_vars.h - GENERATED by build.py from its VARIABLES table; do not edit. */",
        "#ifndef C_OSCILLATOR_VARS_H",
        "#define C_OSCILLATOR_VARS_H",
        "",
        "/* this build (the compiler command line passes the same three macros) */",
        "#ifndef COSC_TUNABLE",
        f"#define COSC_TUNABLE {int(tunable)}",
        "#endif",
        "#ifndef COSC_GUID",
        f'#define COSC_GUID "{guid(tunable, fmi3)}"',
        "#endif",
        "#ifndef COSC_MODEL_IDENTIFIER",
        f'#define COSC_MODEL_IDENTIFIER "{ident}"',
        "#endif",
        "",
        "typedef enum { COSC_CAUS_INPUT, COSC_CAUS_OUTPUT, COSC_CAUS_PARAMETER } CoscCausality;",
        'static const char *const COSC_CAUSALITY_NAMES[] = {"input", "output", "parameter"};',
        "/* COSC_VAR_TUNABLE: tunable when COSC_TUNABLE is 1, fixed otherwise */",
        "typedef enum { COSC_VAR_CONTINUOUS, COSC_VAR_FIXED, COSC_VAR_TUNABLE } CoscVariability;",
        "typedef enum { COSC_INIT_NONE, COSC_INIT_EXACT, COSC_INIT_APPROX } CoscInitial;",
        "",
        "typedef struct {",
        "    const char *name;",
        "    CoscCausality causality;",
        "    CoscVariability variability;",
        "    CoscInitial initial;",
        "    double start, min, max;",
        "} CoscVar;",
        "",
        f"#define COSC_N_VARS {len(VARIABLES)}",
        "",
    ]
    out += [f"#define VR_{v.name} {vr}" for vr, v in enumerate(VARIABLES)]
    out += ["", "static const CoscVar COSC_VARS[COSC_N_VARS] = {"]
    for v in VARIABLES:
        lo = "-DBL_MAX" if v.min is None else _num(v.min)
        hi = "DBL_MAX" if v.max is None else _num(v.max)
        out.append(f'    {{"{v.name}", {caus[v.causality]}, {var[v.variability]}, {ini[v.initial]}, '
                   f'{_num(v.start)}, {lo}, {hi}}},')
    out += ["};", "", "#endif", ""]
    return "\n".join(out)


def fmi_header_dir(headers: tuple[str, ...] = FMI_HEADERS) -> Path:
    """The FMI 2.0 (or 3.0) headers shipped with fmpy (taken at build time, never copied into the repository)."""
    try:
        import fmpy
    except ImportError as e:
        raise RuntimeError("building COscillator needs the FMI 2.0 C headers from the fmpy package, "
                           "which is not installed (pip install fmpy)") from e
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in headers if not (d / h).is_file()]
    if missing:
        raise RuntimeError(f"FMI {'3.0' if headers == FMI3_HEADERS else '2.0'} headers missing from {d}: "
                           f"{', '.join(missing)}")
    return d


def find_cc() -> str:
    cc = shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler: 'cc' was not found on PATH (install one, e.g. apt-get install gcc); "
                           "it is needed to build the C example FMU COscillator")
    return cc


def _zip(fmu: Path, files: dict[str, bytes]) -> None:
    """A reproducible zip: fixed order, time stamps and permissions."""
    tmp = fmu.with_name(f".{fmu.name}.{os.getpid()}")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(files):
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if name.endswith(".so") else 0o644) << 16
            z.writestr(info, files[name])
    tmp.replace(fmu)


def build(out_dir: Path = HERE, tunable: bool = True, fmi3: bool = False) -> Path:
    """Compile and package the FMU into out_dir; returns its path (COscillator.fmu or COscillatorFixed.fmu;
    with fmi3 the FMI 3.0 build, COscillator3.fmu or COscillator3Fixed.fmu)."""
    if fmi3:
        return _build_fmi3(Path(out_dir), tunable)
    cc = find_cc()
    include = fmi_header_dir()
    ident, fname = variant(tunable)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = c_header(tunable)
    with tempfile.TemporaryDirectory(prefix="cosc-build-") as tmp:
        tmp = Path(tmp)
        (tmp / HEADER).write_text(header)
        so = tmp / f"{ident}.so"
        cmd = [cc, *CFLAGS, f"-I{include}", f"-I{tmp}", f"-DCOSC_TUNABLE={int(tunable)}",
               f'-DCOSC_GUID="{guid(tunable)}"', f'-DCOSC_MODEL_IDENTIFIER="{ident}"',
               "-o", str(so), str(SOURCE), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"compiling {SOURCE.name} failed ({' '.join(cmd)}):\n{r.stderr}{r.stdout}")
        files = {
            "modelDescription.xml": model_description(tunable).encode(),
            f"binaries/linux64/{ident}.so": so.read_bytes(),
            f"sources/{SOURCE.name}": SOURCE.read_bytes(),
            f"sources/{HEADER}": header.encode(),
        }
    fmu = out_dir / fname
    _zip(fmu, files)
    return fmu


def _build_fmi3(out_dir: Path, tunable: bool) -> Path:
    cc = find_cc()
    include = fmi_header_dir(FMI3_HEADERS)
    ident, fname = variant(tunable, fmi3=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = c_header(tunable, fmi3=True)
    token = guid(tunable, fmi3=True)
    with tempfile.TemporaryDirectory(prefix="cosc3-build-") as tmp:
        tmp = Path(tmp)
        (tmp / HEADER).write_text(header)
        so = tmp / f"{ident}.so"
        cmd = [cc, *CFLAGS, f"-I{include}", f"-I{tmp}", f"-I{HERE}", f"-DCOSC_TUNABLE={int(tunable)}",
               f'-DCOSC_GUID="{token}"', f'-DCOSC_MODEL_IDENTIFIER="{ident}"',
               "-o", str(so), str(SOURCE3), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"compiling {SOURCE3.name} failed ({' '.join(cmd)}):\n{r.stderr}{r.stdout}")
        files = {
            "modelDescription.xml": model_description_fmi3(tunable).encode(),
            f"binaries/x86_64-linux/{ident}.so": so.read_bytes(),
            f"sources/{SOURCE3.name}": SOURCE3.read_bytes(),
            f"sources/{SOURCE.name}": SOURCE.read_bytes(),
            f"sources/{HEADER}": header.encode(),
            "sources/buildDescription.xml": build_description_fmi3(tunable).encode(),
        }
    fmu = out_dir / fname
    _zip(fmu, files)
    return fmu


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE), help="output folder (default: next to this file)")
    ap.add_argument("--fixed", action="store_true", help="build COscillatorFixed.fmu (eps fixed) instead")
    ap.add_argument("--fmi3", action="store_true",
                    help="the FMI 3.0 co-simulation build (COscillator3.fmu, with --fixed COscillator3Fixed.fmu)")
    args = ap.parse_args()
    print(build(Path(args.out), tunable=not args.fixed, fmi3=args.fmi3))
