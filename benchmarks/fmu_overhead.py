"""Throughput of the plant in-process and through the FMU via fmpy, and their ratio.

Usage: python benchmarks/fmu_overhead.py [--dt 0.005] [--V 1.2] [--T 20]
Both paths do what a rig controller does per communication step: set the torque, step, read
psi and Omega. Target (issue 3): FMU path >= 0.8 of the in-process throughput.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def in_process(V: float, T: float, dt: float) -> float:
    from tyre_caster import TyreCasterPlant, TyreParameters

    pl = TyreCasterPlant(TyreParameters(V=V), Omega0=18.0)
    pl.step(dt)
    n = int(T / dt)
    t0 = time.perf_counter()
    for _ in range(n):
        pl.step(dt, 0.0)
        o = pl.outputs()
        _ = (o["psi"], o["Omega"])
    return T / (time.perf_counter() - t0)


def through_fmu(fmu: Path, V: float, T: float, dt: float) -> float:
    from cbc_master.fmu import PlantFMU

    f = PlantFMU(fmu)
    f.instantiate({"V": V, "Omega0": 18.0})
    f.do_step(dt)
    vrs = [f.vr("psi"), f.vr("Omega")]
    u = [f.vr("M_ctrl")]
    s = f._slave
    n = int(T / dt)
    t = f.time
    t0 = time.perf_counter()
    for _ in range(n):
        s.setReal(u, [0.0])
        s.doStep(t, dt)
        t += dt
        _ = s.getReal(vrs)
    wall = time.perf_counter() - t0
    f.close()
    return T / wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dt", type=float, default=0.005, help="communication step [s]")
    ap.add_argument("--V", type=float, default=1.2)
    ap.add_argument("--T", type=float, default=20.0)
    args = ap.parse_args()
    import build_fmu

    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_fmu.build(tmp)
        through_fmu(fmu, args.V, 0.05, args.dt)  # warm-up: extraction, compilation
        a = in_process(args.V, args.T, args.dt)
        b = through_fmu(fmu, args.V, args.T, args.dt)
    print(f"communication step {args.dt * 1e3:.2f} ms, V = {args.V} m/s, {args.T} s simulated")
    print(f"in-process : {a:8.1f} x real time")
    print(f"through FMU: {b:8.1f} x real time")
    print(f"ratio      : {b / a:8.3f}  (target >= 0.8)")


if __name__ == "__main__":
    main()
