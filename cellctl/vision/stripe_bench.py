"""Benchmark of :func:`~cellctl.vision.stripe.extract_stripe` against a naive baseline.

All three are timed single-threaded (``cv2.setNumThreads(1)``) in one run over the same
synthetic frames, interleaved repeat by repeat so that machine drift affects them alike:

- the extractor (``extract_stripe``, column mode);
- a naive baseline: ``argmax`` along axis 0 plus a 3-point parabola (what one writes first);
- the read limit: ``frame.max()``, one pass over the pixels.

Times are ``time.perf_counter`` medians in milliseconds per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.vision.stripe import FrameError, extract_stripe

DEFAULT_SIZE = "1280x1024"
DEFAULT_REPEAT = 200
N_FRAMES = 4


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (width, height) in pixels; :class:`FrameError` if malformed or too small."""
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise FrameError(f"size must be WIDTHxHEIGHT (e.g. 1280x1024), got {text!r}") from None
    if width < 1 or height < 32:
        raise FrameError(f"size must be at least 1x32 pixels, got {text!r}")
    return width, height


def synthetic_frame(width: int, height: int, seed: int) -> NDArray[np.uint8]:
    """An 8-bit frame with a tilted, slightly curved Gaussian stripe (sigma 2 px, 170 DN)."""
    rng = np.random.default_rng(seed)
    x = np.arange(width) - width / 2
    centre = height * 0.45 + 0.02 * x + 40.0 * (x / max(width, 1)) ** 2 + rng.uniform(-3, 3)
    r = np.arange(height, dtype=np.float64)[:, None]
    img = 10.0 + 170.0 * np.exp(-0.125 * (r - centre) ** 2) + rng.normal(0, 4.0, (height, width))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def naive_stripe(frame: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Baseline: argmax along axis 0 and a 3-point parabola on the raw values (px)."""
    H, W = frame.shape
    peak = np.clip(frame.argmax(axis=0), 1, H - 2)
    cols = np.arange(W)
    a = frame[peak - 1, cols].astype(np.float64)
    b = frame[peak, cols].astype(np.float64)
    c = frame[peak + 1, cols].astype(np.float64)
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        return peak + np.where(den < 0, 0.5 * (a - c) / den, 0.0)


def bench_stripe(size: str = DEFAULT_SIZE, *, repeat: int = DEFAULT_REPEAT) -> dict[str, Any]:
    """Time extractor, naive baseline and read limit; returns the JSON contract object."""
    import cv2

    width, height = parse_size(size)
    frames = [synthetic_frame(width, height, seed) for seed in range(N_FRAMES)]
    variants: dict[str, Callable[[NDArray[np.uint8]], object]] = {
        "extractor": lambda f: extract_stripe(f),
        "naive": naive_stripe,
        "read_limit": lambda f: f.max(),
    }
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        times: dict[str, list[float]] = {name: [] for name in variants}
        for fn in variants.values():  # warm-up
            fn(frames[0])
        for i in range(repeat):
            frame = frames[i % N_FRAMES]
            for name, fn in variants.items():
                t0 = time.perf_counter()
                fn(frame)
                times[name].append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(previous)
    ms = {name: float(np.median(t)) * 1e3 for name, t in times.items()}
    return {
        "size": f"{width}x{height}",
        "extractor_ms": ms["extractor"],
        "naive_ms": ms["naive"],
        "read_limit_ms": ms["read_limit"],
        "ratio_to_read_limit": ms["extractor"] / ms["read_limit"],
        "speedup_vs_naive": ms["naive"] / ms["extractor"],
    }


def format_bench_stripe(report: dict[str, Any]) -> str:
    """Readable text of :func:`bench_stripe`'s report."""
    return "\n".join(
        [
            f"stripe extraction, {report['size']} 8-bit, single thread (medians per frame)",
            f"  extractor   {report['extractor_ms']:8.3f} ms",
            f"  naive       {report['naive_ms']:8.3f} ms  (argmax axis 0 + 3-point parabola)",
            f"  read limit  {report['read_limit_ms']:8.3f} ms  (frame.max())",
            f"  extractor / read limit  {report['ratio_to_read_limit']:6.1f} x",
            f"  speedup vs naive        {report['speedup_vs_naive']:6.1f} x",
        ]
    )
