"""Calibration of the gantry installation-error model from a golden sample, and calibration files."""
