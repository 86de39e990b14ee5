"""Cost per accepted CBC point on the tyre FMU: plant evaluations, simulated and wall seconds.

Usage: python benchmarks/cbc_cost.py [--points 4] [--workers 1 2] [--correctors seed secant release-bisection]
Runs the branch start at V = 1.5 m/s and a short descent towards the Hopf point, once per worker
count, each from an empty journal. Baseline (the seed): at least 7 evaluations per point.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(fmu: Path, workers: int, n_points: int, corrector_name: str) -> dict:
    from cbc_master.continuation import enter_unstable_branch, open_loop_sweep, trace
    from cbc_master.correctors import make_corrector
    from cbc_master.journal import Journal
    from cbc_master.rig import RigConfig
    from cbc_master.service import EvaluationService

    cfg = RigConfig.from_toml(ROOT / "fmu_src" / "tyre_caster.rig.toml")
    c = cfg.continuation
    with tempfile.TemporaryDirectory() as tmp:
        svc = EvaluationService(cfg, fmu, Journal(Path(tmp) / "j.jsonl"), workers=workers)
        corr = make_corrector(corrector_name)
        sw = open_loop_sweep(svc, 1.5, 0.1, 1.5, 1.5, 0.02)
        t0 = time.perf_counter()
        p0 = enter_unstable_branch(svc, sw.points[0], 0.1, c.dA, c.anchor_time, corr)
        t_start = time.perf_counter() - t0
        t0 = time.perf_counter()
        new, _ = trace(svc, [p0], -1, c.A1_step, c.A1_min, 1.0, c.dV, c.anchor_time, corr,
                       max_points=n_points)
        wall = time.perf_counter() - t0
        svc.close()
    return {"workers": workers, "corrector": corr.name, "points": len(new),
            "evals": statistics.mean(p.evaluations for p in new),
            "sim": statistics.mean(p.sim_time for p in new), "wall": wall / max(len(new), 1),
            "start_evals": p0.evaluations, "start_wall": t_start}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=4)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--correctors", nargs="+", default=["seed", "secant", "release-bisection"],
                    help="short names from cbc_master.correctors.CORRECTORS")
    args = ap.parse_args()
    import build_fmu

    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_fmu.build(tmp)
        rows = [measure(fmu, w, args.points, c) for c in args.correctors for w in args.workers]
    print(f"{'corrector':18s} {'workers':>7s} {'points':>6s} {'evals/pt':>8s} {'sim s/pt':>8s} {'wall s/pt':>9s}")
    for r in rows:
        print(f"{r['corrector']:18s} {r['workers']:7d} {r['points']:6d} {r['evals']:8.1f} {r['sim']:8.1f} "
              f"{r['wall']:9.2f}")
    print("(branch start, not included above: "
          + ", ".join(f"{r['start_evals']} evals / {r['start_wall']:.1f} s wall" for r in rows) + ")")


if __name__ == "__main__":
    main()
