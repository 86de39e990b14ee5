"""Command line: ``tyre-caster critical-speed`` and ``tyre-caster simulate``."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np

from .linear import critical_speeds
from .parameters import DAMPING_OPTIONS, MAX_SPEED, ParameterError, TyreParameters
from .plant import PlantError
from .simulate import simulate


def _params(args: argparse.Namespace, **extra: float) -> TyreParameters:
    return TyreParameters(damping=args.damping, n_patch=args.n_patch, **extra)


def _bounded(name: str, value: float, lo: float, hi: float, lo_open: bool = True) -> None:
    """Options are checked before any work: finite, inside the allowed range, named in the message."""
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise ParameterError(f"option {name}={value!r} out of range: {'(' if lo_open else '['}{lo:g}, {hi:g}]")


#: The parameters ``--set`` may change: every float field of TyreParameters except the towing speed,
#: which critical-speed scans (--V-min, --V-max).
SETTABLE: tuple[str, ...] = tuple(f.name for f in fields(TyreParameters) if f.type == "float" and f.name != "V")


def _overrides(items: list[str]) -> dict[str, list[float]]:
    """``--set NAME=VALUE[,VALUE...]`` options as {name: values}: known names, numbers, each name once, at most
    one name with several values (ranges: TyreParameters)."""
    out: dict[str, list[float]] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ParameterError(f"option --set {item!r}: expected NAME=VALUE, NAME one of {', '.join(SETTABLE)}")
        if name == "V":
            raise ParameterError("option --set V: the towing speed is what critical-speed scans; use --V-min/--V-max")
        if name not in SETTABLE:
            raise ParameterError(f"option --set {name}: unknown parameter; known: {', '.join(SETTABLE)}")
        if name in out:
            raise ParameterError(f"option --set {name}: given twice")
        try:
            out[name] = [float(t) for t in text.split(",")]
        except ValueError:
            raise ParameterError(f"option --set {name}={text!r}: the value must be a number "
                                 "(or numbers separated by commas)") from None
    several = [n for n, v in out.items() if len(v) > 1]
    if len(several) > 1:
        raise ParameterError(f"option --set: only one parameter may take several values (here {', '.join(several)})")
    return out


def _boundary_doc(p: TyreParameters, overrides: dict[str, float], crossings: list) -> dict:
    """The JSON of one analysis: the first loss of stability and every boundary found."""
    first = next((c for c in crossings if c.loses_stability), None)
    if first is None:
        return {"set": overrides, "error": "no loss of stability in the scanned speeds"}
    return {"V_cr": first.V_cr, "omega": first.omega, "damping_option": p.damping,
            "frequency_Hz": first.omega / (2 * np.pi), "set": overrides, "boundaries": [c.as_dict() for c in crossings]}


def _critical(args: argparse.Namespace) -> int:
    _bounded("--V-min", args.V_min, 0.0, MAX_SPEED)
    _bounded("--V-max", args.V_max, args.V_min, MAX_SPEED)
    sets = _overrides(args.set)
    varied = next((n for n, v in sets.items() if len(v) > 1), None)
    if varied is not None:  # one analysis per value, in one process (a chart's check of all its slices at once)
        cases = [{**{n: v[0] for n, v in sets.items()}, varied: x} for x in sets[varied]]
        params = [_params(args, **o) for o in cases]  # every value's range checked before any work
        docs = []
        for p, o in zip(params, cases):
            crossings = critical_speeds(p, V_min=args.V_min, V_max=args.V_max)
            docs.append(_boundary_doc(p, o, crossings))
        if args.json:
            print(json.dumps(docs, indent=2, default=float))
        else:
            for d in docs:
                print(f"{varied}={d['set'][varied]!r}: " + (f"V = {d['V_cr']:.6f} m/s  omega = {d['omega']:.6f} rad/s"
                                                            if "V_cr" in d else d["error"]))
        return 0
    overrides = {n: v[0] for n, v in sets.items()}
    p = _params(args, **overrides)  # TyreParameters checks each value's range, naming the parameter
    crossings = critical_speeds(p, V_min=args.V_min, V_max=args.V_max)
    first = next((c for c in crossings if c.loses_stability), None)
    if first is None:
        print(f"no loss of stability in [{args.V_min}, {args.V_max}] m/s", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(_boundary_doc(p, overrides, crossings), indent=2, default=float))
    else:
        print(f"damping option: {p.damping}")
        if overrides:
            print("parameters set: " + ", ".join(f"{k}={v!r}" for k, v in overrides.items()))
        for c in crossings:
            kind = "loses" if c.loses_stability else "regains"
            print(f"V = {c.V_cr:.6f} m/s  omega = {c.omega:.6f} rad/s ({c.omega / 2 / np.pi:.4f} Hz): "
                  f"rectilinear motion {kind} stability")
    return 0


def _can_write(out: Path) -> bool:
    """Tried, not inferred from permission bits (root, read-only file systems, /proc): open the file
    for appending, and remove it again if this made it."""
    existed = out.exists()
    try:
        with open(out, "a"):
            pass
    except OSError:
        return False
    if not existed:
        out.unlink()
    return True


def _simulate(args: argparse.Namespace) -> int:
    _bounded("--V", args.V, 0.0, MAX_SPEED)
    _bounded("--T", args.T, 0.0, 3600.0)
    _bounded("--dt", args.dt, 1e-6, args.T, lo_open=False)
    if args.T / args.dt > 2e7:
        raise ParameterError(f"options --T={args.T!r} / --dt={args.dt!r}: more than 2e7 samples; use a larger --dt")
    _bounded("--Omega0", abs(args.Omega0), -1.0, 1e3)
    out = Path(args.out)
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK) or out.is_dir() or not _can_write(out):
        raise ParameterError(f"option --out={args.out!r}: must be a file in an existing, writable folder")
    p = _params(args, V=args.V)
    run = simulate(p, args.T, psi0=args.psi0, Omega0=args.Omega0, dt=args.dt)
    run.to_csv(args.out)
    per = run.periods
    if per.amplitude.size:
        print(f"{per.amplitude.size} periods; last: amplitude {np.degrees(per.amplitude[-1]):.4f} deg, "
              f"frequency {per.omega[-1] / 2 / np.pi:.4f} Hz; written {args.out}")
    else:
        print(f"no whole period in the record; final |psi| = {abs(run.data['psi'][-1]):.3e} rad; written {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="tyre-caster", description=__doc__)
    ap.add_argument("--damping", default="material", choices=DAMPING_OPTIONS,
                    help="relaxation-zone damping option (model.md section 8)")
    ap.add_argument("--n-patch", type=int, default=TyreParameters.n_patch, help="steps per patch transit")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("critical-speed", help="linear stability boundary of the rectilinear motion")
    c.add_argument("--json", action="store_true")
    c.add_argument("--V-min", type=float, default=0.2)
    c.add_argument("--V-max", type=float, default=12.0)
    c.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a plant parameter (repeatable), e.g. --set l=0.06; one NAME may take several "
                        "values, --set l=0.06,0.07: one analysis each (with --json a list, in order); NAME one of "
                        + ", ".join(SETTABLE))
    s = sub.add_parser("simulate", help="open-loop run from an initial yaw angle/rate (zero history)")
    s.add_argument("--V", type=float, required=True, help="towing speed [m/s]")
    s.add_argument("--psi0", type=float, default=0.0, help="initial yaw angle [rad]")
    s.add_argument("--Omega0", type=float, default=0.0, help="initial yaw rate [rad/s]")
    s.add_argument("--T", type=float, required=True, help="duration [s]")
    s.add_argument("--dt", type=float, default=0.002, help="output interval [s]")
    s.add_argument("--out", required=True, help="CSV file")
    args = ap.parse_args(argv)
    try:
        return _critical(args) if args.cmd == "critical-speed" else _simulate(args)
    except (ParameterError, PlantError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
