"""``cellctl stripe`` and ``cellctl bench stripe``: builders for :mod:`cellctl.cli`.

Register with ``COMMANDS.append(add_stripe_parser)`` and
``BENCH_COMMANDS.append(add_bench_stripe_parser)`` (or list them there). Handlers raise
:class:`~cellctl.errors.CellctlError` subclasses for bad input, which ``cellctl.cli.main``
turns into exit code 2 with one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.argtypes import int_at_least
from cellctl.errors import InputFileError
from cellctl.vision.stripe import FrameError, StripeResult, extract_stripe
from cellctl.vision.stripe_bench import DEFAULT_REPEAT, DEFAULT_SIZE

EXIT_OK = 0


class StripeImageError(InputFileError):
    """A stripe image that cannot be read, or is not an 8- or 16-bit grey image."""


def read_grey_png(path: str) -> NDArray[np.unsignedinteger]:
    """Read an 8- or 16-bit single-channel image as stored (``IMREAD_UNCHANGED``)."""
    import cv2

    # Read the bytes here and decode them: cv2.imread prints its own warning lines on stderr
    # for a missing file, and cannot tell "missing" from "not an image".
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise StripeImageError(f"cannot read file: {exc.strerror or exc}", path=path) from exc
    if not data:
        raise StripeImageError("file is empty (expected a PNG image)", path=path)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StripeImageError(
            f"not a readable image ({len(data)} bytes: truncated, corrupt or not an image "
            "format OpenCV decodes)",
            path=path,
        )
    if img.ndim != 2:
        raise StripeImageError(
            f"not a grey image: {img.shape[2]} channels (need a single-channel PNG)",
            path=path,
        )
    if img.dtype not in (np.uint8, np.uint16):
        raise StripeImageError(f"unsupported depth {img.dtype} (need 8- or 16-bit)", path=path)
    return np.asarray(img)


def _nullable(values: NDArray[np.float64]) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in values]


def stripe_json(result: StripeResult, width: int, height: int) -> dict[str, Any]:
    """The ``cellctl stripe --json`` contract object."""
    return {
        "width": width,
        "height": height,
        "position": _nullable(result.position),
        "peak": [float(v) for v in result.peak],
        "valid": [bool(v) for v in result.valid],
        "saturated": [bool(v) for v in result.saturated],
    }


def format_stripe(result: StripeResult, path: str, width: int, height: int) -> str:
    """Readable summary of one frame's stripe."""
    line = "row" if result.rows else "column"
    n = result.valid.size
    nvalid = int(result.valid.sum())
    lines = [
        f"{path}: {width}x{height}, per {line}: {nvalid} of {n} valid, "
        f"{int(result.saturated.sum())} saturated, noise {result.noise_dn:.2f} DN",
    ]
    if nvalid:
        pos = result.position[result.valid]
        lines.append(
            f"position {float(pos.min()):.3f} .. {float(pos.max()):.3f} px, "
            f"median width (FWHM) {float(np.nanmedian(result.width)):.2f} px, "
            f"median peak {float(np.median(result.peak[result.valid])):.0f} DN"
        )
    return "\n".join(lines)


def _cmd_stripe(args: argparse.Namespace) -> int:
    frame = read_grey_png(args.frame)
    height, width = frame.shape
    try:
        result = extract_stripe(frame, rows=args.rows)
    except FrameError as exc:  # e.g. too small: name the file, not just the frame
        raise StripeImageError(str(exc), path=args.frame) from exc
    if args.json:
        sys.stdout.write(json.dumps(stripe_json(result, width, height), allow_nan=False) + "\n")
    else:
        print(format_stripe(result, args.frame, width, height))
    return EXIT_OK


def _cmd_bench_stripe(args: argparse.Namespace) -> int:
    from cellctl.vision.stripe_bench import bench_stripe, format_bench_stripe

    report = bench_stripe(args.size, repeat=args.repeat)
    if args.json:
        sys.stdout.write(json.dumps(report, indent=2, allow_nan=False) + "\n")
    else:
        print(format_bench_stripe(report))
    return EXIT_OK


def add_stripe_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``stripe FRAME.png [--rows] [--json]`` to the top-level subparsers."""
    p = sub.add_parser(
        "stripe",
        help="extract the laser stripe from one grey PNG frame",
        description="Subpixel laser-stripe centre per image column (per row with --rows) of an "
        "8- or 16-bit grey PNG; pixel-centre convention (row r covers "
        "[r - 0.5, r + 0.5]). See docs/stripe-extraction.md.",
    )
    p.add_argument("frame", metavar="FRAME.png", help="8- or 16-bit single-channel PNG")
    p.add_argument(
        "--rows",
        action="store_true",
        help="the line is roughly vertical: one centre (column) per image row",
    )
    p.add_argument("--json", action="store_true", help="print the JSON contract object")
    p.set_defaults(handler=_cmd_stripe)


def add_bench_stripe_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``stripe [--size WxH] [--repeat N] [--json]`` to the ``bench`` subparsers."""
    p = sub.add_parser(
        "stripe",
        help="time the stripe extractor vs a naive baseline and the read limit",
        description="Single-thread medians per synthetic 8-bit frame: the extractor, a naive "
        "numpy argmax + parabola baseline and the read limit (frame.max()), "
        "interleaved in one run over the same frames.",
    )
    p.add_argument(
        "--size", default=DEFAULT_SIZE, metavar="WxH", help=f"frame size (default {DEFAULT_SIZE})"
    )
    p.add_argument(
        "--repeat",
        type=int_at_least(1),
        default=DEFAULT_REPEAT,
        metavar="N",
        help=f"timed frames per variant (default {DEFAULT_REPEAT})",
    )
    p.add_argument("--json", action="store_true", help="print the JSON contract object")
    p.set_defaults(handler=_cmd_bench_stripe)
