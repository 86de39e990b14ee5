"""Plant throughput: simulated seconds per wall-clock second on one core, on a stable cycle near the fold.

Usage: python benchmarks/plant_throughput.py [--V 1.2] [--T 20] [--interpreted]
``--interpreted`` runs the same kernel with NUMBA_DISABLE_JIT=1 (plain Python + numpy scalars)
in a subprocess, for comparison. Target (issue 2): >= 25x real time compiled.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def measure(V: float, T: float, n_patch: int, split: bool, dt: float) -> dict:
    from tyre_caster import TyreCasterPlant, TyreParameters

    p = TyreParameters(V=V, n_patch=n_patch, split_rear=split)
    pl = TyreCasterPlant(p, Omega0=18.0)
    pl.step(0.01)  # compile / load cache outside the timing
    for _ in range(int(8.0 / dt)):  # settle onto the cycle
        pl.step(dt)
    full = 0
    n = int(T / dt)
    t0 = time.perf_counter()
    for _ in range(n):
        pl.step(dt)
        full += pl.outputs()["full_sliding"] > 0
    wall = time.perf_counter() - t0
    return {"V": V, "n_patch": n_patch, "split_rear": split, "dt": dt, "simulated_s": T, "wall_s": wall,
            "x_real_time": T / wall, "full_sliding_fraction": full / n, "psi_final": pl.psi}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--V", type=float, default=1.2)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--dt", type=float, default=0.01, help="communication step [s]")
    ap.add_argument("--interpreted", action="store_true", help="also time the kernel without numba")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if os.environ.get("_BENCH_CHILD"):
        print(json.dumps(measure(args.V, args.T, 60, True, args.dt)))
        return
    rows = [measure(args.V, args.T, n, s, args.dt) for n, s in ((60, True), (60, False), (120, True), (30, True))]
    if args.interpreted:
        env = dict(os.environ, NUMBA_DISABLE_JIT="1", _BENCH_CHILD="1")
        out = subprocess.run([sys.executable, __file__, "--V", str(args.V), "--T", "0.5", "--dt", str(args.dt)],
                             env=env, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["variant"] = "interpreted (NUMBA_DISABLE_JIT=1)"
        rows.append(r)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'variant':36s} {'n_patch':>7s} {'split':>5s} {'x real time':>11s} {'full-sliding':>12s}")
    for r in rows:
        name = r.get("variant", "numba")
        print(f"{name:36s} {r['n_patch']:7d} {str(r['split_rear']):>5s} {r['x_real_time']:11.1f} "
              f"{r['full_sliding_fraction']:12.3f}")


if __name__ == "__main__":
    main()
