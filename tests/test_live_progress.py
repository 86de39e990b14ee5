"""The live progress display (cbc_master.live_progress; docs/cli.md, "Progress"): on a terminal the
counters with the log lines above them; anywhere else exactly the timestamped lines of
run.stderr_progress; --quiet and --log. No plant runs: the runs are replaced by fakes that log."""
import io
import re
from pathlib import Path

import pytest
from rich.console import Console

from cbc_master import cli, live_progress, run, service
from cbc_master.live_progress import LiveProgress, is_warning, live_display
from cbc_master.service import Cost

ROOT = Path(__file__).resolve().parents[1]
HOPF_RIG = ROOT / "docs" / "examples" / "hopf_oscillator" / "hopf_oscillator.rig.toml"
STAMP = re.compile(r"\[\d\d:\d\d:\d\d\] ")

LINES = ["parameter mu is tunable: set between steps of one instance",
         "open loop mu=-0.5 (kick): A1=1.1 peak=1.2 omega=1",
         "open loop mu=-0.55: A1=1.0 peak=1.1 omega=1 settled=True",
         "branch start: mu=-0.6 A1=0.5 (unstable)",
         "CBC point mu=-0.61 A1_target=0.45 A1=0.45 unstable (exponent +1 1/s; 3 evaluations, 42 s simulated)",
         "journal: journal.jsonl line 3: bad checksum; skipped, recomputed",
         "wrote branch.csv, branch.json, bifurcation.png"]


def _unstamped(text: str) -> list[str]:
    lines = text.splitlines()
    assert all(STAMP.match(x) for x in lines), lines
    return [STAMP.sub("", x, count=1) for x in lines]


def _old_lines(capsys, lines) -> str:
    for m in lines:
        run.stderr_progress(m)
    return capsys.readouterr().err


def test_not_a_terminal_gives_exactly_the_old_lines(capsys):
    old = _old_lines(capsys, LINES)
    with live_display(None, "trace") as live:
        for m in LINES:
            live.log(m)
    new = capsys.readouterr()
    assert new.out == ""
    assert STAMP.sub("", new.err) == STAMP.sub("", old)  # the same bytes but for the clock
    assert re.fullmatch(r"(\[\d\d:\d\d:\d\d\] [^\n]+\n){%d}" % len(LINES), new.err)
    assert live.cbc_points == 2 and live.open_loop_points == 2  # counted all the same


def test_forced_terminal_shows_the_counters_and_the_lines():
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=120, color_system=None)
    cost = Cost(evaluations=7, sim_time=123.0, replayed=2)
    with live_display(True, "trace", console=con, watch_services=False, bound="at most 120 CBC points") as live:
        live.watch(cost)
        for m in LINES:
            live.log(m)
        cost.evaluations += 5
    text = buf.getvalue()
    for m in LINES:  # each log line, timestamped, above the display
        assert re.search(r"\[\d\d:\d\d:\d\d\] " + re.escape(m), text), m
    assert "CBC 2  open loop 2" in text
    assert "12 (2 answered from the journal)" in text and "simulated 123 s" in text
    assert "unknown (at most 120 CBC points)" in text
    assert "wall 0:00:0" in text


def test_units_and_the_time_left():
    t = [100.0]
    p = LiveProgress("chart", total=4, unit="slices", clock=lambda: t[0])
    assert p.time_left() is None and p.estimate() == "unknown until the first of 4 slices is done"
    t[0] += 10
    p.advance(2)
    assert p.time_left() == pytest.approx(10.0)
    assert p.estimate() == "about 0:00:10 (from 2 of 4 slices)"
    p.update(done=4)
    assert p.time_left() == 0.0
    q = LiveProgress("trace", clock=lambda: t[0])
    assert q.estimate() == "unknown"
    q.update(points=3, open_loop=9, evaluations=40, sim_time=12.5, stage="tracing")
    s = q.snapshot()
    assert (s["cbc_points"], s["open_loop_points"], s["evaluations"], s["sim_time"], s["stage"]) == \
        (3, 9, 40, 12.5, "tracing")


def test_forced_terminal_with_units_draws_a_bar():
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=120, color_system=None)
    with live_display(True, "noise-study", total=3, unit="levels", console=con, watch_services=False,
                      unit_done=cli._level_done) as live:
        live.log("noise level 0.5: {'noise': 1}")
        live.log("noise level 0.5: 12 CBC points, lowest unstable A1 0.1")
        live.log("noise level 1: the trace failed (x); its row says so, the next level runs")
    assert live.done == 2
    assert "2/3 levels" in buf.getvalue() and "(from 2 of 3 levels)" in buf.getvalue()


def test_quiet_keeps_only_the_warnings(capsys):
    with live_display(None, "trace", quiet=True) as live:
        for m in LINES:
            live.log(m)
    assert _unstamped(capsys.readouterr().err) == [m for m in LINES if is_warning(m)] == [LINES[5]]
    for m in ("nothing to resume in out: starting a new run", "trace failed; branch.json written",
              "noise level 2: the trace failed (NoRoot); its row says so, the next level runs"):
        assert is_warning(m)
    assert not is_warning(LINES[4])


def test_log_file_gets_every_line_stderr_the_warnings(capsys, tmp_path):
    log = tmp_path / "run.log"
    log.write_text("[00:00:00] an earlier run\n")
    with live_display(None, "trace", log_file=str(log)) as live:
        for m in LINES:
            live.log(m)
    assert _unstamped(log.read_text()) == ["an earlier run", *LINES]  # appended
    assert _unstamped(capsys.readouterr().err) == [LINES[5]]


def test_services_made_meanwhile_are_watched():
    class FakeService:
        def __init__(self, n):
            self.cost = Cost(evaluations=n, sim_time=2.0 * n)
            for hook in service.SERVICE_CREATED:
                hook(self)

    before = list(service.SERVICE_CREATED)
    FakeService(100)  # made before the display: not counted
    with live_display(False, "reproduce") as live:
        FakeService(3)
        FakeService(4)
        assert live.cost() == (7, 14.0, 0)
    assert service.SERVICE_CREATED == before  # the hook is taken away again


def test_the_hook_is_called_by_a_real_service():
    from cbc_master.rig import RigConfig

    cfg = RigConfig.from_toml(HOPF_RIG)
    with live_display(False, "trace") as live:
        s = service.EvaluationService(cfg, cfg.fmu)
        try:
            s.cost.evaluations += 2
            assert live.cost()[0] == 2
        finally:
            s.close()


@pytest.fixture
def fake_runs(monkeypatch):
    """trace/reproduce/noise-study replaced by fakes that log LINES through their `progress`."""
    seen = {}

    def fake(name):
        def f(*args, progress=run.stderr_progress, **kw):
            seen[name] = progress
            for m in LINES:
                progress(m)
            return {"evaluations": 1, "sim_time": 2.0, "wall_time": 3.0}
        return f

    from cbc_master import noise_study, study

    monkeypatch.setattr(run, "run_trace", fake("trace"))
    monkeypatch.setattr(study, "reproduce", fake("reproduce"))
    monkeypatch.setattr(noise_study, "noise_study", fake("noise-study"))
    return seen


@pytest.mark.parametrize("cmd", ["trace", "reproduce", "noise-study"])
def test_cli_not_a_terminal_keeps_the_old_lines(cmd, fake_runs, capsys, tmp_path):
    old = _old_lines(capsys, LINES)
    args = [cmd, "--rig", str(HOPF_RIG), "--out", str(tmp_path / "o")]
    assert cli.main(args) == 0
    got = capsys.readouterr()
    assert STAMP.sub("", got.err) == STAMP.sub("", old)
    assert "results in" in got.out or "done in" in got.out
    assert cli.main(args + ["--quiet"]) == 0
    assert _unstamped(capsys.readouterr().err) == [LINES[5]]
    log = tmp_path / f"{cmd}.log"
    assert cli.main(args + ["--log", str(log)]) == 0
    assert _unstamped(capsys.readouterr().err) == [LINES[5]]
    assert _unstamped(log.read_text()) == LINES


def test_cli_on_a_terminal_draws_the_display(fake_runs, monkeypatch, capsys, tmp_path):
    buf = io.StringIO()
    real = live_progress.live_display

    def on_terminal(enabled, title, *a, **kw):
        assert enabled is None
        return real(True, title, *a, console=Console(file=buf, force_terminal=True, width=120), **kw)

    monkeypatch.setattr(live_progress, "live_display", on_terminal)
    assert cli.main(["trace", "--rig", str(HOPF_RIG), "--out", str(tmp_path / "o")]) == 0
    text = buf.getvalue()
    assert "CBC 2  open loop 2" in text and "CBC points: 60 each way" in text
    assert all(m in text for m in LINES)
    assert "results in" in capsys.readouterr().out


def test_cli_noise_study_counts_its_levels(tmp_path):
    ns = cli.build_parser().parse_args(["noise-study", "--rig", str(HOPF_RIG), "--levels", "1", "2"])
    assert cli._noise_levels(ns) == 2
    ns = cli.build_parser().parse_args(["noise-study", "--rig", str(tmp_path / "missing.toml")])
    assert cli._noise_levels(ns) is None  # the study names the missing file itself, as before


def test_cli_log_into_a_missing_folder_is_a_usage_error(fake_runs, capsys, tmp_path):
    code = cli.main(["trace", "--rig", str(HOPF_RIG), "--out", str(tmp_path / "o"),
                     "--log", str(tmp_path / "no" / "run.log")])
    assert code == 2 and "--log" in capsys.readouterr().err and "trace" not in fake_runs
