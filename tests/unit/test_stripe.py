"""Stripe extraction on synthetic frames with known truth (numpy-generated, fixed seeds)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from cellctl.errors import CellctlError
from cellctl.vision import FrameError, extract_stripe

SIGMA = 2.0
AMP = 170.0
BG = 10.0
NOISE = 4.0


def _truth(width: int, height: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """A gently tilted and curved line with a random subpixel centre in every column."""
    x = np.arange(width) - width / 2
    return (
        height * 0.45
        + rng.uniform(-3, 3)
        + 0.03 * x
        + 60.0 * (x / width) ** 2
        + rng.uniform(-0.5, 0.5, width)
    )


def _frame(
    seed: int,
    *,
    width: int = 1280,
    height: int = 256,
    amp: float = AMP,
    sigma: float = SIGMA,
    bg: float | NDArray[np.float64] = BG,
    noise: float = NOISE,
    scale: float = 1.0,
    dtype: type[np.unsignedinteger] = np.uint8,
    empty: NDArray[np.bool_] | None = None,
    extra: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.unsignedinteger], NDArray[np.float64]]:
    rng = np.random.default_rng(seed)
    centre = _truth(width, height, rng)
    r = np.arange(height, dtype=np.float64)[:, None]
    stripe = amp * np.exp(-0.5 * ((r - centre) / sigma) ** 2)
    if empty is not None:
        stripe[:, empty] = 0.0
    img = bg + stripe + rng.normal(0.0, noise, (height, width))
    if extra is not None:
        img = img + extra
    top = np.iinfo(dtype).max
    return np.clip(np.rint(img * scale), 0, top).astype(dtype), centre


def _rms(res_pos: NDArray[np.float64], truth: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.nanmean((res_pos - truth) ** 2)))


def test_accuracy_rms_within_005_px() -> None:
    errors = []
    for seed in range(3):
        frame, truth = _frame(seed)
        res = extract_stripe(frame)
        assert res.valid.all()
        assert not res.saturated.any()
        errors.append(res.position - truth)
    err = np.concatenate(errors)
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms <= 0.05, rms
    assert abs(float(err.mean())) < 0.01
    assert 0.9 * NOISE < res.noise_dn < 1.2 * NOISE


def test_width_is_fwhm_of_the_stripe() -> None:
    frame, _ = _frame(7)
    res = extract_stripe(frame)
    fwhm = 2.0 * np.sqrt(2.0 * np.log(2.0)) * SIGMA
    assert abs(float(np.median(res.width)) - fwhm) < 0.1 * fwhm


def test_pixel_centre_convention() -> None:
    r = np.arange(40, dtype=np.float64)[:, None]
    img = 10 + 200 * np.exp(-0.5 * ((r - 10.0) / SIGMA) ** 2) * np.ones((1, 8))
    res = extract_stripe(np.rint(img).astype(np.uint8))
    np.testing.assert_allclose(res.position, 10.0, atol=1e-9)


def test_saturated_flat_top_is_unbiased() -> None:
    # Amplitude such that the clipped Gaussian is ~5 px wide at 255 DN.
    amp = (255.0 - BG) / np.exp(-0.5 * (2.5 / SIGMA) ** 2)
    errors = []
    for seed in range(3):
        frame, truth = _frame(100 + seed, amp=amp)
        res = extract_stripe(frame)
        assert res.saturated.mean() > 0.99
        assert res.valid.all()
        run = (frame == 255).sum(axis=0)
        assert 4 <= np.median(run) <= 6
        errors.append(res.position - truth)
    err = np.concatenate(errors)
    assert abs(float(err.mean())) <= 0.05
    assert float(np.sqrt(np.mean(err**2))) <= 0.1


def test_empty_columns_are_invalid() -> None:
    width = 1280
    empty = np.zeros(width, dtype=bool)
    empty[200:500] = True
    empty[900:] = True
    frame, _ = _frame(11, width=width, empty=empty)
    res = extract_stripe(frame)
    assert not res.valid[empty].any()
    assert res.valid[~empty].all()
    assert np.isnan(res.position[empty]).all()
    assert np.isnan(res.width[empty]).all()


def test_noise_only_frames_false_detection_rate() -> None:
    detections = total = 0
    for seed in range(8):
        frame, _ = _frame(200 + seed, amp=0.0)
        res = extract_stripe(frame)
        detections += int(res.valid.sum())
        total += res.valid.size
    assert detections <= 0.001 * total


def test_background_gradient() -> None:
    width, height = 1280, 256
    r = np.arange(height, dtype=np.float64)[:, None]
    x = np.arange(width, dtype=np.float64)[None, :]
    bg = 10.0 + 0.25 * r + 0.02 * x  # 10 .. ~100 DN
    frame, truth = _frame(21, width=width, height=height, bg=bg)
    res = extract_stripe(frame)
    assert res.valid.all()
    assert _rms(res.position, truth) <= 0.05


def test_second_reflection_weaker_is_ignored() -> None:
    width, height = 1280, 256
    rng = np.random.default_rng(5)
    ghost_centre = _truth(width, height, rng) + 40.0
    r = np.arange(height, dtype=np.float64)[:, None]
    ghost = 110.0 * np.exp(-0.5 * ((r - ghost_centre) / 3.0) ** 2)
    frame, truth = _frame(31, width=width, height=height, extra=ghost)
    res = extract_stripe(frame)
    assert res.valid.all()
    assert _rms(res.position, truth) <= 0.05


def test_equal_saturated_reflection_larger_integral_wins() -> None:
    # Both peaks clip at 255; the reflection below is narrower (smaller integral).
    width, height = 640, 256
    rng = np.random.default_rng(6)
    ghost_centre = _truth(width, height, rng) + 50.0
    r = np.arange(height, dtype=np.float64)[:, None]
    ghost = 600.0 * np.exp(-0.5 * ((r - ghost_centre) / 0.8) ** 2)
    frame, truth = _frame(41, width=width, height=height, amp=400.0, extra=ghost)
    assert ((frame[:, :] == 255).sum(axis=0) > 0).all()
    res = extract_stripe(frame)
    assert res.valid.mean() > 0.99
    assert np.nanmax(np.abs(res.position - truth)) < 0.5
    # Mirrored: the primary is now below the reflection; the rule is not "topmost".
    flipped = np.ascontiguousarray(frame[::-1])
    res_f = extract_stripe(flipped)
    assert np.nanmax(np.abs(res_f.position - (height - 1 - truth))) < 0.5


def test_16_bit_frame() -> None:
    frame, truth = _frame(51, scale=256.0, dtype=np.uint16)
    res = extract_stripe(frame)
    assert res.valid.all()
    assert _rms(res.position, truth) <= 0.05
    assert 0.9 * 256 * NOISE < res.noise_dn < 1.2 * 256 * NOISE
    # 16-bit saturation at the dtype maximum is flagged too.
    amp = (255.0 - BG) / np.exp(-0.5 * (2.5 / SIGMA) ** 2)
    sat, truth_s = _frame(52, amp=amp, scale=257.0, dtype=np.uint16)
    res_s = extract_stripe(sat)
    assert res_s.saturated.mean() > 0.99
    assert abs(float(np.nanmean(res_s.position - truth_s))) <= 0.05


def test_roi_positions_in_full_frame_coordinates() -> None:
    frame, truth = _frame(61, width=1280, height=512)
    x, y, w = 300, 150, 400
    h = 512 - 150 - 10
    res = extract_stripe(frame, roi=(x, y, w, h))
    assert res.position.shape == (w,)
    np.testing.assert_array_equal(res.index, np.arange(x, x + w))
    assert res.valid.all()
    assert _rms(res.position, truth[x : x + w]) <= 0.05
    # A ROI that excludes the stripe finds nothing.
    assert not extract_stripe(frame, roi=(0, 400, 1280, 100)).valid.any()


def test_rows_mode_matches_transposed_columns() -> None:
    frame, truth = _frame(71, width=512, height=256)
    vertical = np.ascontiguousarray(frame.T)
    res = extract_stripe(vertical, rows=True)
    assert res.rows and res.position.shape == (512,)
    assert _rms(res.position, truth) <= 0.05
    np.testing.assert_allclose(res.position, extract_stripe(frame).position)
    res_roi = extract_stripe(vertical, rows=True, roi=(20, 100, 200, 300))
    np.testing.assert_array_equal(res_roi.index, np.arange(100, 400))
    assert _rms(res_roi.position, truth[100:400]) <= 0.05


def test_speckle_with_smoothing_along_the_line() -> None:
    width, height = 1280, 256
    rng = np.random.default_rng(81)
    centre = _truth(width, height, rng)
    r = np.arange(height, dtype=np.float64)[:, None]
    speckle = rng.gamma(8.0, 1.0 / 8.0, (height, width))  # multiplicative, contrast 0.35
    img = BG + AMP * np.exp(-0.5 * ((r - centre) / SIGMA) ** 2) * speckle
    img += rng.normal(0.0, NOISE, img.shape)
    frame = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    raw = extract_stripe(frame)
    smoothed = extract_stripe(frame, smooth=5)
    assert smoothed.valid.mean() > 0.99
    # The box filter averages neighbouring columns: compare with the locally averaged truth.
    truth5 = np.convolve(centre, np.ones(5) / 5, mode="same")
    inner = slice(2, width - 2)
    rms_raw = _rms(raw.position[inner], centre[inner])
    rms_smooth = _rms(smoothed.position[inner], truth5[inner])
    assert rms_smooth < rms_raw
    assert rms_smooth < 0.2


@settings(max_examples=40, deadline=None)
@given(c=st.floats(20.0, 40.0), sigma=st.floats(1.2, 3.5), rows=st.booleans())
def test_noise_free_subpixel_centre(c: float, sigma: float, rows: bool) -> None:
    # The background flanks must clear the stripe: half_window ~ 2 sigma. What is left is the
    # flanks' share of the stripe (worst at half-pixel centres): measured <= 0.013 px.
    half_window = max(3, int(np.ceil(2.0 * sigma)))
    r = np.arange(64, dtype=np.float64)[:, None]
    img = 1000 + 50000 * np.exp(-0.5 * ((r - c) / sigma) ** 2) * np.ones((1, 4))
    frame = np.rint(img).astype(np.uint16)
    if rows:
        frame = np.ascontiguousarray(frame.T)
    res = extract_stripe(frame, rows=rows, half_window=half_window)
    assert res.valid.all()
    np.testing.assert_allclose(res.position, c, atol=0.015)


@pytest.mark.parametrize(
    ("frame", "match"),
    [
        (np.zeros((64, 64, 3), np.uint8), "2-D"),
        (np.zeros(64, np.uint8), "2-D"),
        (np.zeros((64, 64), np.float32), "dtype"),
        (np.zeros((64, 64), np.int16), "dtype"),
        (np.zeros((0, 64), np.uint8), "empty"),
        (np.zeros((10, 64), np.uint8), "too small"),
    ],
)
def test_bad_frames(frame: NDArray[np.generic], match: str) -> None:
    with pytest.raises(FrameError, match=match) as info:
        extract_stripe(frame)
    assert isinstance(info.value, CellctlError) and isinstance(info.value, ValueError)


def test_bad_options() -> None:
    frame = np.zeros((64, 64), np.uint8)
    with pytest.raises(FrameError, match="roi"):
        extract_stripe(frame, roi=(10, 10, 60, 20))
    with pytest.raises(FrameError, match="roi"):
        extract_stripe(frame, roi=(0, 0, 0, 20))
    with pytest.raises(FrameError, match="too small"):
        extract_stripe(frame, roi=(0, 0, 64, 8))
    with pytest.raises(FrameError, match="smooth"):
        extract_stripe(frame, smooth=2)
    with pytest.raises(FrameError, match="half_window"):
        extract_stripe(frame, half_window=0)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 300),
    w=st.integers(1, 40),
    top=st.sampled_from([1, 3, 255, 65535]),
    seed=st.integers(0, 2**31),
)
def test_first_last_index_matches_argmax(n: int, w: int, top: int, seed: int) -> None:
    from cellctl.vision.stripe import _first_last_index

    dtype: type[np.unsignedinteger] = np.uint8 if top <= 255 else np.uint16
    a: NDArray[np.unsignedinteger] = (
        np.random.default_rng(seed).integers(0, top + 1, (n, w)).astype(dtype)
    )
    first, last, colmax = _first_last_index(a)
    np.testing.assert_array_equal(first, a.argmax(axis=0))
    np.testing.assert_array_equal(last, n - 1 - a[::-1].argmax(axis=0))
    np.testing.assert_array_equal(colmax, a.max(axis=0))


@settings(max_examples=40, deadline=None)
@given(h=st.integers(16, 200), w=st.integers(1, 30), seed=st.integers(0, 2**31))
def test_peak_search_matches_argmax(h: int, w: int, seed: int) -> None:
    from cellctl.vision.stripe import _first_last_max

    a = np.random.default_rng(seed).integers(0, 6, (h, w)).astype(np.uint8)  # many ties
    first, last, colmax = _first_last_max(a)
    np.testing.assert_array_equal(first, a.argmax(axis=0))
    np.testing.assert_array_equal(last, h - 1 - a[::-1].argmax(axis=0))
    np.testing.assert_array_equal(colmax, a.max(axis=0))


def test_cached_constants_do_not_leak_between_frame_shapes() -> None:
    # The extractor caches index/offset arrays per (rows, width, half_window): results on a
    # frame must not depend on what ran before (other widths, dtypes, windows).
    frame, truth = _frame(11)
    first = extract_stripe(frame)
    other, _ = _frame(12, width=333, height=97, dtype=np.uint16, scale=200.0)
    extract_stripe(other, half_window=5)
    extract_stripe(other, rows=True, roi=(0, 0, 97, 97), half_window=1)
    again = extract_stripe(frame)
    np.testing.assert_array_equal(again.position, first.position)
    np.testing.assert_array_equal(again.valid, first.valid)
    assert again.noise_dn == first.noise_dn
    assert _rms(again.position, truth) <= 0.05
