"""``python -m shimmy_fmu build-fmu --out DIR`` (the same as ``tyre-caster build-fmu``)."""
import sys

from .cli import main

sys.exit(main())
