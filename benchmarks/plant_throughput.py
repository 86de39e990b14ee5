"""Plant throughput on the orbits the studies run, against the kernel of a named git revision, side by side.

Usage: python benchmarks/plant_throughput.py [--against 17db3e5] [--T 10] [--repeats 3] [--json]

Each orbit is run the way the rig drives the plant: ``step(0.005)`` with the torque input set, then the
outputs the tyre rig file records read, every communication step. The kernel of ``--against`` is copied
out of git into a temporary package and run in this same process, alternating with the working tree's
kernel, so the ratio between them holds on any machine (absolute figures differ 3x from machine to
machine; quote them only with the machine). Per orbit the table gives x real time (best of the repeats)
for both kernels, their ratio, and how far the two trajectories part over the simulated time (largest
|psi_new - psi_old| over the largest |psi_old|).

Orbits: the stable cycles at V = 1.2 and 1.5 m/s (reached from a kick and settled for 8 s; 1.5 slides fully
over part of its period), and the unstable side at V = 1.5 and 1.7 m/s (started at about the unstable
cycle's amplitude, results/report.md: 0.139 and 0.032 rad, the small partial-sliding orbits CBC holds).
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "fmu_src/tyre_caster"
DT = 0.005
RECORDED = ("full_sliding", "x_L", "x_R", "x_R2", "F_tyre", "M_tyre")  # fmu_src/tyre_caster.rig.toml [signals] record


@dataclass(frozen=True)
class Orbit:
    name: str
    V: float
    Omega0: float    # initial yaw rate [rad/s] (psi0 = 0)
    settle: float    # simulated seconds before the timing starts


ORBITS = (Orbit("stable 1.2", 1.2, 18.0, 8.0), Orbit("stable 1.5", 1.5, 18.0, 8.0),
          Orbit("unstable-side 1.5", 1.5, 0.139 * 21.95, 0.0), Orbit("unstable-side 1.7", 1.7, 0.032 * 23.6, 0.0))


def load_revision(rev: str, into: Path):
    """The plant package as it was at git revision ``rev``, importable under another name."""
    name = "tyre_caster_" + "".join(c for c in rev if c.isalnum())
    dest = into / name
    if not dest.exists():
        files = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", rev, PACKAGE + "/"],
                               capture_output=True, text=True, check=True).stdout.split()
        dest.mkdir(parents=True)
        for f in files:
            if f.endswith(".py"):
                src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{f}"], capture_output=True,
                                     check=True).stdout
                (dest / Path(f).name).write_bytes(src)
    sys.path.insert(0, str(into))
    return importlib.import_module(name)


def run(package, orbit: Orbit, n_patch: int, T: float) -> tuple[float, list[float]]:
    """(wall seconds for T simulated seconds, psi at every communication step)."""
    plant = package.TyreCasterPlant(package.TyreParameters(V=orbit.V, n_patch=n_patch), Omega0=orbit.Omega0)
    plant.step(DT)  # compile or load the cache outside the timing
    plant.outputs()
    for _ in range(int(round(orbit.settle / DT))):
        plant.step(DT)
    psi = []
    n = int(round(T / DT))
    t0 = time.perf_counter()
    for _ in range(n):
        plant.step(DT, 0.0)
        out = plant.outputs()
        [out[k] for k in RECORDED]
        psi.append(plant.psi)
    return time.perf_counter() - t0, psi


def table(against: str, T: float, repeats: int) -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="shimmy-bench-"))
    try:
        old = load_revision(against, tmp)
        sys.path.insert(0, str(ROOT / "fmu_src"))
        new = importlib.import_module("tyre_caster")
        rows = []
        for n_patch in (60, 120):
            for orbit in ORBITS:
                best = {"old": math.inf, "new": math.inf}
                traj = {}
                for _ in range(repeats):  # alternate, so both see the same machine load
                    for key, pkg in (("old", old), ("new", new)):
                        wall, traj[key] = run(pkg, orbit, n_patch, T)
                        best[key] = min(best[key], wall)
                scale = max(abs(v) for v in traj["old"])
                parted = max(abs(a - b) for a, b in zip(traj["new"], traj["old"])) / scale
                rows.append({"orbit": orbit.name, "V": orbit.V, "n_patch": n_patch, "simulated_s": T,
                             "x_real_time_old": T / best["old"], "x_real_time_new": T / best["new"],
                             "speedup": best["old"] / best["new"], "trajectory_parted_rel": parted})
        return rows
    finally:
        shutil.rmtree(tmp, ignore_errors=True)



def machine() -> str:
    """The CPU model and core count (absolute figures hold only with them)."""
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    return f"{model}, {os.cpu_count()} cores"

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="17db3e5", help="git revision of the kernel to compare with")
    ap.add_argument("--T", type=float, default=10.0, help="simulated seconds per orbit")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not (args.T > 0 and args.repeats >= 1):
        ap.error("--T must be > 0 and --repeats >= 1")
    rows = table(args.against, args.T, args.repeats)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"machine: {machine()}, python {platform.python_version()}; "
          f"step({DT}) with outputs read every step; best of {args.repeats}; T = {args.T} s")
    print(f"| orbit | n_patch | x real time, {args.against} | x real time, this tree | speedup | "
          f"trajectories part (rel.) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['orbit']} | {r['n_patch']} | {r['x_real_time_old']:.1f} | {r['x_real_time_new']:.1f} | "
              f"{r['speedup']:.2f}x | {r['trajectory_parted_rel']:.1e} |")


if __name__ == "__main__":
    main()
