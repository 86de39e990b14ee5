#!/usr/bin/env python
"""Build the towed-wheel plant as an FMI 2.0 co-simulation FMU with pythonfmu.

    python build_fmu.py [--out DIR]      ->  DIR/TyreCaster.fmu (default DIR = build/)

The plant package ``fmu_src/tyre_caster`` is bundled into the FMU's resources under the name
``shimmy_tyre_caster_plant`` (so a Python host that imports ``tyre_caster`` itself never hands the
FMU its own copy). The build is repeatable: the GUID is derived from the bundled sources, and the
archive is re-packed with fixed timestamps and sorted entries, so equal sources give equal bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import re
import shutil
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SLAVE = HERE / "fmu_src" / "shimmy_tyrecaster_slave.py"
PLANT = HERE / "fmu_src" / "tyre_caster"
BUNDLE_NAME = "shimmy_tyre_caster_plant"
FMU_NAME = "TyreCaster.fmu"


def source_digest() -> str:
    """SHA-256 over the slave script and every plant source file (names and contents)."""
    h = hashlib.sha256()
    for f in [SLAVE, *sorted(PLANT.glob("*.py"))]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _repack(path: Path, guid: str) -> None:
    """Fixed timestamps, sorted entries, deterministic GUID and generation date."""
    with zipfile.ZipFile(path) as z:
        items = {n: z.read(n) for n in z.namelist()}
    md = items["modelDescription.xml"].decode()
    md = re.sub(r'guid="[^"]*"', f'guid="{{{guid}}}"', md)
    md = re.sub(r'generationDateAndTime="[^"]*"', 'generationDateAndTime="2026-01-01T00:00:00+00:00"', md)
    items["modelDescription.xml"] = md.encode()
    tmp = path.with_suffix(".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(items):
            info = zipfile.ZipInfo(name, date_time=(2026, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, items[name])
    tmp.replace(path)


def build(out_dir: str | Path = HERE / "build") -> Path:
    """Build the FMU into out_dir and return its path."""
    from pythonfmu.builder import FmuBuilder

    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    digest = source_digest()
    with tempfile.TemporaryDirectory(prefix="shimmy_fmu_") as tmp:
        bundle = Path(tmp) / BUNDLE_NAME
        shutil.copytree(PLANT, bundle, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc"))
        sys.path.insert(0, tmp)  # the builder imports the slave, which imports the bundle
        try:
            fmu = FmuBuilder.build_FMU(SLAVE, dest=out_dir / FMU_NAME, project_files=[bundle],
                                       canGetAndSetFMUstate=True, canSerializeFMUstate=True)
        finally:
            sys.path.remove(tmp)
            for name in [m for m in sys.modules if m == BUNDLE_NAME or m.startswith(BUNDLE_NAME + ".")]:
                del sys.modules[name]
    _repack(Path(fmu), str(uuid.UUID(digest[:32])))
    sys.modules.pop(SLAVE.stem, None)
    return Path(fmu)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "build"), help="output directory (default: build/)")
    args = ap.parse_args(argv)
    path = build(args.out)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
