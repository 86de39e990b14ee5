"""Convergence of the open-loop fold of limit cycles in the step h (issue 13).

Usage: python benchmarks/fold_convergence.py [--n-patch 60 120 240] [--tol 0.0005] [--jobs 2]
Prints, for each n_patch with the split rear region on and off: the fold bracket (bisection,
continuation downwards in V from the stable cycle), the stable cycle's first-harmonic amplitude A1
at 1.2 and 1.18 m/s, and the cycle-to-cycle spread of A1 at 1.5 m/s (20 periods), and the time taken.
"""
from __future__ import annotations

import argparse
import itertools
import math
import time
from multiprocessing import Pool


def one(args: tuple[int, bool, float]) -> dict:
    from tyre_caster import TyreParameters
    from tyre_caster.fold import fold_bracket, stable_cycle

    n_patch, split, tol = args
    t0 = time.perf_counter()
    p = TyreParameters(n_patch=n_patch, split_rear=split)
    fb = fold_bracket(p, tol=tol)
    c15 = stable_cycle(p, 1.5, via=(), record=7.0)
    c12 = stable_cycle(p, 1.2)
    c118 = stable_cycle(p, 1.18, via=(1.5, 1.2))
    return {"n_patch": n_patch, "split": split, "gone": fb.gone, "alive": fb.alive, "runs": fb.runs,
            "A1_1.2": math.degrees(c12.amplitude), "A1_1.18": math.degrees(c118.amplitude),
            "A1_1.5": math.degrees(c15.amplitude), "spread_1.5": math.degrees(c15.fluctuation),
            "spread_1.18": math.degrees(c118.fluctuation), "wall": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-patch", type=int, nargs="+", default=[60, 120, 240])
    ap.add_argument("--tol", type=float, default=5e-4, help="bracket width [m/s]")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    cases = [(n, s, a.tol) for n, s in itertools.product(a.n_patch, (True, False))]
    with Pool(a.jobs) as pool:
        rows = pool.map(one, cases)
    print("| n_patch | split | fold bracket [m/s] | A1 at 1.2 [deg] | A1 at 1.18 [deg] | A1 at 1.5 [deg] "
          "| A1 spread at 1.5 [deg] | A1 spread at 1.18 [deg] | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n_patch']} | {'on' if r['split'] else 'off'} | {r['gone']:.5f} - {r['alive']:.5f} "
              f"| {r['A1_1.2']:.3f} | {r['A1_1.18']:.3f} | {r['A1_1.5']:.3f} | {r['spread_1.5']:.3f} "
              f"| {r['spread_1.18']:.3f} | {r['wall']:.0f} |")


if __name__ == "__main__":
    main()
