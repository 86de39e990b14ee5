"""One tyre FMU instance through fmpy's low-level FMU2Slave, with its own log and clock: the tool of the
tests that check FMI 2.0's status rules and call order (test_fmu_status.py, test_fmu_state_machine.py)."""
import itertools
import zipfile

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cbc_master.fmu import _LOGS, _callbacks  # one process-wide fmpy logger proxy (see cbc_master/fmu.py)

_IDS = itertools.count()
INTEGERS = ("n_patch", "damping_option")


def low_level(tyre_fmu):
    """(model description, unzip folder, value references) of the tyre FMU; skips without its C shim,
    since fmi2Error needs it (pythonfmu alone cannot return it)."""
    with zipfile.ZipFile(tyre_fmu) as z:
        if "resources/shimmy_python.txt" not in z.namelist():  # written only with the FMU's own binary
            pytest.skip("FMU built without its C binary (no cc): pythonfmu's alone cannot return fmi2Error")
    md = read_model_description(str(tyre_fmu))
    return md, extract(str(tyre_fmu)), {v.name: v.valueReference for v in md.modelVariables}


class TyreInstance:
    """Instantiated with the start values given (set again by set_start), initialised unless init=False;
    its log holds the messages routed by its instance name."""

    prefix = "tyre"

    def __init__(self, fmu, init=True, **start):
        md, unzip, self.vr = fmu
        self.name = f"{self.prefix}-{next(_IDS)}"
        self.log = _LOGS.setdefault(self.name, [])
        self.s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                           instanceName=self.name)
        self.s.instantiate(callbacks=_callbacks(), loggingOn=True)
        self.start = start
        self.t = 0.0
        self.set_start()
        if init:
            self.init()

    def set_start(self):
        for k, v in self.start.items():
            self.set(k, v)

    def set(self, name, value):
        if isinstance(value, bool):
            self.s.setBoolean([self.vr[name]], [value])
        elif isinstance(value, int) and name in INTEGERS:
            self.s.setInteger([self.vr[name]], [value])
        else:
            self.s.setReal([self.vr[name]], [float(value)])

    def init(self):
        self.s.setupExperiment(startTime=0.0)
        self.s.enterInitializationMode()
        self.s.exitInitializationMode()
        self.t = 0.0

    def free(self):
        self.s.fmi2FreeInstance(self.s.component)
