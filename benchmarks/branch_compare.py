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
import math
import subprocess
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

ROOT = Path(__file__).resolve().parents[1]


def sides(doc: dict) -> tuple[list[dict], list[dict]]:
    """The CBC points of a branch document in the order traced (seq: from the Hopf end), split at the fold."""
    return split_at_fold(sorted((p for p in doc["points"] if p["branch"] == "cbc"), key=lambda p: p["seq"]))


def split_at_fold(ordered: list[dict]) -> tuple[list[dict], list[dict]]:
    """Points along the branch split at the smallest parameter (the fold), which both halves keep."""
    i = int(np.argmin([p["parameter"] for p in ordered]))
    return ordered[: i + 1], ordered[i:]


def load_branch(path: str | None) -> dict:
    """A branch.json / bifurcation.json; None: results/bifurcation.json as committed (HEAD)."""
    if path:
        return json.loads(Path(path).read_text())
    return json.loads(subprocess.run(["git", "show", "HEAD:results/bifurcation.json"], cwd=ROOT,
                                     capture_output=True, text=True, check=True).stdout)


def side_curve(side: list[dict]) -> tuple[list[float], list[float]]:
    """(parameters, A1) of one side, sorted, each parameter once."""
    side = sorted({round(p["parameter"], 9): p for p in side}.values(), key=lambda p: p["parameter"])
    return [p["parameter"] for p in side], [p["A1"] for p in side]


def interpolate(V: list[float], A: list[float], p: float) -> float:
    """A1 of the side at parameter p: cubic spline (linear with 3 points or fewer); nan outside."""
    if not V[0] <= p <= V[-1]:
        return math.nan
    return float(CubicSpline(V, A)(p)) if len(V) > 3 else float(np.interp(p, V, A))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("new")
    ap.add_argument("old", nargs="?")
    ap.add_argument("--tol", type=float, default=0.2, help="percent; differences above are flagged")
    args = ap.parse_args()
    new, old = load_branch(args.new), load_branch(args.old)
    worst, n, over = 0.0, 0, 0
    for name, o, m in zip(("towards Hopf", "past the fold"), sides(old), sides(new)):
        V, A = side_curve(o)
        for p in m:
            a = interpolate(V, A, p["parameter"])
            if math.isnan(a):
                print(f"{name:13s} {p['parameter']:.4f}: outside the old side [{V[0]:.4f}, {V[-1]:.4f}]")
                continue
            rel = 100 * (p["A1"] / a - 1)
            worst, n, over = max(worst, abs(rel)), n + 1, over + (abs(rel) > args.tol)
            print(f"{name:13s} {p['parameter']:.4f}: A1 {p['A1']:.5f}, old {a:.5f}, {rel:+.3f} %"
                  + ("  <-- over" if abs(rel) > args.tol else ""))
    print(f"{n} points compared, {over} differ by more than {args.tol} %, the largest by {worst:.3f} %")


if __name__ == "__main__":
    main()
