"""Tests of cellctl.sequencer against the simulated cell through the real drivers."""
