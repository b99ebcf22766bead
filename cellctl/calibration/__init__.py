"""Calibration of the gantry installation-error model from a golden sample; calibration files."""
