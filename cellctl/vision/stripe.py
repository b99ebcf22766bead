"""Subpixel laser-stripe extraction from one camera frame (numpy + OpenCV, vectorized).

Coordinates are image pixels with the pixel-centre convention: row ``r`` covers
``[r - 0.5, r + 0.5]``, so a symmetric stripe centred on row 10 gives ``10.0``. Positions are in
full-frame coordinates even when a region of interest is given.

Algorithm (per column; ``rows=True`` transposes the frame first), docs/stripe-extraction.md:

1. Peak sample: the column's strongest sample, found without a strided ``argmax`` (slow on
   row-major frames): a row-block maximum (``reshape(..).max(axis=1)``, contiguous), then a
   packed ``value << bits | index`` key maximized over the blocks, then the same inside the
   chosen block. Both the first (topmost) and last occurrence of the maximum are found.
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
"""

from __future__ import annotations

from dataclasses import dataclass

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


def _check_frame(
    frame: NDArray[np.generic],
    roi: tuple[int, int, int, int] | None,
) -> NDArray[np.unsignedinteger]:
    arr = np.asarray(frame)
    if arr.ndim != 2:
        raise FrameError(f"frame must be a 2-D grey image (H, W), got shape {arr.shape}")
    if arr.dtype not in (np.uint8, np.uint16):
        raise FrameError(f"frame dtype must be uint8 or uint16, got {arr.dtype}")
    if arr.size == 0:
        raise FrameError(f"frame is empty (shape {arr.shape})")
    if roi is not None:
        if len(roi) != 4:
            raise FrameError(f"roi must be (x, y, width, height), got {roi!r}")
        x, y, w, h = (int(v) for v in roi)
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > arr.shape[1] or y + h > arr.shape[0]:
            raise FrameError(
                f"roi (x={x}, y={y}, width={w}, height={h}) is not inside the "
                f"{arr.shape[1]}x{arr.shape[0]} frame"
            )
        arr = arr[y : y + h, x : x + w]
    return arr


def _first_last_max(
    img: NDArray[np.unsignedinteger],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.unsignedinteger]]:
    """Rows of the first and last maximum of every column, and the maxima (contiguous passes).

    ``img`` must be C-contiguous with at least ``BLOCK_ROWS`` rows.
    """
    H, W = img.shape
    nfull = H // BLOCK_ROWS
    blocks = img[: nfull * BLOCK_ROWS].reshape(nfull, BLOCK_ROWS, W).max(axis=1)
    if H % BLOCK_ROWS:
        blocks = np.concatenate([blocks, img[nfull * BLOCK_ROWS :].max(axis=0, keepdims=True)])
    first_block, last_block, colmax = _first_last_index(blocks)
    flat = img.reshape(-1)
    cols = np.arange(W)
    offs = np.arange(BLOCK_ROWS)[:, None] * W
    # The last (partial) block is read as the final BLOCK_ROWS rows; the overlap cannot hold an
    # earlier maximum (that block would have won) and the last index is the largest anyway.
    start_f = np.minimum(first_block * BLOCK_ROWS, H - BLOCK_ROWS)
    first_in, last_in, _ = _first_last_index(flat.take(start_f * W + cols + offs))
    first = start_f + first_in
    last = start_f + last_in
    other = np.flatnonzero(last_block != first_block)
    if other.size:
        start_l = np.minimum(last_block[other] * BLOCK_ROWS, H - BLOCK_ROWS)
        _, last_in_l, _ = _first_last_index(flat.take(start_l * W + other + offs))
        last[other] = start_l + last_in_l
    return first, last, colmax


def _first_last_index(
    a: NDArray[np.unsignedinteger],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.unsignedinteger]]:
    """First and last index of the maximum along axis 0, and the maximum.

    Contiguous reductions only (``argmax`` along axis 0 is strided and several times slower):
    the maximum, an equality mask, then the largest of ``mask * (n - i)`` and ``mask * (i + 1)``.
    """
    n = a.shape[0]
    idx_t = np.uint8 if n < 255 else np.uint16 if n < 65535 else np.uint32
    colmax = a.max(axis=0)
    eq = (a == colmax).view(np.uint8)
    up = np.arange(1, n + 1, dtype=idx_t)[:, None]
    first = n - (eq * up[::-1]).max(axis=0).astype(np.intp)
    last = (eq * up).max(axis=0).astype(np.intp) - 1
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
    start = first.copy()
    end = last.copy()
    wide = np.flatnonzero(last - first > 1)
    if wide.size == 0:
        return start, end
    f, la, v = first[wide], last[wide], colmax[wide]
    top_end = _run_end(img, f, v, wide, +1)
    split = top_end < la
    if not split.any():
        return start, end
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


def _fit(
    img: NDArray[np.unsignedinteger],
    centre: NDArray[np.intp],
    cols: NDArray[np.intp],
    half_window: int,
    sat_level: float | None,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float32],
    NDArray[np.float32],
    NDArray[np.bool_],
]:
    """Gaussian log-LS fit in a window about ``centre`` (columns ``cols``).

    ``sat_level``: clip level whose samples get weight 0, or None when no column here clips.
    Returns (shift from centre (px), fitted sigma (px), background at the centre (DN), flank
    sample differences (DN, for the noise estimate), fit-usable flag).
    """
    H, W = img.shape
    inner = FLANK_GAP + 2
    k = half_window + inner
    # Read only the fit window and the two flank samples on each side (not the gap rows).
    core_idx = np.arange(-half_window, half_window + 1)
    offsets = np.concatenate([[-k, 1 - k], core_idx, [k - 1, k]])
    # Windows that would leave the frame are read shifted inside and flagged unusable.
    inside = (centre >= k) & (centre <= H - 1 - k)
    safe = np.clip(centre, k, H - 1 - k)
    raw = img.reshape(-1).take(safe * W + cols + (offsets * W)[:, None]).astype(np.float32)
    # float32 for the per-sample work (the samples have <= 16 significant bits); the 3x3
    # solve below runs in float64.
    left = raw[0] + raw[1]
    right = raw[-1] + raw[-2]
    core_off = core_idx.astype(np.float32)
    # Background line through the flank means at -(k - 0.5) and +(k - 0.5) rows.
    slope = (right - left) * np.float32(0.5 / (2 * k - 1))
    bg0 = (left + right) * np.float32(0.25)
    core = raw[2:-2]
    v = core - bg0
    v -= core_off[:, None] * slope
    usable = v > 0.5
    # Samples at or below the background get a negligible weight (<= 0.25 against ~1e4 at the
    # peak) instead of a branch; clipped samples get weight 0.
    vpos = np.maximum(v, np.float32(0.5))
    wgt = vpos * vpos
    if sat_level is not None:
        clipped = core >= sat_level
        wgt[clipped] = 0.0
        usable &= ~clipped
    wy = wgt * np.log(vpos)
    powers = core_off[None, :] ** np.arange(5, dtype=np.float32)[:, None]  # (5, n)
    s0, s1, s2, s3, s4 = (powers @ wgt).astype(np.float64)  # sums w x^k, k = 0..4
    t0, t1, t2 = (powers[:3] @ wy).astype(np.float64)  # sums w y x^k, k = 0..2
    # Cramer's rule for the 3x3 normal equations (batched, closed form).
    m1 = s2 * s4 - s3 * s3
    m2 = s1 * s4 - s2 * s3
    m3 = s1 * s3 - s2 * s2
    det = s0 * m1 - s1 * m2 + s2 * m3
    with np.errstate(divide="ignore", invalid="ignore"):
        b = (s0 * (t1 * s4 - s3 * t2) - t0 * m2 + s2 * (s1 * t2 - t1 * s2)) / det
        c = (s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * m3) / det
        shift = -b / (2.0 * c)
        sigma = np.sqrt(-0.5 / c)
    flank_d = np.concatenate([raw[0] - raw[1], raw[-1] - raw[-2]])
    return shift, sigma, bg0, flank_d, inside & (np.count_nonzero(usable, 0) >= 3)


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
    if half_window < 1:
        raise FrameError(f"half_window must be >= 1, got {half_window}")
    if smooth < 1 or smooth % 2 == 0:
        raise FrameError(f"smooth must be an odd integer >= 1, got {smooth}")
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
    centre = (start + end) // 2
    W = img.shape[1]
    saturated = colmax >= sat_level
    any_sat = bool(saturated.any())
    shift, sigma, bg0, flank_d, ok = _fit(
        img,
        centre,
        np.arange(W),
        half_window,
        sat_level if any_sat else None,
    )
    # Flat (saturated) tops need a window reaching half_window rows past the run, so that the
    # fit sees unclipped samples on both sides: refit those columns only.
    long_run = (
        np.flatnonzero(saturated | (end - start > 1))
        if any_sat
        else np.flatnonzero(end - start > 1)
    )
    if long_run.size:
        hw_long = min(
            half_window + int((end - start)[long_run].max() + 1) // 2,
            (img.shape[0] - 1) // 2 - FLANK_GAP - 2,
        )
        s2, g2, b2, _f2, ok2 = _fit(img, centre[long_run], long_run, hw_long, sat_level)
        shift[long_run], sigma[long_run], bg0[long_run], ok[long_run] = s2, g2, b2, ok2
    contrast = colmax.astype(np.float64) - bg0

    absd = np.abs(flank_d)
    half = absd.size // 2
    # Median absolute flank difference (upper median for an even count; 2W samples).
    noise = float(_MAD_TO_SIGMA * np.partition(absd, half)[half] / np.sqrt(2.0))
    threshold = max(threshold_sigma * noise, float(min_contrast))
    reach = np.maximum(half_window, (end - start + 1) / 2 + 1)
    valid = (
        ok
        & (contrast > threshold)
        & np.isfinite(shift)
        & np.isfinite(sigma)
        & (np.abs(shift) <= reach)
    )
    position = np.where(valid, centre + shift + origin, np.nan)
    width = np.where(valid, _FWHM_PER_SIGMA * sigma, np.nan)
    return StripeResult(
        index=np.arange(W) + first_index,
        position=position,
        peak=colmax.astype(np.float64),
        contrast=contrast,
        width=width,
        saturated=saturated,
        valid=valid,
        noise_dn=noise,
        rows=rows,
    )
