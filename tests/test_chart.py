"""The two-parameter chart (cbc-master chart) on a known-answer plant: the plain-C oscillator over its damping
coefficient b, whose fold of cycles is known by shooting for every b (tests/c_oscillator_reference.py) and whose
Hopf point is eps = 0 for every b (the linearisation). The master finds both from measurements only: the Hopf
point from small released oscillations, the fold tracked from slice to slice."""
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import c_oscillator_reference as ref
import numpy as np
import pytest

from cbc_master.chart import Fold, chart, fold_of, predict, SliceResult
from cbc_master.records import PointRecord
from cbc_master.rig import RigError

from conftest import C_EXAMPLE, ROOT

RIG_TEXT = (C_EXAMPLE / "c_oscillator.rig.toml").read_text()


def _rig(tmp: Path, fmu: Path, extra: str = "", **replace: str) -> Path:
    text = RIG_TEXT.replace('path = "COscillator.fmu"', f'path = "{fmu}"')
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    p = tmp / "rig.toml"
    p.write_text(text + extra)
    return p


def _without_wall_times(x):
    if isinstance(x, dict):
        return {k: _without_wall_times(v) for k, v in x.items() if k not in ("wall_time",)}
    if isinstance(x, list):
        return [_without_wall_times(v) for v in x]
    return x


@pytest.fixture(scope="module")
def charted(c_oscillator_fmus, tmp_path_factory):
    """The quick chart of the shipped rig file (3 slices of b), serially: (chart.json, output folder)."""
    tmp = tmp_path_factory.mktemp("chart1")
    rig = _rig(tmp, c_oscillator_fmus["tunable"])
    doc = chart(rig, tmp / "out", quick=True, workers=1, progress=lambda m: None)
    return doc, tmp / "out", rig


def test_fold_curve_matches_shooting(charted):
    doc, _, _ = charted
    assert doc["status"] == "ok"
    assert [s["value"] for s in doc["slices"]] == [1.25, 1.5, 1.75]
    for s in doc["slices"]:
        eps_fold, A1_fold = ref.fold(b=s["value"])
        assert s["fold"]["parameter"] == pytest.approx(eps_fold, rel=0.005), s["value"]
        assert s["fold"]["A1"] == pytest.approx(A1_fold, rel=0.02), s["value"]


def test_hopf_curve_is_the_linear_one(charted):
    doc, _, _ = charted
    lo, hi = -1.0, 0.3  # the rig file's [parameter] range
    for s in doc["slices"]:
        # the linearisation's Hopf point is eps = 0 at every b: within 0.1 % of the parameter range
        assert abs(s["hopf"]["parameter"] - 0.0) <= 1e-3 * (hi - lo), s["value"]
        assert s["hopf"]["omega"] == pytest.approx(ref.OMEGA0, rel=1e-3)
        lo_b, hi_b = s["hopf"]["bracket"]
        rates = dict(map(tuple, s["hopf"]["rates"]))
        assert rates[lo_b] * rates[hi_b] <= 0  # the bracket holds a sign change of the measured rate


def test_tracked_slices_cost_less_than_the_full_trace(charted):
    doc, _, _ = charted
    start = next(s for s in doc["slices"] if s["start"])
    tracked = [s for s in doc["slices"] if not s["start"]]
    assert all("fold" in s["cost"] for s in tracked) and "trace" in start["cost"]
    assert max(s["cost"]["fold"]["evaluations"] for s in tracked) < 0.5 * start["cost"]["trace"]["evaluations"]


def test_robustness_branches_match_shooting(charted):
    """The unstable branch of every slice, traced from its fold down: A1 within 1 % of the unstable cycle."""
    doc, _, _ = charted
    for s in doc["slices"]:
        b = s["value"]
        branch = s["branch"]
        assert len(branch) >= 5
        assert min(p["A1"] for p in branch) < 0.2 * s["fold"]["A1"]  # down towards the Hopf end
        eps_fold = s["fold"]["parameter"]
        away = [p for p in branch if abs(p["parameter"] - eps_fold) > 0.01 * abs(eps_fold)]  # (shooting's own limit)
        for p in away[:: max(1, len(away) // 3)]:
            A1, _ = ref.cycle(p["parameter"], "unstable", b=b)
            assert p["A1"] == pytest.approx(A1, rel=0.01), (b, p["parameter"])


def test_chart_files(charted):
    doc, out, _ = charted
    on_disk = json.loads((out / "chart.json").read_text())
    assert on_disk["slices"][0]["value"] == 1.25
    rows = (out / "chart.csv").read_text().splitlines()
    assert rows[0].startswith("value,start,hopf_parameter") and len(rows) == 4
    assert (out / "chart.png").stat().st_size > 10_000
    md = (out / "chart.md").read_text()
    assert md.startswith("## Stability chart") and "| 1.5 (full trace) |" in md


def test_same_chart_with_two_workers_and_a_dask_cluster(charted, c_oscillator_fmus, tmp_path):
    """Slices are the unit of parallel work: the chart is the same bit for bit however it ran."""
    distributed = pytest.importorskip("distributed")
    doc, _, rig = charted
    two = chart(rig, tmp_path / "two", quick=True, workers=2, progress=lambda m: None)
    assert _without_wall_times(two["slices"]) == _without_wall_times(doc["slices"])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        dask = chart(rig, tmp_path / "dask", quick=True, scheduler=cluster.scheduler_address,
                     progress=lambda m: None)
    assert _without_wall_times(dask["slices"]) == _without_wall_times(doc["slices"])


def test_killed_chart_resumes_to_the_same_chart(charted, tmp_path):
    doc, _, rig = charted
    out = tmp_path / "killed"
    code = (f"from cbc_master.chart import chart\n"
            f"if __name__ == '__main__':\n"
            f"    chart({str(rig)!r}, {str(out)!r}, quick=True, workers=1, progress=lambda m: None)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, start_new_session=True)
    journal = out / "chart" / "b=1.25" / "journal.jsonl"  # the second slice: the first one is done by then
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= 5:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the chart ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "chart.json").exists()
    resumed = chart(rig, out, quick=True, resume=True, workers=1, progress=lambda m: None)
    assert _without_wall_times(resumed["slices"]) == _without_wall_times(doc["slices"])


def test_a_finished_chart_is_neither_overwritten_nor_resumed_silently(charted):
    """Into a folder that holds a chart's journals, a new chart refuses (exit 4) unless --resume or
    --overwrite: nothing finished is lost."""
    from cbc_master.journal import JournalError

    _, out, rig = charted
    before = (out / "chart.json").read_bytes()
    with pytest.raises(JournalError, match="--resume"):
        chart(rig, out, quick=True, workers=1, progress=lambda m: None)
    assert (out / "chart.json").read_bytes() == before
    said = []
    again = chart(rig, out, quick=True, resume=True, workers=1, progress=said.append)  # all from the journals
    assert _without_wall_times(again["slices"]) == _without_wall_times(json.loads(before)["slices"])


def test_second_parameter_refused_before_work(c_oscillator_fmus, tmp_path):
    rig = _rig(tmp_path, c_oscillator_fmus["tunable"], **{'parameter = "b"': 'parameter = "damping"'})
    with pytest.raises(RigError, match="damping"):
        chart(rig, tmp_path / "out", quick=True, workers=1, progress=lambda m: None)
    assert not (tmp_path / "out" / "chart").exists()


@pytest.mark.parametrize("change, message", [
    ({"values = [1.0, 1.25, 1.5, 1.75]": "values = [1.0, 1.5, 1.25]"}, "must be increasing"),
    ({"start_value = 1.5 ": "start_value = 1.6 "}, "start_value=1.6 must be one of values"),
    ({'parameter = "b" ': 'parameter = "eps" '}, "is the bifurcation parameter"),
    ({'parameter = "b" ': 'parameter = "pos" '}, "causality is 'output', expected parameter"),
    ({"values = [1.0, 1.25, 1.5, 1.75]": "values = [-1.0, 1.0, 1.5]"}, r"\[chart\] values: b=-1"),
])
def test_chart_settings_refused_by_key(c_oscillator_fmus, tmp_path, change, message):
    """Refused before any work: nothing is written (no slice is traced first)."""
    rig = _rig(tmp_path, c_oscillator_fmus["tunable"], **change)
    with pytest.raises(RigError, match=message):
        chart(rig, tmp_path / "out", workers=1, progress=lambda m: None)
    assert not (tmp_path / "out" / "chart").exists()


def _pt(V: float, A: float) -> PointRecord:
    nan = math.nan
    return PointRecord("cbc", "bracket", V, A, A, 0.0, 1.0, nan, "unstable", "", nan, nan, nan, nan, nan, nan, nan,
                       nan, nan, nan, nan, nan, True, 1, 1.0, 1.0)


def test_fold_of_a_smooth_fold_is_the_parabola_vertex():
    # V = 1 + (A - 0.5)^2 sampled off the vertex: the parabola through three points is exact
    pts = [_pt(1 + (A - 0.5) ** 2, A) for A in (0.3, 0.42, 0.56, 0.7)]
    f = fold_of(pts)
    assert f.parameter == pytest.approx(1.0, abs=1e-12) and f.A1 == pytest.approx(0.5, abs=1e-12)


def test_fold_of_a_corner_is_the_lowest_point():
    # a corner: the parabola through the three points would turn outside them; the lowest point stands
    pts = [_pt(V, A) for V, A in ((1.2, 0.60), (1.1, 0.65), (1.0, 0.66), (1.6, 0.67))]
    f = fold_of(pts)
    assert (f.parameter, f.A1) == (1.0, 0.66) or f.parameter <= 1.0


def test_prediction_extrapolates_the_nearest_two_slices():
    def s(q, hopf, fold, A):
        return SliceResult(q, False, hopf={"parameter": hopf, "omega": 5.0},
                           fold={"parameter": fold, "A1": A, "A0": 0.0, "omega": 4.0}, branch=[])
    p = predict([s(1.0, 0.0, -0.3, 0.9), s(1.5, 0.0, -0.7, 1.1)], 2.0)
    assert p.hopf == pytest.approx(0.0) and p.fold.parameter == pytest.approx(-1.1) and p.fold.A1 == pytest.approx(1.3)
    # the branch shape: the fold at 0, the Hopf point at 1
    assert p.parameter_at(p.fold.A1) == pytest.approx(p.fold.parameter)


def test_prediction_takes_the_shape_near_the_fold_from_the_nearest_slice_and_below_from_the_first():
    """A slice's successors need its fold, not its branch traced down after it: the shape below the fold
    is the nearest slice's near the fold (its fold points) and the first slice's further down."""
    def pt(V, A):
        return {"parameter": V, "A1": A}
    # first slice: Hopf 2.0, fold 1.0 at A1 1.0; its branch half way (y = 0.5) already at A1 = 0.8
    first = SliceResult(1.0, True, hopf={"parameter": 2.0, "omega": 5.0},
                        fold={"parameter": 1.0, "A1": 1.0, "A0": 0.0, "omega": 4.0}, shape=[pt(1.5, 0.8), pt(1.9, 0.2)])
    # nearest slice: Hopf 3.0, fold 1.0 at A1 1.0; its fold points say y = 0.1 at A1 = 0.9; a branch traced
    # down after its fold (y = 0.9 at A1 = 0.5) that the prediction must not use
    near = SliceResult(1.5, False, hopf={"parameter": 3.0, "omega": 5.0},
                       fold={"parameter": 1.0, "A1": 1.0, "A0": 0.0, "omega": 4.0},
                       fold_points=[pt(1.2, 0.9)], branch=[pt(1.2, 0.9), pt(2.8, 0.5)])
    p = predict([first, near], 1.5)  # (at the nearest slice's own value: its Hopf point and fold)
    assert p.parameter_at(0.9) == pytest.approx(1.2)  # the nearest slice's fold point: y = 0.1
    assert p.parameter_at(0.8) == pytest.approx(1.0 + 0.5 * 2.0)  # the first slice's shape: y = 0.5
    assert p.parameter_at(0.5) == pytest.approx(1.0 + np.interp(0.5, [0.2, 0.8], [0.9, 0.5]) * 2.0)


def test_a_partial_chart_is_written_and_fails(c_oscillator_fmus, tmp_path):
    """A slice whose fold lies outside the parameter range fails; the chart is written with status partial,
    the command exits 3 naming the slice, and the other slices are kept."""
    rig = _rig(tmp_path, c_oscillator_fmus["tunable"], **{"quick_values = [1.25, 1.5, 1.75]":
                                                              "quick_values = [1.5, 1.75, 2.5]"})
    r = subprocess.run([sys.executable, "-m", "cbc_master.cli", "chart", "--rig", str(rig), "--out",
                        str(tmp_path / "out"), "--quick", "--workers", "1"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 3, r.stderr[-2000:]
    assert "error: 1 of 3 slices failed" in r.stderr and "b=2.5: fold:" in r.stderr
    doc = json.loads((tmp_path / "out" / "chart.json").read_text())
    assert doc["status"] == "partial"
    by_value = {s["value"]: s for s in doc["slices"]}
    assert by_value[2.5]["error"] and by_value[2.5]["hopf"] is not None  # its Hopf point was still measured
    assert by_value[1.75]["error"] is None and by_value[1.75]["fold"]["parameter"] == pytest.approx(
        ref.fold(b=1.75)[0], rel=0.005)


def test_fixed_parameter_build_and_curves_only(c_oscillator_fmus, tmp_path):
    """The build whose bifurcation parameter is fixed (a new instance at each value), given by --fmu, with
    robustness = false: the Hopf and fold curves alone, still against shooting, and no branch traced down."""
    rig = _rig(tmp_path, c_oscillator_fmus["tunable"], extra="robustness = false\n")
    doc = chart(rig, tmp_path / "out", quick=True, workers=1, fmu=c_oscillator_fmus["fixed"], progress=lambda m: None)
    assert doc["status"] == "ok"
    for s in doc["slices"]:
        assert s["fold"]["parameter"] == pytest.approx(ref.fold(b=s["value"])[0], rel=0.005)
        assert abs(s["hopf"]["parameter"]) <= 1.3e-3
        assert "branch" not in s["cost"]  # (its branch: only the fold tracking's own points below the fold)


def test_hopf_bracket_keeps_every_sign_change_measured():
    from cbc_master.chart import _sign_change

    # the widening measured -0.333 (rate < 0) and -0.056 (> 0) in two different rounds: that pair brackets
    rates = [(-0.6, -2.0), (-0.5, -1.0), (-0.333, -0.4), (-0.056, 0.3), (0.2, 0.1), (0.3, -0.2)]
    (a, fa), (b, fb) = _sign_change(rates, -0.3)
    assert (a, b) == (-0.333, -0.056) and fa < 0 < fb
    assert _sign_change([(0.0, 1.0), (1.0, 2.0)], 0.5) is None


def test_a_linear_value_of_zero_is_compared_by_difference(c_oscillator_fmus, tmp_path):
    from cbc_master.chart import chart_document, chart_markdown
    from cbc_master.rig import RigConfig

    cfg = RigConfig.from_toml(C_EXAMPLE / "c_oscillator.rig.toml")
    s = SliceResult(1.5, True, hopf={"parameter": -1e-6, "omega": 5.0},
                    fold={"parameter": -0.67, "A1": 1.13, "A0": 0.0, "omega": 4.8}, linear={"V_cr": 0.0})
    doc = chart_document(cfg, [s], False, 1.0)
    assert doc["slices"][0]["hopf_minus_linear"] == -1e-6 and "hopf_vs_linear" not in doc["slices"][0]
    assert "| -1e-06 |" in chart_markdown(doc, 1.0, "m")


@pytest.mark.parametrize("command, expect", [
    # {values}: one run for all slices, a JSON list in order
    ('import json, sys; print(json.dumps([{"V_cr": 2 * float(x)} for x in sys.argv[1].split(",")]))',
     {1.25: {"V_cr": 2.5}, 1.5: {"V_cr": 3.0}}),
    # a list of the wrong length: every slice says why
    ('print("[{}]")', {1.25: "expected a JSON list of 2 objects (one per value)",
                       1.5: "expected a JSON list of 2 objects (one per value)"})])
def test_the_linear_check_of_every_slice_in_one_run(tmp_path, command, expect):
    from cbc_master.chart import linear_checks
    from cbc_master.rig import RigConfig

    text = (C_EXAMPLE / "c_oscillator.rig.toml").read_text()
    rig = tmp_path / "r.toml"
    rig.write_text(text.replace("[chart]", "[chart]\ncritical_command = " + json.dumps(["{python}", "-c", command,
                                                                                        "{values}"]), 1))
    assert linear_checks(RigConfig.from_toml(rig), [1.25, 1.5]) == expect


def test_the_tyres_linear_check_over_several_values_is_each_values_own():
    """`tyre-caster critical-speed --set l=a,b --json` (the tyre chart's one run for all slices) lists what
    `--set l=a` and `--set l=b` print, in order; two parameters with several values are refused."""
    import contextlib

    from tyre_caster import cli

    def run(*args) -> object:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert cli.main(["critical-speed", "--json", *args]) == 0
        return json.loads(buf.getvalue())

    both = run("--set", "l=0.06,0.09")
    assert [d["set"] for d in both] == [{"l": 0.06}, {"l": 0.09}]
    assert [d["V_cr"] for d in both] == [run("--set", "l=0.06")["V_cr"], run("--set", "l=0.09")["V_cr"]]
    assert cli.main(["critical-speed", "--set", "l=0.06,0.07", "--set", "b_t=1,2"]) == 2
