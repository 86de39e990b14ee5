"""A tight-gate reference for the CBC branch: how far is each run's A1 from the orbit itself?

Usage: python benchmarks/branch_reference.py NEW.json [OLD.json] [--tighten 20] [--only-over 0.2]
       (OLD defaults to results/bifurcation.json as committed)

Why: two runs of the master (say, before and after a change of corrector) put their points at their
own speeds, each within the rig's steady-state gate ([measure] tol_amplitude + tol_relative * A1:
2e-4 rad + 0.2 % on the tyre rig). Where they differ by more than a criterion of that size (0.2 %),
this says which of them is off: at each NEW point's speed it solves the same zero problem
(Phi = target - response of the shape-matched target, 6 harmonics) with a gate `--tighten` times
tighter, by its own secant iteration in the target amplitude (not the master's correctors), and
prints the relative A1 difference of NEW and of OLD (cubic spline in the speed on the side of the
fold the point lies on, as benchmarks/branch_compare.py) from that reference.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from branch_compare import interpolate, load_branch, side_curve, sides  # noqa: E402

RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"
HARMONICS = 6   # the bracket corrector's zero problem (cbc_master.correctors.BracketCorrector)


def tight_config(fmu: Path, tighten: float, max_time: float):
    """The tyre rig with its steady-state gate `tighten` times tighter (the FMU, step, gains kept)."""
    from cbc_master.rig import RigConfig
    doc = tomllib.loads(RIG.read_text())
    doc["fmu"]["path"] = str(fmu)
    m = doc["measure"]
    m["tol_amplitude"] /= tighten
    m["tol_relative"] /= tighten
    m["tol_omega"] /= tighten
    m["max_time"] = max_time
    return RigConfig.from_dict(doc, f"{RIG} (gate {tighten:g}x tighter)")


def reference_A1(service, point: dict, anchor_time: float, tol: float = 1e-7, most: int = 8) -> tuple[float, str]:
    """A1 of the held orbit whose Phi is zero at the point's speed (secant in the target amplitude,
    started at the point's own target); nan with the reason where a hold does not settle."""
    from cbc_master.evaluation import Anchor, EvalRequest
    p, A0, om = point["parameter"], point["A0"], point["omega"]

    def held(a: float):
        anchor = Anchor(p, a, A0, om, anchor_time, HARMONICS)
        r = service.evaluate([EvalRequest(p, a, A0, om, anchor=anchor, harmonics=HARMONICS)])[0]
        return (a - r.R_mean, r) if r.settled else (math.nan, r)

    a0 = point["A1_target"]
    a1 = a0 * (1 + 2e-3)
    (f0, r0), (f1, r1) = held(a0), held(a1)
    for n in range(2, most):
        if not (math.isfinite(f0) and math.isfinite(f1)):
            return math.nan, f"unsettled after {n} evaluations"
        if abs(f1) < tol:
            return r1.A1, f"{n} evaluations, |Phi| {abs(f1):.1e}"
        a2 = a1 - f1 * (a1 - a0) / (f1 - f0)
        (a0, f0, r0), (a1, (f1, r1)) = (a1, f1, r1), (a2, held(a2))
    w = f0 / (f0 - f1) if math.isfinite(f0 - f1) and f0 != f1 else math.nan
    return r0.A1 + w * (r1.A1 - r0.A1), f"{most} evaluations, |Phi| {abs(f1):.1e}, interpolated"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("new")
    ap.add_argument("old", nargs="?")
    ap.add_argument("--tighten", type=float, default=20.0, help="divide the gate's tolerances by this")
    ap.add_argument("--max-time", type=float, default=200.0, help="simulated seconds a hold may take [s]")
    ap.add_argument("--only-over", type=float, metavar="PCT",
                    help="only the points where NEW and OLD differ by more than PCT percent (plus every 4th)")
    args = ap.parse_args()
    new, old = load_branch(args.new), load_branch(args.old)
    import build_fmu
    from cbc_master.journal import Journal
    from cbc_master.service import EvaluationService

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = tight_config(build_fmu.build(tmp), args.tighten, args.max_time)
        service = EvaluationService(cfg, cfg.fmu, Journal(Path(tmp) / "journal.jsonl"))
        anchor_time = cfg.continuation.anchor_time
        for name, m, o in zip(("towards Hopf", "past the fold"), sides(new), sides(old)):
            V, A = side_curve(o)
            for i, p in enumerate(m):
                a_old = interpolate(V, A, p["parameter"])
                d_old = 100 * (p["A1"] / a_old - 1)
                if args.only_over is not None and not (abs(d_old) > args.only_over or i % 4 == 0):
                    continue
                ref, how = reference_A1(service, p, anchor_time)
                rows.append((name, p["parameter"], p["A1"], a_old, ref, how))
                print(f"{name:13s} {p['parameter']:.4f}: reference A1 {ref:.5f} ({how}); "
                      f"new {100 * (p['A1'] / ref - 1):+.3f} %, old {100 * (a_old / ref - 1):+.3f} %", flush=True)
        service.close()
    ok = [r for r in rows if math.isfinite(r[4])]
    for label, k in (("new", 2), ("old", 3)):
        d = [abs(100 * (r[k] / r[4] - 1)) for r in ok if math.isfinite(r[k])]
        print(f"{label}: {len(d)} points, largest |difference| from the reference {max(d):.3f} %, "
              f"{sum(x > 0.2 for x in d)} over 0.2 %")


if __name__ == "__main__":
    main()
