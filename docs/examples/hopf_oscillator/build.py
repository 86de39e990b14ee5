"""Build the example plant FMU next to this file: python docs/examples/hopf_oscillator/build.py [--out DIR]"""
import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "hopf_oscillator_slave_shimmyexample.py"


def build(out_dir: Path = HERE, with_state: bool = True) -> Path:
    """Build the FMU; ``with_state=False`` declares no FMU-state support (tests the master's fallback)."""
    from pythonfmu.builder import FmuBuilder

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu = FmuBuilder.build_FMU(SCRIPT, dest=out_dir / "HopfOscillator.fmu", canGetAndSetFMUstate=with_state,
                               canSerializeFMUstate=with_state)
    sys.modules.pop(SCRIPT.stem, None)
    return Path(fmu)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(HERE))
    print(build(Path(ap.parse_args().out)))
