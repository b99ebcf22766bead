"""Calibration files: round trip, checksum, and a specific refusal for every kind of bad file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import (
    CALIBRATION_VERSION,
    Calibration,
    bundled_calibrations,
    calibration_from_result,
    document_checksum,
    load_calibration,
    save_calibration,
)
from cellctl.calibration.golden import Placement, calibrate_gantry
from cellctl.calibration.paper_table3 import build
from cellctl.errors import CalibrationFileError
from cellctl.geometry.gantry_model import PARAMETER_NAMES, GantryParameters
from drivers.sim.gantry_truth import InstallationErrors, VirtualGantry

BUNDLED = Path(__file__).resolve().parents[2] / "cellctl" / "data" / "calibrations"


@pytest.fixture(scope="module")
def calibration() -> tuple[Calibration, list[Placement]]:
    """A real calibration from simulated golden-sample data (two placements of 10 points)."""
    rng = np.random.default_rng(42)
    gantry = VirtualGantry(InstallationErrors.random(rng))
    ref = np.array(
        [
            [438, 318, -3],
            [438, -318, -3],
            [-622, -494, 93],
            [-622, 494, 93],
            [-15.3, -723.9, -78.2],
            [-15.3, 723.9, -78.2],
            [-15.3, -720, -29.4],
            [-15.3, 720, -29.4],
            [-15.3, -720, -127],
            [-15.3, 720, -127],
        ],
        float,
    )
    ids = tuple(f"G{i}" for i in range(len(ref)))
    placements = []
    for k in range(2):
        rot = Rotation.from_euler("xz", [180.0, 10.0 * k], degrees=True)
        cell = rot.apply(ref) + np.array([750.0 + 200 * k, 700.0, 390.0 - 100 * k])
        raw = gantry.readings_for_point_mm(cell) + rng.normal(0.0, 0.01, cell.shape)
        placements.append(Placement(ids, raw, ref))
    result = calibrate_gantry(placements, sensor_noise_mm=0.01)
    return calibration_from_result(result, "unit-test", placements), placements


def write_doc(path: Path, doc: dict[str, Any], *, fix_checksum: bool = True) -> Path:
    if fix_checksum:
        doc["checksum"] = {"algorithm": "sha256", "value": document_checksum(doc)}
    path.write_text(json.dumps(doc, indent=2))
    return path


def saved_doc(cal: Calibration, tmp_path: Path) -> dict[str, Any]:
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    doc: dict[str, Any] = json.loads(path.read_text())
    return doc


def test_round_trip(calibration: tuple[Calibration, list[Placement]], tmp_path: Path) -> None:
    cal, placements = calibration
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    back = load_calibration(path, expected_l0_mm=2190.0)
    assert back.gantry == cal.gantry
    assert back.covariance is not None and cal.covariance is not None
    assert np.array_equal(back.covariance, cal.covariance)
    assert back.standard_uncertainty == cal.standard_uncertainty
    assert back.fixed == cal.fixed and back.unidentifiable == cal.unidentifiable
    assert back.rank == cal.rank and back.condition_number == cal.condition_number
    assert back.checksum == cal.checksum == document_checksum(json.loads(path.read_text()))
    assert back.name == "unit-test" and back.method == "least-squares"
    assert back.created_at.endswith("Z")
    # the data it came from are in the file
    src = back.source["placements"]
    assert [tuple(p["ids"]) for p in src] == [p.ids for p in placements]
    assert np.array_equal(np.array(src[0]["raw_mm"]), placements[0].raw_mm)
    assert np.array_equal(np.array(src[1]["reference_mm"]), placements[1].reference_mm)
    assert back.source["rms_after_mm"] < back.source["rms_before_mm"]
    # saving what was loaded gives the same file content
    again = tmp_path / "again.json"
    save_calibration(back, again)
    assert again.read_text() == path.read_text()


def test_unknown_sections_are_kept_and_checked(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path
) -> None:
    cal, _ = calibration
    doc = saved_doc(cal, tmp_path)
    doc["future"] = {"camera": {"fx_px": 1200.0}, "hand_eye": None}
    path = write_doc(tmp_path / "with_future.json", doc)
    back = load_calibration(path)
    assert back.extra_sections == {"future": {"camera": {"fx_px": 1200.0}, "hand_eye": None}}
    again = tmp_path / "again.json"
    save_calibration(back, again)
    assert json.loads(again.read_text())["future"] == doc["future"]
    # the section is covered by the checksum
    doc["future"]["camera"]["fx_px"] = 1201.0
    write_doc(path, doc, fix_checksum=False)
    with pytest.raises(CalibrationFileError, match="checksum mismatch"):
        load_calibration(path)


def test_flipping_one_digit_is_refused(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path
) -> None:
    cal, _ = calibration
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    text = path.read_text()
    key = text.index('"k_y": ') + len('"k_y": ')
    digit = next(i for i in range(key + 3, key + 12) if text[i].isdigit())
    flipped = text[:digit] + str((int(text[digit]) + 1) % 10) + text[digit + 1 :]
    assert flipped != text
    path.write_text(flipped)
    with pytest.raises(
        CalibrationFileError, match="checksum mismatch: the file is corrupt or was edited"
    ):
        load_calibration(path)


def test_truncated_file_is_refused(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path
) -> None:
    cal, _ = calibration
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(CalibrationFileError, match=r"not valid JSON \(truncated or corrupt"):
        load_calibration(path)


def mutate(doc: dict[str, Any], change: str) -> None:
    g = doc["gantry"]
    if change == "format":
        doc["format"] = "something-else"
    elif change == "newer":
        doc["version"] = CALIBRATION_VERSION + 1
    elif change == "older":
        doc["version"] = 0
    elif change == "missing":
        del g["parameters"]["k_z"]
    elif change == "extra":
        g["parameters"]["k_w"] = 1.0
    elif change == "non-finite":
        g["parameters"]["h_x_mm"] = 1e400  # json.dumps writes Infinity
    elif change == "cov-shape":
        g["covariance"] = [row[:12] for row in g["covariance"]]
    elif change == "cov-asym":
        g["covariance"][0][1] = g["covariance"][0][1] + 1.0
    elif change == "cov-neg":
        g["covariance"][0][0] = -1.0
    elif change == "unc-mismatch":
        name = next(n for n in PARAMETER_NAMES if g["standard_uncertainty"][n] is not None)
        g["standard_uncertainty"][name] *= 2.0
    elif change == "timestamp":
        doc["created_at"] = "2024-01-01T12:00:00+02:00"
    elif change == "model":
        doc["model"]["name"] = "scara"
    elif change == "bad-cosines":
        g["parameters"]["cos_psi_x"] = 0.9
        g["parameters"]["cos_psi_y"] = 0.9
    else:  # pragma: no cover - test table typo
        raise AssertionError(change)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("format", "not a cellctl calibration: format is 'something-else'"),
        ("newer", f"version {CALIBRATION_VERSION + 1} was written by a newer cellctl"),
        ("older", "unsupported calibration file version 0"),
        ("missing", r"missing parameter\(s\) \['k_z'\]"),
        ("extra", r"unknown parameter\(s\) \['k_w'\]"),
        ("non-finite", "non-finite number Infinity"),
        ("cov-shape", "covariance must be a 13x13 matrix"),
        ("cov-asym", "covariance is not symmetric"),
        ("cov-neg", "covariance is not positive semi-definite"),
        ("unc-mismatch", "does not match the covariance diagonal"),
        ("timestamp", "must be in UTC"),
        ("model", "model 'scara' is not supported"),
        ("bad-cosines", "gantry.parameters are invalid.*Z ram"),
    ],
)
def test_each_refusal_is_specific(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path, change: str, message: str
) -> None:
    """Content errors with a valid checksum (a buggy writer, not an edit) are still refused,
    each with its own message."""
    cal, _ = calibration
    doc = saved_doc(cal, tmp_path)
    mutate(doc, change)
    path = tmp_path / f"{change}.json"
    if change == "non-finite":
        path.write_text(json.dumps(doc))  # a checksum cannot be computed over Infinity
    else:
        write_doc(path, doc)
    with pytest.raises(CalibrationFileError, match=message) as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_l0_mismatch_and_other_refusals(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path
) -> None:
    cal, _ = calibration
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    with pytest.raises(CalibrationFileError, match=r"l0 = 2190\.0 mm, this cell has l0 = 2500"):
        load_calibration(path, expected_l0_mm=2500.0)
    with pytest.raises(CalibrationFileError, match="no such calibration file or bundled"):
        load_calibration("no-such-calibration")
    with pytest.raises(CalibrationFileError, match="cannot read file"):
        load_calibration(tmp_path / "missing.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(CalibrationFileError, match="must be a JSON object"):
        load_calibration(tmp_path / "list.json")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CalibrationFileError, match="not a text"):
        load_calibration(tmp_path / "bin.json")
    doc = json.loads(path.read_text())
    del doc["checksum"]
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match="missing 'checksum'"):
        load_calibration(path)


def test_save_refuses_what_could_not_be_loaded(
    calibration: tuple[Calibration, list[Placement]], tmp_path: Path
) -> None:
    cal, _ = calibration
    from dataclasses import replace

    with pytest.raises(CalibrationFileError, match="non-finite"):
        save_calibration(replace(cal, sensor_noise_mm=math.inf), tmp_path / "x.json")
    with pytest.raises(CalibrationFileError, match="ISO 8601"):
        save_calibration(replace(cal, created_at="yesterday"), tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def same_document(a: Any, b: Any, path: str = "") -> None:
    """Equal structure and strings, numbers equal to 1e-12 relative (libm may differ by an
    ulp across platforms, which would change the checksum but not the calibration)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            same_document(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            same_document(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-300), path
    else:
        assert a == b, path


def test_bundled_paper_table3_is_what_build_makes() -> None:
    assert "paper-table3" in bundled_calibrations()
    shipped = json.loads((BUNDLED / "paper-table3.json").read_text())
    rebuilt = build().to_document()
    same_document({k: v for k, v in shipped.items() if k != "checksum"}, rebuilt)
    cal = load_calibration("paper-table3", expected_l0_mm=2190.0)
    assert cal.method == "paper-monte-carlo"
    assert cal.covariance is None
    assert all(v is None for v in cal.standard_uncertainty.values())
    assert cal.gantry.k_x1 == 1.000232 and cal.gantry.k_z == 0.999828
    assert cal.gantry.s_y_mm == 302.385254 and cal.gantry.s_z_mm == 23.581665
    ang = cal.gantry.angles_deg()
    assert ang["theta_x"] == pytest.approx(0.004241, abs=1e-9)
    assert ang["psi_y"] == pytest.approx(89.618786, abs=1e-9)
    assert any("scrambled" in n for n in cal.source["notes"])
    assert any("no uncertainties" in n for n in cal.source["notes"])
    assert isinstance(cal.gantry, GantryParameters)
