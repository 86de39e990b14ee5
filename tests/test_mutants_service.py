"""Tests written against the mutmut survivors (issue 14): the evaluation service, its cost account,
and the FMU boundary (fmu.py) on the example plant.

The service is checked with the plant evaluation replaced by a closed form (Evaluator.evaluate
patched), so what it journals, replays and counts is known exactly; the FMU boundary against an
independent integration of the example plant's equation (scipy) and the FMI contract.
"""
import math
import os
from dataclasses import asdict
from pathlib import Path

import pytest
from scipy.integrate import solve_ivp

from cbc_master import evaluation, service
from cbc_master.evaluation import Anchor, EvalRequest, EvalResult, steps_for
from cbc_master.fmu import FMUStepError, PlantFMU, extract_cached
from cbc_master.journal import Journal
from cbc_master.rig import RigConfig
from cbc_master.service import Cost, EvaluationService, LocalRunner

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "hopf_oscillator"


# ---- the cost account --------------------------------------------------------------------------
def test_a_cost_counts_one_evaluation_and_adds_another_accounts_work_but_not_its_wall_time():
    c = Cost(2, 10.0, 5.0, 1, 3)
    r = EvalResult.failed("x", sim_time=2.5, wall_time=99.0)
    r.restarts = 2
    c.count(r)
    assert c == Cost(3, 12.5, 5.0, 1, 5)  # wall time and replays are the service's, not the result's
    c.add_work(Cost(4, 1.5, 7.0, 9, 1))
    assert c == Cost(7, 14.0, 5.0, 1, 6)
    assert Cost() == Cost(0, 0.0, 0.0, 0, 0)


# ---- the service, with a closed-form plant -----------------------------------------------------
def fake_result(req: EvalRequest) -> EvalResult:
    """A deterministic 'measurement' of a request: A1 = A1_target / 2 + parameter, sim time 1 + |p|."""
    r = EvalResult(True, 0.5 * req.A1 + req.parameter, req.A0, req.omega, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                   {}, 1.0 + abs(req.parameter), 0.01, 8)
    r.restarts = 1 if req.kick else 0
    return r


@pytest.fixture()
def fake_plant(monkeypatch):
    calls = []

    def evaluate(self, req):
        calls.append(req)
        return fake_result(req)

    monkeypatch.setattr(evaluation.Evaluator, "evaluate", evaluate)
    return calls


def example_cfg(fmu: Path) -> RigConfig:
    text = (EXAMPLE / "hopf_oscillator.rig.toml").read_text().replace('path = "HopfOscillator.fmu"', f'path = "{fmu}"')
    import tomllib

    return RigConfig.from_dict(tomllib.loads(text))


def test_the_service_journals_new_results_replays_journaled_ones_and_counts_both(hopf_fmu, tmp_path, fake_plant):
    cfg = example_cfg(hopf_fmu)
    a = Anchor(-0.5, 0.4, 0.0, 6.0, 5.0)
    reqs = [EvalRequest(-0.5, 0.4, 0.0, 6.0, anchor=a), EvalRequest(-0.45, 0.3, 0.0, 6.0, anchor=a),
            EvalRequest(-0.4, 0.3, 0.0, 6.0, kick=True), EvalRequest(-0.4, 0.2, 0.0, 6.0, start="continue")]
    seen = []
    j = Journal(tmp_path / "o" / "journal.jsonl")
    svc = EvaluationService(cfg, hopf_fmu, j)
    svc.on_result = lambda req, res: seen.append((req, res.A1))
    out = svc.evaluate(reqs)
    assert [r.A1 for r in out] == [fake_result(r).A1 for r in reqs]  # in request order
    assert fake_plant == reqs and [q for q, _ in seen] == reqs
    # "continue" runs depend on the instance's state: never journaled
    evals = [e for e in j.entries if e["kind"] == "eval"]
    assert [e["key"] for e in evals] == [r.key() for r in reqs[:3]]
    assert evals[1]["request"] == asdict(reqs[1]) and evals[1]["result"] == fake_result(reqs[1]).to_dict()
    anchor_time = steps_for(5.0, cfg.dt) * cfg.dt  # the shared anchor, counted once
    own = sum(fake_result(r).sim_time for r in reqs)
    assert svc.cost.evaluations == 4 and svc.cost.replayed == 0 and svc.cost.restarts == 1
    assert svc.cost.sim_time == pytest.approx(own + anchor_time, rel=1e-12)
    assert svc.cost.wall_time >= 0.0
    svc.close()
    j.close()

    # a resumed service answers journaled requests from the journal (free), and counts them the same
    j = Journal(tmp_path / "o" / "journal.jsonl", "resume")
    svc = EvaluationService(cfg, hopf_fmu, j)
    seen.clear()
    svc.on_result = lambda req, res: seen.append(req)
    del fake_plant[:]
    again = svc.evaluate(reqs)
    assert fake_plant == [reqs[3]] and seen == [reqs[3]]  # only the "continue" run is computed again
    assert [r.A1 for r in again] == [r.A1 for r in out]
    assert svc.cost.evaluations == 4 and svc.cost.replayed == 3 and svc.cost.restarts == 1
    assert svc.cost.sim_time == pytest.approx(own + anchor_time, rel=1e-12)
    assert len([e for e in j.entries if e["kind"] == "eval"]) == 3  # nothing journaled twice
    # a new anchor is counted the first time a request names it, and only then
    a2 = Anchor(-0.3, 0.4, 0.0, 6.0, 2.5)
    svc.evaluate([EvalRequest(-0.3, 0.2, 0.0, 6.0, anchor=a2), EvalRequest(-0.3, 0.25, 0.0, 6.0, anchor=a2)])
    assert svc.cost.sim_time == pytest.approx(own + anchor_time + 2 * 1.3 + steps_for(2.5, cfg.dt) * cfg.dt,
                                              rel=1e-12)
    svc.close()
    j.close()


def test_without_a_journal_every_request_is_computed(hopf_fmu, fake_plant):
    svc = EvaluationService(example_cfg(hopf_fmu), hopf_fmu)
    req = EvalRequest(-0.5, 0.4, 0.0, 6.0)
    svc.evaluate([req, req])
    assert fake_plant == [req, req] and svc.cost.evaluations == 2 and svc.cost.replayed == 0
    assert svc.cost.sim_time == pytest.approx(2 * 1.5)
    svc.close()


def test_the_services_wall_time_is_the_time_its_calls_took(hopf_fmu, monkeypatch):
    """cost.wall_time is the service's own clock over its calls (not the results' stated wall times):
    a plant that takes 50 ms per evaluation, three calls of two requests, about 0.3 s."""
    import time

    def slow(self, req):
        time.sleep(0.05)
        return fake_result(req)  # states wall_time 0.01: not what the service reports

    monkeypatch.setattr(evaluation.Evaluator, "evaluate", slow)
    svc = EvaluationService(example_cfg(hopf_fmu), hopf_fmu)
    try:
        t0 = time.perf_counter()
        for p in (-0.5, -0.4, -0.3):
            svc.evaluate([EvalRequest(p, 0.4, 0.0, 6.0), EvalRequest(p, 0.5, 0.0, 6.0)])
        elapsed = time.perf_counter() - t0
    finally:
        svc.close()
    assert 0.3 <= svc.cost.wall_time <= elapsed


def test_a_fixed_parameter_has_an_anchor_per_parameter_value(hopf_fmu, tmp_path, fake_plant):
    """For a fixed (not tunable) parameter each value needs its own anchor run: counted per value."""
    import tomllib

    doc = tomllib.loads((EXAMPLE / "hopf_oscillator.rig.toml").read_text())
    doc["fmu"]["path"] = str(hopf_fmu)
    doc["signals"]["parameter"] = "beta"
    doc["parameter"]["range"] = [1.0, 3.0]
    doc["openloop"].update(start=2.0, down_to=1.5, up_to=2.5)
    doc["continuation"]["start"] = 2.0
    cfg = RigConfig.from_dict(doc)
    svc = EvaluationService(cfg, hopf_fmu)
    assert not svc.rig.tunable
    a = Anchor(2.0, 0.4, 0.0, 6.0, 5.0)
    svc.evaluate([EvalRequest(2.0, 0.4, 0.0, 6.0, anchor=a), EvalRequest(2.1, 0.4, 0.0, 6.0, anchor=a),
                  EvalRequest(2.1, 0.3, 0.0, 6.0, anchor=a)])
    own = 3.0 + 3.1 + 3.1
    assert svc.cost.sim_time == pytest.approx(own + 2 * steps_for(5.0, cfg.dt) * cfg.dt, rel=1e-12)
    svc.close()


def test_chains_run_in_order_on_the_local_instance_and_their_costs_are_added(hopf_fmu, fake_plant):
    svc = EvaluationService(example_cfg(hopf_fmu), hopf_fmu)
    before = svc.cost.copy()

    def chain(runner, p, n):
        assert isinstance(runner, LocalRunner) and runner.rig is svc.rig and runner.cfg is svc.cfg
        out = runner.evaluate([EvalRequest(p, 0.2 * k, 0.0, 6.0, kick=k == 0) for k in range(n)])
        assert runner.cost.evaluations == n and runner.cost.wall_time >= 0.0
        return [r.A1 for r in out]

    got = svc.run_chains(chain, [(-0.5, 2), (-0.4, 3)])
    assert got == [pytest.approx([-0.5, -0.4]), pytest.approx([-0.4, -0.3, -0.2])]
    assert [r.parameter for r in fake_plant] == [-0.5, -0.5, -0.4, -0.4, -0.4]
    d = svc.cost - before
    assert (d.evaluations, d.restarts, d.replayed) == (5, 2, 0)
    assert d.sim_time == pytest.approx(2 * 1.5 + 3 * 1.4, rel=1e-12)
    assert svc.run_chains(chain, []) == []
    svc.close()


def test_parallel_evaluation_is_refused_for_an_fmu_without_state_snapshots(tmp_path):
    from conftest import build_hopf

    fmu = build_hopf(tmp_path / "nostate", with_state=False)
    with pytest.raises(RuntimeError, match=r"parallel evaluation needs an FMU with state snapshots"):
        EvaluationService(example_cfg(fmu), fmu, workers=2)
    svc = EvaluationService(example_cfg(fmu), fmu, workers=1)  # serially it runs
    assert not svc.rig.supports_snapshots
    svc.close()
    # nor are workers started (warmed) for it in advance: the refusal comes before any pool exists
    service.close_pools()
    service.start_workers(example_cfg(fmu), fmu, 2)
    assert service._POOLS == {} and service._WARMED == set()


# ---- the FMU boundary --------------------------------------------------------------------------
def hopf_rhs(mu, w0=2 * math.pi, beta=2.0, gamma=1.0, kappa=15.0, u=0.0):
    def f(t, y):
        x, v = y
        E = x * x + (v / w0) ** 2
        return [v, -w0**2 * x - kappa * x**3 + (mu + beta * E - gamma * E * E) * v + u]
    return f


def test_the_example_plant_steps_its_equation_from_the_start_values_set(hopf_fmu):
    with PlantFMU(hopf_fmu) as p:
        assert set(p.variables) >= {"x", "v", "u", "mu"} and p.vr("x") == p.variables["x"].valueReference
        assert p.capabilities.can_get_set_state and p.capabilities.can_serialize_state
        p.instantiate({"mu": -0.3, "x": 0.4, "v": -0.5})
        assert (p.get("x"), p.get("v"), p.get("mu"), p.time) == (0.4, -0.5, -0.3, 0.0)
        p.set({"u": 0.7})
        for _ in range(25):
            p.do_step(0.02)
        assert p.time == pytest.approx(0.5, abs=1e-12)
        ref = solve_ivp(hopf_rhs(-0.3, u=0.7), (0, 0.5), [0.4, -0.5], rtol=1e-11, atol=1e-12).y[:, -1]
        x, v = p.get_reals([p.vr("x"), p.vr("v")])
        assert (x, v) == pytest.approx(tuple(ref), abs=1e-8)
        p.set_reals([p.vr("u")], [0.0])
        assert p.get("u") == 0.0


def test_a_state_restores_bit_exactly_with_its_time_also_through_bytes(hopf_fmu):
    p = PlantFMU(hopf_fmu)
    p.instantiate({"mu": -0.5, "x": 1.0})
    p.set({"u": 0.0})
    for _ in range(10):
        p.do_step(0.01)
    s = p.get_state()
    assert s[1] == p.time
    t_s = p.time
    for _ in range(10):
        p.do_step(0.01)
    after = (p.get("x"), p.get("v"), p.time)
    data = p.serialize_state(s)
    assert isinstance(data, bytes) and data
    p.set_state(s)
    assert p.time == t_s
    for _ in range(10):
        p.do_step(0.01)
    assert (p.get("x"), p.get("v"), p.time) == after
    s2 = p.deserialize_state(data, t_s)
    assert s2[1] == t_s and isinstance(s2[1], float)
    p.set_state(s2)
    for _ in range(10):
        p.do_step(0.01)
    assert (p.get("x"), p.get("v")) == after[:2]
    p.free_state(s)
    p.close()
    p.close()  # closing twice is harmless


def test_an_fmu_without_snapshots_says_so_by_name(tmp_path):
    from conftest import build_hopf

    fmu = build_hopf(tmp_path / "nostate", with_state=False)
    p = PlantFMU(fmu)
    assert not p.capabilities.can_get_set_state and not p.capabilities.can_serialize_state
    p.instantiate({"mu": -0.5})
    with pytest.raises(RuntimeError, match=r"HopfOscillator.fmu does not declare canGetAndSetFMUstate"):
        p.get_state()
    p.close()


def test_an_error_the_plant_logs_becomes_an_fmu_step_error_with_its_log(hopf_fmu):
    p = PlantFMU(hopf_fmu, instance_name="bad")
    assert p.instance_name.startswith("bad#")
    with pytest.raises(FMUStepError, match="initialisation reported an error") as e:
        p.instantiate({"h": 0.0})  # the example refuses a step size of 0 in its initialisation
    assert any("h=0.0" in line for line in e.value.log) and "FMU log:" in str(e.value)
    with pytest.raises(FMUStepError, match=r"doStep failed at t=0 s") as e:
        p.do_step(0.01)
    assert p.time == 0.0  # a failed step does not advance the clock
    p.instantiate({"mu": -0.5})  # the log starts afresh with a new instance
    assert not any("h=0.0" in line for line in p.log)
    p.do_step(0.01)
    assert p.time == 0.01
    p.close()
    q = PlantFMU(hopf_fmu, instance_name="bad")
    assert q.instance_name != p.instance_name  # every instance gets its own name (its own log)


def test_extraction_is_keyed_by_content_and_done_once(hopf_fmu, tmp_path, monkeypatch):
    import hashlib

    digest = hashlib.sha256(hopf_fmu.read_bytes()).hexdigest()[:16]
    target = extract_cached(hopf_fmu, tmp_path / "cache")
    assert target == tmp_path / "cache" / f"HopfOscillator-{digest}"
    assert (target / "modelDescription.xml").is_file()
    marker = target / "marker"
    marker.write_text("kept")
    assert extract_cached(str(hopf_fmu), tmp_path / "cache") == target and marker.read_text() == "kept"
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [target.name]  # no temporary folder left
    monkeypatch.setenv("SHIMMY_FMU_CACHE", str(tmp_path / "env"))
    assert extract_cached(hopf_fmu) == tmp_path / "env" / f"HopfOscillator-{digest}"
    p = PlantFMU(hopf_fmu)
    assert p.unzip_dir == tmp_path / "env" / f"HopfOscillator-{digest}"
    p2 = PlantFMU(hopf_fmu, unzip_dir=str(target))
    assert p2.unzip_dir == target


# ---- workers and the command line's study --------------------------------------------------------
def test_a_pool_of_workers_gives_the_results_of_the_serial_service(hopf_fmu, tmp_path):
    """An EvalRequest fully determines its EvalResult (evaluation.py): in a worker as here. The
    workers run the FMU the service was given (as by --fmu), not the rig file's, which names none here."""
    cfg = example_cfg(tmp_path / "not-here.fmu")
    reqs = [EvalRequest(-0.5, 0.5, 0.0, 6.3, kick=True, gate=(4, 1e-5, 1e-4, 2.0)),
            EvalRequest(-0.45, 0.4, 0.0, 6.3, gate=(4, 1e-5, 1e-4, 1.5))]
    serial = EvaluationService(cfg, hopf_fmu)
    want = [r.to_dict() for r in serial.evaluate(reqs)]
    serial.close()
    j = Journal(tmp_path / "journal.jsonl")
    par = EvaluationService(cfg, hopf_fmu, j, workers=2)
    got = par.evaluate(reqs)
    for w, g in zip(want, got):
        w.pop("wall_time")
        g = g.to_dict()
        g.pop("wall_time")
        # sim_time is a sum of step lengths, rounded differently after earlier runs of the instance
        assert g.pop("sim_time") == pytest.approx(w.pop("sim_time"), rel=1e-12)
        assert repr(g) == repr(w)  # (repr: NaN fields compare unequal)
    assert par.cost.evaluations == 2
    assert sorted(e["key"] for e in j.entries) == sorted(r.key() for r in reqs)  # journaled as they arrive
    par.close()
    j.close()


def test_with_a_pool_each_result_is_journaled_when_it_arrives_not_when_the_batch_ends(hopf_fmu, tmp_path):
    """A batch of a short and a long evaluation on two workers: the short one's journal line is
    written while the long one still runs (a kill then loses only unfinished work)."""
    import time

    cfg = example_cfg(hopf_fmu)
    short = EvalRequest(-0.5, 0.5, 0.0, 6.3, gate=(4, 1e-5, 1e-4, 0.5))
    long = EvalRequest(-0.45, 0.4, 0.0, 6.3, gate=(4, 1e-12, 1e-12, 300.0))  # never settles: 300 s simulated
    j = Journal(tmp_path / "journal.jsonl")
    par = EvaluationService(cfg, hopf_fmu, j, workers=2)
    par.evaluate([EvalRequest(-0.4, 0.5, 0.0, 6.3, gate=(4, 1e-5, 1e-4, 0.2))] * 2)  # workers started
    arrived = {}
    par.on_result = lambda req, r: arrived.setdefault(req.key(), (time.perf_counter(), len(j.entries)))
    try:
        par.evaluate([long, short])
        t_end = time.perf_counter()
    finally:
        par.close()
        j.close()
    (t_short, lines_short), (t_long, _) = arrived[short.key()], arrived[long.key()]
    assert lines_short == 3  # the warm-up's two lines and its own, before the long one's
    assert t_long - t_short > 0.3 and t_end >= t_long


def test_reproduce_hands_its_options_to_the_study_and_maps_errors_to_exit_codes(monkeypatch, capsys):
    import cbc_master.study
    from cbc_master import cli
    from cbc_master.journal import JournalError
    from cbc_master.rig import RigError
    from cbc_master.run import TraceFailed

    seen = {}

    def fake(rig, out, **kw):
        seen.update(kw, rig=rig, out=out)
        return {"wall_time": 12.3}

    monkeypatch.setattr(cbc_master.study, "reproduce", fake)
    code = cli.main(["reproduce", "--rig", "r.toml", "--out", "o", "--quick", "--resume", "--workers", "3"])
    out, err = capsys.readouterr()
    assert code == 0 and out == "study done in 12 s; report: o/report.md\n" and err == ""
    assert callable(seen.pop("progress"))  # the live display's callback (cbc_master.live_progress)
    assert seen == dict(rig="r.toml", out="o", quick=True, resume=True, overwrite=False, workers=3)
    cli.main(["reproduce", "--overwrite"])
    capsys.readouterr()
    assert (seen["overwrite"], seen["resume"], seen["quick"], seen["workers"], seen["out"]) == \
        (True, False, False, 2, "results")
    for exc, code in ((RigError(["bad key"]), 2), (TraceFailed("nothing"), 3), (FMUStepError("doStep", []), 3),
                      (JournalError("in use"), 4)):
        def boom(rig, out, exc=exc, **kw):
            raise exc

        monkeypatch.setattr(cbc_master.study, "reproduce", boom)
        assert cli.main(["reproduce"]) == code
        out, err = capsys.readouterr()
        assert out == "" and err == f"error: {exc}\n"


def test_integer_and_boolean_variables_are_set_and_read_as_such(tyre_fmu):
    with PlantFMU(tyre_fmu) as p:
        p.instantiate({"n_patch": 40.0, "split_rear": 0, "damping_option": 1.0})
        n, split, option = p.get("n_patch"), p.get("split_rear"), p.get("damping_option")
        assert (n, option) == (40, 1) and isinstance(n, int) and not split
        assert p.get("full_sliding") in (0, 1, False, True)
    assert p.variables["n_patch"].type == "Integer" and p.variables["split_rear"].type == "Boolean"


# ---- a run's folder: what it refuses before any work -------------------------------------------
def test_a_run_refuses_contradictory_options_a_file_as_folder_and_a_journal_without_meta(hopf_fmu, tmp_path):
    import json

    from cbc_master.rig import RigError
    from cbc_master.run import run_trace

    cfg = example_cfg(hopf_fmu)
    quiet = lambda m: None  # noqa: E731
    with pytest.raises(RigError) as e:
        run_trace(cfg, hopf_fmu, tmp_path / "a", resume=True, overwrite=True, progress=quiet)
    assert e.value.problems == ["--resume and --overwrite exclude each other"] and not (tmp_path / "a").exists()
    (tmp_path / "f").write_text("x")
    with pytest.raises(RigError) as e:
        run_trace(cfg, hopf_fmu, tmp_path / "f", progress=quiet)
    assert e.value.problems == [f"--out {tmp_path / 'f'}: is a file, expected a folder"]
    out = tmp_path / "nometa"
    out.mkdir()
    (out / "journal.jsonl").write_text(json.dumps({"kind": "eval", "key": "k", "result": {}}) + "\n")
    from cbc_master.journal import Journal, JournalError

    with pytest.raises(JournalError) as e:  # (a format-1 line carries no fingerprint to check it by)
        run_trace(cfg, hopf_fmu, out, resume=True, progress=quiet)
    assert str(e.value) == (f"--resume into {out}: the journal has no intact meta line and 1 of its entries carry "
                            "no fingerprint (format 1, written before checksums), so what it holds cannot be checked "
                            "against this rig file and FMU: start anew with --overwrite, or resume with the master "
                            "version that wrote it")

    Journal(out / "journal.jsonl", "resume").close()  # the refusal released the folder


def test_resume_names_a_different_plant_corrector_and_rig_of_an_older_journal(hopf_fmu, tmp_path):
    import json

    from cbc_master.rig import RigError
    from cbc_master.run import fmu_fingerprint, run_trace

    cfg = example_cfg(hopf_fmu)
    out = tmp_path / "old"
    out.mkdir()
    old_fmu = {"guid": "{not-this-one}", "sha256": "0" * 64}
    meta = {"kind": "meta", "rig": "an older rig", "fmu": old_fmu, "corrector": "seed-surrogate"}  # no rig_settings
    work = {"kind": "eval", "key": "k", "result": {}}  # (a journal of nothing but its meta line is started anew)
    (out / "journal.jsonl").write_text(json.dumps(meta) + "\n" + json.dumps(work) + "\n")
    with pytest.raises(RigError) as e:
        run_trace(cfg, hopf_fmu, out, resume=True, progress=lambda m: None)
    now = fmu_fingerprint(hopf_fmu)
    assert e.value.problems == [
        f"--resume into {out}: the journal was made with other settings; resume with the same ones, or start anew "
        "with --overwrite",
        f"rig settings (by content): journal 'an older rig', now {cfg.fingerprint()!r}",
        f"plant FMU (GUID and file hash): journal {old_fmu!r}, now {now!r}",
        "corrector: journal 'seed-surrogate', now 'bracket'"]
    import hashlib

    assert now == {"sha256": hashlib.sha256(hopf_fmu.read_bytes()).hexdigest(), "guid": PlantFMU(hopf_fmu).md.guid}


# ---- records and journal: edges of the certificate and of the files (later survivors) -----------
# (kept here rather than in test_mutants_records.py: editing that file would make mutmut re-test every
# mutant its tests reach)
from cbc_master.records import departure, interpolate_result, write_branch  # noqa: E402


def held(A_hold, amps, T=0.5, lengths=True, omega=None):
    n = len(amps)
    return EvalResult(True, A_hold, 0.0, 2 * math.pi / T if omega is None else omega, A_hold, 0.0, 0.0, 0.0, 0.0,
                      0.0, 0.0, {}, 1.0, 0.0, 10, release_amplitudes=list(amps), release_times=[k * T for k in range(n)],
                      release_lengths=[T] * n if lengths else [], release_start=0.0)


def test_departure_edges_at_the_noise_floor_and_the_linear_limit():
    # dyadic values, so that the edges are met exactly: orbit 4, noise 0.125 -> floor 0.375
    A, noise, floor = 4.0, 0.125, 0.375
    d = departure(held(A + floor, [A + 1.0]), A, noise)
    assert d.verdict == "within noise" and d.d0 == floor and d.periods == 0          # |d0| <= floor
    # a released period exactly at the floor is back within the noise
    d = departure(held(A + 0.5, [A + 0.375, A + 0.25]), A, noise)
    assert (d.verdict, d.periods, d.d0) == ("towards", 2, 0.5) and math.isnan(d.rate_err)
    assert d.rate == pytest.approx(math.log(floor / 0.5) / 0.25, rel=1e-12)
    d = departure(held(A + 0.5, [A + 0.25, A + 0.375]), A, noise)
    assert d.verdict == "towards" and d.periods == 2 and d.d0 == 0.5
    d = departure(held(A + 0.5, [A + 0.25, A + 0.5]), A, noise)                   # off the floor again
    assert (d.verdict, d.periods, d.d0) == ("within noise", 2, 0.5) and math.isnan(d.rate_err)
    # decayed exactly onto the floor after one period off it: towards
    d = departure(held(A + 0.75, [A + 0.5, A + 0.375]), A, noise)
    assert d.verdict == "towards" and d.periods == 1
    # exactly at the linear limit (1.5 |d0| here) is still fitted, beyond it is not
    d = departure(held(A + 0.625, [A + 0.9375]), A, noise)
    assert d.periods == 1 and math.isfinite(d.rate_err)
    d = departure(held(A + 0.625, [A + 0.9375 + 2**-10]), A, noise)
    assert d.periods == 1 and math.isnan(d.rate_err) and d.verdict == "away"


def test_a_departure_is_decided_at_two_standard_errors():
    """Hold d0 and one released period d1 at t1: the fit through both has rate ln(d1/d0)/t1 and
    error sqrt(s0^2 + s1^2)/t1 with s = floor / (3 |d|); here rate / error = 2.41."""
    A, noise, t1 = 4.0, 0.07, 0.25
    floor = 3 * noise
    for d0, d1, verdict in ((0.5, 0.75, "away"), (0.75, 0.5, "towards")):
        got = departure(held(A + d0, [A + d1]), A, noise)
        rate = math.log(d1 / d0) / t1
        err = math.hypot(floor / (3 * d0), floor / (3 * d1)) / t1
        assert 2 < abs(rate) / err < 3
        assert got.verdict == verdict and got.rate == pytest.approx(rate, rel=1e-9)
        assert got.rate_err == pytest.approx(err, rel=1e-9) and got.periods == 1


def test_three_fit_points_drop_the_hold_itself():
    """With the hold and two released periods in the linear regime the hold is dropped (its jump is the
    switch-off transient): the rate is that of the two released periods alone."""
    A, d0, lam, T = 0.5, 0.01, 1.0, 0.5
    d = [1.3 * d0 * math.exp(lam * (k + 0.5) * T) for k in range(2)] + [0.2]  # the third has run away
    got = departure(held(A + d0, [A + x for x in d], T), A, 1e-6)
    assert got.periods == 2 and got.rate == pytest.approx(lam, rel=1e-9)


def test_without_stated_lengths_a_period_is_two_pi_over_omega_and_none_without_a_frequency():
    A, d0 = 0.5, 0.01
    limit = max(0.15 * A, 1.5 * d0)
    for omega in (0.5, 2.0, 8.0):
        got = departure(held(A + d0, [A + 0.2, A + 0.3], lengths=False, omega=omega), A, 1e-6)
        T = 2 * math.pi / omega
        assert got.verdict == "away" and got.rate == pytest.approx(math.log(limit / d0) / (0.5 * T), rel=1e-12)
    got = departure(held(A + d0, [A + 0.2, A + 0.3], lengths=False, omega=0.0), A, 1e-6)
    assert math.isnan(got.rate)


def test_interpolated_control_keeps_both_components():
    a = EvalResult(True, 0.4, 0.0, 6.0, 0.4, 0.0, 0.0, 0.0, 2.0, -1.0, 1.0, {}, 1.0, 0.1, 10)
    b = EvalResult(True, 0.6, 0.0, 6.0, 0.6, 0.0, 0.0, 0.0, -2.0, 3.0, 1.0, {}, 1.0, 0.1, 10)
    m = interpolate_result(a, b, 0.5)
    assert (m.u_psi, m.u_rate) == (0.0, 1.0) and m.u_peak == 1.0 and m.u_rms == pytest.approx(math.sqrt(0.5))


def test_branch_meta_may_hold_numpy_numbers(tmp_path):
    import json

    import numpy as np

    _, j = write_branch([], tmp_path, meta={"x": np.float32(1.5), "n": np.int64(3)})
    assert json.loads(j.read_text())["meta"] == {"x": 1.5, "n": 3.0}


def test_a_journal_line_with_bytes_that_are_not_utf8_is_read_with_replacements(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_bytes(b'{"kind": "point", "note": "\xff"}\n{"kind": "eval", "key": "k", "result": {}}\n')
    j = Journal(path, "resume")
    assert j.entries[0] == {"kind": "point", "note": "\ufffd"} and set(j.evals) == {"k"} and j.problems == []
    j.close()


# ---- the workers' parent watchdog (runs in worker processes: mutmut cannot see the kill -9 tests) ---
class FakeProcess:
    """What service._watch_parent sees of `os`: a parent pid we set, and an _exit that records its
    code and ends the watchdog thread (never the test process)."""

    def __init__(self, ppid: int):
        import threading

        self.ppid, self.codes, self.exited = ppid, [], threading.Event()

    def getppid(self) -> int:
        return self.ppid

    def getpid(self) -> int:
        return os.getpid()

    def _exit(self, code: int) -> None:
        self.codes.append(code)
        self.exited.set()
        raise SystemExit(code)


@pytest.fixture
def watchdog(monkeypatch):
    """Start service._watch_parent(7) against a FakeProcess; afterwards the parent 'dies' so the
    thread ends before the real `os` is back (else it would end the test process)."""
    import threading

    from cbc_master import service

    fake = FakeProcess(7)
    monkeypatch.setattr(service, "os", fake)
    before = {t.ident for t in threading.enumerate()}
    service._watch_parent(7)
    fake.threads = [t for t in threading.enumerate() if t.ident not in before]
    yield fake
    fake.ppid = 1
    for t in fake.threads:
        t.join(5)
    assert not any(t.is_alive() for t in fake.threads)


ignores_the_watchdogs_exit = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")


@ignores_the_watchdogs_exit
def test_a_worker_whose_parent_lives_keeps_running_in_a_daemon_thread(watchdog):
    assert [t.name for t in watchdog.threads] == ["parent-watchdog"]
    assert watchdog.threads[0].daemon  # never holds the worker process open
    assert not watchdog.exited.wait(1.2) and watchdog.codes == []
    assert watchdog.threads[0].is_alive()


@ignores_the_watchdogs_exit
def test_a_worker_whose_parent_changed_exits_within_a_second_with_a_failure_status(watchdog):
    watchdog.ppid = 1  # re-parented: the master died
    assert watchdog.exited.wait(1.5), "the watchdog did not end the worker"
    assert watchdog.codes == [1]


# ---- a kept series (the orbit figures' data; only the whole-paper study reads it otherwise) ----------
def test_a_kept_series_is_the_measured_window_column_by_column(hopf_fmu):
    import numpy as np

    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    service = EvaluationService(cfg, hopf_fmu, None)
    try:
        plain, kept = service.evaluate([EvalRequest(-0.5, 0.6, 0.0, 6.5),
                                        EvalRequest(-0.5, 0.6, 0.0, 6.5, keep_series=True)])
    finally:
        service.close()
    assert plain.settled and kept.settled and plain.series is None
    S = {k: np.array(v) for k, v in kept.series.items()}
    assert list(S) == ["t", "angle", "rate", "control", "target", "plant_torque"]  # no [signals] record
    t = S["t"]
    assert np.allclose(np.diff(t), cfg.dt, rtol=1e-6)  # every communication step of the window
    # the window is the measurement's: `periods` of them at the measured frequency
    assert t[-1] - t[0] == pytest.approx(cfg.measure.window * 2 * math.pi / kept.omega, rel=0.05)
    assert S["angle"].max() == pytest.approx(kept.peak, rel=1e-3)
    # rate is the angle's derivative
    amp = 0.6 * kept.omega
    assert np.max(np.abs(np.gradient(S["angle"], t) - S["rate"])[2:-2]) < 1e-3 * amp
    # the target and the control are control.py's phase-locked PD law at the measured state, written
    # in polar form (its module docstring): target A0 + A1 (x - A0) / R, u = kp (target - x) + kd v (A1 / R - 1),
    # R the polar radius about (A0, 0) at the measured frequency (the hold's fixed point)
    x, v = S["angle"], S["rate"]
    R = np.hypot(x - kept.A0, v / kept.omega)
    assert np.max(np.abs(S["target"] - (kept.A0 + 0.6 * (x - kept.A0) / R))) < 1e-4 * 0.6
    law = cfg.kp * (S["target"] - x) + cfg.kd * v * (0.6 / R - 1.0)
    assert np.max(np.abs(law - S["control"])) < 1e-4 * np.max(np.abs(S["control"]))
    assert math.sqrt(float(np.mean(S["control"] ** 2))) == pytest.approx(kept.u_rms, rel=0.01)
    assert np.isnan(S["plant_torque"]).all()  # the example rig declares no plant torque


# ---- what runs the evaluations, refused by name before any evaluation ------------------------------
def test_evaluation_setups_that_cannot_be_had_are_named_option_errors(hopf_fmu, tmp_path, monkeypatch, capsys):
    """No Dask for --scheduler, an address with no scheduler, a pool for an FMU without state snapshots:
    each a ServiceSetupError naming the option and what to do, exit 2 from the CLI (was: a traceback)."""
    import sys

    from cbc_master import cli
    from cbc_master.service import ServiceSetupError
    from conftest import build_hopf
    from test_cbc_master import small_rig

    cfg = RigConfig.from_toml(EXAMPLE / "hopf_oscillator.rig.toml")
    with pytest.raises(ServiceSetupError, match=r"--scheduler not-an-address: no Dask scheduler there \(.*\); "
                                                r"start one \(dask scheduler\) and give its address"):
        EvaluationService(cfg, hopf_fmu, None, scheduler="not-an-address")
    rig = small_rig(tmp_path, hopf_fmu)
    assert cli.main(["trace", "--rig", str(rig), "--out", str(tmp_path / "a"), "--scheduler", "not-an-address"]) == 2
    assert capsys.readouterr().err.startswith("error: --scheduler not-an-address: no Dask scheduler there")
    plain = build_hopf(tmp_path / "plain", with_state=False)
    assert cli.main(["trace", "--rig", str(rig), "--fmu", str(plain), "--out", str(tmp_path / "b"),
                     "--workers", "2"]) == 2
    assert "parallel evaluation needs an FMU with state snapshots" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # as if the cluster extra were not installed
    with pytest.raises(ServiceSetupError, match=r"pip install 'shimmy-cbc\[cluster\]'"):
        EvaluationService(cfg, hopf_fmu, None, scheduler="tcp://127.0.0.1:8786")


def test_a_failed_initialisation_call_is_named_with_the_fmus_own_words(hopf_fmu, monkeypatch):
    """PlantFMU.instantiate: an FMU that refuses setupExperiment (or the initialisation mode calls)
    gives an FMUStepError naming that call and the status, not fmpy's bare exception (seed 11: the
    call's name in the message was not checked)."""
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    for call in ("setupExperiment", "enterInitializationMode", "exitInitializationMode"):
        def refuse(self, *args, _call=call):
            raise FMICallException(f"fmi2{_call[0].upper()}{_call[1:]}", 3)

        with monkeypatch.context() as m:
            m.setattr(FMU2Slave, call, refuse)
            plant = PlantFMU(hopf_fmu)
            with pytest.raises(FMUStepError, match=rf"^{call} failed at t=0 s: fmi2\w+ failed with status 3 "
                                                   r"\(error\)\.$"):
                plant.instantiate()
            plant.close()
