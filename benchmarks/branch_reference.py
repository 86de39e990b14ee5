"""A tight-gate reference for a CBC branch: how far is each committed point's A1 from the orbit itself?

Usage: python benchmarks/branch_reference.py BRANCH.json [OLD.json] [--rig RIG] [--slice VALUE]
           [--tighten 20] [--max-time 200] [--only-over PCT] [--tol 0.2]

BRANCH.json is what the master wrote: a branch.json / bifurcation.json (its CBC points), or a chart.json
with ``--slice VALUE`` (that slice's fold-tracking points and branch, on the rig with the chart's second
parameter at VALUE, as the chart ran it). ``--rig`` is the rig file the branch was traced on (default: the
tyre's, whose FMU is built into a temporary folder; any other rig's [fmu] path must exist). OLD.json,
optional, is a second run of the same rig and slice, compared at BRANCH's speeds (cubic spline in the
speed on the side of the fold the point lies on, as benchmarks/branch_compare.py); no OLD, no comparison.

Why: a run of the master puts its points at its own speeds, each within the rig's steady-state gate
([measure] tol_amplitude + tol_relative * A1: 2e-4 rad + 0.2 % on the tyre rig). At each point's speed
this solves the same zero problem (Phi = target - response of the shape-matched target, 6 harmonics)
with a gate `--tighten` times tighter, by its own secant iteration in the target amplitude (not the
master's correctors), and prints the point's relative A1 difference from that reference. Where the
tight hold does not settle or the secant finds no root the row says so: near a fold that means the
point's speed has no orbit at that amplitude, only a slow passage the rig's gate took for one.

Exit status: 0 when every point with a reference is within --tol percent, 1 when one is not or has no
reference, 2 on a bad file or option.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from branch_compare import interpolate, side_curve, split_at_fold  # noqa: E402

TYRE_RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"
HARMONICS = 6   # the bracket corrector's zero problem (cbc_master.correctors.BracketCorrector)


class ReferenceError(ValueError):
    """The branch file, slice or rig cannot be used; the message says why."""


def _values(chart: dict) -> str:
    return ", ".join(f"{s['value']:g}" for s in chart["slices"])


def cbc_points(doc: dict, slice_value: float | None) -> tuple[list[dict], tuple[str, float] | None]:
    """The CBC points of a branch document, in the order they were traced (a chart slice: its branch and
    fold-tracking points, each once, by A1), and the (name, value) of a chart's second parameter."""
    if "slices" in doc:
        if slice_value is None:
            raise ReferenceError("a chart file needs --slice VALUE (one of "
                                 f"{_values(doc)})")
        found = [s for s in doc["slices"] if math.isclose(s["value"], slice_value, rel_tol=1e-9)]
        if not found:
            raise ReferenceError(f"--slice {slice_value:g}: the chart has no such slice (its values: "
                                 f"{_values(doc)})")
        s = found[0]
        pts = {(p["parameter"], p["A1"]): p for p in (s.get("branch") or []) + (s.get("fold_points") or [])}
        return sorted(pts.values(), key=lambda p: p["A1"]), (doc["second_parameter"], s["value"])
    if slice_value is not None:
        raise ReferenceError("--slice is for a chart file; this is a branch file")
    # seq orders them along the branch from the Hopf end (the way down has negative seq)
    pts = sorted((p for p in doc.get("points", []) if p.get("branch") == "cbc"), key=lambda p: p["seq"])
    if not pts:
        raise ReferenceError("the branch file has no CBC points")
    return pts, None


def named_sides(pts: list[dict]) -> list[tuple[str, list[dict]]]:
    """The points along the branch on each side of the fold, named."""
    return list(zip(("towards Hopf", "past the fold"), split_at_fold(pts)))


def tight_config(rig: Path, fmu: str, fixed: tuple[str, float] | None, tighten: float, max_time: float):
    """The rig with its steady-state gate `tighten` times tighter (FMU, step and gains kept) and, for a
    chart slice, its second parameter a start value as the chart set it."""
    from cbc_master.rig import RigConfig
    cfg = RigConfig.from_toml(rig)
    doc = cfg.file.model_dump(mode="python")
    m = doc["measure"]
    m["tol_amplitude"] /= tighten
    m["tol_relative"] /= tighten
    m["tol_omega"] /= tighten
    m["max_time"] = max_time
    if fixed is not None:
        doc["start"] = {**doc["start"], fixed[0]: float(fixed[1])}
    for key in ("study", "noise_study", "chart"):
        doc[key] = None
    out = RigConfig.from_dict(doc, f"{rig} (gate {tighten:g}x tighter)")
    out.fmu = fmu
    return out


def reference_A1(service, point: dict, anchor_time: float, tol: float = 2e-5, most: int = 8) -> tuple[float, str]:
    """A1 of the held orbit whose Phi is zero at the point's speed: a secant in the target amplitude, started
    at the point's own target, until its step is below `tol` x the amplitude (the root's A1 then interpolated
    between the last two holds); nan with the reason where a hold does not settle. Why a step criterion, not
    |Phi|: where the control holds the orbit close to any target (a small orbit) Phi is small everywhere,
    |dPhi/dA| ~ 0.03 on the tyre at A1 = 1e-3 rad, so |Phi| < 1e-7 still left the root 0.2 % off."""
    from cbc_master.evaluation import Anchor, EvalRequest
    p, A0, om = point["parameter"], point["A0"], point["omega"]

    def held(a: float):
        anchor = Anchor(p, a, A0, om, anchor_time, HARMONICS)
        r = service.evaluate([EvalRequest(p, a, A0, om, anchor=anchor, harmonics=HARMONICS)])[0]
        return (a - r.R_mean, r) if r.settled else (math.nan, r)

    a0 = point["A1_target"]
    a1 = a0 * (1 + 2e-3)
    (f0, r0), (f1, r1) = held(a0), held(a1)
    for n in range(2, most + 1):
        if not (math.isfinite(f0) and math.isfinite(f1)):
            return math.nan, f"unsettled after {n} evaluations"
        if f1 == f0:
            return math.nan, f"Phi flat after {n} evaluations"
        w = f0 / (f0 - f1)
        a2 = a0 + w * (a1 - a0)
        if abs(a2 - a1) <= tol * abs(a1):
            return r0.A1 + w * (r1.A1 - r0.A1), f"{n} evaluations, secant step {abs(a2 - a1) / abs(a1):.1e} of A1"
        if n == most:
            break
        if not 0 < a2 < 3 * a0:
            return math.nan, f"no root near the point (the secant left for A1_target {a2:.4g})"
        (a0, f0, r0), (a1, (f1, r1)) = (a1, f1, r1), (a2, held(a2))
    return r0.A1 + w * (r1.A1 - r0.A1), (f"{most} evaluations, secant step {abs(a2 - a1) / abs(a1):.1e} of A1, "
                                         "not converged: the last secant's root")


def _fmu_for(rig: Path, tmp: str) -> str:
    from cbc_master.rig import RigConfig
    if rig.resolve() == TYRE_RIG.resolve():
        import build_fmu
        return str(build_fmu.build(tmp))
    fmu = RigConfig.from_toml(rig).fmu
    if not fmu or not Path(fmu).is_file():
        raise ReferenceError(f"the rig's FMU {fmu!r} does not exist: build it first (the rig's study "
                             "build_command, or cbc-master reproduce, builds it)")
    return fmu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("branch", help="branch.json, bifurcation.json or chart.json (with --slice)")
    ap.add_argument("old", nargs="?", help="another run of the same rig (and slice) to compare as well")
    ap.add_argument("--rig", type=Path, default=TYRE_RIG, help="the rig file the branch was traced on")
    ap.add_argument("--slice", type=float, help="a chart's slice: the value of its second parameter")
    ap.add_argument("--tighten", type=float, default=20.0, help="divide the gate's tolerances by this")
    ap.add_argument("--max-time", type=float, default=200.0, help="simulated seconds a hold may take [s]")
    ap.add_argument("--tol", type=float, default=0.2, metavar="PCT", help="criterion [%%] (exit status 1 above)")
    ap.add_argument("--fallback-tighten", type=float, default=5.0,
                    help="where a hold does not settle at --tighten (full-sliding orbits never settle exactly), "
                         "try this factor (0: no second try)")
    ap.add_argument("--below", type=float, metavar="A1", help="only the points with A1 below this")
    ap.add_argument("--above", type=float, metavar="A1", help="only the points with A1 above this")
    ap.add_argument("--near-fold", type=int, metavar="K", help="only the K points nearest the fold's speed")
    ap.add_argument("--only-over", type=float, metavar="PCT",
                    help="only the points where BRANCH and OLD differ by more than PCT percent (plus every 4th)")
    args = ap.parse_args(argv)
    try:
        if not args.tighten >= 1 or not args.max_time > 0:
            raise ReferenceError(f"--tighten must be >= 1 and --max-time > 0 (got {args.tighten:g}, {args.max_time:g})")
        pts, fixed = cbc_points(json.loads(Path(args.branch).read_text()), args.slice)
        old = cbc_points(json.loads(Path(args.old).read_text()), args.slice)[0] if args.old else None
        if not args.rig.is_file():
            raise ReferenceError(f"--rig {args.rig}: no such file")
    except (OSError, json.JSONDecodeError, KeyError, ReferenceError) as e:
        print(f"branch_reference: {e}", file=sys.stderr)
        return 2
    if args.only_over is not None and old is None:
        print("branch_reference: --only-over needs OLD.json", file=sys.stderr)
        return 2
    from cbc_master.journal import Journal
    from cbc_master.service import EvaluationService

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            fmu = _fmu_for(args.rig, tmp)
        except ReferenceError as e:
            print(f"branch_reference: {e}", file=sys.stderr)
            return 2
        cfg = tight_config(args.rig, fmu, fixed, args.tighten, args.max_time)
        service = EvaluationService(cfg, cfg.fmu, Journal(Path(tmp) / "journal.jsonl"))
        fallback = None
        if args.fallback_tighten:
            fcfg = tight_config(args.rig, fmu, fixed, args.fallback_tighten, args.max_time)
            (Path(tmp) / "fallback").mkdir()
            fallback = EvaluationService(fcfg, fcfg.fmu, Journal(Path(tmp) / "fallback" / "journal.jsonl"))
        anchor_time = cfg.continuation.anchor_time
        old_sides = dict(named_sides(old)) if old else {}
        seen = set()
        if args.near_fold:
            low = min(p["parameter"] for p in pts)
            seen = {id(p) for p in sorted(pts, key=lambda p: p["parameter"] - low)[args.near_fold:]}
        for name, side in named_sides(pts):
            curve = side_curve(old_sides[name]) if old else None
            for i, p in enumerate(side):
                if id(p) in seen:
                    continue
                seen.add(id(p))
                a_old = interpolate(*curve, p["parameter"]) if curve else math.nan
                if args.only_over is not None and not (abs(100 * (p["A1"] / a_old - 1)) > args.only_over or i % 4 == 0):
                    continue
                if (args.below is not None and not p["A1"] < args.below) or \
                        (args.above is not None and not p["A1"] > args.above):
                    continue
                ref, how = reference_A1(service, p, anchor_time)
                if how.startswith("unsettled") and fallback is not None:
                    ref, how = reference_A1(fallback, p, anchor_time)
                    how += f"; gate {args.fallback_tighten:g}x tighter (unsettled at {args.tighten:g}x)"
                rows.append((name, p, a_old, ref))
                d = 100 * (p["A1"] / ref - 1)
                line = (f"{name:13s} {cfg.parameter}={p['parameter']:.5f} A1={p['A1']:.6g}: reference {ref:.6g} "
                        f"({how}); {d:+.3f} %")
                if old:
                    line += f", old {100 * (a_old / ref - 1):+.3f} %"
                print(line, flush=True)
        service.close()
        if fallback is not None:
            fallback.close()
    ok = [r for r in rows if math.isfinite(r[3])]
    missing = len(rows) - len(ok)
    worst = 0.0
    for label, get in (("branch", lambda r: r[1]["A1"]), ("old", lambda r: r[2])):
        if label == "old" and old is None:
            continue
        d = [abs(100 * (get(r) / r[3] - 1)) for r in ok if math.isfinite(get(r))]
        if d:
            print(f"{label}: {len(d)} points with a reference, largest |difference| {max(d):.3f} %, "
                  f"{sum(x > args.tol for x in d)} over {args.tol:g} %")
            if label == "branch":
                worst = max(d)
    if missing:
        print(f"{missing} point(s) without a reference (no settled hold or no root at their speed)")
    return 0 if ok and not missing and worst <= args.tol else 1


if __name__ == "__main__":
    sys.exit(main())
