"""pwfsrec code generator: exported model + calibration -> allocation-free C99 (see README.md)."""
GENERATOR_VERSION = "0.1.0"
