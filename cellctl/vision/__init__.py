"""Laser-stripe vision: subpixel stripe extraction (more to come: triangulation, features)."""

from cellctl.vision.stripe import FrameError, StripeResult, extract_stripe

__all__ = ["FrameError", "StripeResult", "extract_stripe"]
