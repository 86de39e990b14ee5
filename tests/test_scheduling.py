"""How the master shares the workers: the sweep beside the trace, chains held to a capacity,
prefetched evaluations. Each must leave the results exactly as a serial run gives them."""
from __future__ import annotations

import json
from dataclasses import replace
import time
from pathlib import Path

import pytest

from test_cbc_master import branch_numbers, small_rig

from cbc_master.evaluation import EvalRequest
from cbc_master.journal import Journal
from cbc_master.rig import RigConfig
from cbc_master.run import run_trace
from cbc_master.service import EvaluationService


def beside_rig(tmp_path: Path, fmu: Path) -> Path:
    """The small example rig with the ascent bounded in the rig file (then the trace need not wait
    for the sweep's largest amplitude and runs beside it) and a sweep of four chains."""
    p = small_rig(tmp_path, fmu)
    text = p.read_text().replace("[continuation]", "[continuation]\nA1_max = 3.0")
    text = text.replace("up_to = -0.45", "up_to = -0.3\nkicks = [-0.4]")
    p.write_text(text)
    return p


def totals(out: Path) -> tuple:
    m = json.loads((out / "branch.json").read_text())["meta"]
    return m["status"], m["evaluations"], round(m["sim_time"], 9), m["fold_bracket_open_loop"]


def kinds(out: Path) -> list[str]:
    return [json.loads(line)["kind"] for line in (out / "journal.jsonl").read_text().splitlines()]


def test_the_sweep_beside_the_trace_gives_the_serial_branch_and_costs(hopf_fmu, tmp_path):
    rig = RigConfig.from_toml(beside_rig(tmp_path, hopf_fmu))
    run_trace(rig, hopf_fmu, tmp_path / "serial", progress=lambda m: None)
    run_trace(rig, hopf_fmu, tmp_path / "beside", workers=2, progress=lambda m: None)
    assert branch_numbers(tmp_path / "serial") == branch_numbers(tmp_path / "beside")
    assert totals(tmp_path / "serial") == totals(tmp_path / "beside")
    assert sum(p[0] == "cbc" for p in branch_numbers(tmp_path / "serial")) >= 3
    # serial: the sweep is journaled before the trace's first evaluation; beside it: after some of them
    serial, beside = kinds(tmp_path / "serial"), kinds(tmp_path / "beside")
    assert serial.index("sweep") < serial.index("eval")
    assert beside.index("eval") < beside.index("sweep")


def test_without_a_bound_in_the_rig_file_the_trace_waits_for_the_sweep(hopf_fmu, tmp_path):
    """The default ascent bound (1.1 x the largest stable A1) comes from the sweep: the trace may not
    start its continuation before the sweep is done (else its stopping point would depend on timing)."""
    rig = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    assert rig.continuation.A1_max is None
    run_trace(rig, hopf_fmu, tmp_path / "w", workers=2, progress=lambda m: None)
    entries = [json.loads(line) for line in (tmp_path / "w" / "journal.jsonl").read_text().splitlines()]
    at_sweep = [e["kind"] for e in entries].index("sweep")
    # before the sweep's entry at most the branch start's own evaluations (no held orbit of a trace step
    # away from the start parameter)
    start = rig.continuation.start
    assert all(e["request"]["parameter"] == start for e in entries[:at_sweep] if e["kind"] == "eval")


def _timed_chain(runner, seconds: float) -> tuple[float, float]:
    t0 = time.time()
    time.sleep(seconds)
    return t0, time.time()


def _overlaps(spans: list[tuple[float, float]]) -> int:
    """The largest number of spans running at one moment."""
    events = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans])
    now = most = 0
    for _, d in events:
        now += d
        most = max(most, now)
    return most


def test_chains_held_to_a_capacity_never_run_more_at_once(hopf_fmu, tmp_path):
    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    service = EvaluationService(cfg, hopf_fmu, workers=2)
    try:
        service.run_chains(_timed_chain, [(0.01,)] * 2)  # the workers up
        held = service.run_chains(_timed_chain, [(0.4,)] * 4, capacity=lambda: 1)
        free = service.run_chains(_timed_chain, [(0.4,)] * 4)
    finally:
        service.close()
    assert _overlaps(held) == 1
    assert _overlaps(free) == 2
    assert all(b - a >= 0.4 for a, b in held + free)


def numbers(r) -> str:
    """An evaluation's results without its wall time (NaN compares equal as text)."""
    return json.dumps({k: v for k, v in r.to_dict().items() if k != "wall_time"}, sort_keys=True)


def test_a_prefetched_evaluation_is_the_one_evaluate_returns_counted_once(hopf_fmu, tmp_path):
    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    reqs = [EvalRequest(mu, 0.0, 0.0, 1.0, control=False, kick=True, gate=cfg.openloop.gate) for mu in (-0.5, -0.55)]
    reqs[0] = replace(reqs[0], gate=(4, 1e-12, 1e-12, 60.0))  # never settles: 60 s simulated, long enough to time
    serial = EvaluationService(cfg, hopf_fmu, Journal(tmp_path / "s" / "journal.jsonl"))
    expected = serial.evaluate(reqs)
    serial.close()
    journal = Journal(tmp_path / "p" / "journal.jsonl")
    service = EvaluationService(cfg, hopf_fmu, journal, workers=2)
    try:
        service.prefetch(reqs[:1])
        deadline = time.time() + 60
        while not all(f.done() for f in service._ahead.values()) and time.time() < deadline:
            time.sleep(0.02)
        t0 = time.perf_counter()
        first = service.evaluate(reqs[:1])  # already computed on a worker: collected, not computed again
        collected = time.perf_counter() - t0
        got = first + service.evaluate(reqs[1:])
        assert not service._ahead
    finally:
        service.close()
        journal.close()
    assert [numbers(r) for r in got] == [numbers(r) for r in expected]
    assert collected < 0.1 * expected[0].wall_time, (collected, expected[0].wall_time)
    assert service.cost.evaluations == 2 and service.cost.sim_time == serial.cost.sim_time
    lines = (tmp_path / "p" / "journal.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["key"] for x in lines) == sorted(r.key() for r in reqs)


def test_prefetch_without_a_pool_does_nothing(hopf_fmu, tmp_path):
    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    service = EvaluationService(cfg, hopf_fmu)
    service.prefetch([EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True)])
    assert service.cost.evaluations == 0 and service.pool_workers == 0
    service.close()


def test_a_trace_that_fails_beside_the_sweep_keeps_the_sweep_and_the_finished_points(hopf_fmu, tmp_path,
                                                                                     monkeypatch):
    import pytest

    from cbc_master import run

    real_trace = run.trace

    def failing_up(service, start, direction, *args, **kw):
        if direction > 0:
            raise RuntimeError("injected failure of the upward trace")
        return real_trace(service, start, direction, *args, **kw)

    monkeypatch.setattr(run, "trace", failing_up)
    rig = RigConfig.from_toml(beside_rig(tmp_path, hopf_fmu))
    with pytest.raises(RuntimeError, match="injected"):
        run_trace(rig, hopf_fmu, tmp_path / "f", workers=2, progress=lambda m: None)
    doc = json.loads((tmp_path / "f" / "branch.json").read_text())
    assert doc["meta"]["status"] == "failed" and "injected" in doc["meta"]["error"]
    branches = [p["branch"] for p in doc["points"]]
    assert branches.count("stable-openloop") >= 5  # the whole sweep, finished in its thread
    assert branches.count("cbc") >= 2  # the branch start and the downward trace


def test_a_kick_is_a_cold_start_journaled_and_replayed_even_when_it_begins_a_chain(hopf_fmu, tmp_path):
    """A request that kicks (or gives start values) does not depend on the instance's state, whatever
    its `start` says: the trace's own start kick is the sweep chain's kick request, key and noise alike."""
    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    kick = EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True, start="continue", gate=cfg.openloop.gate)
    assert not kick.runs_on
    assert EvalRequest(-0.5, 0.1, 0.0, 1.0, start="continue").runs_on
    assert not EvalRequest(-0.5, 0.1, 0.0, 1.0, start="continue", start_values=(("x", 1.0),)).runs_on
    journal = Journal(tmp_path / "j" / "journal.jsonl")
    service = EvaluationService(cfg, hopf_fmu, journal)
    first = service.evaluate([kick])[0]
    again = service.evaluate([kick])[0]
    service.close()
    journal.close()
    assert journal.evals.keys() == {kick.key()} and service.cost.replayed == 1
    assert numbers(first) == numbers(again)


def test_sweep_chains_visit_every_grid_point_once_down_chains_first():
    from cbc_master.continuation import SweepChain, sweep_chains

    start, step, lo, hi = 1.5, 0.02, 0.9, 2.4
    chains = sweep_chains(start, step, lo, hi, kicks=(1.3, 1.7, 2.1, 1.1049))
    assert [(c.kick_at, c.direction) for c in chains][:4] == [(1.5, -1), (pytest.approx(1.3), -1),
                                                               (pytest.approx(1.1), -1), (1.5, +1)]
    visited = []
    for c in chains:
        p = c.kick_at if c.record_kick else c.kick_at + c.direction * step
        while (p - c.until) * c.direction <= 1e-12:  # as _run_chain steps
            visited.append(round(p, 9))
            p += c.direction * step
    grid = [round(lo + k * step, 9) for k in range(round((hi - lo) / step) + 1)]
    assert sorted(visited) == grid  # each once: no chain runs into the next one's kick
    assert sweep_chains(start, step, lo, hi) == [SweepChain(start, -1, lo), SweepChain(start, +1, hi, False)]


def _stamp(seconds: float) -> tuple[float, float]:
    t0 = time.time()
    time.sleep(seconds)
    return t0, time.time()


def test_background_work_waits_for_a_free_worker_and_work_others_wait_for_goes_first():
    """A chart's branches run beside its chains of folds only on workers the chains leave idle: on a pool
    of one worker busy with a task, a background task is not submitted until that task has ended, while a
    task submitted normally is queued at once (and runs before the background one)."""
    import threading

    from cbc_master.service import _Pool

    pool = _Pool(1)
    try:
        busy = pool.submit(_stamp, 1.0)
        got: dict = {}
        t = threading.Thread(target=lambda: got.update(bg=pool.submit(_stamp, 0.1, background=True)))
        t.start()
        time.sleep(0.3)  # the background submission waits: one task in flight on one worker
        assert "bg" not in got and pool.in_flight == 1
        front = pool.submit(_stamp, 0.1)  # normal work is queued at once
        assert pool.in_flight == 2
        t.join(timeout=30)
        bg = got["bg"]
        assert busy.result()[1] <= front.result()[0] + 1e-3 and front.result()[1] <= bg.result()[0] + 1e-3
        assert pool.in_flight == 0
    finally:
        pool.shutdown(wait=True)


def test_held_orbits_of_one_anchor_go_together_only_while_workers_are_short(hopf_fmu, tmp_path, monkeypatch):
    """A step's held orbits share their warm-start anchor: while the pool has workers free for the whole
    batch each is its own task (all at once); while it has not, they go as one task, whose worker makes
    the anchor run once. Either way the results, costs and journal are the serial ones."""
    from cbc_master.evaluation import Anchor

    cfg = RigConfig.from_toml(small_rig(tmp_path, hopf_fmu))
    anchor = Anchor(-0.5, 1.0, 0.0, 6.3, cfg.continuation.anchor_time)
    other = Anchor(-0.52, 1.0, 0.0, 6.3, cfg.continuation.anchor_time)
    reqs = [EvalRequest(-0.5, 1.0, 0.0, 6.3, anchor=anchor), EvalRequest(-0.5, 1.05, 0.0, 6.3, anchor=anchor),
            EvalRequest(-0.52, 1.0, 0.0, 6.3, anchor=other), EvalRequest(-0.5, 0.0, 0.0, 1.0, control=False, kick=True)]
    serial = EvaluationService(cfg, hopf_fmu, Journal(tmp_path / "s" / "journal.jsonl"))
    expected = serial.evaluate(reqs)
    serial.close()
    for free, tasks in ((4, [[0], [1], [2], [3]]), (1, [[0, 1], [2], [3]])):
        journal = Journal(tmp_path / f"p{free}" / "journal.jsonl")
        service = EvaluationService(cfg, hopf_fmu, journal, workers=2)
        try:
            monkeypatch.setattr(service._pool, "free", lambda: free)
            assert service._tasks(reqs, [0, 1, 2, 3]) == tasks
            got = service.evaluate(reqs)
        finally:
            service.close()
            journal.close()
        assert [numbers(r) for r in got] == [numbers(r) for r in expected]
        assert service.cost.evaluations == 4 and service.cost.sim_time == serial.cost.sim_time
