"""Bad camera frames into the stripe extractor and the sweep processing: wrong shape (colour,
1-D, empty, too small, another size than the camera was calibrated for), wrong depth (float,
signed, 32-bit, bool, foreign byte order), NaN, bad ROI and options. Each gives a FrameError
(GeometryError for impossible axis readings) naming what is wrong; the caller's frame is never
modified; odd memory layouts (non-contiguous, Fortran order, negative strides) are not bad
input and give the same result as the contiguous frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from cellctl.errors import CellctlError, GeometryError
from cellctl.geometry.transforms import RigidTransform
from cellctl.sequencer.sweep import process_frame
from cellctl.vision.features import StripeScan, measure_flange
from cellctl.vision.stripe import FrameError, extract_stripe
from cellctl.vision.triangulation import (
    CameraIntrinsics,
    LaserPlane,
    SensorModel,
    design_camera_pose,
)
from tests.badinput.conftest import assert_bad_input, run_cli

W, H = 160, 96


def stripe_frame(
    width: int = W, height: int = H, dtype: Any = np.uint8, seed: int = 3
) -> NDArray[Any]:
    """A frame with a Gaussian stripe along the rows (its true row per column is ``truth``)."""
    rng = np.random.default_rng(seed)
    truth = height / 2 + 0.04 * (np.arange(width) - width / 2)
    r = np.arange(height, dtype=np.float64)[:, None]
    peak = 170 if dtype == np.uint8 else 40000
    img = 10 + peak * np.exp(-0.125 * (r - truth) ** 2) + rng.normal(0, 2, (height, width))
    return np.clip(np.rint(img), 0, np.iinfo(dtype).max).astype(dtype)


GOOD = stripe_frame()

# (id, frame, message part)
BAD_FRAMES: list[tuple[str, Any, str]] = [
    ("colour-bgr", np.dstack([GOOD] * 3), "3-channel colour image"),
    ("colour-bgra", np.dstack([GOOD] * 4), "4-channel colour image"),
    ("one-channel-3d", GOOD[:, :, None], "2-D grey image (H, W), got shape (96, 160, 1)"),
    ("one-dimensional", GOOD[0], "2-D grey image (H, W), got shape (160,)"),
    ("scalar", np.uint8(7), "numpy array"),
    ("list", GOOD.tolist(), "must be a numpy array (H, W), got list"),
    (
        "float32",
        GOOD.astype(np.float32),
        "dtype must be uint8 or uint16 (8- or 16-bit grey), got float32",
    ),
    ("float-nan", np.where(GOOD > 100, np.nan, GOOD.astype(np.float64)), "got float64"),
    ("int16", GOOD.astype(np.int16), "got int16"),
    ("uint32", GOOD.astype(np.uint32), "got uint32"),
    ("bool", GOOD > 100, "got bool"),
    ("big-endian-16", GOOD.astype(">u2"), "not in this machine's byte order"),
    ("empty-rows", np.zeros((0, W), np.uint8), "frame is empty (shape (0, 160))"),
    ("empty-cols", np.zeros((H, 0), np.uint8), "frame is empty (shape (96, 0))"),
    ("too-few-rows", GOOD[:12], "too small: 12 px across the line (rows), need >= 16"),
]


@pytest.mark.parametrize(
    ("frame", "needle"), [c[1:] for c in BAD_FRAMES], ids=[c[0] for c in BAD_FRAMES]
)
def test_bad_frame_is_refused_and_left_as_it_was(frame: Any, needle: str) -> None:
    copy = np.array(frame, copy=True) if isinstance(frame, np.ndarray) else frame
    with pytest.raises(FrameError) as info:
        extract_stripe(frame)
    assert needle in str(info.value), str(info.value)
    assert isinstance(info.value, CellctlError) and isinstance(info.value, ValueError)
    if isinstance(frame, np.ndarray):
        assert frame.dtype == copy.dtype and np.array_equal(frame, copy, equal_nan=True)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"roi": (0, 0, W, H + 1)}, "is not inside the 160x96 frame"),
        ({"roi": (-1, 0, 10, H)}, "is not inside"),
        ({"roi": (0, 0, 0, H)}, "is not inside"),
        ({"roi": (0, 0, W)}, "roi must be (x, y, width, height)"),
        ({"roi": (0.5, 0, 10, H)}, "roi must hold four integers"),
        ({"roi": (True, 0, 10, H)}, "roi must hold four integers"),
        ({"roi": "0,0,10,10"}, "roi must be (x, y, width, height)"),
        ({"half_window": 0}, "half_window must be an integer >= 1, got 0"),
        ({"half_window": 2.5}, "half_window must be an integer >= 1, got 2.5"),
        ({"half_window": 60}, "too small: 96 px across the line (rows), need >= 129"),
        ({"smooth": 2}, "smooth must be an odd integer >= 1, got 2"),
        ({"smooth": 3.0}, "smooth must be an odd integer"),
        (
            {"threshold_sigma": float("nan")},
            "threshold_sigma must be a finite number >= 0, got nan",
        ),
        ({"threshold_sigma": -1.0}, "threshold_sigma must be a finite number >= 0"),
        ({"min_contrast": float("inf")}, "min_contrast must be a finite number >= 0 DN, got inf"),
        ({"saturation": float("nan")}, "saturation must be a finite level > 0 DN, got nan"),
        ({"saturation": 0}, "saturation must be a finite level > 0 DN, got 0"),
    ],
    ids=lambda v: str(v),
)
def test_bad_roi_and_options(kwargs: dict[str, Any], needle: str) -> None:
    frame = GOOD.copy()
    with pytest.raises(FrameError) as info:
        extract_stripe(frame, **kwargs)
    assert needle in str(info.value), str(info.value)
    assert np.array_equal(frame, GOOD)


@pytest.mark.parametrize(
    "view",
    [
        lambda f: np.asfortranarray(f),
        lambda f: np.ascontiguousarray(np.pad(f, ((0, 0), (0, 7)))[:, :W]),  # copy: reference
        lambda f: np.pad(f, ((0, 0), (0, 7)))[:, :W],  # row stride > width
        lambda f: np.repeat(f, 2, axis=1)[:, ::2],  # column stride 2
        lambda f: f[::-1][::-1],  # negative strides twice
    ],
    ids=["fortran", "padded-copy", "padded-view", "strided", "negative-strides"],
)
def test_memory_layout_is_not_bad_input(view: Any) -> None:
    frame = view(GOOD)
    before = frame.copy()
    ref = extract_stripe(np.ascontiguousarray(GOOD))
    got = extract_stripe(frame)
    np.testing.assert_array_equal(got.position, ref.position)
    np.testing.assert_array_equal(got.valid, ref.valid)
    assert got.frame_shape == (H, W)
    assert np.array_equal(frame, before)
    assert ref.valid.mean() > 0.9  # the reference frame does hold a stripe


def test_read_only_frames_work_and_rows_mode_checks_the_other_axis() -> None:
    frame = GOOD.copy()
    frame.setflags(write=False)
    assert extract_stripe(frame).valid.any()
    with pytest.raises(FrameError, match=r"12 px across the line \(columns\)"):
        extract_stripe(GOOD[:, :12], rows=True)


# -- frames against the sensor calibration ---------------------------------------------------


def sensor_model(width: int = W, height: int = H) -> SensorModel:
    k = np.array([[400.0, 0.0, width / 2], [0.0, 400.0, height / 2], [0.0, 0.0, 1.0]])
    pose = design_camera_pose(200.0, 100.0)
    # The laser sheet y_s = 0 of the sensor frame, in the camera frame.
    normal_c = pose.rotation @ np.array([0.0, 1.0, 0.0])
    plane = LaserPlane.from_point_normal(pose.translation_mm, normal_c)
    return SensorModel(
        CameraIntrinsics(k, np.zeros(5), width, height), plane, pose, RigidTransform.identity()
    )


def scans_of(frame: NDArray[Any], n: int = 8) -> list[StripeScan]:
    stripe = extract_stripe(frame)
    return [StripeScan.from_stripe(stripe, (100.0, 200.0 + i, 300.0)) for i in range(n)]


def test_a_frame_of_another_size_than_calibrated_is_refused() -> None:
    model = sensor_model()
    good = scans_of(GOOD)
    pts = model.stripe_to_cell(
        good[0].position_px, good[0].readings_mm, frame_shape=good[0].frame_shape
    )
    assert np.isfinite(pts).all(axis=1).mean() > 0.9  # the right size works
    for frame, needle in [
        (
            stripe_frame(2 * W, H),
            f"frame is {2 * W}x{H} px but the sensor was calibrated for {W}x{H} px",
        ),
        (
            stripe_frame(W, 2 * H),
            f"frame is {W}x{2 * H} px but the sensor was calibrated for {W}x{H} px",
        ),
        (stripe_frame(W // 2, H), f"frame is {W // 2}x{H} px"),
    ]:
        with pytest.raises(FrameError, match=needle.replace("(", r"\(")):
            measure_flange(scans_of(frame), model, feature="P1", nominal_mm=np.zeros(3))
    # Without a known frame size, stripe pixels beyond the calibrated image are still refused.
    wide = extract_stripe(stripe_frame(2 * W, H))
    with pytest.raises(FrameError, match=f"outside the calibrated {W}x{H} px image"):
        model.stripe_to_sensor(wide.position, index=wide.index)


@pytest.mark.parametrize(
    ("make", "error", "needle"),
    [
        (
            lambda s: StripeScan(s.position_px, s.valid[:-1], s.readings_mm),
            FrameError,
            "valid has shape (159,)",
        ),
        (
            lambda s: StripeScan(s.position_px[None, :], s.valid[None, :], s.readings_mm),
            FrameError,
            "position_px must be 1-D",
        ),
        (
            lambda s: StripeScan(s.position_px, s.valid, s.readings_mm, index=np.arange(3)),
            FrameError,
            "index has shape (3,)",
        ),
        (
            lambda s: StripeScan(s.position_px, s.valid, np.array([1.0, np.nan, 2.0])),
            GeometryError,
            "three finite axis readings",
        ),
        (
            lambda s: StripeScan(s.position_px, s.valid, np.array([1.0, 2.0])),
            GeometryError,
            "three finite axis readings",
        ),
        (
            lambda s: StripeScan(s.position_px, s.valid, s.readings_mm, r_deg=float("inf")),
            GeometryError,
            "r_deg must be finite",
        ),
    ],
    ids=["valid-length", "2-d-position", "index-length", "nan-reading", "two-readings", "inf-r"],
)
def test_inconsistent_scans_are_refused(make: Any, error: type[Exception], needle: str) -> None:
    scan = scans_of(GOOD, 1)[0]
    with pytest.raises(error) as info:
        make(scan)
    assert needle in str(info.value)


def test_sensor_to_cell_refuses_impossible_readings() -> None:
    model = sensor_model()
    with pytest.raises(GeometryError, match="three finite values"):
        model.sensor_to_cell(np.zeros((2, 3)), [1.0, 2.0, float("nan")])
    with pytest.raises(GeometryError, match="finite R"):
        model.sensor_to_cell(np.zeros((2, 3)), [1.0, 2.0, 3.0], float("nan"))


@pytest.mark.parametrize("case", ["colour-bgr", "float32", "empty-rows", "big-endian-16"])
def test_sweep_frame_processing_refuses_bad_frames(case: str) -> None:
    frame, needle = next(c[1:] for c in BAD_FRAMES if c[0] == case)
    with pytest.raises(FrameError) as info:
        process_frame(frame, (1.0, 2.0, 3.0), 0.0)
    assert needle in str(info.value)
    processed = process_frame(GOOD, (1.0, 2.0, 3.0), 0.0)
    assert processed.scan.frame_shape == (H, W) and processed.n_peak > 0


# -- cellctl stripe FRAME.png --------------------------------------------------------------------


def _raw(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _png(path: Path, img: NDArray[Any]) -> Path:
    assert cv2.imwrite(str(path), img)
    return path


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda d: d / "absent.png", "cannot read file: No such file or directory"),
        (lambda d: d, "cannot read file: Is a directory"),
        (lambda d: _raw(d / "e.png", b""), "file is empty"),
        (lambda d: _raw(d / "t.png", b"not a png"), "not a readable image (9 bytes"),
        (
            lambda d: _raw(d / "cut.png", _png(d / "full.png", GOOD).read_bytes()[:200]),
            "not a readable image (200 bytes: truncated",
        ),
        (lambda d: _png(d / "c.png", np.dstack([GOOD] * 3)), "not a grey image: 3 channels"),
        (
            lambda d: _png(d / "c16.png", np.dstack([GOOD.astype(np.uint16)] * 4)),
            "not a grey image: 4 channels",
        ),
        (lambda d: _png(d / "f.tiff", GOOD.astype(np.float32)), "unsupported depth float32"),
        (lambda d: _png(d / "small.png", GOOD[:10]), "too small: 10 px across the line"),
    ],
    ids=[
        "missing",
        "directory",
        "empty",
        "text",
        "truncated",
        "colour",
        "colour-16-alpha",
        "float-tiff",
        "too-small",
    ],
)
def test_stripe_cli_bad_images(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, needle: str
) -> None:
    path = make(tmp_path)
    run = run_cli(capsys, ["stripe", str(path), "--json"])
    assert_bad_input(run, f"cellctl: error: {path}: ", needle)


@settings(
    max_examples=150,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    shape=st.lists(st.integers(0, 48), min_size=0, max_size=3).map(tuple),
    dtype=st.sampled_from(["u1", "u2", ">u2", "i1", "i2", "u4", "f4", "f8", "?"]),
    rows=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_any_array_gives_a_result_of_its_width_or_a_frame_error(
    shape: tuple[int, ...], dtype: str, rows: bool, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    arr = (rng.random(shape) * 300).astype(dtype)
    if arr.dtype.kind == "f" and arr.size:
        arr.flat[0] = np.nan
    before = arr.copy()
    try:
        res = extract_stripe(arr, rows=rows)
    except FrameError:
        assert np.array_equal(arr, before, equal_nan=True)
        return
    assert arr.dtype in (np.uint8, np.uint16) and arr.ndim == 2
    n = arr.shape[0] if rows else arr.shape[1]
    assert res.position.shape == res.valid.shape == (n,)
    assert np.isfinite(res.position[res.valid]).all() and np.isnan(res.position[~res.valid]).all()
    assert np.array_equal(arr, before)
