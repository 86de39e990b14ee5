"""The FMU build is repeatable, and `python build_fmu.py` is only an entry to the packaged builder.

build_fmu.py (checkout) and ``shimmy_fmu.builder`` (what ``tyre-caster build-fmu`` runs) build the same
sources into byte-identical FMUs; a second build gives the same bytes again; the GUID is the digest of
the bundled sources.
"""
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT


def _build_fmu_module():
    sys.path.insert(0, str(ROOT))
    try:
        import build_fmu
    finally:
        sys.path.remove(str(ROOT))
    return build_fmu


@pytest.mark.parametrize("shim", [True, False], ids=["shim", "no-shim"])
def test_checkout_entry_and_packaged_builder_give_identical_bytes(tmp_path, shim):
    import shimmy_fmu.builder as packaged

    build_fmu = _build_fmu_module()
    a = build_fmu.build(tmp_path / "a", shim=shim)
    b = packaged.build(tmp_path / "b", shim=shim)
    c = build_fmu.build(tmp_path / "c", shim=shim)
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()
    assert build_fmu.source_digest() == packaged.source_digest()
    with zipfile.ZipFile(a) as z:
        md = z.read("modelDescription.xml").decode()
    digest = packaged.source_digest()
    guid = f"{digest[:8]}-{digest[8:12]}-{digest[12:16]}-{digest[16:20]}-{digest[20:32]}"
    assert f'guid="{{{guid}}}"' in md


def test_the_commands_take_the_same_flags(tmp_path):
    """`python build_fmu.py`, `tyre-caster build-fmu` and `python -m shimmy_fmu build-fmu`: --out, --no-shim."""
    outs = []
    for i, cmd in enumerate(([sys.executable, str(ROOT / "build_fmu.py")],
                             [sys.executable, "-c", "import sys; from shimmy_fmu.cli import tyre_caster; "
                                                    "sys.exit(tyre_caster())", "build-fmu"],
                             [sys.executable, "-m", "shimmy_fmu", "build-fmu"])):
        out = tmp_path / str(i)
        r = subprocess.run(cmd + ["--out", str(out), "--no-shim"], cwd=tmp_path, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == str(out / "TyreCaster.fmu")
        outs.append((out / "TyreCaster.fmu").read_bytes())
    assert outs[0] == outs[1] == outs[2]
    help_text = subprocess.run([sys.executable, str(ROOT / "build_fmu.py"), "--help"], capture_output=True,
                               text=True).stdout
    assert "--out" in help_text and "--no-shim" in help_text


def test_tyre_caster_command_keeps_the_plant_commands_and_lists_build_fmu(capsys):
    from shimmy_fmu.cli import tyre_caster

    with pytest.raises(SystemExit):
        tyre_caster(["--help"])
    out = capsys.readouterr().out
    assert "critical-speed" in out and "simulate" in out and "build-fmu" in out
    assert tyre_caster(["paths"]) == 0
    paths = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert paths["rig"] == str(ROOT / "fmu_src" / "tyre_caster.rig.toml")
    assert paths["shim"] == str(ROOT / "fmu_src" / "fmu_shim" / "shim.c")
    assert paths["examples"] == str(ROOT / "docs" / "examples")
