"""Subpixel laser-stripe extraction from one camera frame (numpy + OpenCV, vectorized).

Coordinates are image pixels with the pixel-centre convention: row ``r`` covers
``[r - 0.5, r + 0.5]``, so a symmetric stripe centred on row 10 gives ``10.0``. Positions are in
full-frame coordinates even when a region of interest is given.

Algorithm (per column; ``rows=True`` transposes the frame first), docs/stripe-extraction.md:

1. Peak sample: the column's strongest sample, found without a strided ``argmax`` (slow on
   row-major frames): a row-block maximum (``reshape(..).max(axis=1)``, the only full pass),
   the first block holding the column maximum from contiguous reductions of an equality mask
   times ranks, then the same inside that block (one gather for all columns). Both the first
   (topmost) and last occurrence of the maximum are found; the last block is looked up only
   for the few columns whose maximum occurs in more than one block.
2. Primary-peak rule: the strongest sample. Equal maxima in one contiguous run (a saturated flat
   top) are one peak, centred on the run. Equal maxima in separate runs (e.g. a saturated
   second reflection) -> the run with the larger background-subtracted integral over
   ``+-half_window`` rows; equal integrals -> the topmost.
3. Local background: a straight line through the means of two flank samples on each side
   (``half_window + 3`` and ``+ 4`` rows from the peak), so background gradients cancel.
4. Noise: robust (MAD) standard deviation of the flank-sample differences pooled over all
   columns; a column is valid when its peak exceeds the background by
   ``max(threshold_sigma * noise, min_contrast)``, the window lies inside the frame and the fit
   is a proper maximum.
5. Subpixel centre: weighted least-squares Gaussian fit (parabola on the log of the
   background-subtracted samples, weights ``v**2``, i.e. inverse variance of ``log v``) over
   ``+-half_window`` rows; clipped (saturated) samples get weight 0, so flat tops do not bias the
   centre. Measured against centre of gravity and the 3-point Gaussian in the docs.

Speed (docs, "Measured speed"): index/offset arrays are cached per frame width and window, the
per-sample work is float32, and columns whose maximum is unique skip the run machinery.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import cast

import numpy as np
from numpy.typing import NDArray

from cellctl.errors import CellctlError

__all__ = ["FrameError", "StripeResult", "extract_stripe"]

#: Rows per block in the coarse peak search (a power of two; 16 measured fastest with 8/32).
BLOCK_ROWS = 16
#: Rows left out between the fit window and the two background flank samples on each side.
FLANK_GAP = 2
#: Longest run of equal maxima (rows) examined for contiguity / a second peak.
MAX_RUN_ROWS = 64
_MAD_TO_SIGMA = 1.482602218505602
_FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


class FrameError(CellctlError, ValueError):
    """A frame (or ROI) that the stripe extractor cannot process; the message says why."""


@dataclass(frozen=True)
class StripeResult:
    """Stripe centre and quality per column (``rows=False``) or per row (``rows=True``).

    All arrays have one entry per scanned line (column or row) of the ROI; ``index`` holds the
    full-frame column (or row) number of each entry.

    - ``position``: subpixel centre (px, full-frame row, or column with ``rows=True``), NaN where
      invalid;
    - ``peak``: the strongest sample (DN, raw frame units);
    - ``contrast``: peak minus the local background (DN);
    - ``width``: FWHM of the fitted Gaussian (px), NaN where invalid;
    - ``saturated``: the peak sample reached ``saturation``;
    - ``valid``: the centre is a measurement (False: no stripe, too faint, at the border, or no
      proper maximum).
    """

    index: NDArray[np.intp]
    position: NDArray[np.float64]
    peak: NDArray[np.float64]
    contrast: NDArray[np.float64]
    width: NDArray[np.float64]
    saturated: NDArray[np.bool_]
    valid: NDArray[np.bool_]
    noise_dn: float
    rows: bool
    frame_shape: tuple[int, int] | None = None
    """(height, width) of the full frame the stripe came from (px), so that a frame of another
    size than the camera was calibrated for can be refused (None: not known)."""


def _check_frame(
    frame: NDArray[np.generic],
    roi: tuple[int, int, int, int] | None,
) -> NDArray[np.unsignedinteger]:
    # O(1) checks only (shape, dtype, flags): the extractor is benchmarked per frame.
    if not isinstance(frame, np.ndarray):
        raise FrameError(f"frame must be a numpy array (H, W), got {type(frame).__name__}")
    arr = frame
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        raise FrameError(
            f"frame is a {arr.shape[2]}-channel colour image {arr.shape}: the stripe extractor "
            "needs a 2-D grey image (H, W) from the camera"
        )
    if arr.ndim != 2:
        raise FrameError(f"frame must be a 2-D grey image (H, W), got shape {arr.shape}")
    if arr.dtype.kind != "u" or arr.dtype.itemsize not in (1, 2):
        raise FrameError(
            f"frame dtype must be uint8 or uint16 (8- or 16-bit grey), got {arr.dtype}"
        )
    if not arr.dtype.isnative:
        raise FrameError(
            f"frame dtype {arr.dtype.str} is not in this machine's byte order (swap it first: "
            "the pixel values would be misread)"
        )
    if arr.size == 0:
        raise FrameError(f"frame is empty (shape {arr.shape})")
    if roi is not None:
        if not isinstance(roi, tuple | list) or len(roi) != 4:
            raise FrameError(f"roi must be (x, y, width, height), got {roi!r}")
        if not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in roi):
            raise FrameError(f"roi must hold four integers (x, y, width, height), got {roi!r}")
        x, y, w, h = (int(v) for v in roi)
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > arr.shape[1] or y + h > arr.shape[0]:
            raise FrameError(
                f"roi (x={x}, y={y}, width={w}, height={h}) is not inside the "
                f"{arr.shape[1]}x{arr.shape[0]} frame"
            )
        arr = arr[y : y + h, x : x + w]
    return cast("NDArray[np.unsignedinteger]", arr)  # dtype checked above: uint8 or uint16


@lru_cache(maxsize=64)
def _flat_offsets(row_offsets: tuple[int, ...], width: int) -> NDArray[np.intp]:
    """``row_offsets[:, None] * width + column``: flat indices of rows about row 0 (cached).

    Cached per (offsets, width) because building this (n, W) int array per call cost about as
    much as the gather it feeds; read-only so that a caller cannot corrupt the cache.
    """
    base = np.asarray(row_offsets, dtype=np.intp)[:, None] * width + np.arange(width)
    base.setflags(write=False)
    return base


@lru_cache(maxsize=64)
def _ranks(n: int) -> tuple[NDArray[np.unsignedinteger], NDArray[np.unsignedinteger]]:
    """``1..n`` and ``n..1`` as (n, 1) columns, smallest unsigned type holding n (cached)."""
    idx_t: type[np.unsignedinteger] = np.uint8 if n < 255 else np.uint16 if n < 65535 else np.uint32
    up: NDArray[np.unsignedinteger] = np.arange(1, n + 1, dtype=idx_t)[:, None]
    down: NDArray[np.unsignedinteger] = np.ascontiguousarray(up[::-1])
    up.setflags(write=False)
    down.setflags(write=False)
    return up, down


def _first_last_max(
    img: NDArray[np.unsignedinteger],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.unsignedinteger]]:
    """Rows of the first and last maximum of every column, and the maxima (contiguous passes).

    ``img`` must be C-contiguous with at least ``BLOCK_ROWS`` rows.
    """
    H, W = img.shape
    nfull = H // BLOCK_ROWS
    # The one full pass over the frame (~1.4x a bare frame.max()); everything after it reads
    # only a few rows per column.
    blocks = img[: nfull * BLOCK_ROWS].reshape(nfull, BLOCK_ROWS, W).max(axis=1)
    if H % BLOCK_ROWS:
        blocks = np.concatenate([blocks, img[nfull * BLOCK_ROWS :].max(axis=0, keepdims=True)])
    # Block level: the first block holding the column maximum, and which columns hold it in
    # more than one block (rare: a tie with a second reflection or a long flat top). A count is
    # cheaper than a second index search over all blocks; the last block is then found for the
    # few tied columns only.
    colmax = blocks.max(axis=0)
    eq = (blocks == colmax).view(np.uint8)
    up, down = _ranks(blocks.shape[0])
    first_block = blocks.shape[0] - np.multiply(eq, down).max(axis=0).astype(np.intp)
    other = np.flatnonzero(eq.sum(axis=0, dtype=up.dtype) > 1)
    flat = img.reshape(-1)
    base = _flat_offsets(tuple(range(BLOCK_ROWS)), W)
    # The last (partial) block is read as the final BLOCK_ROWS rows; the overlap cannot hold an
    # earlier maximum (that block would have won) and the last index is the largest anyway.
    start_f = np.minimum(first_block * BLOCK_ROWS, H - BLOCK_ROWS)
    # One gather of the winning block of every column; the block maximum is the column maximum,
    # so it is passed on rather than recomputed.
    first_in, last_in, _ = _first_last_index(flat.take(base + start_f * W), colmax)
    first = start_f + first_in
    last = start_f + last_in
    if other.size:
        # Few columns: a strided argmax over the reversed (blocks, n) and (rows, n) gathers.
        nb = blocks.shape[0]
        last_block = nb - 1 - eq[::-1, other].argmax(axis=0)
        start_l = np.minimum(last_block * BLOCK_ROWS, H - BLOCK_ROWS)
        win_l = flat.take(base[:, other] + start_l * W)
        last_in_l = BLOCK_ROWS - 1 - (win_l[::-1] == colmax[other]).argmax(axis=0)
        last[other] = start_l + last_in_l
    return first, last, colmax


def _first_last_index(
    a: NDArray[np.unsignedinteger],
    colmax: NDArray[np.unsignedinteger] | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.unsignedinteger]]:
    """First and last index of the maximum along axis 0, and the maximum.

    Contiguous reductions only (``argmax`` along axis 0 is strided and several times slower):
    the maximum, an equality mask, then the largest of ``mask * (n - i)`` and ``mask * (i + 1)``.
    ``colmax``: the maxima along axis 0 when the caller already has them.
    """
    n = a.shape[0]
    if colmax is None:
        colmax = a.max(axis=0)
    eq = (a == colmax).view(np.uint8)
    up, down = _ranks(n)
    # One scratch array for both products (the mask is 0/1, so n fits the rank type).
    prod = np.multiply(eq, down)
    first = n - prod.max(axis=0).astype(np.intp)
    np.multiply(eq, up, out=prod)
    last = prod.max(axis=0).astype(np.intp) - 1
    return first, last, colmax


def _run_end(
    img: NDArray[np.unsignedinteger],
    start: NDArray[np.intp],
    value: NDArray[np.unsignedinteger],
    cols: NDArray[np.intp],
    step: int,
) -> NDArray[np.intp]:
    """Last row of the run of ``value`` that starts at ``start`` going ``step`` (+1 / -1)."""
    H = img.shape[0]
    offs = np.arange(MAX_RUN_ROWS)[:, None] * step
    rows = start + offs
    inside = (rows >= 0) & (rows < H)
    same = (img[np.clip(rows, 0, H - 1), cols] == value) & inside
    length = np.where(same.all(axis=0), MAX_RUN_ROWS, np.argmin(same, axis=0))
    return start + (length - 1) * step


def _window_integral(
    img: NDArray[np.unsignedinteger],
    centre: NDArray[np.intp],
    cols: NDArray[np.intp],
    half_window: int,
) -> NDArray[np.float64]:
    H = img.shape[0]
    inner = FLANK_GAP + 2
    k = half_window + inner
    rows = np.clip(centre + np.arange(-k, k + 1)[:, None], 0, H - 1)
    w = img[rows, cols].astype(np.float64)
    bg = 0.25 * (w[0] + w[1] + w[-1] + w[-2])
    return w[inner:-inner].sum(axis=0) - bg * (2 * half_window + 1)


def _choose_runs(
    img: NDArray[np.unsignedinteger],
    first: NDArray[np.intp],
    last: NDArray[np.intp],
    colmax: NDArray[np.unsignedinteger],
    half_window: int,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Start and end row of the primary run of maxima per column (rule in the module doc)."""
    # Adjacent equal maxima (last - first == 1) are one run already: only wider gaps are
    # examined, and the inputs are returned uncopied when no column needs a change.
    wide = np.flatnonzero(last - first > 1)
    if wide.size == 0:
        return first, last
    f, la, v = first[wide], last[wide], colmax[wide]
    top_end = _run_end(img, f, v, wide, +1)
    split = top_end < la
    if not split.any():
        return first, last
    start = first.copy()
    end = last.copy()
    s_idx = wide[split]
    bottom_start = _run_end(img, la[split], v[split], s_idx, -1)
    top_c = (f[split] + top_end[split]) // 2
    bot_c = (bottom_start + la[split]) // 2
    top_i = _window_integral(img, top_c, s_idx, half_window)
    bot_i = _window_integral(img, bot_c, s_idx, half_window)
    take_bottom = bot_i > top_i
    start[s_idx] = np.where(take_bottom, bottom_start, f[split])
    end[s_idx] = np.where(take_bottom, la[split], top_end[split])
    return start, end


@lru_cache(maxsize=64)
def _fit_constants(
    half_window: int,
) -> tuple[tuple[int, ...], NDArray[np.float32], NDArray[np.float32]]:
    """Row offsets read by the fit, the core offsets as a column and their powers 0..4 (cached).

    Offsets: the two flank samples on each side and the ``+-half_window`` core (not the gap
    rows). The powers feed the normal-equation sums as one small matrix product.
    """
    k = half_window + FLANK_GAP + 2
    core_idx = np.arange(-half_window, half_window + 1)
    offsets = (-k, 1 - k, *core_idx.tolist(), k - 1, k)
    core_off = core_idx.astype(np.float32)
    powers = core_off[None, :] ** np.arange(5, dtype=np.float32)[:, None]  # (5, n)
    core_col = np.ascontiguousarray(core_off[:, None])
    powers.setflags(write=False)
    core_col.setflags(write=False)
    return offsets, core_col, powers


def _fit(
    img: NDArray[np.unsignedinteger],
    centre: NDArray[np.intp],
    cols: NDArray[np.intp] | None,
    half_window: int,
    sat_level: float | None,
    *,
    want_flanks: bool = True,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float32],
    NDArray[np.float32] | None,
    NDArray[np.bool_],
]:
    """Gaussian log-LS fit in a window about ``centre`` (columns ``cols``; None: all columns).

    ``sat_level``: clip level whose samples get weight 0, or None when no column here clips.
    Returns (shift from centre (px), fitted sigma (px), background at the centre (DN), absolute
    flank sample differences (DN, shape (2, n), for the noise estimate; None unless
    ``want_flanks``), fit-usable flag).
    """
    H, W = img.shape
    k = half_window + FLANK_GAP + 2
    offsets, core_col, powers = _fit_constants(half_window)
    base = _flat_offsets(offsets, W)
    if cols is not None:
        base = base[:, cols]
    # Windows that would leave the frame are read shifted inside and flagged unusable
    # (minimum/maximum: np.clip's result for integers with less call overhead).
    safe = np.minimum(np.maximum(centre, k), H - 1 - k)
    inside = safe == centre
    raw = img.reshape(-1).take(base + safe * W).astype(np.float32)
    # float32 for the per-sample work (the samples have <= 16 significant bits); the 3x3
    # solve below runs in float64.
    left = raw[0] + raw[1]
    right = raw[-1] + raw[-2]
    # Background line through the flank means at -(k - 0.5) and +(k - 0.5) rows.
    slope = (right - left) * np.float32(0.5 / (2 * k - 1))
    bg0 = (left + right) * np.float32(0.25)
    core = raw[2:-2]
    v = core - bg0
    v -= core_col * slope
    usable = v > 0.5
    # Samples at or below the background get a negligible weight (<= 0.25 against ~1e4 at the
    # peak) instead of a branch; clipped samples get weight 0. In place: v is not needed again.
    vpos = np.maximum(v, np.float32(0.5), out=v)
    wgt = vpos * vpos
    if sat_level is not None:
        clipped = core >= sat_level
        wgt[clipped] = 0.0
        usable &= ~clipped
    wy = np.log(vpos)
    wy *= wgt
    s0, s1, s2, s3, s4 = (powers @ wgt).astype(np.float64)  # sums w x^k, k = 0..4
    t0, t1, t2 = (powers[:3] @ wy).astype(np.float64)  # sums w y x^k, k = 0..2
    # Cramer's rule for the 3x3 normal equations (batched, closed form); q is shared by b, c.
    m1 = s2 * s4 - s3 * s3
    m2 = s1 * s4 - s2 * s3
    m3 = s1 * s3 - s2 * s2
    det = s0 * m1 - s1 * m2 + s2 * m3
    q = s1 * t2 - t1 * s2
    with np.errstate(divide="ignore", invalid="ignore"):
        b = (s0 * (t1 * s4 - s3 * t2) - t0 * m2 + s2 * q) / det
        c = (s0 * (s2 * t2 - t1 * s3) - s1 * q + t0 * m3) / det
        shift = -b / (2.0 * c)
        sigma = np.sqrt(-0.5 / c)
    flank_d = None
    if want_flanks:
        flank_d = np.empty((2, raw.shape[1]), dtype=np.float32)
        np.subtract(raw[0], raw[1], out=flank_d[0])
        np.subtract(raw[-1], raw[-2], out=flank_d[1])
        np.abs(flank_d, out=flank_d)
    # Count of usable samples per column: a uint8/uint16 sum over the (short) window axis is a
    # contiguous reduction, several times faster than count_nonzero along axis 0.
    n_core = core.shape[0]
    count_t = np.uint8 if n_core < 255 else np.uint16 if n_core < 65535 else np.uint32
    n_usable = usable.view(np.uint8).sum(axis=0, dtype=count_t)
    return shift, sigma, bg0, flank_d, inside & (n_usable >= 3)


def extract_stripe(
    frame: NDArray[np.generic],
    *,
    rows: bool = False,
    roi: tuple[int, int, int, int] | None = None,
    half_window: int = 3,
    threshold_sigma: float = 8.0,
    min_contrast: float = 5.0,
    saturation: float | None = None,
    smooth: int = 1,
) -> StripeResult:
    """Stripe centre (subpixel) and quality per column of ``frame`` (per row with ``rows``).

    ``frame``: uint8 or uint16 grey image (H, W). ``roi``: ``(x, y, width, height)`` in pixels
    of the full frame; results cover the ROI's columns (rows) and positions stay full-frame.
    ``half_window``: fit half-width (rows) about the peak, for stripes of sigma ~1.5-3 px.
    ``threshold_sigma`` / ``min_contrast`` (DN): validity threshold on peak over background.
    ``saturation`` (DN): clip level, default the dtype maximum. ``smooth``: odd box length along
    the line direction (1 = none) against speckle. Raises :class:`FrameError` on bad input.
    """
    if isinstance(half_window, bool) or not isinstance(half_window, int) or half_window < 1:
        raise FrameError(f"half_window must be an integer >= 1, got {half_window!r}")
    if isinstance(smooth, bool) or not isinstance(smooth, int) or smooth < 1 or smooth % 2 == 0:
        raise FrameError(f"smooth must be an odd integer >= 1, got {smooth!r}")
    # NaN would silently turn every comparison false: no column valid, or no clipping seen.
    if not (math.isfinite(threshold_sigma) and threshold_sigma >= 0):
        raise FrameError(f"threshold_sigma must be a finite number >= 0, got {threshold_sigma!r}")
    if not (math.isfinite(min_contrast) and min_contrast >= 0):
        raise FrameError(f"min_contrast must be a finite number >= 0 DN, got {min_contrast!r}")
    if saturation is not None and not (math.isfinite(saturation) and saturation > 0):
        raise FrameError(f"saturation must be a finite level > 0 DN, got {saturation!r}")
    k = half_window + FLANK_GAP + 2
    img = _check_frame(frame, roi)
    x0, y0 = (int(roi[0]), int(roi[1])) if roi is not None else (0, 0)
    if rows:
        img = np.ascontiguousarray(img.T)
        origin, first_index = x0, y0
    else:
        img = np.ascontiguousarray(img)  # a copy only for an ROI narrower than the frame
        origin, first_index = y0, x0
    need = max(2 * k + 1, BLOCK_ROWS)
    if img.shape[0] < need:
        raise FrameError(
            f"frame/ROI too small: {img.shape[0]} px across the line "
            f"({'columns' if rows else 'rows'}), need >= {need}"
        )
    if smooth > 1:
        import cv2

        img = np.asarray(cv2.blur(img, (smooth, 1)), dtype=img.dtype)
    sat_level = float(np.iinfo(img.dtype).max) if saturation is None else float(saturation)

    first, last, colmax = _first_last_max(img)
    start, end = _choose_runs(img, first, last, colmax, half_window)
    span = end - start
    centre = (start + end) // 2
    W = img.shape[1]
    saturated = colmax >= sat_level
    any_sat = bool(saturated.any())
    shift, sigma, bg0, flank_d, ok = _fit(
        img,
        centre,
        None,
        half_window,
        sat_level if any_sat else None,
    )
    assert flank_d is not None  # want_flanks defaults to True
    # Flat (saturated) tops need a window reaching half_window rows past the run, so that the
    # fit sees unclipped samples on both sides: refit those columns only.
    long_run = np.flatnonzero(saturated | (span > 1)) if any_sat else np.flatnonzero(span > 1)
    if long_run.size:
        hw_long = min(
            half_window + int(span[long_run].max() + 1) // 2,
            (img.shape[0] - 1) // 2 - FLANK_GAP - 2,
        )
        s2, g2, b2, _f2, ok2 = _fit(
            img, centre[long_run], long_run, hw_long, sat_level, want_flanks=False
        )
        shift[long_run], sigma[long_run], bg0[long_run], ok[long_run] = s2, g2, b2, ok2
    peak = colmax.astype(np.float64)
    contrast = peak - bg0

    absd = flank_d.reshape(-1)
    half = absd.size // 2
    # Median absolute flank difference (upper median for an even count; 2W samples).
    noise = float(_MAD_TO_SIGMA * np.partition(absd, half)[half] / np.sqrt(2.0))
    threshold = max(threshold_sigma * noise, float(min_contrast))
    # Without long runs every span is <= 1, so (span + 1) / 2 + 1 <= 2 and the reach is
    # half_window itself for half_window >= 2 (the default): skip the array.
    reach: float | NDArray[np.float64] = (
        np.maximum(half_window, (span + 1) / 2 + 1)
        if long_run.size or half_window < 2
        else float(half_window)
    )
    valid = (
        ok
        & (contrast > threshold)
        & np.isfinite(shift)
        & np.isfinite(sigma)
        & (np.abs(shift) <= reach)
    )
    position = centre + shift
    if origin:
        position += origin
    position = np.where(valid, position, np.nan)
    width = np.where(valid, _FWHM_PER_SIGMA * sigma, np.nan)
    return StripeResult(
        index=np.arange(first_index, first_index + W),
        position=position,
        peak=peak,
        contrast=contrast,
        width=width,
        saturated=saturated,
        valid=valid,
        noise_dn=noise,
        rows=rows,
        frame_shape=(int(frame.shape[0]), int(frame.shape[1])),
    )
