"""Master mechanics: rig checks, failures, journal/resume after kill -9, parallel = serial, tyre smoke."""
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import hopf_reference
import pytest

from cbc_master.evaluation import EvalRequest
from cbc_master.fmu import PlantFMU
from cbc_master.journal import Journal
from cbc_master.rig import Rig, RigConfig, RigError, check_rig
from cbc_master.run import run_trace
from cbc_master.service import EvaluationService

from conftest import EXAMPLE, ROOT, build_hopf

TYRE_RIG = ROOT / "fmu_src" / "tyre_caster.rig.toml"




def small_rig(tmp_path: Path, fmu: Path) -> Path:
    """The example rig with a short sweep and a short trace (a test-sized run)."""
    doc = tomllib.loads((EXAMPLE / "hopf_oscillator.rig.toml").read_text())
    text = (EXAMPLE / "hopf_oscillator.rig.toml").read_text()
    text = text.replace('path = "HopfOscillator.fmu"', f'path = "{fmu}"')
    text = text.replace(f"down_to = {doc['openloop']['down_to']}", "down_to = -0.6")
    text = text.replace(f"up_to = {doc['openloop']['up_to']}", "up_to = -0.45")
    text = text.replace("[continuation]", "[continuation]\nmax_points = 2")
    p = tmp_path / "small.rig.toml"
    p.write_text(text)
    return p


def branch_numbers(out: Path) -> list[tuple]:
    doc = json.loads((out / "branch.json").read_text())
    return [(p["branch"], p["parameter"], p["A1_target"], p["A1"], p["omega"], p["stability"], p["evaluations"])
            for p in doc["points"]]


# ---- rig file ---------------------------------------------------------------------------------
def test_rig_mismatches_are_reported_by_name(tyre_fmu):
    doc = tomllib.loads(TYRE_RIG.read_text())
    doc["signals"].update(input="psi", angle="yaw", parameter="F_tyre", record=["full_sliding", "nope"])
    doc["start"]["Omega"] = 1.0
    cfg = RigConfig.from_dict(doc)
    problems = check_rig(cfg, PlantFMU(tyre_fmu))
    text = "\n".join(problems)
    assert "input 'psi': causality is 'output'" in text
    assert "angle 'yaw': unknown variable" in text
    assert "record 'nope': unknown variable" in text
    assert "parameter 'F_tyre': causality is 'output', expected parameter" in text
    assert "[start] 'Omega': causality 'output', variability 'continuous', initial 'calculated'" in text
    assert "initial = exact or approx" in text  # the refusal quotes the FMI rule
    with pytest.raises(RigError):
        Rig(cfg, tyre_fmu)


def test_malformed_rig_file_lists_every_missing_field():
    with pytest.raises(RigError) as e:
        RigConfig.from_dict({"signals": {"angle": "x"}, "step": {"dt": -1}, "control": {}})
    msg = str(e.value)
    for word in ("input", "rate", "parameter", "dt=-1", "kp", "kd"):
        assert word in msg


def test_shipped_tyre_rig_fits_the_tyre_fmu(tyre_fmu):
    cfg = RigConfig.from_toml(TYRE_RIG)
    assert check_rig(cfg, PlantFMU(tyre_fmu)) == []


# ---- failures ---------------------------------------------------------------------------------
def test_step_failure_ends_the_evaluation_with_a_message_and_keeps_the_journal(hopf_fmu, tmp_path):
    doc = tomllib.loads((EXAMPLE / "hopf_oscillator.rig.toml").read_text())
    doc["kick"] = {"start": {"x": 1e6}}  # the cubic stiffness makes this explode within one step
    cfg = RigConfig.from_dict(doc)
    journal = Journal(tmp_path / "journal.jsonl")
    service = EvaluationService(cfg, hopf_fmu, journal)
    good = service.evaluate([EvalRequest(-0.5, 0.5, 0.0, 6.5)])[0]
    bad = service.evaluate([EvalRequest(-0.5, 0.0, 0.0, 6.5, control=False, kick=True)])[0]
    after = service.evaluate([EvalRequest(-0.4, 0.5, 0.0, 6.5)])[0]
    service.close()
    journal.close()
    assert good.settled and after.settled
    assert not bad.settled and "doStep failed" in bad.error and "non-finite" in bad.error
    lines = [json.loads(x) for x in (tmp_path / "journal.jsonl").read_text().splitlines()]
    assert [e["result"]["settled"] for e in lines] == [True, False, True]


# ---- FMUs without state snapshots -------------------------------------------------------------
def test_fmu_without_state_support_runs_on_and_refuses_parallel(tmp_path):
    from cbc_master.continuation import enter_unstable_branch, open_loop_sweep

    fmu = build_hopf(tmp_path, with_state=False)
    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    service = EvaluationService(cfg, fmu, Journal(tmp_path / "j.jsonl"))
    assert not service.rig.supports_snapshots
    sw = open_loop_sweep(service, -0.5, 0.1, -0.5, -0.5, 0.05)
    assert sw.lost_between == []  # nothing lost here
    p = enter_unstable_branch(service, sw.points[0], 0.1, 0.05, 5.0)  # warm starts by running on
    service.close()
    assert p is not None and p.stability == "unstable"
    assert p.A1 == pytest.approx(hopf_reference.cycles(-0.5)[0][0], rel=0.03)
    with pytest.raises(RuntimeError, match="snapshots"):
        EvaluationService(cfg, fmu, None, workers=2)


def test_without_snapshots_the_fold_is_bisected_from_fresh_starts_on_the_last_live_orbit(tmp_path):
    """An FMU without state snapshots cannot run on from the last live cycle's state: each midpoint
    starts afresh on that cycle's orbit ([on_orbit_start]), so the open-loop fold is still bracketed
    to step / 2^bisections around the shooting reference's; without [on_orbit_start] there is no way
    to start on an orbit, and the bracket stays the sweep's step."""
    from cbc_master.continuation import open_loop_sweep

    fmu = build_hopf(tmp_path, with_state=False)
    doc = tomllib.loads((EXAMPLE / "hopf_oscillator.rig.toml").read_text())
    fold = hopf_reference.fold()
    for on_orbit, width in ((True, 0.05 / 8), (False, 0.05)):
        d = dict(doc) if on_orbit else {k: v for k, v in doc.items() if k != "on_orbit_start"}
        service = EvaluationService(RigConfig.from_dict(d), fmu, None)
        said = []
        try:
            sw = open_loop_sweep(service, -0.5, 0.05, -1.2, -0.5, 0.05, bisect=3, progress=said.append)
        finally:
            service.close()
        (alive, gone), = sw.lost_between
        assert gone < fold < alive and alive - gone == pytest.approx(width), on_orbit
        assert sum(m.startswith("open loop bisection") for m in said) == (3 if on_orbit else 0)
        assert min(p.parameter for p in sw.points) == alive  # the bisection's live midpoints are sweep points


# ---- journal and resume -----------------------------------------------------------------------
def kill_midway(rig: Path, out: Path, n_ref: int) -> list[str]:
    """Start ``cbc-master trace`` and kill -9 it once its journal holds half of `n_ref` evaluations
    (after the sweep and some CBC evaluations); returns the command (to resume with)."""
    cmd = [sys.executable, "-m", "cbc_master.cli", "trace", "--rig", str(rig), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / "journal.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if journal.exists() and journal.read_text().count('"kind": "eval"') >= n_ref // 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "branch.json").exists()
    return cmd


def test_killed_run_resumes_to_the_same_branch(hopf_fmu, tmp_path):
    rig = small_rig(tmp_path, hopf_fmu)
    ref_out = tmp_path / "ref"
    run_trace(RigConfig.from_toml(rig), hopf_fmu, ref_out, progress=lambda m: None)
    n_ref = (ref_out / "journal.jsonl").read_text().count('"kind": "eval"')
    out = tmp_path / "killed"
    cmd = kill_midway(rig, out, n_ref)
    journal = out / "journal.jsonl"
    n_before = journal.read_text().count('"kind": "eval"')
    assert subprocess.run(cmd + ["--resume"], capture_output=True).returncode == 0
    assert branch_numbers(out) == branch_numbers(ref_out)
    entries = [json.loads(x) for x in journal.read_text().splitlines()]
    keys = [e["key"] for e in entries if e["kind"] == "eval"]
    assert len(keys) == len(set(keys)) and len(keys) > n_before  # nothing redone, the rest done


def test_parallel_and_serial_runs_give_identical_branches(hopf_fmu, tmp_path):
    rig = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    run_trace(rig, hopf_fmu, tmp_path / "serial", progress=lambda m: None)
    run_trace(rig, hopf_fmu, tmp_path / "parallel", workers=2, progress=lambda m: None)
    assert branch_numbers(tmp_path / "serial") == branch_numbers(tmp_path / "parallel")
    assert len(branch_numbers(tmp_path / "serial")) >= 5


def test_an_evaluations_cost_does_not_depend_on_what_ran_before(hopf_fmu, tmp_path):
    """The simulated seconds of an evaluation are counted in steps: bit for bit the same on a fresh
    instance and on one that has run for a while (a worker's history must not reach the results)."""
    from cbc_master.evaluation import EvalRequest, Evaluator
    from cbc_master.rig import Rig

    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    req = EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True, gate=cfg.openloop.gate)
    fresh = Evaluator(Rig(cfg)).evaluate(req)
    busy = Evaluator(Rig(cfg))
    for mu in (-0.55, -0.6, -0.45):
        busy.evaluate(EvalRequest(mu, 0.0, 0.0, 1.0, control=False, kick=True, gate=cfg.openloop.gate))
    again = busy.evaluate(req)
    assert again.sim_time == fresh.sim_time and fresh.sim_time > 0
    assert fresh.sim_time == round(fresh.sim_time / cfg.dt) * cfg.dt  # a whole number of steps


# ---- the tyre ---------------------------------------------------------------------------------
def test_smoke_tyre_fmu_has_an_unstable_orbit_below_the_critical_speed(tyre_fmu, tmp_path):
    from cbc_master.continuation import enter_unstable_branch, open_loop_sweep

    cfg = RigConfig.from_toml(TYRE_RIG)
    service = EvaluationService(cfg, tyre_fmu, Journal(tmp_path / "j.jsonl"))
    sw = open_loop_sweep(service, 1.5, 0.1, 1.5, 1.5, 0.02)
    p = enter_unstable_branch(service, sw.points[0], 0.1, 0.03, 6.0)
    service.close()
    V_cr = float(json.loads(subprocess.run([sys.executable, "-m", "tyre_caster.cli", "critical-speed", "--json"],
                                           capture_output=True, text=True, check=True).stdout)["V_cr"])
    assert p is not None and p.parameter < V_cr
    assert p.stability == "unstable"
    assert 0 < p.A1 < sw.points[0].A1
    assert math.isfinite(p.records["full_sliding"]) and p.records["full_sliding"] == 0.0


def test_dask_cluster_gives_the_same_results_as_serial(hopf_fmu, tmp_path):
    """Both kinds of work a cluster takes: batches of evaluations, and the open-loop sweep's chains
    (state-dependent runs, each on one worker's instance), with the same numbers and costs as serial.
    The FMU is the one given (as by --fmu), not the rig file's [fmu] path, which names none here: the
    workers must be handed it (seed 11: a submit without the path fell back to the rig file's)."""
    distributed = pytest.importorskip("distributed", reason="optional extra: pip install 'shimmy-cbc[cluster]'")
    from cbc_master.continuation import open_loop_sweep

    rig = tmp_path / "hopf.rig.toml"
    rig.write_text((EXAMPLE / "hopf_oscillator.rig.toml").read_text().replace(
        'path = "HopfOscillator.fmu"', 'path = "not-here.fmu"', 1))
    cfg = RigConfig.from_toml(rig)
    reqs = [EvalRequest(-0.5, a, 0.0, 6.5) for a in (0.4, 0.5, 0.6)]

    def work(service):
        sweep = open_loop_sweep(service, -0.5, 0.05, -0.6, -0.4, 0.05, bisect=0, kicks=(-0.4,))
        return service.evaluate(reqs), sweep, service.cost

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        d = EvaluationService(cfg, hopf_fmu, None, scheduler=cluster.scheduler_address)
        on_cluster, sweep_d, cost_d = work(d)
        d.close()
    s = EvaluationService(cfg, hopf_fmu, None)
    serial, sweep_s, cost_s = work(s)
    s.close()
    assert [r.A1 for r in on_cluster] == [r.A1 for r in serial]
    assert [(p.parameter, p.A1) for p in sweep_d.points] == [(p.parameter, p.A1) for p in sweep_s.points]
    assert len(sweep_s.points) == 5 and (cost_d.evaluations, cost_d.sim_time) == (cost_s.evaluations, cost_s.sim_time)


def test_separatrix_runs_end_once_decided_with_the_same_outcome(hopf_fmu, tmp_path):
    """The seed's separatrix bisection, with runs ended as soon as two periods lie well inside or well
    outside the unstable cycle, brackets the critical initial rate exactly as full-length runs do, for
    less simulated time; and the bracket holds the unstable cycle's rate amplitude (shooting reference)."""
    from cbc_master.study_common import separatrices

    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    mu = -0.5
    (A_u, w_u), (A_s, _) = hopf_reference.cycles(mu)[:2]
    spent, found = [], []
    for i, unstable in enumerate((None, {mu: A_u})):
        (tmp_path / f"s{i}").mkdir()
        journal = Journal(tmp_path / f"s{i}" / "journal.jsonl")
        service = EvaluationService(cfg, hopf_fmu, journal)
        found.append(separatrices(service, [(mu, A_s)], "v", 0.0, 8.0, 20.0, 6, unstable=unstable))
        spent.append(service.cost.sim_time)
        service.close()
        journal.close()
    assert found[0] == found[1] and found[0][0]["bracketed"]
    assert spent[1] < 0.7 * spent[0]
    lo, hi = found[0][0]["lo"], found[0][0]["hi"]
    assert lo <= A_u * w_u * 1.15 and hi >= A_u * w_u * 0.85  # the critical rate is near the cycle's rate amplitude
