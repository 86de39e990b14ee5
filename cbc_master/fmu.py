"""A plant FMU opened through fmpy: names, capabilities, one instance, captured log messages.

Why a class of its own: everything the master does to a plant goes through this boundary, so it
is the one place that knows fmpy. Variables are looked up by name (never by value reference),
capability flags are read from the model description, and every FMI failure becomes a
:class:`FMUStepError` carrying the FMU's own log messages.

FMI 2.0 and FMI 3.0 co-simulation FMUs alike (chosen from the model description's ``fmiVersion``):
for FMI 3.0 a thin adapter (:class:`_Slave3`) gives fmpy's ``FMU3Slave`` the calls the 2.0 path makes,
and the variables are shown with the FMI 2.0 type name ``Real`` for ``Float64`` scalars (any other
FMI 3.0 type keeps its name with a note, so a rig file naming it as a signal is refused by that
name). Nothing above this module needs to know which standard a plant speaks. FMI 3.0's own rules:
event mode is never requested (``eventModeUsed=false``; an FMU with Clock variables, which need it,
is refused), early return is not allowed (``earlyReturnAllowed=false``), and a step that still
returns early, asks for event handling or to terminate is a failed step naming what it did.
"""
from __future__ import annotations

import atexit
import ctypes
import hashlib
import itertools
import os
import weakref
import zipfile
from dataclasses import dataclass
from pathlib import Path

from fmpy import extract, platform, platform_tuple, read_model_description, sharedLibraryExtension
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Error)
from fmpy import calloc, free
from fmpy.fmi3 import (FMU3Slave, fmi3Boolean, fmi3InstanceEnvironment, fmi3IntermediateUpdateCallback,
                       fmi3LogMessageCallback, fmi3ValueReference)
from fmpy.logging import addLoggerProxy


# One logger for the whole process. fmpy's native logger proxy keeps a single global pointer to
# the Python logger, so a per-instance callback that is garbage collected leaves it dangling and
# the next message (often during interpreter shutdown) corrupts the heap. The thunk is created
# once, deliberately never freed, and routes messages by instance name.
_LOGS: dict[str, list[str]] = {}
_CALLBACKS = None
_LIVE: "weakref.WeakSet[PlantFMU]" = weakref.WeakSet()
_LIBRARIES: dict[str, ctypes.CDLL] = {}
_IDS = itertools.count()

# Ctrl-C and FMUs that run Python in this interpreter (pythonfmu): a KeyboardInterrupt raised inside the
# FMU's own code is caught there and becomes an FMI error status, a failed evaluation that would be
# journaled as a result. With :func:`defer_interrupts` installed (the command line does), SIGINT during
# an FMU call is held until the call returns and raised then, in the master's code. SIGTERM (what
# `timeout`, batch schedulers and `docker stop` send) is handled the same way, as `Terminated`, and SIGHUP
# (the terminal or ssh session closed) as `HungUp`.
_IN_FMU = 0
_PENDING_INTERRUPT: type | None = None  # the exception a stop signal held during an FMU call raises
_HOLD = 0                               # > 0: the run is writing what it finished (see hold_signals)
#: the stop signals this process received, by name ("SIGINT", "SIGTERM", "SIGHUP"), in order
RECEIVED: list[str] = []


class Terminated(KeyboardInterrupt):
    """The run was stopped by SIGTERM: handled as Ctrl-C is (what was finished is written, the journal
    keeps the rest), reported under its own name and exit code (143)."""


class HungUp(KeyboardInterrupt):
    """The run was stopped by SIGHUP (its terminal or ssh session closed): handled as SIGTERM is, reported
    under its own name and exit code (129)."""


def stop_exception(name: str | None) -> type:
    """The exception a stop signal (by name) raises: Terminated for SIGTERM, HungUp for SIGHUP,
    KeyboardInterrupt for SIGINT."""
    return {"SIGTERM": Terminated, "SIGHUP": HungUp}.get(name, KeyboardInterrupt)


def _on_sigint(signum, frame) -> None:
    """SIGINT or SIGTERM: raised as KeyboardInterrupt or Terminated; held to the end of an FMU call or
    of :func:`hold_signals` (a second signal raises at once)."""
    global _PENDING_INTERRUPT
    import signal

    name = signal.Signals(signum).name
    RECEIVED.append(name)
    if (_IN_FMU or _HOLD) and _PENDING_INTERRUPT is None:
        _PENDING_INTERRUPT = stop_exception(name)  # raised once the call returns
        return
    raise stop_exception(name)


def defer_interrupts():
    """Install the handler above for SIGINT, SIGTERM and SIGHUP (in the main thread; a no-op elsewhere); returns
    {signal: the handler it replaced} (for signal.signal, to restore them), or None."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        return {sig: signal.signal(sig, _on_sigint) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    return None


class hold_signals:
    """Context in which a stop signal is only recorded (one; a second raises at once): what the run
    has finished is written whole. At its end the held signal is raised, unless ``raise_held=False``
    (the caller reports it: it is in :data:`RECEIVED`)."""

    def __init__(self, raise_held: bool = True):
        self.raise_held = raise_held

    def __enter__(self):
        global _HOLD
        _HOLD += 1
        return self

    def __exit__(self, *exc):
        global _HOLD, _PENDING_INTERRUPT
        _HOLD -= 1
        if _PENDING_INTERRUPT is not None and not _HOLD and not _IN_FMU:
            held, _PENDING_INTERRUPT = _PENDING_INTERRUPT, None
            if self.raise_held and exc[0] is None:
                raise held
        return False


class _fmu_code:
    """Context of an FMU call: SIGINT and SIGTERM are deferred to its end (see _on_sigint)."""

    def __enter__(self):
        global _IN_FMU
        _IN_FMU += 1

    def __exit__(self, *exc):
        global _IN_FMU, _PENDING_INTERRUPT
        _IN_FMU -= 1
        if _PENDING_INTERRUPT is not None and not _IN_FMU and not _HOLD:
            held, _PENDING_INTERRUPT = _PENDING_INTERRUPT, None
            raise held
        return False


def _route_log(env, instance, status, category, message) -> None:
    name = instance.decode(errors="replace") if instance else ""
    _LOGS.setdefault(name, []).append(
        f"[{status}] {category.decode(errors='replace') if category else ''}: "
        f"{message.decode(errors='replace') if message else ''}")


#: FMI 3.0: the logger gets no instance name, only the instance environment the importer passed to
#: fmi3InstantiateCoSimulation; each instance passes its own number, mapped here to its instance name
_ENV_NAMES: dict[int, str] = {}
_LOGGER3 = None


def _route_log3(env, status, category, message) -> None:
    name = _ENV_NAMES.get(env or 0, "")
    _LOGS.setdefault(name, []).append(
        f"[{status}] {category.decode(errors='replace') if category else ''}: "
        f"{message.decode(errors='replace') if message else ''}")


def _logger3():
    """The one FMI 3.0 log-message callback of the process (immortal, as the FMI 2.0 one)."""
    global _LOGGER3
    if _LOGGER3 is None:
        _LOGGER3 = fmi3LogMessageCallback(_route_log3)
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(_LOGGER3))
    return _LOGGER3


def _callbacks() -> fmi2CallbackFunctions:
    global _CALLBACKS
    if _CALLBACKS is None:
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_route_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(cb))
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(cb))  # immortal: see above
        _CALLBACKS = cb
    return _CALLBACKS


@atexit.register
def _close_all() -> None:
    """Free every instance, then release pythonfmu's interpreter guard while Python is alive.

    pythonfmu 0.7 binaries keep a static shared_ptr that a C++ exit handler destroys and the
    library's unload hook then resets again (a double release that corrupts the heap at process
    exit, seen as "corrupted double-linked list"). Calling the exported
    ``finalizePythonInterpreter`` here empties it first, which makes both later calls no-ops.
    """
    for f in list(_LIVE):
        f.close()
    for dll in _LIBRARIES.values():
        fin = getattr(dll, "finalizePythonInterpreter", None)
        if fin is not None:
            fin()


def log_summary(log: list[str], limit: int = 5) -> list[str]:
    """The FMU's own log lines worth showing a user, one line each: its warnings and errors (all its
    lines when it gave none), the last ``limit`` of them, without the internal tracebacks a Python FMU
    logs (such a message becomes its last line, the exception, and is dropped when another error line
    of the log says the same)."""
    def status(m: str) -> int:
        try:
            return int(m[1:m.index("]")])
        except ValueError:
            return 0

    lines: list[tuple[int, str, bool]] = []
    for m in log:
        head, sep, body = m.partition(": ")
        parts = [x.rstrip() for x in body.splitlines() if x.strip()] if sep else [m]
        if not parts:
            continue
        trace = parts[0].startswith("Traceback (most recent call last)")
        tb = next((i for i, x in enumerate(parts) if "Traceback (most recent call last)" in x), None)
        if trace:
            text = parts[-1].strip()
        elif tb is not None:  # a message, then a traceback: the message and the traceback's last line
            before = parts[tb].split("Traceback (most recent call last)", 1)[0].strip()
            text = " ".join([*(x.strip() for x in parts[:tb]), *([before] if before else []), parts[-1].strip()])
        else:
            text = " ".join(x.strip() for x in parts)
        lines.append((status(m), f"{head}: {text}" if sep else text, trace))
    errors = [x for x in lines if x[0] >= 1]
    chosen = errors or lines
    plain = [t for _, t, tr in chosen if not tr]
    out = []
    for s_, t, tr in chosen:
        if tr:  # the exception of a traceback: only when no other line carries its message
            msg = t.split(": ", 1)[-1].split(": ", 1)[-1]
            if any(msg in p_ for p_ in plain):
                continue
        if t not in out:
            out.append(t)
    return out[-limit:]


class FMUStepError(RuntimeError):
    """An FMI call returned a non-OK status; ``log`` holds the FMU's messages (all of them; the
    message shows :func:`log_summary`'s lines, once). ``fix``: what to change, when it is known."""

    def __init__(self, message: str, log: list[str], fix: str | None = None):
        self.call = message
        self.log = list(log)
        self.fix = fix
        shown = log_summary(self.log)
        super().__init__(message + ("\n  FMU log: " + "\n  FMU log: ".join(shown) if shown else ""))

    def __reduce__(self):  # rebuilt from its parts in the process that receives it (a pool's parent)
        return (type(self), (self.call, self.log, self.fix))


class FMURefused(FMUStepError):
    """The FMU could not be brought up: its binary does not load, it refused to make an instance
    (a GUID that does not match its binary, ...), or refused the start values or initialisation."""


#: what a Python FMU (pythonfmu) logs when its slave module cannot be imported or its class not made
_PYTHON_FAILURE = ("SyntaxError", "ImportError", "ModuleNotFoundError", "Traceback (most recent call last)", "py exception", "findClass", "importing the slave")


def _instantiate_fix(log: list[str]) -> str:
    """What to change when fmi2Instantiate made no instance, from what the FMU's log says: a GUID
    mismatch only when the log names the GUID, Python sources that fail to import when it says so."""
    text = "\n".join(log)
    if "guid" in text.lower():
        return ("a GUID in modelDescription.xml that does not match its binary means the file was edited or mixed "
                "up: re-export the FMU")
    if any(k in text for k in _PYTHON_FAILURE):
        return ("the FMU's Python sources (its slave module in resources/) fail to import or to make the slave, "
                "as its log says: fix them and re-export the FMU")
    if text.strip():
        return "the FMU's log says why; fix what it names, or re-export the FMU"
    return ("the FMU logged nothing; a GUID in modelDescription.xml that does not match its binary is a common cause "
            "(the file was edited or mixed up): re-export the FMU")


class UnusableFMUError(ValueError):
    """An FMU this master cannot drive, named before any work is done: not FMI 2.0 or 3.0 co-simulation
    (or an FMI 3.0 one that needs event mode), a model description that does not parse or validate,
    or no binary for this platform."""


class FMUCacheError(UnusableFMUError):
    """The folder the FMU is extracted into (SHIMMY_FMU_CACHE, else ~/.cache/shimmy-cbc/fmu) cannot be
    written; ``fix``: what to change."""

    def __init__(self, message: str, fix: str):
        super().__init__(message)
        self.fix = fix

    def __reduce__(self):
        return (type(self), (str(self), self.fix))


DRIVES = "this master drives FMI 2.0 and 3.0 co-simulation FMUs"


def is_fmi3(md) -> bool:
    """An FMI 3.0 model description (fmiVersion 3.0, or a later 3.x)."""
    return str(md.fmiVersion).startswith("3.")


def read_description(fmu_path: str | Path):
    """The FMU's model description, refused with the reason unless it is a valid FMI 2.0 or 3.0
    co-simulation description this master can drive. Why here: an FMU from another tool may be
    FMI 1.0, model exchange only, need FMI 3.0's event mode, or be malformed; fmpy's own exception
    (lxml's, a schema report) is no message."""
    try:
        md = read_model_description(str(fmu_path))
    except Exception as e:  # fmpy's ValidationError, lxml's XMLSyntaxError, ...: whatever the file makes it raise
        lines = [x.strip() for x in str(e).strip().splitlines() if x.strip()] or [type(e).__name__]
        raise UnusableFMUError(f"FMU {fmu_path}: modelDescription.xml is not a valid FMI model description: "
                               + " ".join(lines[:4]) + (" ..." if len(lines) > 4 else "")) from e
    if md.fmiVersion != "2.0" and not is_fmi3(md):
        raise UnusableFMUError(f"FMU {fmu_path}: FMI {md.fmiVersion}; {DRIVES}")
    if md.coSimulation is None:
        other = "scheduled execution" if getattr(md, "scheduledExecution", None) is not None else "model exchange"
        raise UnusableFMUError(f"FMU {fmu_path}: {other} only (no <CoSimulation>); {DRIVES}")
    if is_fmi3(md):
        clocks = [v.name for v in md.modelVariables if v.type == "Clock"]
        if clocks:
            raise UnusableFMUError(
                f"FMU {fmu_path}: FMI 3.0 co-simulation with Clock variables ({', '.join(clocks[:3])}"
                f"{', ...' if len(clocks) > 3 else ''}): it requires event mode, which this master does not use "
                f"(eventModeUsed=false); {DRIVES} that step without event mode")
    return md


def binary_path(model_identifier: str, fmi3: bool = False) -> str:
    """The FMU's shared library for this platform, inside the FMU: binaries/linux64/... (FMI 2.0) or
    binaries/x86_64-linux/... (FMI 3.0 names platforms by a tuple)."""
    return f"binaries/{platform_tuple if fmi3 else platform}/{model_identifier}{sharedLibraryExtension}"


def check_binary(fmu_path: str | Path, model_identifier: str, fmi3: bool = False) -> None:
    """Refuse an FMU without a shared library for this platform (a Windows-only FMU here), naming the
    platforms it has, before an instance is attempted (fmpy would raise a bare Exception then)."""
    lib = binary_path(model_identifier, fmi3)
    with zipfile.ZipFile(fmu_path) as z:
        names = z.namelist()
    if lib not in names:
        has = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        sources = " (only sources/: build its binary for this platform first)" if any(
            n.startswith("sources/") for n in names) and not has else ""
        raise UnusableFMUError(f"FMU {fmu_path}: no binary for {lib.split('/')[1]} ({lib}); "
                               f"it has {', '.join(has) if has else 'no binaries'}{sources}")


def check_usable(fmu_path: str | Path):
    """The model description of an FMU this master can drive (read_description, check_binary)."""
    md = read_description(fmu_path)
    check_binary(fmu_path, md.coSimulation.modelIdentifier, is_fmi3(md))
    return md


def extract_cached(fmu_path: str | Path, cache_root: str | Path | None = None) -> Path:
    """Extract an FMU once into a folder keyed by its content hash.

    Why: a stable extraction folder lets a compiled plant (numba, ...) keep its cache between
    processes and runs, and workers of a pool share one copy.
    """
    fmu_path = Path(fmu_path)
    digest = hashlib.sha256(fmu_path.read_bytes()).hexdigest()[:16]
    root = Path(cache_root or os.environ.get("SHIMMY_FMU_CACHE", Path.home() / ".cache" / "shimmy-cbc" / "fmu"))
    target = root / f"{fmu_path.stem}-{digest}"
    if not (target / "modelDescription.xml").exists():
        import shutil

        tmp = root / f".{target.name}.{os.getpid()}"
        try:
            root.mkdir(parents=True, exist_ok=True)
            extract(str(fmu_path), str(tmp))
        except OSError as e:  # an unwritable or full cache folder: named, and no half extraction left
            shutil.rmtree(tmp, ignore_errors=True)
            raise FMUCacheError(f"FMUCacheNotWritable: the FMU cache folder {root}, where the FMU is extracted "
                                f"before it runs, cannot be written ({e.strerror or e})",
                                fix="make that folder writable (or free space there), or set SHIMMY_FMU_CACHE to "
                                    "a writable folder") from None
        try:
            tmp.rename(target)
        except OSError:  # another process won the race: its copy is the same
            shutil.rmtree(tmp, ignore_errors=True)
    return target


class _Variable3:
    """An FMI 3.0 model variable as the rest of the master reads one: the same attributes as fmpy's
    (name, valueReference, causality, variability, initial, start, min, max, ...), and ``type`` the FMI
    2.0 name ``Real`` for a Float64 scalar. Any other type (Float32, Int32, Boolean, an array, ...) keeps
    its FMI 3.0 name with a note, so a check naming the types it takes refuses it by that name."""

    def __init__(self, v):
        self._v = v
        dims = getattr(v, "dimensions", None)
        if v.type == "Float64" and not dims:
            self.type = "Real"
        elif dims:
            self.type = f"{v.type} array (FMI 3.0: only scalar Float64 variables can be signals)"
        else:
            self.type = f"{v.type} (FMI 3.0: only Float64 variables can be signals)"
        self.fmi3_type = v.type

    def __getattr__(self, name):
        return getattr(self._v, name)

    def __reduce__(self):  # (pickled with a model description: rebuilt from the fmpy variable)
        return (_Variable3, (self._v,))


class _Slave3(FMU3Slave):
    """fmpy's FMI 3.0 co-simulation slave with the calls PlantFMU makes of an FMI 2.0 one (setReal for
    fmi3SetFloat64, getFMUstate for fmi3GetFMUState, ...). Instantiated with this module's logger and
    an instance environment that names the instance, without event mode, early return or
    intermediate updates."""

    def __init__(self, env_id: int, **kwargs):
        super().__init__(**kwargs)
        self.env_id = env_id
        self._start_time = 0.0
        self.last_step = (False, False, False, 0.0)

    def instantiate(self, callbacks=None, loggingOn=True):
        self.intermediateUpdate = fmi3IntermediateUpdateCallback()  # NULL: providesIntermediateUpdate unused
        resources = os.path.join(self.unzipDirectory, "resources") + os.path.sep
        self.component = self.fmi3InstantiateCoSimulation(
            self.instanceName.encode("utf-8"), self.guid.encode("utf-8"), resources.encode("utf-8"),
            fmi3Boolean(False), fmi3Boolean(loggingOn), fmi3Boolean(False), fmi3Boolean(False),
            (fmi3ValueReference * 0)(), 0, fmi3InstanceEnvironment(self.env_id), _logger3(), self.intermediateUpdate)
        if not self.component:
            raise Exception("Failed to instantiate FMU")

    def setupExperiment(self, tolerance=None, startTime=0.0):  # FMI 3.0: part of fmi3EnterInitializationMode
        self._start_time = startTime

    def enterInitializationMode(self):
        super().enterInitializationMode(startTime=self._start_time)

    def setReal(self, vr, values):
        self.setFloat64(vr, values)

    def getReal(self, vr):
        return self.getFloat64(vr)

    def doStep(self, currentCommunicationPoint, communicationStepSize, noSetFMUStatePriorToCurrentPoint=False):
        self.last_step = super().doStep(currentCommunicationPoint, communicationStepSize,
                                        noSetFMUStatePriorToCurrentPoint)
        return self.last_step

    getFMUstate = FMU3Slave.getFMUState
    setFMUstate = FMU3Slave.setFMUState
    freeFMUstate = FMU3Slave.freeFMUState
    serializeFMUstate = FMU3Slave.serializeFMUState

    def deSerializeFMUstate(self, data: bytes):
        return self.deserializeFMUState(data)

    def free_instance(self) -> None:
        self.fmi3FreeInstance(self.component)


@dataclass
class Capabilities:
    can_get_set_state: bool
    can_serialize_state: bool
    can_handle_variable_step: bool


@dataclass(eq=False)
class PlantFMU:
    """One co-simulation instance of a plant FMU (FMI 2.0 or 3.0: the same calls either way)."""

    path: Path
    unzip_dir: Path | None = None
    instance_name: str = "plant"
    fmi3 = False  # (not a field: set from the model description in __post_init__; FMI 2.0 by default)

    def __post_init__(self) -> None:
        self.instance_name = f"{self.instance_name}#{next(_IDS)}"
        self.log: list[str] = _LOGS.setdefault(self.instance_name, [])
        self.path = Path(self.path)
        self.md = check_usable(self.path)
        #: the FMI 3.0 path (the model description's fmiVersion); only this module reads it
        self.fmi3: bool = is_fmi3(self.md)
        self.variables = {v.name: (_Variable3(v) if self.fmi3 else v) for v in self.md.modelVariables}
        cs = self.md.coSimulation
        self.capabilities = Capabilities(bool(cs.canGetAndSetFMUstate), bool(cs.canSerializeFMUstate),
                                         bool(cs.canHandleVariableCommunicationStepSize))
        self.unzip_dir = Path(self.unzip_dir) if self.unzip_dir else extract_cached(self.path)
        self._slave: FMU2Slave | _Slave3 | None = None
        #: the instance is in stepComplete or stepFailed, the FMI 2.0 states in which fmi2Terminate is
        #: allowed (not in instantiated or initializationMode, after a refused initialisation, nor after a
        #: call that returned fmi2Error or fmi2Fatal): close() terminates only then
        self._stepping = False
        self.time = 0.0

    # ---- life cycle -----------------------------------------------------------------------------
    def _call(self, what: str, fn, *args):
        try:
            with _fmu_code():
                return fn(*args)
        except FMICallException as e:
            # FMI 2.0's error state, FMI 3.0's fmi3Error/fmi3Fatal (the same codes): free or reset only
            if getattr(e, "status", fmi2Error) >= fmi2Error:
                self._stepping = False
            raise FMUStepError(f"{what} failed at t={self.time:.6g} s: {e}", self.log) from None

    def instantiate(self, parameters: dict[str, float | int | bool] | None = None, start_time: float = 0.0) -> None:
        """Instantiate, set start parameters, initialise (the log starts afresh)."""
        if self._slave is not None:  # an instance whose initialisation was refused: free it first
            self.close()
        self.log.clear()
        lib = binary_path(self.md.coSimulation.modelIdentifier, self.fmi3)
        cwd = os.getcwd()  # (fmpy changes into the binary's folder and stays there when loading fails)
        kwargs = dict(guid=self.md.guid, unzipDirectory=str(self.unzip_dir),
                      modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=self.instance_name)
        try:
            with _fmu_code():
                if self.fmi3:
                    env_id = next(_IDS) + 1  # (never 0: a NULL environment names no instance)
                    _ENV_NAMES[env_id] = self.instance_name
                    slave = _Slave3(env_id, **kwargs)
                else:
                    slave = FMU2Slave(**kwargs)
        except Exception as e:  # fmpy: a bare Exception around the loader's OSError
            cause = str(e.__context__ or e)
            cause = cause.split(f"{sharedLibraryExtension}: ", 1)[-1] if sharedLibraryExtension in cause else cause
            raise FMURefused(f"FMU {self.path.name}: its binary {lib} does not load here: {cause}", self.log,
                             fix=f"use an FMU with a working binary for {platform} (rebuild or re-export it "
                                 "for this platform)") from None
        finally:
            os.chdir(cwd)
        try:
            with _fmu_code():
                slave.instantiate(callbacks=_callbacks(), loggingOn=True)
        except Exception:  # fmpy: "Failed to instantiate model" (fmi2Instantiate returned NULL)
            call = "fmi3InstantiateCoSimulation" if self.fmi3 else "fmi2Instantiate"
            raise FMURefused(f"FMU {self.path.name}: {call} refused to make an instance", self.log,
                             fix=_instantiate_fix(self.log)) from None
        self._slave = slave
        _LIVE.add(self)
        _LIBRARIES.setdefault(str(self._slave.dll._name), self._slave.dll)
        # start values go in before fmi2EnterInitializationMode: the one window in which FMI 2.0 lets an
        # importer set every kind of start value (parameters, inputs, outputs/locals with initial
        # exact or approx; "approx" ones may not be set in initialisation mode). FMI 3.0 the same, in
        # Instantiated (before fmi3EnterInitializationMode, which takes the start time; then straight
        # to Step Mode: no event mode)
        fix = ("change the start values or parameter the FMU refuses ([start], [kick] start, [parameter] range; "
               "its log names them)")
        try:
            if parameters:
                self.set(parameters)
            self._call("setupExperiment", self._slave.setupExperiment, None, start_time)
            self._call("enterInitializationMode", self._slave.enterInitializationMode)
            self._call("exitInitializationMode", self._slave.exitInitializationMode)
        except FMUStepError as e:  # (still instantiated or in initializationMode: close() only frees it)
            raise FMURefused(e.call, self.log, fix=fix) from None
        self._stepping = True
        self.time = start_time
        if any("[3]" in m or "[4]" in m for m in self.log):
            raise FMURefused("initialisation reported an error", self.log, fix=fix)

    def trial(self, parameters: dict[str, float | int | bool], input_vr: int, value: float, dt: float) -> None:
        """Bring the FMU up once as a run would, and down again: instantiate, start values,
        initialise, one step of ``dt`` with ``value`` on the input, a state snapshot (taken, restored,
        serialised and read back, as far as declared), terminate. Raises :class:`FMUStepError` with
        the FMU's own log on any refusal. Why: an FMU that cannot do this fails every run."""
        try:
            self.instantiate(parameters)
            self.set_reals([input_vr], [float(value)])
            self.do_step(dt)
            if self.capabilities.can_get_set_state:
                st = self.get_state()
                self.set_state(st)
                if self.capabilities.can_serialize_state:
                    again = self.deserialize_state(self.serialize_state(st), st[1])
                    self.free_state(again)
                self.free_state(st)
            self._stepping = False  # (terminated, or refused: close only frees it)
            self._call("terminate", self._slave.terminate)
        finally:
            self.close()

    def close(self) -> None:
        """Terminate the instance where FMI 2.0 allows it (stepComplete, stepFailed: after a successful
        initialisation), then free it, always. Why not terminate always: after a refused initialisation
        the instance is still in initializationMode, where fmi2Terminate is an error (the FMU logs one)."""
        if self._slave is not None:
            if self._stepping:
                self._stepping = False
                try:
                    self._slave.terminate()
                except FMICallException:
                    pass
            # free the instance but keep the shared library loaded: unloading a pythonfmu binary
            # while the interpreter still holds objects it created corrupts the heap at exit
            if self.fmi3:
                self._slave.free_instance()
                _ENV_NAMES.pop(self._slave.env_id, None)
            else:
                self._slave.fmi2FreeInstance(self._slave.component)
            self._slave = None

    def __enter__(self) -> "PlantFMU":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- values ---------------------------------------------------------------------------------
    def vr(self, name: str) -> int:
        return self.variables[name].valueReference

    def set(self, values: dict[str, float | int | bool]) -> None:
        for name, value in values.items():
            v = self.variables[name]
            if v.type == "Real":
                self._call(f"setReal({name})", self._slave.setReal, [v.valueReference], [float(value)])
            elif self.fmi3:
                raise TypeError(f"variable {name}: type {v.type}")
            elif v.type in ("Integer", "Enumeration"):
                self._call(f"setInteger({name})", self._slave.setInteger, [v.valueReference], [int(value)])
            elif v.type == "Boolean":
                self._call(f"setBoolean({name})", self._slave.setBoolean, [v.valueReference], [bool(value)])
            else:
                raise TypeError(f"variable {name}: type {v.type} not supported")

    def get_reals(self, vrs: list[int]) -> list[float]:
        return self._call("getReal", self._slave.getReal, vrs)

    def get(self, name: str) -> float | int | bool:
        v = self.variables[name]
        getters = {"Real": self._slave.getReal}
        if not self.fmi3:
            getters.update({"Integer": self._slave.getInteger, "Enumeration": self._slave.getInteger,
                            "Boolean": self._slave.getBoolean})
        if v.type not in getters:
            raise TypeError(f"variable {name}: type {v.type} not supported")
        getter = getters[v.type]
        return self._call(f"get({name})", getter, [v.valueReference])[0]

    def set_reals(self, vrs: list[int], values: list[float]) -> None:
        self._call("setReal", self._slave.setReal, vrs, values)

    def do_step(self, dt: float) -> None:
        if self.fmi3:
            # fmi3DoStep's outputs: instantiated with eventModeUsed=false and earlyReturnAllowed=false, an
            # FMU must complete the step; one that returns early, or asks for event handling or to stop, did
            # not take the step the master asked for: a failed step that says which
            no_set_prior = not self.capabilities.can_get_set_state  # (the master restores earlier states)
            event, stop, early, last = self._call("doStep", self._slave.doStep, self.time, dt, no_set_prior)
            self._stepping = True  # (the call returned OK or warning: Step Mode)
            what = [w for w, flag in (("eventHandlingNeeded", event), ("terminateSimulation", stop),
                                      ("earlyReturn", early)) if flag]
            if what:
                raise FMUStepError(
                    f"doStep failed at t={self.time:.6g} s: fmi3DoStep returned {' and '.join(what)}=true"
                    + (f" (lastSuccessfulTime={last:.9g})" if early else "")
                    + "; this master steps without event mode or early return (eventModeUsed=false, "
                      "earlyReturnAllowed=false)", self.log)
        else:
            self._call("doStep", self._slave.doStep, self.time, dt)
            self._stepping = True  # (a step taken: stepComplete)
        self.time += dt

    # ---- state ----------------------------------------------------------------------------------
    def get_state(self):
        """Opaque FMU state with the current time; only when the FMU declares the capability."""
        if not self.capabilities.can_get_set_state:
            raise RuntimeError(f"{self.path.name} does not declare "
                               f"{'canGetAndSetFMUState' if self.fmi3 else 'canGetAndSetFMUstate'}")
        return (self._call("getFMUstate", self._slave.getFMUstate), self.time)

    def set_state(self, state) -> None:
        self._call("setFMUstate", self._slave.setFMUstate, state[0])
        self._stepping = True  # (the states this master takes are of a running instance)
        self.time = state[1]

    def free_state(self, state) -> None:
        self._call("freeFMUstate", self._slave.freeFMUstate, state[0])

    def serialize_state(self, state) -> bytes:
        return bytes(self._call("serializeFMUstate", self._slave.serializeFMUstate, state[0]))

    def deserialize_state(self, data: bytes, time: float):
        """State from serialize_state's bytes; the caller supplies the time it was taken at."""
        return (self._call("deSerializeFMUstate", self._slave.deSerializeFMUstate, data), float(time))
