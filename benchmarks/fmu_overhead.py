"""Throughput of the plant in-process and through the FMU via fmpy, and their ratio.

Usage: python benchmarks/fmu_overhead.py [--dt 0.005] [--T 10] [--repeats 3]
Both paths do what the rig does per communication step with the tyre rig file
(fmu_src/tyre_caster.rig.toml): set the torque, step, read psi, Omega and the signals it records.
Runs alternate between the two paths (best of the repeats), on the orbits of
benchmarks/plant_throughput.py. Target (issue 26): the FMU path loses at most 15 % (ratio >= 0.85).
"""
from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "fmu_src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from plant_throughput import ORBITS, Orbit, machine  # noqa: E402  (the same orbits as the plant's table)

RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"


def recorded() -> list[str]:
    with open(RIG, "rb") as f:
        return list(tomllib.load(f)["signals"]["record"])


def in_process(orbit: Orbit, T: float, dt: float, names: list[str]) -> float:
    from tyre_caster import TyreCasterPlant, TyreParameters

    pl = TyreCasterPlant(TyreParameters(V=orbit.V), Omega0=orbit.Omega0)
    pl.step(dt)
    pl.outputs()
    if orbit.settle:
        pl.step(orbit.settle)
    n = int(round(T / dt))
    t0 = time.perf_counter()
    for _ in range(n):
        pl.step(dt, 0.0)
        o = pl.outputs()
        _ = [o[k] for k in names]
    return T / (time.perf_counter() - t0)


def through_fmu(fmu: Path, orbit: Orbit, T: float, dt: float, names: list[str]) -> float:
    from cbc_master.fmu import PlantFMU

    f = PlantFMU(fmu)
    f.instantiate({"V": orbit.V, "Omega0": orbit.Omega0})
    f.do_step(dt)
    if orbit.settle:
        f.do_step(orbit.settle)
    types = {v.name: v.type for v in f.md.modelVariables}
    reals = [f.vr(k) for k in names if types[k] == "Real"]
    bools = [f.vr(k) for k in names if types[k] == "Boolean"]
    u = [f.vr("M_ctrl")]
    s = f._slave
    n = int(round(T / dt))
    t = f.time
    t0 = time.perf_counter()
    for _ in range(n):
        s.setReal(u, [0.0])
        s.doStep(t, dt)
        t += dt
        _ = s.getReal(reals)
        if bools:
            _ = s.getBoolean(bools)
    wall = time.perf_counter() - t0
    f.close()
    return T / wall



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=0.005, help="communication step [s]")
    ap.add_argument("--T", type=float, default=10.0, help="simulated seconds per orbit and path")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if not (args.dt > 0 and args.T > 0 and args.repeats >= 1):
        ap.error("--dt and --T must be > 0, --repeats >= 1")
    import build_fmu

    names = ["psi", "Omega"] + recorded()
    print(f"machine: {machine()}, python {platform.python_version()}; "
          f"communication step {args.dt * 1e3:.2f} ms; reads {', '.join(names)}; best of {args.repeats}")
    print("| orbit | in-process, x real time | through the FMU, x real time | ratio |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_fmu.build(tmp)
        through_fmu(fmu, ORBITS[0], 0.05, args.dt, names)  # warm-up: extraction, compilation
        for orbit in ORBITS:
            a = b = 0.0
            for _ in range(args.repeats):  # alternate, so both see the same machine load
                a = max(a, in_process(orbit, args.T, args.dt, names))
                b = max(b, through_fmu(fmu, orbit, args.T, args.dt, names))
            print(f"| {orbit.name} | {a:.1f} | {b:.1f} | {b / a:.3f} |")
    print("target: ratio >= 0.85 (the FMU path loses at most 15 %)")


if __name__ == "__main__":
    main()
