"""A whole trace as one named, resumable run: open-loop sweep, branch start, CBC both ways, files.

Why its own module: the CLI only parses arguments; this is the sequence a user runs, and it can
be called from Python with the same effect (tests do).
"""
from __future__ import annotations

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


class TraceFailed(RuntimeError):
    """The trace found nothing to report (no stable cycle from the kick, ...): never a success."""


def stderr_progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_sweep(service: EvaluationService, journal: Journal, progress: Callable[[str], None]):
    """Open-loop sweep, taken from the journal when a finished one is there."""
    done = journal.find("sweep")
    if done is not None:
        progress("open-loop sweep: taken from the journal")
        return [PointRecord(**p) for p in done["points"]], [tuple(x) for x in done["lost"]]
    ol = service.cfg.openloop
    sw = open_loop_sweep(service, ol.start, ol.step, ol.down_to, ol.up_to, ol.alive, ol.bisect, progress=progress)
    journal.append({"kind": "sweep", "points": [asdict(p) for p in sw.points], "lost": sw.lost_between})
    return sw.points, sw.lost_between


def run_trace(cfg: RigConfig, fmu: str | Path, out: str | Path, resume: bool = False, workers: int = 1,
              scheduler: str | None = None, corrector: Corrector | None = None,
              progress: Callable[[str], None] = stderr_progress, max_points: int | None = None) -> dict:
    """Trace the stable and unstable branches of the rig's plant; write branch.csv/json and a plot."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    journal = Journal(out / "journal.jsonl", resume=resume)
    rig_id = cfg.fingerprint()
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

        corrector = make_corrector(cfg.continuation.corrector)
    c = cfg.continuation
    t0 = time.perf_counter()
    path = ("tunable: set between steps of one instance" if service.rig.tunable else
            "fixed: a new FMU instance at each parameter value, started near the orbit")
    progress(f"parameter {cfg.parameter} is {path}")
    try:
        stable, lost = run_sweep(service, journal, progress)
        if not stable:
            raise TraceFailed(f"no stable cycle at {cfg.parameter}={cfg.openloop.start} from the kick: nothing to "
                              "continue from (make the [kick] larger, or move [openloop] start)")
        start = next((p for p in stable if abs(p.parameter - c.start) < 1e-9 * max(1.0, abs(c.start))), None)
        points = list(stable)
        reasons = {}
        if start is None:
            reasons["start"] = f"no stable orbit at {cfg.parameter}={c.start} to start from"
        else:
            p0 = enter_unstable_branch(service, start, c.walk_step or 2 * c.A1_step, c.dA, c.anchor_time, corrector,
                                       progress=progress)
            if p0 is None:
                reasons["start"] = "no unstable orbit found below the stable one"
            else:
                points.append(p0)
                progress(f"branch start: {cfg.parameter}={p0.parameter:.5g} A1={p0.A1:.5g} ({p0.stability})")
                A1_max = c.A1_max or 1.1 * max(p.A1 for p in stable)
                n = max_points or c.max_points
                for direction, name in ((-1, "down"), (+1, "up")):
                    ol = cfg.openloop
                    new, why = trace(service, [p0], direction, c.A1_step, c.A1_min, A1_max, c.dV, c.anchor_time,
                                     corrector, max_points=n, progress=progress, arclength=c.arclength,
                                     parameter_window=(ol.down_to, ol.up_to),
                                     points_after_fold=10**9 if c.points_after_fold is None else c.points_after_fold)
                    for i, p in enumerate(new, start=1):
                        p.seq = direction * i
                    points += new
                    reasons[name] = why
                    progress(f"trace {name}: {why}")
        meta = {"parameter": cfg.parameter, "rig": cfg.source, "fmu": str(fmu), "corrector": corrector.name,
                "fold_bracket_open_loop": lost, "stop_reasons": reasons,
                "parameter_path": path, "restarts": service.cost.restarts,
                "evaluations": service.cost.evaluations, "sim_time": service.cost.sim_time,
                "wall_time": time.perf_counter() - t0}
        if not service.rig.tunable:
            progress(f"fixed parameter: {service.cost.restarts} new FMU instances")
        write_branch(points, out, "branch", meta)
        plot = cfg.continuation.plot
        bifurcation_plot(points, out / "bifurcation.png", cfg.parameter, plot.scale, plot.unit,
                         marks={"fold (open loop)": lost[0][0] if lost else math.nan})
        progress(f"wrote {out / 'branch.csv'}, {out / 'branch.json'}, {out / 'bifurcation.png'}")
        return meta
    finally:
        service.close()
        journal.close()
