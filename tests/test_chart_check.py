"""benchmarks/chart_check.py on small synthetic chart files (linear checks only; the fold bracket faked).

The real fold bracket costs about 30 s a slice and is run by the script itself, not here.
"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from tyre_caster import TyreParameters
from tyre_caster.linear import critical_speeds

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("chart_check", ROOT / "benchmarks" / "chart_check.py")
cc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cc)


def _linear(l: float):
    return next(c for c in critical_speeds(TyreParameters(l=l)) if c.loses_stability)


@pytest.fixture(scope="module")
def lin075():
    return _linear(0.075)


def _write(tmp_path, slices, **extra) -> Path:
    doc = {"parameter": "V", "second_parameter": "l", "slices": slices, "status": "complete", **extra}
    p = tmp_path / "chart.json"
    p.write_text(json.dumps(doc))
    return p


def test_default_slice_whose_hopf_is_the_linear_value_passes(tmp_path, lin075, capsys):
    path = _write(tmp_path, [{"value": 0.075, "hopf": {"parameter": lin075.V_cr, "omega": lin075.omega},
                              "fold": {"parameter": 1.1626, "A1": 0.667}, "start": True, "error": None}])
    assert cc.main([str(path), "--no-fold"]) == 0
    out = capsys.readouterr().out
    assert "| hopf (linear critical speed) | 0.075 |" in out and "PASS" in out and "FAIL" not in out
    assert f"{lin075.V_cr:.6f}" in out and "1 of 1 checks passed" in out


def test_hopf_off_by_more_than_the_criterion_or_missing_fails(tmp_path, lin075, capsys):
    path = _write(tmp_path, [
        {"value": 0.075, "hopf": {"parameter": lin075.V_cr * 1.0009, "omega": lin075.omega}, "fold": None,
         "start": True},
        {"value": 0.07, "hopf": None, "fold": None, "start": False},
        {"value": 0.08, "hopf": {"parameter": _linear(0.08).V_cr * 1.0012, "omega": 25.0}, "fold": None}])
    assert cc.main([str(path), "--no-fold"]) == 1
    rows = cc.check(json.loads(path.read_text()), fold=False)
    assert [(r["value"], r["ok"]) for r in rows] == [(0.07, False), (0.075, True), (0.08, False)]
    assert rows[0]["note"] == "chart has no Hopf point" and rows[2]["rel"] == pytest.approx(0.0012, rel=1e-9)
    assert "1 of 3 checks passed; 2 FAILED" in capsys.readouterr().out
    assert cc.main([str(path), "--no-fold", "--hopf-tol", "0.002"]) == 1  # the missing one still fails


def test_fold_rows_use_the_bracket_midpoint_on_the_start_and_end_slices(tmp_path, lin075, monkeypatch):
    """fold_bracket is faked (its cost is the script's, not the test's): the jobs it gets and the rows."""
    jobs = []

    def fake(job):
        jobs.append(job)
        name, value, V_fold, rel = job
        mid = {0.06: 1.0, 0.075: 1.1626 / 1.002, 0.09: 1.3}[value]
        return {"alive": mid + 2e-4, "gone": mid - 2e-4, "runs": 9, "wall": 0.0, "spread": 1e-3}

    monkeypatch.setattr(cc, "_bracket", fake)
    hopf = {"parameter": lin075.V_cr, "omega": lin075.omega}
    slices = [{"value": v, "hopf": hopf, "fold": {"parameter": f, "A1": 0.6}, "start": v == 0.075}
              for v, f in ((0.06, 1.0), (0.07, 1.1), (0.075, 1.1626), (0.09, 1.3))]
    slices[0]["fold"] = None
    doc = cc.load_chart(_write(tmp_path, slices))
    rows = [r for r in cc.check(doc) if r["check"] == "fold"]
    assert [r["value"] for r in rows] == [0.06, 0.075, 0.09]          # start slice and both ends, not 0.07
    assert [j[1:] for j in jobs] == [(0.075, 1.1626, 5e-4), (0.09, 1.3, 5e-4)]
    assert rows[0]["ok"] is False and "chart has no fold" in rows[0]["note"]
    assert rows[1]["rel"] == pytest.approx(0.002, rel=1e-9) and rows[1]["ok"] is True
    assert "start slice" in rows[1]["note"]
    assert rows[2]["rel"] == pytest.approx(0.0, abs=1e-12) and rows[2]["ok"] is True
    jobs.clear()
    rows = [r for r in cc.check(doc, chosen=[0.09], fold_tol=1e-3) if r["check"] == "fold"]
    assert [r["value"] for r in rows] == [0.09] and len(jobs) == 1


def test_a_bracket_whose_open_loop_motion_is_not_periodic_is_not_compared(tmp_path, lin075, monkeypatch, capsys):
    """Where the belt carries a modulated motion down to the bracket (the cycle lost its stability above the
    fold), the bracket is not the fold of cycles: the row says so, neither PASS nor FAIL, and the exit status
    counts only real failures."""
    spread = {0.075: 0.5e-2, 0.09: 6.5e-2}
    monkeypatch.setattr(cc, "_bracket", lambda job: {"alive": job[2] + 2e-4, "gone": job[2] - 2e-4, "runs": 9,
                                                     "wall": 0.0, "spread": spread[job[1]]})
    hopf = {"parameter": lin075.V_cr, "omega": lin075.omega}
    slices = [{"value": v, "hopf": hopf if v == 0.075 else {"parameter": _linear(v).V_cr, "omega": 1.0},
               "fold": {"parameter": f, "A1": 0.6}, "start": v == 0.075} for v, f in ((0.075, 1.1626), (0.09, 1.54))]
    path = _write(tmp_path, slices)
    rows = {r["value"]: r for r in cc.check(cc.load_chart(path)) if r["check"] == "fold"}
    assert rows[0.075]["ok"] is True and rows[0.09]["ok"] is None and "not a periodic orbit" in rows[0.09]["note"]
    assert cc.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "NOT COMPARABLE" in out and "3 of 4 checks passed; 1 not comparable" in out
    spread[0.075] = float("nan")  # no periodic motion seen at all: not comparable either
    assert [r["ok"] for r in cc.check(cc.load_chart(path)) if r["check"] == "fold"] == [None, None]
    monkeypatch.setattr(cc, "_bracket", lambda job: {"alive": job[2] + 2e-4, "gone": job[2] - 2e-4, "runs": 9,
                                                     "wall": 0.0, "spread": float("nan"), "lasted": False})
    rows = [r for r in cc.check(cc.load_chart(path)) if r["check"] == "fold"]  # decayed: compared, and said
    assert [r["ok"] for r in rows] == [True, True] and all("trial is too short" in r["note"] for r in rows)


def test_the_attractor_spread_tells_a_periodic_orbit_from_a_modulated_motion():
    """On the plant itself (short runs): the stable cycle well above the fold at l = 0.06 is periodic (spread
    well below the criterion); 9 % below that speed, above the open-loop bracket, the motion is modulated."""
    p = TyreParameters(l=0.06)
    top = cc._top_cycle(p, 1.05)
    periodic, lasted = cc.attractor_spread(p, 1.05, top.state, T=15.0, peaks=20)
    assert lasted and periodic < 0.1 * cc.PERIODIC
    modulated, lasted = cc.attractor_spread(p, 0.95, top.state, T=30.0, peaks=40)
    assert lasted and modulated > cc.PERIODIC


@pytest.mark.parametrize("doc, needle", [
    ({"parameter": "V", "second_parameter": "l", "slices": []}, "no list of slices"),
    ({"parameter": "eps", "second_parameter": "l", "slices": [{"value": 1}]}, "parameter 'eps'"),
    ({"parameter": "V", "second_parameter": "ll", "slices": [{"value": 1}]}, "second_parameter 'll'"),
    ({"parameter": "V", "second_parameter": "a", "slices": [{"value": -1.0}]}, "parameter a=-1.0 out of range")])
def test_bad_chart_files_are_refused_with_the_reason(doc, needle, tmp_path, capsys):
    p = tmp_path / "chart.json"
    p.write_text(json.dumps(doc))
    assert cc.main([str(p), "--no-fold"]) == 2
    assert needle in capsys.readouterr().err
    assert cc.main([str(tmp_path / "missing.json")]) == 2
    assert "cannot read the chart file" in capsys.readouterr().err


def test_unknown_fold_slice_is_refused_before_any_work(tmp_path, lin075, capsys, monkeypatch):
    monkeypatch.setattr(cc, "linear_V", lambda *a: pytest.fail("work started before the check"))
    path = _write(tmp_path, [{"value": 0.075, "hopf": None, "fold": None, "start": True}])
    assert cc.main([str(path), "--fold-slices", "0.08"]) == 2
    assert "--fold-slices 0.08" in capsys.readouterr().err
