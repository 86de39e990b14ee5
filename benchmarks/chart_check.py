"""Check a two-parameter chart (cbc-master chart) of the tyre plant against the plant's own analyses.

Usage: python benchmarks/chart_check.py [CHART_JSON] [--no-fold] [--fold-slices V1 V2 ...] [--jobs 2]

CHART_JSON (default results/chart.json) is the chart's result file:
``{"parameter": "V", "second_parameter": "l", "slices": [{"value": 0.075, "hopf": {"parameter": .., "omega": ..},
"fold": {"parameter": .., "A1": ..}, "start": true}, ...]}``; a slice's hopf or fold may be null (it failed).

For every slice: the linear critical speed of ``TyreParameters(**{second_parameter: value})``
(tyre_caster.linear.critical_speeds, first loss of stability) against the chart's Hopf point
(relative difference, criterion ``--hopf-tol``, default 0.1 %). For three slices (the start slice and
the two ends of the value range; ``--fold-slices`` to choose): the open-loop fold by
tyre_caster.fold.fold_bracket, bisected between 1.04x and 0.97x of the chart's fold with a bracket of
``--bracket-tol`` (default 5e-4) of V, against the chart's fold (relative difference to the bracket's
midpoint, criterion ``--fold-tol``, default 0.3 %). A slice whose hopf or fold is null fails its row.
Prints a markdown table with PASS/FAIL per row; exit status 1 if any check fails, 2 on a bad file or option.

Cost: one fold bracket at l = 0.075 takes about 30 s (9 open-loop runs of 40 s simulated; Intel Xeon @
2.60GHz); the linear checks take about 0.2 s per slice. ``--no-fold``: the linear checks only.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import fields
from multiprocessing import Pool
from pathlib import Path

HOPF_TOL, FOLD_TOL, BRACKET_TOL = 1e-3, 3e-3, 5e-4
ALIVE, GONE = 1.04, 0.97  # fold_bracket's V_alive, V_gone as multiples of the chart's fold


class ChartError(ValueError):
    """The chart file or an option is unusable; the message says why."""


def _settable() -> tuple[str, ...]:
    from tyre_caster import TyreParameters

    return tuple(f.name for f in fields(TyreParameters) if f.type == "float" and f.name != "V")


def load_chart(path: Path) -> dict:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ChartError(f"{path}: cannot read the chart file: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("slices"), list) or not doc["slices"]:
        raise ChartError(f"{path}: not a chart file (no list of slices)")
    if doc.get("parameter") != "V":
        raise ChartError(f"{path}: parameter {doc.get('parameter')!r}: the tyre plant's references are in V")
    if doc.get("second_parameter") not in _settable():
        raise ChartError(f"{path}: second_parameter {doc.get('second_parameter')!r} is not one of {_settable()}")
    for i, s in enumerate(doc["slices"]):
        if not isinstance(s, dict) or not isinstance(s.get("value"), (int, float)) or isinstance(s.get("value"), bool):
            raise ChartError(f"{path}: slice {i} has no numeric 'value'")
        try:
            params_of(doc, s["value"])
        except ValueError as e:  # ParameterError: names the parameter and its range
            raise ChartError(f"{path}: slice {i}: {e}") from None
    return doc


def params_of(doc: dict, value: float):
    from tyre_caster import TyreParameters

    return TyreParameters(**{doc["second_parameter"]: float(value)})


def linear_V(doc: dict, value: float) -> tuple[float, float] | None:
    """(V_cr, omega) of the first loss of stability, None if there is none in the scanned range."""
    from tyre_caster.linear import critical_speeds

    first = next((c for c in critical_speeds(params_of(doc, value)) if c.loses_stability), None)
    return (first.V_cr, first.omega) if first else None


def fold_slices(doc: dict, chosen: list[float] | None) -> list[dict]:
    """The slices whose fold is checked: the chosen values, or the start slice and the two ends."""
    sl = doc["slices"]
    if chosen is not None:
        out = []
        for v in chosen:
            match = [s for s in sl if math.isclose(s["value"], v, rel_tol=1e-9, abs_tol=1e-12)]
            if not match:
                raise ChartError(f"--fold-slices {v!r}: no slice with that value; values: {[s['value'] for s in sl]}")
            out.append(match[0])
        return out
    ends = [min(sl, key=lambda s: s["value"]), max(sl, key=lambda s: s["value"])]
    picked = [s for s in sl if s.get("start")] + ends
    out, seen = [], set()
    for s in picked:
        if s["value"] not in seen:
            seen.add(s["value"])
            out.append(s)
    return sorted(out, key=lambda s: s["value"])


def _bracket(job: tuple[str, float, float, float]) -> dict:
    from tyre_caster import TyreParameters
    from tyre_caster.fold import fold_bracket

    from tyre_caster import ParameterError, PlantError

    name, value, V_fold, rel_tol = job
    t0 = time.perf_counter()
    try:
        fb = fold_bracket(TyreParameters(**{name: value}), V_alive=ALIVE * V_fold, V_gone=GONE * V_fold,
                          tol=rel_tol * V_fold)
    except (ParameterError, PlantError) as e:  # e.g. the cycle survives at 0.97x the chart's fold
        return {"error": str(e)}
    return {"alive": fb.alive, "gone": fb.gone, "runs": fb.runs, "wall": time.perf_counter() - t0}


def check(doc: dict, *, fold: bool = True, chosen: list[float] | None = None, hopf_tol: float = HOPF_TOL,
          fold_tol: float = FOLD_TOL, bracket_tol: float = BRACKET_TOL, jobs: int = 1) -> list[dict]:
    """One row per check: {"check", "value", "chart", "reference", "rel", "criterion", "ok", "note"}."""
    name = doc["second_parameter"]
    rows = []
    for s in sorted(doc["slices"], key=lambda s: s["value"]):
        lin = linear_V(doc, s["value"])
        h = s.get("hopf")
        row = {"check": "hopf", "value": s["value"], "chart": None, "reference": lin[0] if lin else None,
               "rel": None, "criterion": hopf_tol, "ok": False, "note": ""}
        if lin is None:
            row["note"] = "no linear loss of stability in [0.2, 12] m/s"
        elif not (isinstance(h, dict) and isinstance(h.get("parameter"), (int, float))):
            row["note"] = "chart has no Hopf point"
        else:
            row["chart"] = float(h["parameter"])
            row["rel"] = row["chart"] / lin[0] - 1
            row["ok"] = abs(row["rel"]) <= hopf_tol
            if isinstance(h.get("omega"), (int, float)):
                row["note"] = f"omega {h['omega']:.4f} vs {lin[1]:.4f} rad/s"
        rows.append(row)
    if not fold:
        return rows
    todo, frows = [], []
    for s in fold_slices(doc, chosen):
        f = s.get("fold")
        row = {"check": "fold", "value": s["value"], "chart": None, "reference": None, "rel": None,
               "criterion": fold_tol, "ok": False, "note": "start slice" if s.get("start") else ""}
        if isinstance(f, dict) and isinstance(f.get("parameter"), (int, float)) and f["parameter"] > 0:
            row["chart"] = float(f["parameter"])
            todo.append((name, float(s["value"]), row["chart"], bracket_tol))
        else:
            row["note"] = (row["note"] + "; " if row["note"] else "") + "chart has no fold"
        frows.append(row)
    if jobs > 1 and len(todo) > 1:
        with Pool(min(jobs, len(todo))) as pool:
            results = pool.map(_bracket, todo)
    else:
        results = [_bracket(j) for j in todo]
    it = iter(results)
    for row in frows:
        if row["chart"] is None:
            continue
        try:
            b = next(it)
        except StopIteration:  # pragma: no cover
            break
        if "error" in b:
            row["note"] = (row["note"] + "; " if row["note"] else "") + f"fold_bracket: {b['error']}"
            continue
        row["reference"] = 0.5 * (b["alive"] + b["gone"])
        row["rel"] = row["chart"] / row["reference"] - 1
        row["ok"] = abs(row["rel"]) <= fold_tol
        note = f"bracket [{b['gone']:.5f}, {b['alive']:.5f}], {b['runs']} runs, {b['wall']:.0f} s"
        row["note"] = f"{row['note']}; {note}" if row["note"] else note
    return rows + frows


def table(doc: dict, rows: list[dict]) -> str:
    name = doc["second_parameter"]
    out = [f"| check | {name} | chart V [m/s] | reference V [m/s] | rel. diff | criterion | result | note |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ref = "linear critical speed" if r["check"] == "hopf" else "open-loop fold (midpoint)"
        num = (lambda x: "-" if x is None else f"{x:.6f}")
        rel = "-" if r["rel"] is None else f"{100 * r['rel']:+.4f} %"
        out.append(f"| {r['check']} ({ref}) | {r['value']:g} | {num(r['chart'])} | {num(r['reference'])} | {rel} | "
                   f"{100 * r['criterion']:g} % | {'PASS' if r['ok'] else 'FAIL'} | {r['note']} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("chart", nargs="?", default="results/chart.json", help="chart result file (JSON)")
    ap.add_argument("--no-fold", action="store_true", help="the linear (Hopf) checks only: fast")
    ap.add_argument("--fold-slices", type=float, nargs="+", default=None, metavar="VALUE",
                    help="values of the second parameter whose fold is checked (default: start slice and both ends)")
    ap.add_argument("--hopf-tol", type=float, default=HOPF_TOL, help="relative criterion for the Hopf point")
    ap.add_argument("--fold-tol", type=float, default=FOLD_TOL, help="relative criterion for the fold")
    ap.add_argument("--bracket-tol", type=float, default=BRACKET_TOL, help="fold bracket width relative to V")
    ap.add_argument("--jobs", type=int, default=1, help="fold brackets run in parallel processes")
    a = ap.parse_args(argv)
    try:
        for opt, v in (("--hopf-tol", a.hopf_tol), ("--fold-tol", a.fold_tol), ("--bracket-tol", a.bracket_tol)):
            if not (math.isfinite(v) and 0 < v < 0.5):
                raise ChartError(f"option {opt}={v!r} out of range: (0, 0.5)")
        if a.jobs < 1:
            raise ChartError(f"option --jobs={a.jobs!r} out of range: >= 1")
        doc = load_chart(Path(a.chart))
        if a.fold_slices is not None:
            fold_slices(doc, a.fold_slices)  # checked before any work
        rows = check(doc, fold=not a.no_fold, chosen=a.fold_slices, hopf_tol=a.hopf_tol, fold_tol=a.fold_tol,
                     bracket_tol=a.bracket_tol, jobs=a.jobs)
    except ChartError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"chart {a.chart}: {doc['parameter']} over {doc['second_parameter']}, {len(doc['slices'])} slices\n")
    print(table(doc, rows))
    failed = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} checks passed" + (f"; {len(failed)} FAILED" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
