"""Branch points and how they are written (CSV for tables, JSON for everything).

Why a flat record: every number a user needs to judge a point (target vs measured amplitude,
residual control relative to the plant's own torque, cost, how stability was decided) sits on
one row, so the CSV is self-explanatory and the JSON round-trips.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .evaluation import EvalResult


@dataclass
class PointRecord:
    branch: str                   # "stable-openloop" or "cbc"
    corrector: str
    parameter: float
    A1_target: float
    A1: float
    A0: float
    omega: float
    peak: float
    stability: str                # "stable", "unstable" or "undetermined"
    stability_method: str
    growth_rate: float            # open-loop growth rate released from the point itself [1/s]
    growth_below: float           # net growth released from the held orbit at target A1 - delta
    growth_above: float           # ... at target A1 + delta (signs: the orbit's stability)
    certificate_delta: float
    residual: float               # A1_target - A1 at the accepted point
    u_rms: float
    u_peak: float
    plant_rms: float
    u_rms_rel: float
    u_peak_rel: float
    u_psi: float
    u_rate: float
    settled: bool
    evaluations: int
    sim_time: float
    wall_time: float
    records: dict[str, float] = field(default_factory=dict)
    note: str = ""
    seq: int = 0                  # position along the traced branch (start 0, towards the Hopf point < 0)

    def flat(self) -> dict:
        d = asdict(self)
        recs = d.pop("records")
        d.update({f"rec_{k}": v for k, v in recs.items()})
        return d


def growth_rate(res: EvalResult | None, skip: int = 1) -> float:
    """Open-loop growth rate d ln(A1)/dt after the control is switched off [1/s].

    Fitted over the release periods after the first `skip` (which still carry the switch-off
    transient). NaN when there was no release or fewer than three usable periods.
    """
    if res is None or len(res.release_amplitudes) < skip + 3:
        return math.nan
    A = np.array(res.release_amplitudes[skip:])
    t = np.array(res.release_times[skip:])
    if np.any(A <= 0):
        return math.nan
    return float(np.polyfit(t, np.log(A), 1)[0])


def net_growth_rate(res: EvalResult | None, skip: int = 1) -> float:
    """Net open-loop growth over the whole release, ln(A_end / A_start) / duration [1/s].

    Why for the certificate: it only asks on which side of the orbit the released motion ends up,
    which a long release answers robustly even where cycle-to-cycle noise spoils a fitted rate.
    """
    if res is None or len(res.release_amplitudes) < skip + 3:
        return math.nan
    A, t = res.release_amplitudes, res.release_times
    if A[skip] <= 0 or A[-1] <= 0:
        return math.nan
    return math.log(A[-1] / A[skip]) / (t[-1] - t[skip])


def stability_from_certificate(g_below: float, g_above: float, min_rate: float = 0.0) -> str:
    """Released just below and just above the orbit: departing on both sides means unstable.

    Rates smaller than `min_rate` [1/s] in magnitude are taken as noise (undetermined)."""
    if not (math.isfinite(g_below) and math.isfinite(g_above)) or min(abs(g_below), abs(g_above)) <= min_rate:
        return "undetermined"
    if g_above > 0 > g_below:
        return "unstable"
    if g_above < 0 < g_below:
        return "stable"
    return "undetermined"


def make_point(branch: str, corrector: str, parameter: float, A1_target: float, res: EvalResult,
               evaluations: int, sim_time: float, wall_time: float, stability: str | None = None,
               method: str = "", note: str = "", below: EvalResult | None = None,
               above: EvalResult | None = None, delta: float = math.nan, min_rate: float = 0.0) -> PointRecord:
    g_below, g_above = net_growth_rate(below), net_growth_rate(above)
    if stability is None:
        stability = stability_from_certificate(g_below, g_above, min_rate)
        method = (f"release test on both sides of the orbit (targets A1 -/+ {delta:.3g}): "
                  f"growth rates {g_below:+.3g} / {g_above:+.3g} 1/s")
    rel = lambda x: x / res.plant_rms if res.plant_rms and math.isfinite(res.plant_rms) else math.nan  # noqa: E731
    return PointRecord(branch, corrector, parameter, A1_target, res.A1, res.A0, res.omega, res.peak, stability,
                       method, growth_rate(res), g_below, g_above, delta,
                       A1_target - res.A1 if math.isfinite(A1_target) else math.nan, res.u_rms,
                       res.u_peak, res.plant_rms, rel(res.u_rms), rel(res.u_peak), res.u_psi, res.u_rate,
                       res.settled, evaluations, sim_time, wall_time, dict(res.records), note)


def write_branch(points: list[PointRecord], out_dir: str | Path, stem: str = "branch",
                 meta: dict | None = None) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [p.flat() for p in points]
    cols = list(rows[0]) if rows else []
    for r in rows:
        cols += [k for k in r if k not in cols]
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=cols)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    csv_path = write_atomic(out_dir / f"{stem}.csv", text.getvalue())
    doc = {"meta": meta or {}, "points": [asdict(p) for p in points]}
    json_path = write_atomic(out_dir / f"{stem}.json", json.dumps(doc, indent=1, default=float, allow_nan=True))
    return csv_path, json_path


def write_atomic(path: Path, text: str) -> Path:
    """Write via a temporary file and a rename: a reader (or a kill) never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_branch(path: str | Path) -> tuple[dict, list[PointRecord]]:
    doc = json.loads(Path(path).read_text())
    return doc.get("meta", {}), [PointRecord(**p) for p in doc["points"]]
