#!/usr/bin/env python
"""Start-up cost of the tyre FMU in fresh processes: first ever vs later (issue 10 c).

    python benchmarks/fmu_startup.py [--fmu build/TyreCaster.fmu] [--runs 4] [--user-cache]

Each run is a new Python process that extracts the FMU into a new temporary folder (as every
host does), then times fmi2Instantiate, initialisation and the first doStep (where numba compiles
the plant, or loads it from its cache). By default the runs share a fresh, empty plant cache
(SHIMMY_CBC_CACHE), so run 1 is the first start on a machine and the others are later starts;
--user-cache uses ~/.cache/shimmy-cbc instead.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time, tempfile
t0 = time.perf_counter()
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
t_import = time.perf_counter() - t0
fmu = sys.argv[1]
md = read_model_description(fmu)
d = extract(fmu, tempfile.mkdtemp(prefix="fmu_startup_"))
vr = {v.name: v.valueReference for v in md.modelVariables}
s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="b")
t1 = time.perf_counter(); s.instantiate(); t_inst = time.perf_counter() - t1
t1 = time.perf_counter()
s.setReal([vr["Omega0"]], [5.0]); s.setupExperiment(startTime=0.0)
s.enterInitializationMode(); s.exitInitializationMode(); s.doStep(0.0, 0.005)
t_first = time.perf_counter() - t1
t1 = time.perf_counter()
for i in range(1, 201):
    s.doStep(i * 0.005, 0.005)
t_steps = (time.perf_counter() - t1) / 200
s.terminate(); s.freeInstance()
print(json.dumps(dict(import_fmpy=t_import, instantiate=t_inst, init_and_first_step=t_first, per_step=t_steps,
                      total=time.perf_counter() - t0)))
"""


def run_once(fmu: Path, env: dict) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD, str(fmu)], capture_output=True, text=True, env=env,
                         timeout=600)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"child failed ({out.returncode}): {out.stderr[-2000:]}")
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["process_wall"] = wall
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fmu", type=Path, default=None, help="FMU to time (default: build a fresh one in a temp dir)")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--user-cache", action="store_true", help="use ~/.cache/shimmy-cbc instead of a fresh cache")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fmu_startup_") as tmp:
        fmu = args.fmu
        if fmu is None:
            sys.path.insert(0, str(ROOT))
            import build_fmu
            fmu = build_fmu.build(Path(tmp) / "build")
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR")}
        if not args.user_cache:
            env["SHIMMY_CBC_CACHE"] = str(Path(tmp) / "cache")
        print(f"FMU {fmu}; plant cache {'~/.cache/shimmy-cbc' if args.user_cache else env['SHIMMY_CBC_CACHE']}")
        print(f"{'run':>4} {'import fmpy':>12} {'instantiate':>12} {'init+1st step':>14} {'step':>9} "
              f"{'process':>9}")
        for i in range(1, args.runs + 1):
            r = run_once(fmu, env)
            label = "first" if i == 1 and not args.user_cache else "later"
            print(f"{i:>4} {r['import_fmpy']:>11.3f}s {r['instantiate']:>11.3f}s {r['init_and_first_step']:>13.3f}s "
                  f"{r['per_step'] * 1e6:>7.1f}us {r['process_wall']:>8.2f}s  ({label})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
