"""Compare the CBC branch of two runs at the same parameter, side by side of the fold.

Usage: python benchmarks/branch_compare.py NEW.json [OLD.json] [--tol 0.2]
       (OLD defaults to results/bifurcation.json as committed: git show HEAD:results/bifurcation.json)

Each branch is split at its smallest parameter (the fold) into the side towards the Hopf point and
the side past the fold; the old side is interpolated by a cubic spline in the parameter at every new
point's parameter, and the relative difference in A1 is printed (points beyond the old side's range
are listed, not compared). Used to check that a change of the master leaves the branch where it was.
"""
from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

ROOT = Path(__file__).resolve().parents[1]


def sides(doc: dict) -> tuple[list[dict], list[dict]]:
    cbc = sorted((p for p in doc["points"] if p["branch"] == "cbc"), key=lambda p: p["seq"])
    i = int(np.argmin([p["parameter"] for p in cbc]))
    return cbc[: i + 1], cbc[i:]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("new")
    ap.add_argument("old", nargs="?")
    ap.add_argument("--tol", type=float, default=0.2, help="percent; differences above are flagged")
    args = ap.parse_args()
    new = json.loads(Path(args.new).read_text())
    old = json.loads(Path(args.old).read_text() if args.old else subprocess.run(
        ["git", "show", "HEAD:results/bifurcation.json"], cwd=ROOT, capture_output=True, text=True, check=True).stdout)
    worst, n, over = 0.0, 0, 0
    for name, o, m in zip(("towards Hopf", "past the fold"), sides(old), sides(new)):
        o = sorted({round(p["parameter"], 9): p for p in o}.values(), key=lambda p: p["parameter"])
        V, A = [p["parameter"] for p in o], [p["A1"] for p in o]
        for p in m:
            if not V[0] <= p["parameter"] <= V[-1]:
                print(f"{name:13s} {p['parameter']:.4f}: outside the old side [{V[0]:.4f}, {V[-1]:.4f}]")
                continue
            a = float(CubicSpline(V, A)(p["parameter"])) if len(V) > 3 else float(np.interp(p["parameter"], V, A))
            rel = 100 * (p["A1"] / a - 1)
            worst, n, over = max(worst, abs(rel)), n + 1, over + (abs(rel) > args.tol)
            print(f"{name:13s} {p['parameter']:.4f}: A1 {p['A1']:.5f}, old {a:.5f}, {rel:+.3f} %"
                  + ("  <-- over" if abs(rel) > args.tol else ""))
    print(f"{n} points compared, {over} differ by more than {args.tol} %, the largest by {worst:.3f} %")


if __name__ == "__main__":
    main()
