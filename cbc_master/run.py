"""A whole trace as one named, resumable run: open-loop sweep, branch start, CBC both ways, files.

Why its own module: the CLI only parses arguments; this is the sequence a user runs, and it can
be called from Python with the same effect (tests do).
"""
from __future__ import annotations

import hashlib
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from .continuation import enter_unstable_branch, open_loop_sweep, trace
from .correctors import Corrector
from .journal import Journal
from .plots import bifurcation_plot
from .records import PointRecord, write_branch
from .rig import RigConfig, RigError
from .service import EvaluationService


def stderr_progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_sweep(service: EvaluationService, journal: Journal, progress: Callable[[str], None]):
    """Open-loop sweep, taken from the journal when a finished one is there."""
    done = journal.find("sweep")
    if done is not None:
        progress("open-loop sweep: taken from the journal")
        return [PointRecord(**p) for p in done["points"]], [tuple(x) for x in done["lost"]]
    ol = service.cfg.openloop
    sw = open_loop_sweep(service, float(ol["start"]), float(ol["step"]), float(ol["down_to"]), float(ol["up_to"]),
                         float(ol.get("alive", 0.0)), int(ol.get("bisect", 3)), progress=progress)
    journal.append({"kind": "sweep", "points": [asdict(p) for p in sw.points], "lost": sw.lost_between})
    return sw.points, sw.lost_between


def run_trace(cfg: RigConfig, fmu: str | Path, out: str | Path, resume: bool = False, workers: int = 1,
              scheduler: str | None = None, corrector: Corrector | None = None,
              progress: Callable[[str], None] = stderr_progress, max_points: int | None = None) -> dict:
    """Trace the stable and unstable branches of the rig's plant; write branch.csv/json and a plot."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    journal = Journal(out / "journal.jsonl", resume=resume)
    rig_id = hashlib.sha1(repr(cfg).encode()).hexdigest()
    first = journal.find("meta")
    if first is None:
        journal.append({"kind": "meta", "rig": rig_id, "fmu": str(fmu)})
    elif first["rig"] != rig_id:
        journal.close()
        raise RigError([f"--resume: the rig settings differ from those of the journal in {out} "
                        "(resume with the same rig file, or start a new run)"])
    service = EvaluationService(cfg, fmu, journal, workers=workers, scheduler=scheduler)
    if corrector is None:
        from .correctors import make_corrector

        corrector = make_corrector(str(cfg.continuation.get("corrector", "seed")))
    c = cfg.continuation
    t0 = time.perf_counter()
    try:
        stable, lost = run_sweep(service, journal, progress)
        start = next((p for p in stable if abs(p.parameter - float(c["start"])) < 1e-12), None)
        points = list(stable)
        reasons = {}
        if start is None:
            reasons["start"] = f"no stable orbit at {cfg.parameter}={c['start']} to start from"
        else:
            p0 = enter_unstable_branch(service, start, float(c.get("walk_step", 2 * c["A1_step"])), float(c["dA"]),
                                       float(c["anchor_time"]), corrector, progress=progress)
            if p0 is None:
                reasons["start"] = "no unstable orbit found below the stable one"
            else:
                points.append(p0)
                progress(f"branch start: {cfg.parameter}={p0.parameter:.5g} A1={p0.A1:.5g} ({p0.stability})")
                A1_max = float(c.get("A1_max", 1.1 * max(p.A1 for p in stable)))
                n = max_points or int(c.get("max_points", 60))
                for direction, name in ((-1, "down"), (+1, "up")):
                    ol = cfg.openloop
                    window = (float(ol.get("down_to", -math.inf)), float(ol.get("up_to", math.inf)))
                    new, why = trace(service, [p0], direction, float(c["A1_step"]), float(c["A1_min"]), A1_max,
                                     float(c["dV"]), float(c["anchor_time"]), corrector, max_points=n,
                                     progress=progress, arclength=bool(c.get("arclength", True)),
                                     parameter_window=window,
                                     points_after_fold=int(c.get("points_after_fold", 10**9)))
                    for i, p in enumerate(new, start=1):
                        p.seq = direction * i
                    points += new
                    reasons[name] = why
                    progress(f"trace {name}: {why}")
        meta = {"parameter": cfg.parameter, "rig": cfg.source, "fmu": str(fmu), "corrector": corrector.name,
                "fold_bracket_open_loop": lost, "stop_reasons": reasons,
                "evaluations": service.cost.evaluations, "sim_time": service.cost.sim_time,
                "wall_time": time.perf_counter() - t0}
        write_branch(points, out, "branch", meta)
        plot = cfg.continuation.get("plot", {})
        bifurcation_plot(points, out / "bifurcation.png", cfg.parameter, float(plot.get("scale", 1.0)),
                         str(plot.get("unit", "")),
                         marks={"fold (open loop)": lost[0][0] if lost else math.nan})
        progress(f"wrote {out / 'branch.csv'}, {out / 'branch.json'}, {out / 'bifurcation.png'}")
        return meta
    finally:
        service.close()
        journal.close()
