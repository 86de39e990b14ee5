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
    growth_below: float           # release from below the orbit: departure rate d ln|A - A_orbit|/dt [1/s]
    growth_above: float           # ... from above (> 0: away from the orbit, < 0: towards it)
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
    exponent: float = math.nan    # measured Floquet exponent of the orbit (the releases' departure rate) [1/s]
    exponent_err: float = math.nan  # its standard error [1/s] (nan: only a bound or nothing measured)
    parameter_err: float = math.nan  # standard error of the parameter from the measurement noise (CBC points)
    A1_err: float = math.nan        # ... and of A1 (corrector's fit, or its bracket's interpolation)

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


@dataclass(frozen=True)
class Departure:
    """Where one release went relative to the open-loop orbit it was held next to.

    Why this measure: a released motion always moves the way the control was holding it back, so
    its direction alone says nothing; what decides stability is whether its distance from the
    orbit, d = A1 - A_orbit, shrinks or grows. For a hyperbolic orbit |d| ~ |d0| exp(lambda t), so the
    fitted rate is the orbit's leading Floquet exponent lambda (ln|multiplier| / period)."""

    d0: float          # held amplitude minus the orbit's at the switch-off [angle]
    rate: float        # d ln|d| / dt [1/s]: > 0 away from the orbit, < 0 towards it (a bound, or a
                       # large-offset estimate, if rate_err is nan)
    rate_err: float    # its standard error [1/s]
    verdict: str       # "away", "towards" or "within noise"
    periods: int = 0   # released periods the verdict rests on


NO_DEPARTURE = Departure(math.nan, math.nan, math.nan, "within noise")


def departure(res: EvalResult | None, A_orbit: float, noise: float) -> Departure:
    """Classify a release (held orbit ``res.A1`` switched off at ``res.release_start``) against
    the orbit amplitude ``A_orbit`` at the same parameter; ``noise`` is the amplitude scatter
    that cannot be told apart from the orbit [angle]."""
    if res is None or not res.release_amplitudes or not math.isfinite(res.release_start) \
            or not (math.isfinite(A_orbit) and math.isfinite(res.A1)):
        return NO_DEPARTURE
    floor = 3.0 * max(noise, 1e-12 * max(abs(A_orbit), 1e-300))
    d0 = res.A1 - A_orbit
    if abs(d0) <= floor:
        return Departure(d0, math.nan, math.nan, "within noise")
    period = 2 * math.pi / res.omega if res.omega > 0 else math.nan
    lengths = res.release_lengths or [period] * len(res.release_times)
    t = [t0 + 0.5 * T for t0, T in zip(res.release_times, lengths)]
    d = [A - A_orbit for A in res.release_amplitudes]
    # the linear regime: while the departure is small next to the orbit (or not much beyond where it
    # was held), before the motion runs away to rest or to another cycle
    limit = max(0.15 * abs(A_orbit), 1.5 * abs(d0))
    n = next((k for k, dk in enumerate(d) if abs(dk) > limit), len(d))
    if n == 0:  # left the neighbourhood within the first period
        return Departure(d0, math.log(limit / abs(d0)) / max(t[0] - res.release_start, 1e-9), math.nan, "away", 1)
    t, d = t[:n], d[:n]
    k_end = next((k for k, dk in enumerate(d) if abs(dk) <= floor), len(d))  # leading periods off the orbit
    if k_end == 0:
        if all(abs(dk) <= floor for dk in d):  # back on the orbit within the noise at the first period
            return Departure(d0, math.log(floor / abs(d0)) / max(t[0] - res.release_start, 1e-9), math.nan,
                             "towards", len(d))
        return Departure(d0, math.nan, math.nan, "within noise", len(d))
    ts = np.array([res.release_start] + t[:k_end])
    ys = np.log(np.abs(np.array([d0] + d[:k_end])))
    w = np.abs(np.array([d0] + d[:k_end])) / floor * 3.0  # 1 / standard error of ln|d|
    if len(ts) >= 3:  # the switch-off transient is in the intercept, not the rate
        ts, ys, w = ts[1:], ys[1:], w[1:]
    A = np.column_stack([np.ones_like(ts), ts - ts[0]])
    cov = np.linalg.inv(A.T @ (A * (w**2)[:, None]))
    coef = cov @ (A.T @ (w**2 * ys))
    rate = float(coef[1])
    err = math.sqrt(cov[1, 1])
    if len(ts) >= 3:
        resid = ys - A @ coef
        err = max(err, math.sqrt(float(np.sum(resid**2)) / (len(ts) - 2) / float(np.sum((ts - ts.mean())**2))))
    if k_end < len(d) and all(abs(x) <= floor for x in d[k_end:]):
        verdict = "towards"  # decayed into the noise
    elif rate - 2 * err > 0:
        verdict = "away"
    elif rate + 2 * err < 0:
        verdict = "towards"
    else:
        verdict = "within noise"
    return Departure(d0, rate, err, verdict, k_end)


def settling(res: EvalResult | None, noise: float) -> Departure:
    """Classify a release without knowing where the orbit is: does the released motion come to rest
    at a level of its own (towards an orbit: it attracts), or keep drifting the way it set off (away)?

    Why a second measure: an orbit that attracts strongly can hardly be held off itself, so its held
    orbit lies within the uncertainty of where the branch is; released from a larger offset, it
    settles within a period or two, which the released amplitudes show by themselves, even when
    they scatter from period to period (full-sliding orbits). Needs three released periods."""
    if res is None or len(res.release_amplitudes) < 3 or not math.isfinite(res.A1):
        return NO_DEPARTURE
    a = np.array(res.release_amplitudes[1:])
    k = np.arange(len(a))
    slope, icpt = np.polyfit(k, a, 1)
    level = float(np.mean(a))
    scatter = float(np.std(a - (slope * k + icpt)))  # about the trend: a drift is not scatter
    floor = 3.0 * max(scatter, noise, 1e-12 * abs(res.A1))
    d0 = res.A1 - level
    T = float(np.mean(res.release_lengths)) if res.release_lengths else 2 * math.pi / res.omega
    if abs(d0) <= floor:
        return Departure(d0, math.nan, math.nan, "within noise", len(a) + 1)
    drift = float(slope) * len(a)  # change over the released periods
    if abs(drift) < 0.5 * abs(d0) or abs(drift) <= floor:  # at rest at its own level
        mu = max(abs(res.release_amplitudes[0] - level), floor / 3.0) / abs(d0)
        return Departure(d0, math.log(min(mu, 1.0)) / T, math.nan, "towards", len(a) + 1)
    if np.sign(drift) == -np.sign(d0):  # still moving away from where it was held
        return Departure(d0, math.nan, math.nan, "away", len(a) + 1)
    return Departure(d0, math.nan, math.nan, "within noise", len(a) + 1)


def stability_from_departures(below: Departure, above: Departure, sides_needed: int = 1) -> tuple[str, float, float]:
    """(stability, exponent, its error) from the releases below and above the orbit.

    Both sides away: unstable; both towards: stable; one side within the noise: the other decides
    (a hyperbolic orbit departs or returns on both sides alike) unless ``sides_needed`` is 2 (a noisy
    rig, where one side's verdict may be the noise's); away on one side and towards on the other is
    the signature of a fold (semi-stable), undetermined."""
    sides = [s for s in (below, above) if s.verdict != "within noise"]
    verdicts = {s.verdict for s in sides}
    if len(verdicts) != 1 or len(sides) < sides_needed:
        return "undetermined", math.nan, math.nan
    measured = [s for s in sides if math.isfinite(s.rate_err)]
    if measured:
        # the plain mean: an error in where the orbit is taken to be biases the two sides oppositely
        rates = np.array([s.rate for s in measured])
        lam = float(np.mean(rates))
        err = max(math.sqrt(sum(s.rate_err**2 for s in measured)) / len(measured), 0.5 * float(np.ptp(rates)))
    else:  # only bounds: strongly attracting, back within the noise in one period
        lam, err = float(max(s.rate for s in sides)), math.nan
    return ("unstable" if verdicts == {"away"} else "stable"), lam, err


def interpolate_result(r0: EvalResult, r1: EvalResult, w: float) -> EvalResult:
    """The orbit between two held orbits at weight w (0: r0, 1: r1): the root of the zero problem
    located from a bracket without evaluating it. The residual control is the first harmonic of the
    interpolated control (its signed components interpolate; its rms does not)."""
    lin = lambda a, b: (1 - w) * a + w * b  # noqa: E731
    u_psi, u_rate = lin(r0.u_psi, r1.u_psi), lin(r0.u_rate, r1.u_rate)
    u1 = math.hypot(u_psi, u_rate)
    recs = {k: lin(r0.records.get(k, math.nan), r1.records.get(k, math.nan)) for k in r0.records}
    return EvalResult(r0.settled and r1.settled, lin(r0.A1, r1.A1), lin(r0.A0, r1.A0), lin(r0.omega, r1.omega),
                      lin(r0.peak, r1.peak), max(r0.spread, r1.spread), u1 / math.sqrt(2.0), u1, u_psi, u_rate,
                      lin(r0.plant_rms, r1.plant_rms), recs, 0.0, 0.0, min(r0.periods, r1.periods),
                      R_mean=lin(r0.R_mean, r1.R_mean), top=lin(r0.top, r1.top))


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


def _branch_state(path: Path) -> tuple[str, int] | None:
    """(status, number of points) of a branch.json; None if there is none, ("unreadable", 0) if damaged."""
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return str(doc.get("meta", {}).get("status")), len(doc["points"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return "unreadable", 0


def write_run_branch(points: list[PointRecord], out_dir: str | Path, meta: dict,
                     stem: str = "branch") -> tuple[Path, str]:
    """A run's branch files, never replacing a more complete branch: returns (the .json written, a note
    on what was kept, "" when nothing was).

    Why: a failed run (a resume that breaks early, a damaged journal) must not empty or shrink a
    finished branch. A run that ends "ok" replaces anything (its journal was checked against the rig
    file and FMU); a failed one replaces only a failed branch with no more points (or none), and is
    otherwise written beside it as ``<stem>.failed.csv``/``.json``. When ``<stem>`` itself is written,
    an older ``<stem>.failed.*`` (a less complete attempt) is removed."""
    out_dir = Path(out_dir)
    main = out_dir / f"{stem}.json"
    old = _branch_state(main)
    if meta.get("status") != "ok" and old is not None and not (old[0] not in ("ok", "unreadable")
                                                               and old[1] <= len(points)):
        _, json_path = write_branch(points, out_dir, f"{stem}.failed", meta)
        what = f"status {old[0]}, {old[1]} points" if old[0] != "unreadable" else "which cannot be read"
        return json_path, (f"{main.name} keeps the earlier, more complete branch ({what}); this failed run's "
                           f"{len(points)} points are in {json_path.name}")
    _, json_path = write_branch(points, out_dir, stem, meta)
    for beside in (out_dir / f"{stem}.failed.csv", out_dir / f"{stem}.failed.json"):
        beside.unlink(missing_ok=True)
    return json_path, ""


def write_atomic(path: Path, text: str) -> Path:
    """Write via a temporary file and a rename: a reader (or a kill) never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, a kill signal: no half-written temporary file is left behind
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_branch(path: str | Path) -> tuple[dict, list[PointRecord]]:
    doc = json.loads(Path(path).read_text())
    return doc.get("meta", {}), [PointRecord(**p) for p in doc["points"]]
