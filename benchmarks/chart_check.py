"""Check a two-parameter chart (cbc-master chart) of the tyre plant against the plant's own analyses.

Usage: python benchmarks/chart_check.py [CHART_JSON] [--no-fold] [--fold-slices V1 V2 ...] [--jobs 2]

CHART_JSON (default results/chart.json) is the chart's result file:
``{"parameter": "V", "second_parameter": "l", "slices": [{"value": 0.075, "hopf": {"parameter": .., "omega": ..},
"fold": {"parameter": .., "A1": ..}, "start": true}, ...]}``; a slice's hopf or fold may be null (it failed).

For every slice: the linear critical speed of ``TyreParameters(**{second_parameter: value})``
(tyre_caster.linear.critical_speeds, first loss of stability) against the chart's Hopf point
(relative difference, criterion ``--hopf-tol``, default 0.1 %). For three slices (the start slice and
the two ends of the value range; ``--fold-slices`` to choose): the open-loop fold by fold_bracket's
trials (tyre_caster.fold: continuation downwards in V from the settled cycle at 1.04x the chart's fold,
40 s per trial), stepped down in 0.5 % steps to the first speed where the cycle is gone (not below
0.97x) and then bisected to ``--bracket-tol`` (default 5e-4) of V, against the chart's fold (relative
difference to the bracket's midpoint, criterion ``--fold-tol``, default 0.3 %). Why a staircase and
not fold_bracket's own first jump to the middle of the bracket: see ``_bracket``. A slice whose hopf
or fold is null fails its row.
Prints a markdown table with PASS/FAIL per row, or NOT COMPARABLE for a fold whose open-loop motion at the
bracket's top is not a periodic orbit (see attractor_spread); exit status 1 if any check fails, 2 on a bad
file or option.

The top cycle is reached from a kick at 1.1x the linear critical speed in steps of 5 % (see _top_cycle).
Measured (staircase from two chart folds each): l = 0.06: 0.89294 / 0.89278; l = 0.075: 1.15988 / 1.15990
(CBC fold 1.16258: +0.23 %); l = 0.09: 1.53971 / 1.53928 m/s.

Cost (Intel Xeon @ 2.60GHz, 2 cores shared, compiled kernel cached): fold_bracket at l = 0.075 with
1.04x/0.97x takes 5-7 s (9 runs of 40 s simulated; 29 s in a process that first compiles the kernel);
this check takes 11-18 runs, 6-14 s a slice; the linear checks take about 0.2 s per slice.
``--no-fold``: the linear checks only.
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
ALIVE, GONE = 1.04, 0.97  # the open-loop fold is looked for between these multiples of the chart's fold
STAIR = 0.005             # staircase step from ALIVE downwards, relative to V (see _bracket)
A_MIN = 1e-3              # [rad] the cycle at the top must be a large one (not the rest state)
PERIODIC = 0.03           # peak spread (max - min of the last 40 peaks of psi, / their mean) above which the
                          # open-loop attractor at the bracket is not a periodic orbit (see attractor_spread)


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


def _top_cycle(params, V_top: float):
    """The large cycle at V_top, reached gently: kicked at 1.1x the linear critical speed (the rest is
    unstable there, so the kick cannot fall back to it), then continued down in steps of at most 5 %.
    fold.stable_cycle's kick at 1.5 m/s and one jump to V does not reach the cycle for every plant:
    at l = 0.09 (open-loop fold 1.539 m/s, V_cr 2.318 m/s) it ends at rest."""
    from tyre_caster.fold import run_cycle
    from tyre_caster.linear import critical_speeds

    first = next((c for c in critical_speeds(params) if c.loses_stability), None)
    V = max(1.1 * first.V_cr, V_top) if first else max(1.5, V_top)
    state = run_cycle(params, V, None, 8.0, 0.5).state
    while V > V_top:
        V = max(V / 1.05, V_top)
        state = run_cycle(params, V, state, 8.0, 0.5).state
    return run_cycle(params, V_top, state, 0.0, 3.0)  # settled: record 3 s more for A_ref


def attractor_spread(params, V: float, state, T: float = 30.0, peaks: int = 40) -> tuple[float, bool]:
    """How far the open-loop motion at V (run T s on from ``state``) is from a periodic orbit: the spread
    of its last `peaks` maxima of psi relative to their mean (nan with fewer maxima), and whether it lasted
    (its last maximum above half its first: near the fold a motion that survived a trial may still be
    passing the fold's ghost, slowly, on its way to rest).

    Why: the open-loop bisection finds where the motion the belt carries down in speed disappears. That is
    the fold of cycles only if that motion is the stable periodic orbit. Measured on the tyre (peaks of 30 s):
    l = 0.075 at V = 1.17 (0.6 % above its fold) 1.3 %; l = 0.11 at V = 2.46: 0.007 %; l = 0.06 at
    V = 1.05: 0.09 %, but at V = 0.95 11 % for 150 s on end (a modulated motion: what the 5 % steps from
    above reach there is not periodic), and 0.28 % again at the top of its bracket (0.8929,
    reached by the 0.5 % staircase from 0.921).
    """
    import numpy as np

    from tyre_caster import TyreCasterPlant

    pl = TyreCasterPlant(params)
    pl.set_state(state)
    pl.set_speed(V)
    h = pl.params.step
    psi = np.empty(int(round(T / h)))
    for i in range(psi.size):
        pl.step(h)
        psi[i] = pl.psi
    tops = [psi[i] for i in range(1, psi.size - 1) if psi[i - 1] < psi[i] >= psi[i + 1]]
    lasted = len(tops) >= 2 and tops[-1] > 0.5 * tops[0]
    if len(tops) < peaks or not lasted:
        return math.nan, lasted
    top = tops[-peaks:]
    return float((max(top) - min(top)) / np.mean(top)), lasted


def _bracket(job: tuple[str, float, float, float]) -> dict:
    """The open-loop fold between 1.04x and 0.97x of the chart's fold, bracketed to rel_tol of V.

    fold_bracket's trials and criterion (continuation downwards in V from the settled cycle, T = 40 s
    per trial, alive while A1 > half the A1 at the top), but reached by a staircase of 0.5 % steps
    before bisecting: fold_bracket's first bisection step jumps from V_alive to the middle of the
    bracket, and a jump of 3.5 % of V that lands within about 0.5 % above the fold throws the plant out
    of the stable cycle's basin (measured at l = 0.075: fold_bracket(V_alive=1.2091, V_gone=1.1277)
    gives [1.16841, 1.16873], from V_alive=1.2153, V_gone=1.1335 it gives [1.15974, 1.16006]; the
    CBC fold is 1.16258). After the staircase every jump is at most 0.5 % and halves from there.
    """
    from tyre_caster import ParameterError, PlantError, TyreParameters
    from tyre_caster.fold import _alive

    name, value, V_fold, rel_tol = job
    t0, T = time.perf_counter(), 40.0
    params = TyreParameters(**{name: value})
    try:
        top = _top_cycle(params, ALIVE * V_fold)
        if not top.amplitude > A_MIN:
            return {"error": f"no large cycle at {ALIVE:g}x the chart's fold (V = {ALIVE * V_fold:.5f}, A1 = "
                             f"{top.amplitude:.2e} rad): the open-loop fold is higher than that"}
        A_ref, state, hi, runs = top.amplitude, top.state, ALIVE * V_fold, 1
        V, lo = hi, None
        while lo is None:
            V -= STAIR * V_fold
            if V < GONE * V_fold:
                return {"error": f"the cycle survives at {GONE:g}x the chart's fold (V = {V + STAIR * V_fold:.5f})"}
            alive, c = _alive(params, V, state, A_ref, T)  # fold_bracket's own trial and criterion
            runs += 1
            if alive:
                hi, state = V, c.state
            else:
                lo = V
        if runs == 2:  # gone at the first step: the top was not on the cycle, or the fold is > 3.5 % higher
            return {"error": f"the cycle is gone already at {V:.5f} ({1 - STAIR / ALIVE:.4f}x the top): "
                             f"the open-loop fold is more than {100 * (ALIVE - STAIR - 1):.1f} % above the chart's"}
        while hi - lo > rel_tol * V_fold * (1 + 1e-9):
            mid = 0.5 * (hi + lo)
            alive, c = _alive(params, mid, state, A_ref, T)
            runs += 1
            if alive:
                hi, state = mid, c.state
            else:
                lo = mid
        spread, lasted = attractor_spread(params, hi, state)
    except (ParameterError, PlantError) as e:
        return {"error": str(e)}
    return {"alive": hi, "gone": lo, "runs": runs, "spread": spread, "lasted": lasted, "wall": time.perf_counter() - t0}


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
        note = f"bracket [{b['gone']:.5f}, {b['alive']:.5f}], {b['runs']} runs, {b['wall']:.0f} s; "
        if not b.get("lasted", True):
            note += ("the motion at its top decays in 30 s more (a 40 s trial is too short there: the open-loop "
                     "fold lies higher)")
        elif not b["spread"] <= PERIODIC:
            row["ok"] = None
            note += (f"peak spread of the motion at its top {100 * b['spread']:.2g} % (> {100 * PERIODIC:g} %: not a "
                     "periodic orbit; the bracket is where that motion disappears, not the fold of cycles: not comparable)")
        else:
            note += f"peak spread of the motion at its top {100 * b['spread']:.2g} %"
        row["note"] = f"{row['note']}; {note}" if row["note"] else note
    return rows + frows


VERDICT = {True: "PASS", False: "FAIL", None: "NOT COMPARABLE"}


def table(doc: dict, rows: list[dict]) -> str:
    name = doc["second_parameter"]
    out = [f"| check | {name} | chart V [m/s] | reference V [m/s] | rel. diff | criterion | result | note |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ref = "linear critical speed" if r["check"] == "hopf" else "open-loop fold (midpoint)"
        num = (lambda x: "-" if x is None else f"{x:.6f}")
        rel = "-" if r["rel"] is None else f"{100 * r['rel']:+.4f} %"
        out.append(f"| {r['check']} ({ref}) | {r['value']:g} | {num(r['chart'])} | {num(r['reference'])} | {rel} | "
                   f"{100 * r['criterion']:g} % | {VERDICT[r['ok']]} | {r['note']} |")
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
    failed = [r for r in rows if r["ok"] is False]
    apart = [r for r in rows if r["ok"] is None]
    print(f"\n{len(rows) - len(failed) - len(apart)} of {len(rows)} checks passed" + (f"; {len(failed)} FAILED" if failed else "")
          + (f"; {len(apart)} not comparable (the reference is not the fold there)" if apart else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
