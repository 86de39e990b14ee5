"""Cost of CBC: plant evaluations, simulated and wall seconds per accepted point, and the speed-up of
a whole trace with two workers, on the tyre FMU and on the example plant.

Usage:
    python benchmarks/cbc_cost.py descent [--points 4] [--workers 1 2] [--correctors seed secant bracket]
    python benchmarks/cbc_cost.py trace [--plants tyre hopf] [--workers 1 2]
    python benchmarks/cbc_cost.py results [results/bifurcation.json]

``descent``: the branch start at V = 1.5 m/s and a short descent towards the Hopf point, per
corrector and worker count, each from an empty journal (baseline, the seed: at least 7 evaluations
per point). ``trace``: ``run_trace`` of the whole rig file (open-loop sweep, branch start, both
directions) per plant and worker count: per-point costs over every CBC point (branch start and fold
corners included) and the wall time. ``results``: the same per-point figures of a finished study.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PLANTS = {"tyre": (ROOT / "fmu_src" / "tyre_caster.rig.toml", None),
          "hopf": (ROOT / "docs" / "examples" / "hopf_oscillator" / "hopf_oscillator.rig.toml",
                   ROOT / "docs" / "examples" / "hopf_oscillator" / "HopfOscillator.fmu")}


def _tyre_fmu(tmp: str) -> Path:
    import build_fmu

    return build_fmu.build(tmp)


def descent(fmu: Path, workers: int, n_points: int, corrector_name: str) -> dict:
    from cbc_master.continuation import enter_unstable_branch, open_loop_sweep, trace
    from cbc_master.correctors import make_corrector
    from cbc_master.journal import Journal
    from cbc_master.rig import RigConfig
    from cbc_master.service import EvaluationService

    cfg = RigConfig.from_toml(PLANTS["tyre"][0])
    c = cfg.continuation
    with tempfile.TemporaryDirectory() as tmp:
        svc = EvaluationService(cfg, fmu, Journal(Path(tmp) / "j.jsonl"), workers=workers)
        corr = make_corrector(corrector_name)
        sw = open_loop_sweep(svc, 1.5, 0.1, 1.5, 1.5, 0.02)
        t0 = time.perf_counter()
        p0 = enter_unstable_branch(svc, sw.points[0], 0.1, c.dA, c.anchor_time, corr)
        t_start = time.perf_counter() - t0
        t0 = time.perf_counter()
        new, _ = trace(svc, [p0], -1, c.A1_step, c.A1_min, 1.0, c.dV, c.anchor_time, corr, max_points=n_points)
        wall = time.perf_counter() - t0
        svc.close()
    return {"workers": workers, "corrector": corr.name, "points": len(new),
            "evals": statistics.mean(p.evaluations for p in new),
            "sim": statistics.mean(p.sim_time for p in new), "wall": wall / max(len(new), 1),
            "start_evals": p0.evaluations, "start_wall": t_start}


def per_point(points: list[dict]) -> dict:
    cbc = [p for p in points if p["branch"] == "cbc"]
    return {"points": len(cbc), "evals": statistics.mean(p["evaluations"] for p in cbc),
            "sim": statistics.mean(p["sim_time"] for p in cbc),
            "undetermined": sum(p["stability"] == "undetermined" for p in cbc)}


def whole_trace(plant: str, fmu: Path, workers: int) -> dict:
    from cbc_master.rig import RigConfig
    from cbc_master.run import run_trace

    cfg = RigConfig.from_toml(PLANTS[plant][0])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_trace(cfg, fmu, tmp, workers=workers, progress=lambda m: None)
        wall = time.perf_counter() - t0
        doc = json.loads((Path(tmp) / "branch.json").read_text())
    return {"plant": plant, "workers": workers, "wall": wall, **per_point(doc["points"])}


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    d = sub.add_parser("descent")
    d.add_argument("--points", type=int, default=4)
    d.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    d.add_argument("--correctors", nargs="+", default=["seed", "secant", "bracket"],
                   help="short names from cbc_master.correctors.CORRECTORS")
    t = sub.add_parser("trace")
    t.add_argument("--plants", nargs="+", default=list(PLANTS), choices=list(PLANTS))
    t.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    r = sub.add_parser("results")
    r.add_argument("path", nargs="?", default=str(ROOT / "results" / "bifurcation.json"))
    args = ap.parse_args()
    if args.what == "results":
        f = per_point(json.loads(Path(args.path).read_text())["points"])
        print(f"{args.path}: {f['points']} CBC points, {f['evals']:.2f} evaluations and {f['sim']:.1f} s simulated "
              f"per point (certificate included), {f['undetermined']} undetermined")
        return
    with tempfile.TemporaryDirectory() as tmp:
        tyre = _tyre_fmu(tmp)
        if args.what == "descent":
            rows = [descent(tyre, w, args.points, c) for c in args.correctors for w in args.workers]
            print(f"{'corrector':18s} {'workers':>7s} {'points':>6s} {'evals/pt':>8s} {'sim s/pt':>8s} {'wall s/pt':>9s}")
            for x in rows:
                print(f"{x['corrector']:18s} {x['workers']:7d} {x['points']:6d} {x['evals']:8.1f} {x['sim']:8.1f} "
                      f"{x['wall']:9.2f}")
            print("(branch start, not included above: "
                  + ", ".join(f"{x['start_evals']} evals / {x['start_wall']:.1f} s wall" for x in rows) + ")")
            return
        rows = [whole_trace(p, PLANTS[p][1] or tyre, w) for p in args.plants for w in args.workers]
    print(f"{'plant':6s} {'workers':>7s} {'points':>6s} {'evals/pt':>8s} {'sim s/pt':>8s} {'undet.':>6s} "
          f"{'wall s':>7s} {'speed-up':>8s}")
    for x in rows:
        base = next(y["wall"] for y in rows if y["plant"] == x["plant"] and y["workers"] == min(args.workers))
        print(f"{x['plant']:6s} {x['workers']:7d} {x['points']:6d} {x['evals']:8.2f} {x['sim']:8.1f} "
              f"{x['undetermined']:6d} {x['wall']:7.1f} {base / x['wall']:8.2f}")


if __name__ == "__main__":
    main()
