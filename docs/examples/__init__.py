"""shimmy_fmu.examples: the example plants as package data (this folder, ``docs/examples/``).

``hopf_oscillator/`` (a pythonfmu plant) and ``c_oscillator/`` (a plain-C plant): sources, build
scripts, rig files and, where built before packaging, their FMUs. Find the folder with
``tyre-caster paths`` or :func:`shimmy_fmu.examples_dir`; ``docs/bring-your-own-fmu.md`` walks through them.
"""
