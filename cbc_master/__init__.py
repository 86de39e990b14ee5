"""cbc_master: plant-agnostic control-based continuation that drives an FMU like a test rig.

Knows nothing about tyres: every plant detail comes from the FMU's model description and a rig file.
"""
__version__ = "0.1.0"
