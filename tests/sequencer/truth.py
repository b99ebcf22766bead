"""Truth deviations of the load on the simulated fixture, computed independently of cellctl:
the true part-frame points through a least-squares fit of P1..P4 onto design (scipy's
``Rotation.align_vectors``) and an own lower-arm construction (tests/support/truth.py)."""

from __future__ import annotations

from tests.support.truth import FEATURES, true_deviations

__all__ = ["FEATURES", "true_deviations"]
