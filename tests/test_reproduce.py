"""`cbc-master reproduce --quick` end to end on the tyre FMU: outputs exist and are consistent."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    subprocess.run([sys.executable, "-m", "cbc_master.cli", "reproduce", "--quick", "--out", str(out)],
                   cwd=ROOT, check=True, capture_output=True, timeout=600)
    return out


def test_outputs_exist_and_figures_are_pngs(quick):
    for name in ("bifurcation.csv", "bifurcation.json", "report.md", "numbers.json"):
        assert (quick / name).stat().st_size > 0
    for name in ("bifurcation.png", "orbits.png"):
        data = (quick / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_branches_are_consistent(quick):
    doc = json.loads((quick / "bifurcation.json").read_text())
    n = json.loads((quick / "numbers.json").read_text())
    V_cr = n["V_cr"]
    pts = doc["points"]
    stable = sorted((p for p in pts if p["branch"] == "stable-openloop"), key=lambda p: p["parameter"])
    cbc = sorted((p for p in pts if p["branch"] == "cbc"), key=lambda p: p["seq"])  # along the branch
    assert len(stable) >= 5 and len(cbc) >= 5
    i_fold = min(range(len(cbc)), key=lambda i: cbc[i]["parameter"])
    unstable_side = cbc[: i_fold + 1]
    for p in unstable_side:
        assert p["parameter"] < V_cr
        A_s = min(stable, key=lambda s: abs(s["parameter"] - p["parameter"]))["A1"]
        assert 0 < p["A1"] <= A_s * 1.02
    assert any(p["stability"] == "unstable" for p in unstable_side)
    # the branches meet at the fold: CBC fold within 1 % of where the open-loop cycle disappears,
    # and the amplitudes agree there
    (alive, gone), = doc["meta"]["fold_bracket_open_loop"]
    fold = cbc[i_fold]
    assert abs(fold["parameter"] / alive - 1) < 0.01
    A_fold_ol = stable[0]["A1"]
    assert abs(fold["A1"] / A_fold_ol - 1) < 0.05
    # past the fold the trace is on the stable branch
    beyond = cbc[i_fold + 1:]
    assert beyond and all(p["parameter"] > fold["parameter"] for p in beyond)
    # the certificate decides every point further than 1 % from the fold: unstable towards the Hopf
    # point; stable past the fold, where the open-loop runs settle on the same orbits
    Vs, As = [s["parameter"] for s in stable], [s["A1"] for s in stable]
    for i, p in enumerate(cbc):
        if abs(p["parameter"] / fold["parameter"] - 1) <= 0.01:
            continue
        if i <= i_fold:
            assert p["stability"] == "unstable", p["stability_method"]
        else:
            assert p["stability"] == "stable", p["stability_method"]
            assert abs(p["A1"] / np.interp(p["parameter"], Vs, As) - 1) < 0.01


def test_report_states_the_command_and_commit(quick):
    text = (quick / "report.md").read_text()
    assert "cbc-master reproduce" in text and "commit" in text
    assert "separatrix" in text.lower()
