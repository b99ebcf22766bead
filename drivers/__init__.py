"""Hardware drivers and their simulated twins.

This package knows bytes and protocols only: Modbus TCP registers, serial lines, camera frames.
It never imports :mod:`cellctl` (an import-linter contract in CI keeps it so) and knows nothing
of the part program or the metrology. ``drivers.sim`` holds the simulated hardware and the
virtual world that gives it its physical truth.
"""
