"""Malformed calibration files (versioned JSON with checksum, incl. the "sensor" section):
CalibrationFileError naming the file and the entry; nothing is written over an existing
calibration, and `cellctl evaluate`/`calibrate` exit 2 with one line.

The mutations start from the bundled paper-table3 calibration; the checksum is recomputed after
each semantic mutation (so that the check under test, not the checksum, refuses the file)."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellctl.calibration.calfile import (
    document_checksum,
    load_calibration,
    parse_calibration,
    save_calibration,
)
from cellctl.errors import CalibrationFileError
from cellctl.geometry.gantry_model import PARAMETER_NAMES
from cellctl.vision.sensor_calibration import SensorCalibration, sensor_calibration_of
from tests.badinput.conftest import FileState, assert_bad_input, bundled_text, run_cli

BASE: dict[str, Any] = json.loads(bundled_text("calibrations", "paper-table3.json"))
N = len(PARAMETER_NAMES)


def sensor_section() -> dict[str, Any]:
    """A sensor section in SensorCalibration.to_json's layout (checked below to round-trip)."""
    return {
        "format": "cellctl-sensor",
        "version": 1,
        "design": {"standoff_mm": 200.0, "baseline_mm": 100.0},
        "camera": {
            "width": 1280,
            "height": 1024,
            "camera_matrix": [[2400.0, 0.0, 640.0], [0.0, 2400.0, 512.0], [0.0, 0.0, 1.0]],
            "dist_coeffs": [-0.05, 0.01, 0.0, 0.0, 0.0],
            "rms_px": 0.08,
            "std_camera_px": [0.5, 0.5, 0.3, 0.3],
            "std_dist": [0.001, 0.002, 0.0, 0.0, 0.0],
            "per_view_rms_px": [0.07, 0.09],
            "n_views": 12,
            "rejected_views": [3],
        },
        "laser_plane": {
            "normal": [0.0, 0.894427, -0.447214],
            "distance_mm": 0.0001,
            "rms_mm": 0.004,
            "normal_std_deg": [0.01, 0.01],
            "distance_std_mm": 0.003,
            "n_points": 4000,
            "n_poses": 6,
            "rejected": {"outlier_points": 3},
        },
        "mount": {
            "rotvec_deg": [0.01, -0.02, 0.03],
            "translation_mm": [0.1, -0.2, 0.05],
            "rms_mm": 0.006,
            "rotation_std_deg": [0.001, 0.001, 0.002],
            "translation_std_mm": [0.002, 0.002, 0.003],
            "n_points": 900,
            "n_positions": 9,
            "rejected": {},
        },
    }


def with_covariance(doc: dict[str, Any]) -> None:
    u = 1e-3 * (1.0 + np.arange(N))
    doc["gantry"]["covariance"] = np.diag(u**2).tolist()
    doc["gantry"]["standard_uncertainty"] = dict(zip(PARAMETER_NAMES, u.tolist(), strict=True))


def write(path: Path, doc: Any, *, fix_checksum: bool = True) -> Path:
    if fix_checksum and isinstance(doc, dict) and isinstance(doc.get("checksum"), dict):
        doc["checksum"]["value"] = document_checksum(doc)
    path.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return path


def setp(*keys: str | int, value: Any) -> Callable[[dict[str, Any]], None]:
    def apply(doc: dict[str, Any]) -> None:
        target: Any = doc
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value

    return apply


def delp(*keys: str) -> Callable[[dict[str, Any]], None]:
    def apply(doc: dict[str, Any]) -> None:
        target: Any = doc
        for k in keys[:-1]:
            target = target[k]
        del target[keys[-1]]

    return apply


def cov(change: Callable[[np.ndarray], None]) -> Callable[[dict[str, Any]], None]:
    def apply(doc: dict[str, Any]) -> None:
        with_covariance(doc)
        c = np.array(doc["gantry"]["covariance"])
        change(c)
        doc["gantry"]["covariance"] = c.tolist()

    return apply


def sensor(change: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
    def apply(doc: dict[str, Any]) -> None:
        doc["sensor"] = sensor_section()
        change(doc["sensor"])

    return apply


def _asym(c: np.ndarray) -> None:
    c[0, 1] = 1e-7


def _not_psd(c: np.ndarray) -> None:
    c[0, 1] = c[1, 0] = 1.0  # |off-diagonal| far above sqrt(c00 c11)


def _diag_mismatch(c: np.ndarray) -> None:
    c[2, 2] *= 4.0


# (id, mutation, message part)
CASES: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    (
        "format",
        setp("format", value="something-else"),
        "not a cellctl calibration: format is 'something-else'",
    ),
    ("version-newer", setp("version", value=2), "version 2 was written by a newer cellctl"),
    ("version-older", setp("version", value=0), "unsupported calibration file version 0"),
    ("version-string", setp("version", value="1"), "version must be an integer, got '1'"),
    ("checksum-missing", delp("checksum"), "the calibration file is missing 'checksum'"),
    (
        "checksum-algorithm",
        setp("checksum", "algorithm", value="md5"),
        "checksum algorithm 'md5' is not supported",
    ),
    ("name-empty", setp("name", value=""), "name must be a non-empty string"),
    ("name-missing", delp("name"), "the calibration file is missing 'name'"),
    (
        "created-not-iso",
        setp("created_at", value="yesterday"),
        "created_at 'yesterday' is not an ISO 8601 timestamp",
    ),
    ("created-not-utc", setp("created_at", value="2026-12-13T08:00:00+01:00"), "must be in UTC"),
    ("model-name", setp("model", "name", value="gantry-2d"), "model 'gantry-2d' is not supported"),
    ("l0-negative", setp("model", "l0_mm", value=-2190.0), "model.l0_mm must be > 0"),
    ("l0-string", setp("model", "l0_mm", value="2190"), "model.l0_mm must be a number"),
    (
        "gantry-unknown-key",
        setp("gantry", "colour", value=1),
        "gantry has unknown key(s) ['colour']",
    ),
    (
        "parameter-missing",
        delp("gantry", "parameters", "k_z"),
        "gantry.parameters is missing parameter(s) ['k_z']",
    ),
    (
        "parameter-unknown",
        setp("gantry", "parameters", "k_w", value=1.0),
        "gantry.parameters has unknown parameter(s) ['k_w']",
    ),
    (
        "parameter-string",
        setp("gantry", "parameters", "h_x_mm", value="0.2"),
        "gantry.parameters.h_x_mm must be a number",
    ),
    (
        "parameter-bool",
        setp("gantry", "parameters", "k_y", value=True),
        "gantry.parameters.k_y must be a number",
    ),
    (
        "uncertainty-missing",
        delp("gantry", "standard_uncertainty", "k_x1"),
        "gantry.standard_uncertainty must name exactly the 13",
    ),
    (
        "uncertainty-negative",
        setp("gantry", "standard_uncertainty", "k_x1", value=-1e-4),
        "gantry.standard_uncertainty.k_x1 is negative",
    ),
    (
        "covariance-shape",
        setp("gantry", "covariance", value=[[1.0, 0.0], [0.0, 1.0]]),
        "gantry.covariance must be a 13x13 matrix",
    ),
    ("covariance-asymmetric", cov(_asym), "gantry.covariance is not symmetric"),
    ("covariance-not-psd", cov(_not_psd), "gantry.covariance is not positive semi-definite"),
    (
        "covariance-diagonal",
        cov(_diag_mismatch),
        f"gantry.standard_uncertainty.{PARAMETER_NAMES[2]} = 0.003 does not match the "
        "covariance diagonal",
    ),
    (
        "fixed-unknown",
        setp("gantry", "fixed", value=["k_q"]),
        "gantry.fixed names unknown parameter(s) ['k_q']",
    ),
    (
        "rank-out-of-range",
        setp("gantry", "rank", value=14),
        "gantry.rank must be an integer in 0..13",
    ),
    ("noise-zero", setp("sensor_noise_mm", value=0.0), "sensor_noise_mm must be > 0"),
    ("method-empty", setp("method", value=""), "method must be a non-empty string"),
    ("source-list", setp("source", value=[]), "source must be a JSON object"),
    ("sensor-not-object", setp("sensor", value=[1, 2]), "sensor must be a JSON object, got list"),
    (
        "sensor-format",
        sensor(setp("format", value="cellctl-sensor-v0")),
        "sensor: expected format 'cellctl-sensor' version 1",
    ),
    (
        "sensor-version",
        sensor(setp("version", value=2)),
        "sensor: expected format 'cellctl-sensor' version 1",
    ),
    ("sensor-no-camera", sensor(delp("camera")), "sensor is missing 'camera'"),
    (
        "sensor-matrix-2x3",
        sensor(setp("camera", "camera_matrix", value=[[1.0, 0, 0], [0, 1.0, 0]])),
        "sensor.camera.camera_matrix must be 3x3, got 2x3",
    ),
    (
        "sensor-matrix-ragged",
        sensor(setp("camera", "camera_matrix", value=[[1.0, 0, 0], [0, 1.0], [0, 0, 1]])),
        "sensor.camera.camera_matrix: rows of different lengths",
    ),
    (
        "sensor-matrix-string",
        sensor(setp("camera", "camera_matrix", 0, 2, value="640")),
        "sensor.camera.camera_matrix[0][2] must be a number",
    ),
    (
        "sensor-focal-negative",
        sensor(setp("camera", "camera_matrix", 1, 1, value=-2400.0)),
        "focal lengths fx, fy must be > 0",
    ),
    (
        "sensor-dist-count",
        sensor(setp("camera", "dist_coeffs", value=[0.0, 0.0, 0.0])),
        "sensor.camera.dist_coeffs must hold 4, 5, 8, 12, 14 coefficients, got 3",
    ),
    (
        "sensor-width-zero",
        sensor(setp("camera", "width", value=0)),
        "sensor.camera.width must be >= 1, got 0",
    ),
    (
        "sensor-height-float",
        sensor(setp("camera", "height", value=1024.0)),
        "sensor.camera.height must be an integer",
    ),
    (
        "sensor-normal-zero",
        sensor(setp("laser_plane", "normal", value=[0.0, 0.0, 0.0])),
        "sensor.laser_plane.normal must be a non-zero 3-vector",
    ),
    (
        "sensor-normal-short",
        sensor(setp("laser_plane", "normal", value=[0.0, 1.0])),
        "sensor.laser_plane.normal must be a non-zero 3-vector",
    ),
    (
        "sensor-distance-missing",
        sensor(delp("laser_plane", "distance_mm")),
        "sensor.laser_plane is missing 'distance_mm'",
    ),
    (
        "sensor-rotvec-short",
        sensor(setp("mount", "rotvec_deg", value=[0.0, 0.0])),
        "sensor.mount.rotvec_deg must hold 3 numbers, got 2",
    ),
    (
        "sensor-standoff-zero",
        sensor(setp("design", "standoff_mm", value=0.0)),
        "sensor.design.standoff_mm must be > 0",
    ),
    (
        "sensor-rejected-list",
        sensor(setp("mount", "rejected", value=[])),
        "sensor.mount.rejected must be a JSON object",
    ),
]


def test_the_baselines_are_valid(tmp_path: Path) -> None:
    doc = copy.deepcopy(BASE)
    with_covariance(doc)
    doc["sensor"] = sensor_section()
    cal = load_calibration(write(tmp_path / "ok.json", doc))
    # The sensor baseline is the real layout: the vision layer reads it and writes it back.
    sc = sensor_calibration_of(cal)
    assert isinstance(sc, SensorCalibration)
    assert_same(json.loads(json.dumps(sc.to_json())), doc["sensor"])


def assert_same(got: Any, want: Any, where: str = "sensor") -> None:
    """Same layout (keys, lengths) and values (numbers to 1e-5 relative)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-5, abs=1e-9), where
    else:
        assert got == want, where


@pytest.mark.parametrize(("mutate", "needle"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_malformed_calibration_is_refused_naming_the_entry(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], None], needle: str
) -> None:
    doc = copy.deepcopy(BASE)
    mutate(doc)
    path = write(tmp_path / "bad.json", doc)
    with pytest.raises(CalibrationFileError) as info:
        load_calibration(str(path))
    assert info.value.path == str(path)
    assert str(info.value).startswith(f"{path}: ")
    assert needle in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "not valid JSON (truncated or corrupt?)"),
        (
            bundled_text("calibrations", "paper-table3.json")[:700],
            "not valid JSON (truncated or corrupt?)",
        ),
        ('{"format": NaN}', "non-finite number NaN is not allowed"),
        ('{"format": -Infinity}', "non-finite number -Infinity is not allowed"),
        ("[1, 2, 3]", "the calibration file must be a JSON object, got list"),
        ('"cellctl-calibration"', "must be a JSON object, got str"),
    ],
    ids=["empty", "truncated", "nan", "infinity", "list", "string"],
)
def test_corrupt_json_text(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "c.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(CalibrationFileError) as info:
        load_calibration(path)
    assert needle in str(info.value), str(info.value)
    if "truncated" in needle:
        assert "at line" in str(info.value)


def test_edited_value_fails_the_checksum_and_not_utf8(tmp_path: Path) -> None:
    doc = copy.deepcopy(BASE)
    doc["gantry"]["parameters"]["k_x1"] = 1.5
    path = write(tmp_path / "edited.json", doc, fix_checksum=False)
    with pytest.raises(
        CalibrationFileError, match="checksum mismatch: the file is corrupt or was edited"
    ):
        load_calibration(path)
    raw = path.read_bytes().replace(b"paper-table3", b"paper-t\xe4ble3")
    path.write_bytes(raw)
    with pytest.raises(CalibrationFileError, match="not a text"):
        load_calibration(path)
    with pytest.raises(
        CalibrationFileError, match=r"calibration is for a gantry with l0 = 2190\.0 mm"
    ):
        parse_calibration(json.dumps(BASE), "p.json", expected_l0_mm=2000.0)


def test_an_invalid_calibration_is_never_written_over_a_good_one(tmp_path: Path) -> None:
    good = load_calibration("paper-table3")
    out = tmp_path / "active.json"
    save_calibration(good, out)
    before = FileState.of(out)
    import dataclasses

    bad = dataclasses.replace(good, sensor_noise_mm=float("nan"))
    with pytest.raises(CalibrationFileError):
        save_calibration(bad, out)
    bad_sensor = dataclasses.replace(good, extra_sections={"sensor": {"format": "cellctl-sensor"}})
    with pytest.raises(CalibrationFileError, match="sensor"):
        save_calibration(bad_sensor, out)
    assert FileState.of(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["active.json"], "no temp file left"


def test_a_failed_write_leaves_the_target_and_no_temp_file(tmp_path: Path) -> None:
    good = load_calibration("paper-table3")
    target = tmp_path / "is-a-directory.json"
    target.mkdir()
    (target / "keep").write_text("x")
    with pytest.raises(OSError):
        save_calibration(good, target)
    assert (target / "keep").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["is-a-directory.json"]
    with pytest.raises(OSError):
        save_calibration(good, tmp_path / "no-such-dir" / "cal.json")


@pytest.mark.parametrize("case", ["checksum-algorithm", "sensor-matrix-2x3", "covariance-not-psd"])
def test_evaluate_refuses_a_bad_calibration_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    mutate, needle = next(c[1:] for c in CASES if c[0] == case)
    doc = copy.deepcopy(BASE)
    mutate(doc)
    path = write(tmp_path / "bad.json", doc)
    before = FileState.of(path)
    run = run_cli(capsys, ["evaluate", "--paper", "--calibration", str(path), "--json"])
    assert_bad_input(run, str(path), needle)
    assert FileState.of(path) == before


@settings(
    max_examples=120,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(data=st.data())
def test_any_value_anywhere_gives_a_calibration_or_a_calibration_file_error(
    data: st.DataObject,
) -> None:
    """Replace one value at a random place of a valid document (checksum fixed) by an
    arbitrary JSON value: either it still loads, or CalibrationFileError; never another
    exception."""
    doc = copy.deepcopy(BASE)
    with_covariance(doc)
    doc["sensor"] = sensor_section()
    node: Any = doc
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = data.draw(st.sampled_from(keys))
        if (
            key == "checksum"
            or not isinstance(node[key], dict | list)
            or not node[key]
            or data.draw(st.booleans())
        ):
            break
        node = node[key]
    value = data.draw(
        st.recursive(
            st.none()
            | st.booleans()
            | st.integers(-(2**70), 2**70)
            | st.floats(allow_nan=False, allow_infinity=False)
            | st.text(max_size=5),
            lambda inner: (
                st.lists(inner, max_size=4)
                | st.dictionaries(st.text(max_size=4), inner, max_size=3)
            ),
            max_leaves=8,
        )
    )
    node[key] = value
    if isinstance(doc.get("checksum"), dict):
        doc["checksum"]["value"] = document_checksum(doc)
    try:
        parse_calibration(json.dumps(doc), "fuzz.json")
    except CalibrationFileError as exc:
        assert exc.path == "fuzz.json" and str(exc).startswith("fuzz.json: ")
